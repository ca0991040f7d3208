"""Paper §5.1 (Newton in the control space) and §5.2 (calibration in the velocity space).

Truths are independent of the code under test: the simulator's PAPER_T_PLANNED_ACTUAL,
the GTSAM graph estimator, forward kinematics of the planned joints, finite differences of
rollouts, RK4 integration of eq. (35), and a Kabsch fit written here.
"""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion.control_newton import ControlSpaceProblem, d_matrix, solve
from fusion.errors import DegenerateGrid, UsageError
from fusion.estimators.base import covariance_from_information, fisher_information
from fusion.estimators.graph import graph
from fusion.estimators.velocity_space import (
    GridPoses,
    VelocitySpaceCalibration,
    calibrate_velocity_space,
    consistent_signs,
    encoder_models,
    grid_poses,
    velocity_space,
    velocity_space_problem,
)
from fusion.evaluation.synthesis import PAPER_T_PLANNED_ACTUAL, ZEBRA_ZERO_HOME, preset, simulate
from fusion.replan.control_space import joint_space_problem, plan_joint_path
from fusion.sensors import build_models
from tests.poses import pose_distance

HOME = np.array(ZEBRA_ZERO_HOME)


def assert_never_increases(history: np.ndarray) -> None:
    assert np.all(np.diff(history) <= 0.0), history


def finite_difference_D(problem: ControlSpaceProblem, u: np.ndarray, output, step=1e-6):
    """d output(rollout(u)[-1]) / d u.ravel() by central differences."""
    columns = []
    for j in range(u.size):
        du = np.zeros(u.size)
        du[j] = step
        plus = output(problem.rollout(u + du.reshape(u.shape))[-1])
        minus = output(problem.rollout(u - du.reshape(u.shape))[-1])
        columns.append((plus - minus) / (2 * step))
    return np.column_stack(columns)


# -- §5.1: joint-space path planning --------------------------------------------------------


def check_plan(robot, q_target: np.ndarray, horizon: float = 1.0, M: int = 10) -> None:
    T_target = robot.T_actual_tip(q_target)
    solution = plan_joint_path(robot, HOME, T_target, horizon=horizon, M=M, tol=1e-10)
    assert solution.converged
    assert solution.iterations <= 20
    assert solution.eps_norm <= 1e-8
    assert_never_increases(solution.eps_history)
    # Independent: integrate theta_dot = u ourselves, then forward kinematics.
    theta_T = HOME + (horizon / M) * solution.u.sum(axis=0)
    np.testing.assert_allclose(solution.x[-1], theta_T, atol=1e-12)
    dp, dR = pose_distance(robot.T_actual_tip(theta_T), T_target)
    assert dp <= 1e-8 and dR <= 1e-8


def test_joint_space_planning_reaches_a_pose(zebra):
    check_plan(zebra, HOME + np.array([0.4, -0.3, 0.25, 0.3, -0.35, 0.5]))
    solution = plan_joint_path(zebra, HOME, zebra.T_actual_tip(HOME + 0.3))
    assert solution.iterations >= 2 and solution.eps_history[0] > 0.05


@settings(max_examples=6, deadline=None)
@given(st.lists(st.floats(-0.5, 0.5), min_size=6, max_size=6))
def test_joint_space_planning_property(zebra, offset):
    check_plan(zebra, HOME + np.array(offset), horizon=2.0, M=8)


def test_joint_space_error_jacobian_matches_finite_differences(zebra):
    T_target = zebra.T_actual_tip(HOME + np.array([0.2, 0.1, -0.2, 0.3, 0.2, -0.4]))
    problem = joint_space_problem(zebra, HOME, T_target, horizon=1.0, M=3)
    u = np.random.default_rng(3).normal(scale=0.3, size=(3, 6))
    xs, Psi, Gamma = problem.linearize(u)
    D = d_matrix(Psi, Gamma, problem.error_jacobian(xs[-1]))
    np.testing.assert_allclose(D, finite_difference_D(problem, u, problem.error), atol=1e-7)


def test_frozen_linearization_is_exact_for_kinematic_control(zebra):
    problem = joint_space_problem(zebra, HOME, zebra.T_actual_tip(HOME + 0.1), M=4)
    frozen = replace(problem, linearization="frozen", discretize=None)
    u = np.random.default_rng(0).normal(size=(4, 6))
    _, Psi, Gamma = problem.linearize(u)
    _, Psi_f, Gamma_f = frozen.linearize(u)
    np.testing.assert_allclose(np.array(Psi_f), np.array(Psi), atol=1e-12)
    np.testing.assert_allclose(np.array(Gamma_f), np.array(Gamma), atol=1e-12)


def unicycle_problem(M: int = 4) -> ControlSpaceProblem:
    """x = [px, py, heading], u = [speed, turn rate]: A depends on x and u."""

    def f(x, u):
        return np.array([u[0] * np.cos(x[2]), u[0] * np.sin(x[2]), u[1]])

    def dfdx(x, u):
        A = np.zeros((3, 3))
        A[0, 2], A[1, 2] = -u[0] * np.sin(x[2]), u[0] * np.cos(x[2])
        return A

    def dfdu(x, u):
        return np.array([[np.cos(x[2]), 0.0], [np.sin(x[2]), 0.0], [0.0, 1.0]])

    return ControlSpaceProblem(
        f, dfdx, dfdu, x0=np.zeros(3), control_dim=2, horizon=2.0, M=M,
        x_desired=np.array([1.0, 0.5, 0.3]),
    )  # fmt: skip


def test_generic_D_M_matches_finite_differences_of_the_rollout():
    problem = unicycle_problem()
    u = np.random.default_rng(1).normal(size=(4, 2))
    _, Psi, Gamma = problem.linearize(u)
    np.testing.assert_allclose(
        d_matrix(Psi, Gamma), finite_difference_D(problem, u, lambda x: x), atol=1e-8
    )


def test_generic_solver_steers_a_nonlinear_system():
    solution = solve(unicycle_problem(M=6), tol=1e-12)
    assert solution.converged and solution.eps_norm <= 1e-12
    assert_never_increases(solution.eps_history)


def test_line_search_never_accepts_an_increase():
    # A bad first step (gamma = 8) must be cut back until ||eps|| decreases.
    solution = solve(unicycle_problem(M=6), tol=1e-12, step=8.0)
    assert_never_increases(solution.eps_history)
    assert np.all(solution.steps < 8.0) and solution.converged


# -- §5.2: the velocity space ---------------------------------------------------------------


@pytest.fixture(scope="module")
def paper_models(paper_simulation):
    cs = paper_simulation.calibration_set
    return build_models(cs)


@pytest.fixture(scope="module")
def encoders(paper_models):
    return encoder_models(paper_models)


@pytest.fixture(scope="module")
def calibration(encoders) -> VelocitySpaceCalibration:
    return calibrate_velocity_space(encoders)


def test_recovers_the_truth_and_agrees_with_the_graph(paper_models, encoders, calibration):
    assert len(encoders) == 18 and all(m.has_orientation for m in encoders)
    assert calibration.converged and calibration.iterations <= 10
    assert_never_increases(calibration.eps_history)
    assert calibration.eps_history[-1] <= 1e-12
    truth = PAPER_T_PLANNED_ACTUAL.pose3()
    assert max(pose_distance(calibration.T_planned_actual, truth)) <= 1e-6
    T_graph = graph(paper_models).T_planned_actual
    assert max(pose_distance(calibration.T_planned_actual, T_graph)) <= 1e-6


def test_the_motion_carries_the_actual_grid_onto_the_planned_grid(encoders, calibration):
    # x_i(T) = T_c(T) x_actual_i must be the planned grid (the relation of the module doc).
    T_c = calibration.transform_at(calibration.horizon)
    for m in encoders:
        np.testing.assert_allclose(T_c.transformFrom(m.p_actual_tip), m.p_planned_grid, atol=1e-9)
        R = T_c.rotation().compose(m.R_actual_tip)
        assert np.linalg.norm(gtsam.Rot3.Logmap(m.R_planned_grid.between(R))) <= 1e-9
    # ... and the solver's own state at T holds the same frame pose (eq. 33-34).
    x_T = calibration.solution.x[-1]
    np.testing.assert_allclose(x_T[:3], T_c.translation(), atol=1e-12)


#: [m, rad] pose_distance of a pose to itself: R^T R and its Logmap leave a few ulp of
#: round-off, CPU-dependent (3.9e-31 seen); one interval of the motion moves T_c by
#: ~8e-3.
SAME_POSE = 1e-12


def test_transform_at_the_horizon_is_the_estimate(calibration):
    T = calibration.T_planned_actual
    assert max(pose_distance(calibration.transform_at(calibration.horizon), T)) <= SAME_POSE
    assert max(pose_distance(calibration.transform_at(7.0), T)) <= SAME_POSE
    assert max(pose_distance(calibration.transform_at(0.0), gtsam.Pose3())) <= SAME_POSE
    # Exact: outside [0, T) the twist is the literal zero vector, not a computed one.
    np.testing.assert_array_equal(calibration.twist_at(calibration.horizon), np.zeros(6))
    np.testing.assert_array_equal(calibration.twist_at(9.0), np.zeros(6))
    assert calibration.twists.shape == (50, 6) and calibration.horizon == 5.0


def twist_by_differences(calibration: VelocitySpaceCalibration, t: float, dt: float = 1e-5):
    """(p_dot, omega) with R_dot = [omega]x R, from T_c at t +- dt."""
    before, after = calibration.transform_at(t - dt), calibration.transform_at(t + dt)
    p_dot = (np.asarray(after.translation()) - np.asarray(before.translation())) / (2 * dt)
    omega = gtsam.Rot3.Logmap(after.rotation().compose(before.rotation().inverse())) / (2 * dt)
    return np.concatenate([p_dot, omega])


def test_transform_at_is_the_integral_of_twist_at(calibration):
    twists = np.random.default_rng(5).normal(scale=[0.02] * 3 + [0.2] * 3, size=(10, 6))
    varying = VelocitySpaceCalibration.from_twists(2.0, twists)
    for motion in (calibration, varying):
        h = motion.horizon / motion.M
        for t in np.linspace(0.0, motion.horizon, 23)[1:-1]:
            if min(t % h, h - t % h) < 1e-4:
                continue  # straddles a knot
            np.testing.assert_allclose(
                twist_by_differences(motion, t), motion.twist_at(t), atol=1e-7
            )


def test_spatial_twist_satisfies_the_definition():
    twists = np.random.default_rng(6).normal(scale=0.1, size=(4, 6))
    motion = VelocitySpaceCalibration.from_twists(1.0, twists)
    t, dt = 0.37, 1e-6
    T_dot = (motion.transform_at(t + dt).matrix() - motion.transform_at(t - dt).matrix()) / (2 * dt)
    hat = T_dot @ np.linalg.inv(motion.transform_at(t).matrix())  # (dT/dt) T^-1
    spatial = motion.spatial_twist_at(t)
    np.testing.assert_allclose(hat[:3, 3], spatial[:3], atol=1e-8)
    np.testing.assert_allclose(hat[[2, 0, 1], [1, 2, 0]], spatial[3:], atol=1e-8)


def test_exact_flow_matches_rk4_integration_of_eq_35(encoders):
    grid = grid_poses(encoders)
    problem = velocity_space_problem(grid, horizon=1.0, M=3)
    reference = replace(problem, flow=None, discretize=None, substeps=200)
    u = np.random.default_rng(2).normal(scale=[0.05] * 3 + [0.3] * 3, size=(3, 6))
    x_exact, Psi, Gamma = problem.linearize(u)
    x_rk4, Psi_rk4, Gamma_rk4 = reference.linearize(u)
    np.testing.assert_allclose(x_exact, x_rk4, atol=1e-12)
    for k in range(3):
        np.testing.assert_allclose(Psi[k].toarray(), Psi_rk4[k], atol=1e-11)
        np.testing.assert_allclose(Gamma[k], Gamma_rk4[k], atol=1e-11)


def test_velocity_space_D_M_matches_finite_differences(encoders):
    problem = velocity_space_problem(grid_poses(encoders[:5]), horizon=1.0, M=3)
    u = np.random.default_rng(4).normal(scale=[0.05] * 3 + [0.3] * 3, size=(3, 6))
    _, Psi, Gamma = problem.linearize(u)
    np.testing.assert_allclose(
        d_matrix(Psi, Gamma), finite_difference_D(problem, u, lambda x: x), atol=1e-8
    )


def test_a_quaternion_of_the_other_sign_gives_the_same_answer(encoders, calibration):
    grid = grid_poses(encoders)
    flip = np.ones((len(grid.oriented), 1))
    flip[[2, 11]] = -1.0
    for changed in (
        replace(grid, q_planned=grid.q_planned * flip),
        replace(grid, q_actual=grid.q_actual * flip),
    ):
        other = calibrate_velocity_space(changed)
        assert other.converged
        assert max(pose_distance(other.T_planned_actual, calibration.T_planned_actual)) <= 1e-12


def test_consistent_signs_agree_on_the_implied_rotation():
    rng = np.random.default_rng(8)
    R = gtsam.Rot3.AxisAngle(np.array([0.0, 0.6, 0.8]), 3.0)  # near pi: w ~ 0.07
    q_actual, q_planned = [], []
    for _ in range(6):
        R_a = gtsam.Rot3.Expmap(rng.normal(size=3))
        q_actual.append(rng.choice([-1, 1]) * quaternion_of(R_a))
        q_planned.append(rng.choice([-1, 1]) * quaternion_of(R.compose(R_a)))
    signed = consistent_signs(np.array(q_actual), np.array(q_planned))
    implied = [
        quaternion_product(qp, qa * [1, -1, -1, -1])
        for qp, qa in zip(signed, q_actual, strict=True)
    ]
    for q in implied:
        np.testing.assert_allclose(q, implied[0], atol=1e-12)
    assert implied[0][0] >= 0


def quaternion_of(R: gtsam.Rot3) -> np.ndarray:
    q = R.toQuaternion()
    return np.array([q.w(), q.x(), q.y(), q.z()])


def quaternion_product(a, b) -> np.ndarray:
    """Hamilton product a * b of [w, x, y, z] quaternions."""
    wa, va, wb, vb = a[0], np.asarray(a[1:]), b[0], np.asarray(b[1:])
    return np.concatenate([[wa * wb - va @ vb], wa * vb + wb * va + np.cross(va, vb)])


def test_pose_lists_give_the_same_answer(encoders, calibration):
    planned = [gtsam.Pose3(m.R_planned_grid, m.p_planned_grid) for m in encoders]
    actual = [gtsam.Pose3(m.R_actual_tip, m.p_actual_tip) for m in encoders]
    other = calibrate_velocity_space((planned, actual), horizon=5.0, M=50)
    assert max(pose_distance(other.T_planned_actual, calibration.T_planned_actual)) <= 1e-12


def kabsch(p_actual: np.ndarray, p_planned: np.ndarray) -> gtsam.Pose3:
    """Unweighted least-squares rigid fit p_planned ~ R p_actual + t."""
    ca, cp = p_actual.mean(axis=0), p_planned.mean(axis=0)
    U, _, Vt = np.linalg.svd((p_planned - cp).T @ (p_actual - ca))
    S = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    R = U @ S @ Vt
    return gtsam.Pose3(gtsam.Rot3(R), cp - R @ ca)


def test_noisy_positions_give_the_least_squares_fit(paper_experiment):
    # paper-experiment: N = 50 points without orientation, noisy encoders.
    models = encoder_models(build_models(paper_experiment.calibration_set))
    result = calibrate_velocity_space(models)
    assert result.converged and result.eps_history[-1] > 1e-5  # inconsistent data
    assert_never_increases(result.eps_history)
    grid = grid_poses(models)
    T_fit = kabsch(grid.p_actual, grid.p_planned)
    assert max(pose_distance(result.T_planned_actual, T_fit)) <= 1e-9


def test_estimate_conversion(paper_models, encoders):
    estimate = velocity_space(paper_models)
    assert estimate.estimator == "velocity-space" and estimate.sensors == ("encoders",)
    truth = PAPER_T_PLANNED_ACTUAL.pose3()
    assert max(pose_distance(estimate.T_planned_actual, truth)) <= 1e-6
    expected = covariance_from_information(
        fisher_information(encoders, estimate.T_planned_actual), encoders
    )
    np.testing.assert_allclose(estimate.covariance, expected, rtol=1e-12)
    # The graph on the same readings reports (nearly) the same covariance.
    np.testing.assert_allclose(estimate.covariance, graph(encoders).covariance, rtol=1e-4)
    assert len(estimate.history) == estimate.iterations + 1


def test_control_signals_for_fig_5(calibration):
    t, v_c, omega_c = calibration.control_signals()
    assert t.shape == (51,) and v_c.shape == omega_c.shape == (50, 3)
    h = t[1] - t[0]
    # The integrals of the signals give the estimate's translation (eq. 31).
    np.testing.assert_allclose(
        h * v_c.sum(axis=0), calibration.T_planned_actual.translation(), atol=1e-12
    )


def test_degenerate_and_wrong_inputs(paper_models):
    collinear = GridPoses(
        p_actual=np.array([[0.1 * i, 0.0, 0.0] for i in range(4)]),
        p_planned=np.array([[0.1 * i, 0.01, 0.0] for i in range(4)]),
        oriented=np.zeros(0, dtype=int),
        q_actual=np.zeros((0, 4)),
        q_planned=np.zeros((0, 4)),
    )
    with pytest.raises(DegenerateGrid):
        calibrate_velocity_space(collinear)
    with pytest.raises(UsageError):
        velocity_space([m for m in paper_models if m.sensor != "encoders"])
    with pytest.raises(ValueError):
        GridPoses(np.zeros((3, 3)), np.zeros((2, 3)), np.zeros(0), np.zeros((0, 4)), np.zeros(0))


def test_noisy_grids_converge_to_the_least_squares_optimum():
    """On noisy data |eps| cannot reach zero; the solver must still say it converged."""
    from dataclasses import replace as replace_config

    from fusion.estimators.velocity_space import velocity_space

    for seed in range(10):
        cs = simulate(replace_config(preset("paper-experiment"), seed=seed)).calibration_set
        estimate = velocity_space(build_models(cs, sensors=["encoders"]))
        assert estimate.converged, seed
        assert estimate.nees(cs.truth.pose3()) < 200  # near the truth, not stuck far off
