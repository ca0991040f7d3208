"""Replanning and kinematic control (paper §4, §5.3) against independent truth.

Truth here is computed apart from the code under test: the paper's circle formula written
out, FK of the recorded joints composed with the true base error, numerical derivatives
of poses, arm-length geometry for reach, and the simulator's true base error for the Monte
Carlo coverage.
"""

from __future__ import annotations

import csv
from dataclasses import replace

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from fusion.errors import JointLimitError
from fusion.estimators.graph import graph
from fusion.estimators.velocity_space import calibrate_velocity_space, encoder_models
from fusion.evaluation.synthesis import (
    PAPER_T_PLANNED_ACTUAL,
    ZEBRA_ZERO_HOME,
    preset,
    simulate,
)
from fusion.geometry import R_TOOL_DOWN, adjoint_v_omega
from fusion.replan.cartesian import (
    CartesianLaw,
    DampedInverse,
    closed_loop_rates,
    open_loop_rates,
    replanned_position,
    replanned_velocity,
)
from fusion.replan.control import (
    PoseLaw,
    VelocitySpaceLaw,
    calibration_spatial_twist,
    composed_spatial_velocity,
    orientation_error,
    pose_control_rates,
    predicted_tip_error_covariance,
    spatial_twist,
    tip_error_jacobian,
    velocity_space_rates,
)
from fusion.replan.simulation import (
    UnreachableTrajectoryError,
    rotation_angles,
    simulate_replan,
)
from fusion.replan.trajectories import (
    CIRCLE_CENTRE,
    CircleTrajectory,
    JointTrajectory,
    TrajectoryFormatError,
    read_trajectory_csv,
    write_trajectory_csv,
)
from fusion.sensors import build_models

T_PAPER = PAPER_T_PLANNED_ACTUAL.pose3()
IDENTITY = gtsam.Pose3()
HOME = np.array(ZEBRA_ZERO_HOME)
R0, W0 = 0.075, np.pi / 5  # paper §6
#: A tool tilt slerped in over the circle, so the orientation loop has work to do.
R_TILTED = gtsam.Rot3.Rz(1.0).compose(gtsam.Rot3.Ry(0.4)).compose(R_TOOL_DOWN)


def paper_circle(t):
    """Paper §6 written out: c + [r0 sin(w0 t), 0, r0 cos(w0 t)]."""
    t = np.atleast_1d(t)
    return np.asarray(CIRCLE_CENTRE) + R0 * np.column_stack([np.sin(W0 * t), 0 * t, np.cos(W0 * t)])


def true_tip(robot, q, T_true):
    """The tip in the planned frame from FK of recorded joints and the true base error."""
    return T_true.compose(robot.T_actual_tip(q))


class StandInCalibration:
    """A velocity-space calibration with a constant signal: ``v_c = p_bb1 / H``, ``omega_c =
    Log(R_bb1) / H``, integrated exactly (eq. 31-32: ``p = v_c t``, ``R = Exp(omega_c t)``)."""

    def __init__(self, T: gtsam.Pose3, horizon: float = 5.0) -> None:
        self.horizon = horizon
        self.T_planned_actual = T
        self.v = np.asarray(T.translation()) / horizon
        self.w = gtsam.Rot3.Logmap(T.rotation()) / horizon

    def twist_at(self, t: float) -> np.ndarray:
        return np.r_[self.v, self.w] if 0.0 <= t < self.horizon else np.zeros(6)

    def transform_at(self, t: float) -> gtsam.Pose3:
        s = min(max(t, 0.0), self.horizon)
        return gtsam.Pose3(gtsam.Rot3.Expmap(self.w * s), self.v * s)


def numeric_spatial_velocity(T_of_t, t, h=1e-5):
    """``(T_dot T^-1)^vee`` as ``[v, omega]`` by central differences on the group."""
    xi = gtsam.Pose3.Logmap(T_of_t(t + h).compose(T_of_t(t - h).inverse())) / (2 * h)
    return np.r_[xi[3:], xi[:3]]  # gtsam's [omega, v] -> [v, omega]


def ramp(robot, rates, duration):
    """Joint plan ``theta(t) = home + t * rates``."""
    rates = np.asarray(rates, float)
    return JointTrajectory(
        robot,
        lambda t: HOME + np.outer(t, rates),
        lambda t: np.tile(rates, (len(t), 1)),
        duration,
    )


# -- trajectories --------------------------------------------------------------------------


@pytest.mark.parametrize("T", [IDENTITY, T_PAPER], ids=["planned", "actual"])
def test_circle_centre_is_reachable_from_both_bases(zebra, T):
    """72 points of the circle, tool down, chained IK within the limits, away from limits
    and singularities (the documented choice of CIRCLE_CENTRE)."""
    q = HOME.copy()
    x, y, _ = T.transformTo(paper_circle(0.0)[0])
    q[0] = np.arctan2(y, x)
    for t in np.arange(72) * (2 * np.pi / W0) / 72:
        target = T.between(gtsam.Pose3(R_TOOL_DOWN, paper_circle(t)[0]))
        q = zebra.ik(target, q, tol=1e-10)
        assert zebra.within_limits(q)
        reached = T.compose(zebra.T_actual_tip(q))
        assert np.linalg.norm(reached.translation() - paper_circle(t)[0]) < 1e-9
        assert np.min(np.minimum(q - zebra.lower, zebra.upper - q)) > 0.3
        assert np.linalg.svd(zebra.jacobian_actual(q), compute_uv=False)[-1] > 0.09


def test_circle_samples_the_paper_formula_and_its_derivatives():
    circle = CircleTrajectory(orientation_end=R_TILTED, duration=10.0)
    t = np.array([0.0, 0.3, 2.5, 4.99, 7.0])
    s = circle.sample(t)
    assert np.allclose(s.p, paper_circle(t), atol=1e-15)
    h = 1e-6
    for i, ti in enumerate(t[1:], start=1):
        dp = (paper_circle(ti + h) - paper_circle(ti - h))[0] / (2 * h)
        assert np.allclose(s.v[i], dp, atol=1e-8)
        dR = circle.pose(ti + h).rotation().compose(circle.pose(ti - h).rotation().inverse())
        assert np.allclose(s.omega[i], gtsam.Rot3.Logmap(dR) / (2 * h), atol=1e-8)
    assert circle.pose(0.0).rotation().equals(R_TOOL_DOWN, 1e-12)
    assert circle.pose(10.0).rotation().equals(R_TILTED, 1e-12)
    assert np.allclose(circle.twist(0.0)[1], 0) and np.allclose(circle.twist(10.0)[1], 0)


def test_joint_trajectory_is_fk_and_its_jacobian(zebra):
    """Paper eq. (18)-(19): p_bd = k(theta_bd), p_bd_dot = J_p theta_bd_dot."""
    rates = np.array([0.1, -0.05, 0.08, 0.2, -0.1, 0.3])
    plan = ramp(zebra, rates, 2.0)
    h = 1e-6
    for t in (0.0, 0.7, 1.9):
        theta = HOME + t * rates
        assert plan.pose(t).equals(zebra.T_actual_tip(theta), 1e-12)
        dp = (zebra.p_actual_tip(theta + h * rates) - zebra.p_actual_tip(theta - h * rates)) / (
            2 * h
        )
        v, omega = plan.twist(t)
        assert np.allclose(v, dp, atol=1e-8)
        R_plus = zebra.T_actual_tip(theta + h * rates).rotation()
        R_minus = zebra.T_actual_tip(theta - h * rates).rotation()
        assert np.allclose(omega, gtsam.Rot3.Logmap(R_plus.compose(R_minus.inverse())) / (2 * h))


def test_sampled_plans_rest_outside_their_span(zebra, tmp_path):
    rates = np.array([0.1, 0.1, -0.1, 0.2, 0.1, 0.3])
    t = np.linspace(0.0, 2.0, 9)
    plan = JointTrajectory.from_samples(zebra, t, HOME + np.outer(np.sin(t), rates))
    assert plan.duration == 2.0
    assert plan.pose(0.5).equals(zebra.T_actual_tip(HOME + np.sin(0.5) * rates), 1e-12)  # a knot
    assert plan.pose(3.0).equals(plan.pose(2.0), 1e-12)
    assert np.allclose(np.r_[plan.twist(3.0)], 0) and not np.allclose(np.r_[plan.twist(1.9)], 0)
    path = tmp_path / "line.csv"
    path.write_text("t,x,y,z\n0,0.0,0.38,0.155\n2,0.1,0.38,0.155\n")
    line = read_trajectory_csv(path)
    assert np.allclose(line.pose(5.0).translation(), [0.1, 0.38, 0.155])
    assert np.allclose(np.r_[line.twist(5.0)], 0) and np.allclose(line.twist(1.0)[0], [0.05, 0, 0])


def test_csv_round_trip_interpolates_the_circle(tmp_path):
    circle = CircleTrajectory(orientation_end=R_TILTED, duration=10.0)
    path = tmp_path / "circle.csv"
    write_trajectory_csv(circle, np.linspace(0, 10, 1001), path)
    loaded = read_trajectory_csv(path)
    assert loaded.duration == 10.0
    t = np.linspace(0.05, 9.95, 37)
    got, want = loaded.sample(t), circle.sample(t)
    assert np.max(np.abs(got.p - want.p)) < 1e-8  # cubic spline at 100 Hz
    assert np.max(np.abs(got.v - want.v)) < 1e-6
    assert np.max(rotation_angles(np.transpose(got.R, (0, 2, 1)) @ want.R)) < 1e-6
    assert np.max(np.abs(got.omega - want.omega)) < 1e-3  # piecewise-constant rate


def test_csv_position_only_holds_the_given_orientation(tmp_path):
    path = tmp_path / "line.csv"
    path.write_text("# a straight line\nt,x,y,z\n0,0.0,0.38,0.155\n\n2,0.1,0.38,0.155\n")
    loaded = read_trajectory_csv(path, orientation=R_TILTED)
    assert np.allclose(loaded.pose(1.0).translation(), [0.05, 0.38, 0.155])
    assert loaded.pose(1.0).rotation().equals(R_TILTED, 1e-12)
    assert np.allclose(loaded.twist(0.5)[0], [0.05, 0, 0])


@pytest.mark.parametrize(
    ("text", "where", "value"),
    [
        ("t,x,y,z\n0,0,0,0\n1,0,abc,0\n", "row 3, column y", "abc"),
        ("t,x,y,z\n0,0,0,0\n1,0,nan,0\n", "row 3, column y", "nan"),
        ("t,x,y\n0,0,0\n1,0,0\n", "row 1", "t,x,y"),
        ("t,x,y,z\n0,0,0,0\n1,0,0\n", "row 3", "1,0,0"),
        ("t,x,y,z\n0,0,0,0\n2,0,0,0\n2,1,0,0\n", "row 4, column t", "2.0"),
        ("t,x,y,z\n0.5,0,0,0\n2,0,0,0\n", "row 2, column t", "0.5"),
        ("t,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n1,0,0,0,0.9,0,0,0\n", "row 3, columns", "0.9"),
    ],
)
def test_csv_errors_name_file_row_column_and_value(tmp_path, text, where, value):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(TrajectoryFormatError) as info:
        read_trajectory_csv(path)
    message = str(info.value)
    assert str(path) in message and where in message and value in message


def test_csv_errors_for_missing_or_short_files(tmp_path):
    with pytest.raises(TrajectoryFormatError, match="cannot read"):
        read_trajectory_csv(tmp_path / "missing.csv")
    (tmp_path / "one.csv").write_text("t,x,y,z\n0,0,0,0\n")
    with pytest.raises(TrajectoryFormatError, match="too few samples"):
        read_trajectory_csv(tmp_path / "one.csv")


# -- equations -----------------------------------------------------------------------------


def test_replanned_position_and_velocity_map_back_to_the_plan():
    """Eq. (20)-(21): the replanned point, seen from the actual base, is the planned one."""
    p_bd, v_bd = paper_circle([0.0, 1.0, 2.0]), np.array([[0.1, -0.2, 0.3]] * 3)
    p_b1d = replanned_position(T_PAPER, p_bd)
    for p_a, p_b in zip(p_b1d, p_bd, strict=True):
        assert np.allclose(T_PAPER.transformFrom(p_a), p_b, atol=1e-15)
    assert np.allclose(replanned_velocity(T_PAPER, v_bd) @ T_PAPER.rotation().matrix().T, v_bd)


@pytest.mark.parametrize("rotating", [True, False], ids=["eq43", "eq38"])
def test_velocity_mapping_against_finite_differences(zebra, rotating):
    """Eq. (43) (and eq. 38 for a fixed T): the spatial velocity of T_c(t) T_b1e(t)."""
    calibration = StandInCalibration(T_PAPER)
    rates = np.array([0.2, -0.1, 0.15, 0.3, -0.2, 0.25])

    def T_c(t):
        return calibration.transform_at(t) if rotating else T_PAPER

    def T_b1e(t):
        return zebra.T_actual_tip(HOME + t * rates)

    for t in (0.5, 2.0, 4.0):
        numeric = numeric_spatial_velocity(lambda s: T_c(s).compose(T_b1e(s)), t)
        p_b1e = T_b1e(t).translation()
        V_b1e = spatial_twist(*np.split(zebra.jacobian_actual(HOME + t * rates) @ rates, 2), p_b1e)
        twist_c = calibration.twist_at(t) if rotating else np.zeros(6)
        V_c = calibration_spatial_twist(twist_c, T_c(t).translation())
        assert np.allclose(composed_spatial_velocity(V_c, T_c(t), V_b1e), numeric, atol=1e-8)
        if rotating:  # eq. (31)'s v_c is not the spatial velocity's linear part
            wrong = composed_spatial_velocity(twist_c, T_c(t), V_b1e)
            assert np.linalg.norm(wrong - numeric) > 1e-5  # 1000 x the tolerance above


def test_adjoint_is_the_paper_matrix():
    """Eq. (43): Ad_T = [[R, [p]x R], [0, R]] on [v, omega]."""
    R, p = T_PAPER.rotation().matrix(), T_PAPER.translation()
    P = np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]])
    assert np.allclose(adjoint_v_omega(T_PAPER), np.block([[R, P @ R], [np.zeros((3, 3)), R]]))


def test_orientation_error_turns_toward_the_desired_orientation():
    """Eq. (42) in the stable order: omega = K e reduces the error (the paper's literal
    q_e * q_d^-1 has the opposite sign)."""
    R_d = R_TILTED.matrix()
    phi = np.array([0.3, -0.2, 0.1])
    R_e = gtsam.Rot3.Expmap(phi).matrix() @ R_d  # current = Exp(phi) desired
    e = orientation_error(R_d, R_e)
    assert np.allclose(e, -np.sin(np.linalg.norm(phi) / 2) * phi / np.linalg.norm(phi))
    R_next = gtsam.Rot3.Expmap(0.01 * e).matrix() @ R_e  # one small step of omega = e
    angle = rotation_angles(np.array([R_d.T @ R_e, R_d.T @ R_next]))
    assert angle[1] < angle[0]
    paper = (gtsam.Rot3(R_e).compose(gtsam.Rot3(R_d).inverse())).toQuaternion()  # q_e q_d^-1
    sign = 1 if paper.w() >= 0 else -1
    assert np.allclose(sign * np.array([paper.x(), paper.y(), paper.z()]), -e)
    assert np.allclose(orientation_error(R_d, R_d), 0)


def test_plans_agree_with_the_literal_equations(zebra):
    """The pre-sampled command (ControlPlan) against eq. (23), (38)-(42), (43)-(44) spelled out."""
    circle = CircleTrajectory(orientation_end=R_TILTED, duration=10.0)
    calibration = StandInCalibration(T_PAPER)
    damping = DampedInverse()
    rng = np.random.default_rng(3)
    t = np.array([0.4, 2.2, 4.7, 6.0])
    s = circle.sample(t)
    plans = {
        "cartesian": CartesianLaw(T_PAPER).plan(s),
        "pose": PoseLaw(T_PAPER).plan(s),
        "velocity": VelocitySpaceLaw(calibration).plan(s),
    }
    for i, ti in enumerate(t):
        q = HOME + rng.normal(scale=0.1, size=6)
        T_b1e = zebra.T_actual_tip(q)
        p, R = T_b1e.translation(), T_b1e.rotation().matrix()
        T_bd = circle.pose(ti)
        v_bd, omega_bd = circle.twist(ti)
        J = zebra.jacobian_actual(q)
        fast = damping.solve(J[:3], plans["cartesian"].command(i, p, R))[0]
        literal = closed_loop_rates(zebra, q, T_PAPER, T_bd.translation(), v_bd)
        assert np.allclose(fast, literal, atol=1e-12)
        fast = damping.solve(J, plans["pose"].command(i, p, R))[0]
        literal = pose_control_rates(zebra, q, T_PAPER, T_bd, v_bd, omega_bd)
        assert np.allclose(fast, literal, atol=1e-10)
        fast = damping.solve(J, plans["velocity"].command(i, p, R))[0]
        literal = velocity_space_rates(
            zebra, q, calibration.transform_at(ti), calibration.twist_at(ti), T_bd, v_bd, omega_bd
        )
        assert np.allclose(fast, literal, atol=1e-10)
    open_loop = open_loop_rates(zebra, q, T_PAPER, v_bd)
    assert np.allclose(open_loop, damping.solve(J[:3], replanned_velocity(T_PAPER, v_bd))[0])


def test_damped_inverse_is_the_pseudo_inverse_until_the_threshold():
    rng = np.random.default_rng(0)
    J, x = rng.normal(size=(3, 6)), rng.normal(size=3)
    damping = DampedInverse()
    q_dot, s_min = damping.solve(J, x)
    assert np.allclose(q_dot, np.linalg.pinv(J) @ x)
    assert s_min == pytest.approx(np.linalg.svd(J, compute_uv=False)[-1])
    J6, x6 = rng.normal(size=(6, 6)), rng.normal(size=6)
    s_min6 = damping.solve(J6, x6)[1]
    assert np.allclose(damping.solve_near(J6, x6, s_min6), np.linalg.solve(J6, x6))
    singular = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 1e-9])
    q_dot, s_min = damping.solve(singular, np.ones(6))
    assert s_min == pytest.approx(1e-9)
    assert np.max(np.abs(q_dot)) <= 1 / (2 * damping.max_damping) + 1e-9
    assert np.allclose(damping.solve_near(singular, np.ones(6), s_min), q_dot, rtol=1e-6)


# -- tracking with the exact T (acceptance) ------------------------------------------------


@pytest.fixture(scope="module")
def exact_runs(zebra):
    """Both laws on the circle with the true T, from a start 0.05 rad off on every joint."""
    runs = {}
    for name, law, trajectory in [
        ("cartesian", CartesianLaw(T_PAPER), CircleTrajectory(duration=10.0)),
        ("pose", PoseLaw(T_PAPER), CircleTrajectory(orientation_end=R_TILTED, duration=10.0)),
    ]:
        start = T_PAPER.between(trajectory.pose(0.0))
        q0 = zebra.ik(start, HOME, tol=1e-12) + 0.05
        runs[name] = (simulate_replan(zebra, trajectory, law, T_PAPER, q0=q0), trajectory)
    return runs


@pytest.mark.parametrize("name", ["cartesian", "pose"])
def test_exact_T_tracks_the_circle(zebra, exact_runs, name):
    run, _ = exact_runs[name]
    independent = np.array(
        [
            np.linalg.norm(true_tip(zebra, run.q[k], T_PAPER).translation() - paper_circle(tk))
            for k, tk in zip(range(0, len(run.t), 250), run.t[::250], strict=True)
        ]
    )
    t = run.t[::250]
    assert independent[0] > 0.01  # a real initial error to converge from
    assert np.allclose(independent, run.position_error_norm[::250], atol=1e-12)
    assert np.max(independent[t >= 1.0]) < 1e-4
    assert np.max(independent[t >= 5.0]) < 1e-6
    assert run.max_position_error_after(5.0) < 1e-6
    assert 0.0 < run.converge_time < 1.0


def test_exact_T_pose_control_holds_the_orientation(zebra, exact_runs):
    run, trajectory = exact_runs["pose"]
    for k in range(5000, len(run.t), 500):
        R_true = true_tip(zebra, run.q[k], T_PAPER).rotation()
        R_want = trajectory.pose(run.t[k]).rotation()
        assert np.linalg.norm(gtsam.Rot3.Logmap(R_want.between(R_true))) < 1e-6
    assert run.max_orientation_error_after(5.0) < 1e-6
    assert run.orientation_error[0] > 0.01


def test_euler_commands_lag_where_the_midpoint_does_not(zebra):
    """Why the midpoint rule: plain Euler leaves a steady lag ~ h a / (2 K) above 1e-6 rad."""
    trajectory = CircleTrajectory(orientation_end=R_TILTED, duration=6.0)
    errors = {}
    for integrator in ("euler", "midpoint"):
        run = simulate_replan(
            zebra, trajectory, PoseLaw(T_PAPER), T_PAPER, q_guess=HOME, integrator=integrator
        )
        errors[integrator] = run.max_orientation_error_after(2.0)
    assert errors["euler"] > 1e-6 > 10 * errors["midpoint"]


# -- tracking with T unknown (velocity space) ----------------------------------------------


def test_velocity_space_control_catches_up_by_the_horizon(zebra):
    """Eq. (43)-(44): starting as if the base were where planned, the tip reaches the
    planned circle when T_c(t) reaches the estimate at the 5 s horizon."""
    calibration = StandInCalibration(T_PAPER, horizon=5.0)
    run = simulate_replan(
        zebra, CircleTrajectory(duration=7.0), VelocitySpaceLaw(calibration), T_PAPER, q_guess=HOME
    )
    at = {tk: true_tip(zebra, run.q[round(tk * 1000)], T_PAPER) for tk in (0.0, 4.0, 5.0, 7.0)}
    error = {tk: np.linalg.norm(T.translation() - paper_circle(tk)[0]) for tk, T in at.items()}
    assert error[0.0] > 0.05 and error[4.0] > 1e-3
    assert error[5.0] <= 1e-4 and error[7.0] <= 1e-4
    assert run.max_position_error_after(5.0) <= 1e-4


def test_velocity_space_control_with_the_real_calibration(zebra, paper_simulation):
    cs = paper_simulation.calibration_set
    calibration = calibrate_velocity_space(encoder_models(build_models(cs)))
    T_true = cs.truth.pose3()
    run = simulate_replan(
        zebra, CircleTrajectory(duration=6.0), VelocitySpaceLaw(calibration), T_true, q_guess=HOME
    )
    assert run.position_error_norm[0] > 0.05
    assert run.max_position_error_after(calibration.horizon) <= 1e-4


# -- estimated T: the covariance's prediction ----------------------------------------------


def test_tip_error_jacobian_is_the_first_order_effect_of_the_base_error(zebra):
    T_est = T_PAPER
    p_b1d = replanned_position(T_est, paper_circle(1.0)[0])
    R_b1d = T_est.rotation().inverse().compose(R_TILTED)
    xi = np.array([2e-4, -1e-4, 3e-4, 5e-5, -4e-5, 6e-5])
    T_true = T_est.compose(gtsam.Pose3.Expmap(xi))
    tip = T_true.compose(gtsam.Pose3(R_b1d, p_b1d))  # where the commanded tip really is
    dp = tip.translation() - paper_circle(1.0)[0]
    dtheta = gtsam.Rot3.Logmap(tip.rotation().compose(R_TILTED.inverse()))
    predicted = tip_error_jacobian(T_est, p_b1d) @ xi
    assert np.allclose(predicted, np.r_[dp, dtheta], atol=1e-7)  # second order: |xi|^2 ~ 1e-7
    assert np.linalg.norm(np.r_[dp, dtheta]) > 1e-4


def test_monte_carlo_tracking_error_within_the_predicted_bound(zebra):
    """60 noisy calibrations (paper-experiment, graph estimate): run with the estimate,
    measure with the truth. The tip position error's Mahalanobis distance under the
    predicted covariance stays within the 3-sigma bound (chi-square, 3 dof, 99.73 %) in
    >= 99 % of the samples. The orientation error likewise, allowing one miss in 60 (for a
    consistent estimator two or more misses have probability 1.2 %)."""
    bound = chi2.ppf(0.9973, 3)
    circle = CircleTrajectory()
    d2_position, d2_orientation = [], []
    for seed in range(60):
        cs = simulate(replace(preset("paper-experiment"), seed=seed)).calibration_set
        T_true, estimate = cs.truth.pose3(), graph(build_models(cs))
        T_est = estimate.T_planned_actual
        run = simulate_replan(
            zebra, circle, PoseLaw(T_est), T_true, duration=1.0, rate=250, q_guess=HOME
        )
        tip = true_tip(zebra, run.q[-1], T_true)
        dp = tip.translation() - paper_circle(run.t[-1])[0]
        R_bd = circle.pose(run.t[-1]).rotation()
        dtheta = gtsam.Rot3.Logmap(tip.rotation().compose(R_bd.inverse()))
        p_b1d = replanned_position(T_est, paper_circle(run.t[-1])[0])
        C = predicted_tip_error_covariance(T_est, estimate.covariance, p_b1d)
        d2_position.append(dp @ np.linalg.solve(C[:3, :3], dp))
        d2_orientation.append(dtheta @ np.linalg.solve(C[3:, 3:], dtheta))
    d2_position, d2_orientation = np.array(d2_position), np.array(d2_orientation)
    assert np.mean(d2_position <= bound) >= 0.99
    assert np.sum(d2_orientation > bound) <= 1
    for d2 in (d2_position, d2_orientation):
        assert 2.0 < np.mean(d2) < 4.0  # chi-square(3) mean 3: the bound is not loose either


# -- safety --------------------------------------------------------------------------------


def test_joint_limit_found_before_motion(zebra):
    """The tool roll turns at 1 rad/s from 0: it would pass its pi limit at t = pi s."""
    plan = ramp(zebra, [0, 0, 0, 0, 0, 1.0], 5.0)
    with pytest.raises(JointLimitError) as info:
        simulate_replan(zebra, plan, PoseLaw(IDENTITY), IDENTITY, q0=HOME)
    error = info.value
    assert error.before_motion and error.joint == "tool_roll" and error.limit == np.pi
    assert np.pi <= error.time <= np.pi + 5.0 / 72 + 1e-9
    assert error.joint_value > np.pi
    assert "tool_roll" in str(error) and f"{error.time:.4f}" in str(error)


def test_joint_limit_found_during_motion(zebra):
    plan = ramp(zebra, [0, 0, 0, 0, 0, 1.0], 5.0)
    with pytest.raises(JointLimitError) as info:
        simulate_replan(zebra, plan, PoseLaw(IDENTITY), IDENTITY, q0=HOME, check_reachability=False)
    error = info.value
    assert not error.before_motion and error.joint == "tool_roll"
    assert np.pi <= error.time <= np.pi + 2e-3  # the first 1 ms sample past the crossing
    assert np.pi < error.joint_value < np.pi + 2e-3


def test_start_outside_the_limits_is_refused(zebra):
    q0 = HOME.copy()
    q0[2] = 2.0  # elbow limit 100 deg = 1.745 rad
    with pytest.raises(JointLimitError, match="elbow"):
        simulate_replan(zebra, CircleTrajectory(), PoseLaw(T_PAPER), T_PAPER, q0=q0)


def _wrist_distance(p_actual_tip):
    """Tool down: the wrist centre is 0.085 m above the tip; distance from the shoulder."""
    return np.linalg.norm(np.asarray(p_actual_tip) + np.array([0, 0, 0.085 - 0.24]))


def test_unreachable_trajectory_is_refused_before_motion(zebra):
    circle = CircleTrajectory(centre=(0.2, 0.38, 0.155))
    with pytest.raises(UnreachableTrajectoryError) as info:
        simulate_replan(zebra, circle, PoseLaw(T_PAPER), T_PAPER, q_guess=HOME)
    error = info.value
    reach = 0.2794 + 0.2286  # l1 + l2: stretched arm
    assert error.time > 0.5
    p_fail = T_PAPER.transformTo(circle.pose(error.time).translation())
    p_start = T_PAPER.transformTo(circle.pose(0.0).translation())
    assert np.allclose(error.target, p_fail, atol=1e-6)
    assert _wrist_distance(p_fail) > reach > _wrist_distance(p_start)
    assert f"t = {error.time:.4f} s" in str(error)


def test_unreachable_start_is_refused(zebra):
    circle = CircleTrajectory(centre=(0.0, 0.47, 0.155))
    with pytest.raises(UnreachableTrajectoryError, match="start pose") as info:
        simulate_replan(zebra, circle, PoseLaw(T_PAPER), T_PAPER, q_guess=HOME)
    assert abs(info.value.time) <= 1e-12  # the plan's first sample, before any motion


def test_singularity_is_crossed_damped_and_reported(zebra):
    """The plan turns the wrist pitch through 0 (wrist roll and tool roll aligned)."""
    plan = ramp(zebra, [0, 0, 0, 0, -0.5, 0], 3.0)
    run = simulate_replan(zebra, plan, PoseLaw(IDENTITY), IDENTITY, q0=HOME)
    independent = [
        np.linalg.svd(zebra.jacobian_actual(q), compute_uv=False)[-1] for q in run.q[::10]
    ]
    assert run.min_singular_value < 1e-3
    assert run.min_singular_value == pytest.approx(np.min(run.singular_values))
    assert np.allclose(run.singular_values[::10], independent, atol=1e-12)
    assert np.all(np.isfinite(run.q_dot)) and np.max(np.abs(run.q_dot)) < 1.0
    assert 1e-7 < run.max_position_error < 1e-3  # damping costs some accuracy, briefly
    assert run.final_position_error < 1e-9


# -- the result ----------------------------------------------------------------------------


def test_run_writes_its_csv_files(zebra, tmp_path):
    run = simulate_replan(
        zebra, CircleTrajectory(), PoseLaw(T_PAPER), T_PAPER, duration=0.05, q_guess=HOME
    )
    trajectory_csv, tracking_csv = run.write_csv(tmp_path / "out")
    with trajectory_csv.open() as stream:
        rows = list(csv.reader(stream))
    names = list(zebra.joint_names)
    assert rows[0] == ["t", *names, *(f"{n}_dot" for n in names)]
    table = np.array(rows[1:], dtype=float)
    assert table.shape == (51, 13)
    assert np.array_equal(table[:, 0], run.t)
    assert np.array_equal(table[:, 1:7], run.q) and np.array_equal(table[:, 7:], run.q_dot)
    with tracking_csv.open() as stream:
        rows = list(csv.reader(stream))
    assert rows[0][0] == "t" and rows[0][-2:] == ["position_error", "orientation_error"]
    table = np.array(rows[1:], dtype=float)
    assert np.array_equal(table[:, 4], run.position_error_norm)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "tracking.csv",
        "trajectory.csv",
    ]


def test_converge_time_is_the_last_crossing(zebra):
    calibration = StandInCalibration(T_PAPER, horizon=2.0)
    run = simulate_replan(
        zebra, CircleTrajectory(duration=3.0), VelocitySpaceLaw(calibration), T_PAPER, q_guess=HOME
    )
    error = run.position_error_norm
    k = round(run.converge_time * run.rate)
    assert error[k - 1] >= 1e-3 and np.all(error[k:] < 1e-3)
    assert run.time_to_converge(1e-12) is None
