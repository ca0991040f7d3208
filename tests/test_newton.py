"""The paper's Newton baseline (§3.1, eq. 4-6): Jacobian, rate, basin, LM, degeneracy.

Independent truths: central differences (Jacobian), gtsam's Ypr and Rz/Ry/Rx (rotation),
the simulator's truth and the SVD closed form (Horn/Umeyama, with unit weights the exact
unweighted optimum) for the estimates, Monte Carlo draws for the covariance.
"""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion.errors import DegenerateGrid, UsageError
from fusion.estimators.closed_form import closed_form, horn, point_pairs, stack_pairs
from fusion.estimators.newton import (
    iterate,
    jacobian,
    newton,
    residual,
    rotation_and_derivatives,
)
from fusion.evaluation.synthesis import (
    PAPER_T_PLANNED_ACTUAL,
    preset,
    random_misplacements,
    simulate,
)
from fusion.format.records import PoseRecord
from fusion.geometry import pose_from_rpy_zyx, rot_from_rpy_zyx, rotation_angle, rpy_zyx_from_rot
from fusion.sensors import build_models
from fusion.sensors.laser import LaserMeasurement
from tests.conftest import unit_vectors
from tests.jacobians import assert_jacobian_close, numerical_jacobian
from tests.poses import pose_difference

BETA = 0.75
DEG = np.pi / 180


def x_of(T: gtsam.Pose3) -> np.ndarray:
    """``[p (m), Phi (rad)]`` of a pose (paper eq. 2)."""
    return np.concatenate([T.translation(), rpy_zyx_from_rot(T.rotation())])


def pose_of(x: np.ndarray) -> gtsam.Pose3:
    return pose_from_rpy_zyx(x[:3], x[3:])


@pytest.fixture(scope="module")
def noisy_models(paper_experiment):
    """The paper-experiment preset as shipped (seed 2024): 112 readings, 112 pairs."""
    return build_models(paper_experiment.calibration_set)


@pytest.fixture(scope="module")
def noisy_pairs(noisy_models):
    p_planned, p_actual, _ = stack_pairs(point_pairs(noisy_models)[1])
    return p_planned, p_actual


@pytest.fixture(scope="module")
def x_star(noisy_pairs) -> np.ndarray:
    """The unweighted least-squares optimum of eq. (4), from the SVD closed form."""
    p_planned, p_actual = noisy_pairs
    return x_of(horn(p_planned, p_actual, np.ones(len(p_actual))))


def errors_to(run, x_ref: np.ndarray) -> np.ndarray:
    return np.array([np.linalg.norm(x - x_ref) for x in run.xs])


# --- eq. (5): the analytic Jacobian ------------------------------------------------------

ANGLES = [
    (0.0, 0.0, 0.0),
    (0.38, 0.0, 0.0),
    (2.9, -1.3, 3.1),
    (-3.0, 80 * DEG, 1.0),
    (1.7, -80 * DEG, -2.4),
    (-0.5, 89 * DEG, 2.0),
]


@pytest.mark.parametrize(
    "Phi", ANGLES + [tuple(np.random.default_rng(k).uniform(-3, 3, 3)) for k in range(4)]
)
def test_the_jacobian_of_eq5_matches_central_differences_of_f(Phi):
    rng = np.random.default_rng(7)
    p_actual = rng.uniform(-0.6, 0.6, (9, 3))
    p_planned = rng.uniform(-0.6, 0.6, (9, 3))
    x = np.concatenate([rng.uniform(-0.5, 0.5, 3), Phi])
    numeric = numerical_jacobian(lambda x: residual(x, p_planned, p_actual), x)
    J = jacobian(x, p_actual)
    assert_jacobian_close(J, numeric, rel=1e-7)
    # df/dp = -[I ... I]^T, exactly: each entry sums p * 0 and 1 * -1 (no round-off).
    assert np.array_equal(J[:, :3], -np.tile(np.eye(3), (9, 1)))


@pytest.mark.parametrize("Phi", ANGLES)
def test_rotation_and_its_derivatives_are_the_zyx_factor_products(Phi):
    phi, theta, psi = Phi
    Rz = gtsam.Rot3.Rz(phi).matrix()
    Ry = gtsam.Rot3.Ry(theta).matrix()
    Rx = gtsam.Rot3.Rx(psi).matrix()
    hat = gtsam.Rot3.Hat
    # d/da exp(a [e]x) = exp(a [e]x) [e]x: an independent form of dRz, dRy, dRx.
    expected = [
        Rz @ Ry @ Rx,
        Rz @ hat([0, 0, 1.0]) @ Ry @ Rx,
        Rz @ Ry @ hat([0, 1.0, 0]) @ Rx,
        Rz @ Ry @ Rx @ hat([1.0, 0, 0]),
    ]
    M = rotation_and_derivatives(Phi)
    np.testing.assert_allclose(M, expected, atol=1e-15)
    np.testing.assert_allclose(M[0], rot_from_rpy_zyx(Phi).matrix(), atol=1e-15)


# --- noise-free presets ------------------------------------------------------------------


@pytest.mark.parametrize("name", ["paper-experiment", "paper-simulation"])
def test_noise_free_presets_recover_the_truth_and_agree_with_the_closed_form(name):
    cs = simulate(replace(preset(name), noise_scale=0.0)).calibration_set
    models = build_models(cs)
    T_true = cs.truth.pose3()
    tight = newton(models, tol=1e-12)
    assert tight.converged
    assert pose_difference(tight.T_planned_actual, T_true) <= 1e-9
    assert pose_difference(tight.T_planned_actual, closed_form(models).T_planned_actual) <= 1e-9
    # The default tol stops while beta = 0.75 still leaves (1 - beta) / beta of the last
    # step: ~1e-7 here (measured 9.8e-8), not 1e-9.
    default = newton(models)
    stop_precision = (1 - BETA) / BETA * 1e-6 * np.linalg.norm(x_of(T_true))
    assert default.converged and default.iterations == 11
    assert 1e-9 < pose_difference(default.T_planned_actual, T_true) <= 1.5 * stop_precision


# --- convergence on the noisy paper experiment -------------------------------------------


def test_beta_075_contracts_the_error_by_one_minus_beta_per_iteration(noisy_pairs, x_star):
    p_planned, p_actual = noisy_pairs
    run = iterate(p_planned, p_actual, np.zeros(6), beta=BETA, tol=1e-15, max_iterations=40)
    e = errors_to(run, x_star)
    ratios = [e[k + 1] / e[k] for k in range(len(e) - 1) if e[k + 1] > 1e-11]
    # Near x*: e(k+1) = [(1 - beta) I - beta H^-1 S] e(k) + O(e^2), with S the residual
    # curvature; beta = 1 measures |H^-1 S| < 2e-3 (next test), so 1 - beta +- 0.005 holds
    # once e is small. The first step from identity (0.38 rad off) is still nonlinear.
    assert 0.26 < ratios[0] < 0.30  # measured 0.2725
    assert len(ratios) >= 15
    assert all(abs(r - (1 - BETA)) <= 0.005 for r in ratios[2:])  # measured 0.2507 .. 0.2500
    # Error below 1e-3 of the initial one, the "converged" look of Fig. 4: 6 iterations
    # (after 5 it is 1.08e-3: the first, nonlinear steps contract by a little less).
    first = next(k for k, ek in enumerate(e) if ek < 1e-3 * e[0])
    assert first == 6


def test_beta_1_reaches_a_relative_step_of_1e6_in_four_iterations(noisy_pairs, x_star):
    p_planned, p_actual = noisy_pairs
    run = iterate(p_planned, p_actual, np.zeros(6), beta=1.0)
    assert run.converged and run.iterations == 4
    assert np.linalg.norm(run.x - x_star) <= 1e-9
    long = iterate(p_planned, p_actual, np.zeros(6), beta=1.0, tol=1e-15, max_iterations=20)
    e = errors_to(long, x_star)
    # Not zero-residual: Gauss-Newton's linear rate |H^-1 S| (measured 5e-4 .. 9e-4).
    assert e[3] / e[2] < 2e-3 and e[4] / e[3] < 2e-3


def test_beta_075_needs_eleven_iterations_to_a_relative_step_of_1e6(noisy_pairs, x_star):
    p_planned, p_actual = noisy_pairs
    run = iterate(p_planned, p_actual, np.zeros(6), beta=BETA)
    # 0.75 * 0.25^k <= 1e-6 at k = 10: the 11th step (measured 7.9e-7; the 10th 3.2e-6).
    assert run.converged and 10 <= run.iterations <= 12
    assert run.iterations == 11
    stop_precision = (1 - BETA) / BETA * 1e-6 * np.linalg.norm(x_star)
    assert np.linalg.norm(run.x - x_star) <= 1.5 * stop_precision


def test_the_estimate_records_the_iterates_and_the_unweighted_optimum(noisy_models, x_star):
    estimate = newton(noisy_models)
    assert estimate.estimator == "newton" and estimate.converged
    assert len(estimate.history) == estimate.iterations + 1
    # The identity guess through pose_from_rpy_zyx and a Logmap: round-off of a few ulp at
    # most, where the first Newton step moves by ~0.3 (m or rad).
    assert pose_difference(estimate.history[0], gtsam.Pose3()) <= 1e-12
    assert estimate.history[-1].equals(estimate.T_planned_actual, 0.0)
    assert pose_difference(estimate.T_planned_actual, pose_of(x_star)) <= 1e-6
    assert set(estimate.residuals) == {"encoders", "camera", "laser"}
    assert estimate.sensors == ("encoders", "camera", "laser")
    # Unweighted, so not the weighted closed form: they differ by far more than 1e-6.
    assert (
        pose_difference(estimate.T_planned_actual, closed_form(noisy_models).T_planned_actual)
        > 1e-5
    )


def test_max_iterations_reached_is_not_converged(noisy_models):
    estimate = newton(noisy_models, max_iterations=3)
    assert not estimate.converged and estimate.iterations == 3


def test_a_pose_initial_guess_is_the_first_iterate(noisy_models, x_star):
    start = closed_form(noisy_models).T_planned_actual
    estimate = newton(noisy_models, x0=start, tol=1e-10)
    assert pose_difference(estimate.history[0], start) <= 1e-12
    assert pose_difference(estimate.T_planned_actual, pose_of(x_star)) <= 1e-9


def test_the_covariance_is_the_spread_of_the_estimates_over_noise_draws():
    cs = simulate(replace(preset("paper-experiment"), noise_scale=0.0)).calibration_set
    models = build_models(cs)
    T_true = cs.truth.pose3()
    p_planned, p_actual, covariances = stack_pairs(point_pairs(models)[1])
    predicted = newton(models).covariance
    rng = np.random.default_rng(12)
    L = np.linalg.cholesky(covariances)
    draws = []
    for _ in range(1500):
        noisy_actual = p_actual + np.einsum("nij,nj->ni", L, rng.normal(size=p_actual.shape))
        run = iterate(p_planned, noisy_actual, x_of(T_true), beta=1.0, tol=1e-12)
        draws.append(gtsam.Pose3.Logmap(pose_of(run.x).between(T_true)))
    empirical = np.cov(np.array(draws).T)
    # 1500 draws: a variance is known to sqrt(2 / 1500) = 3.7%; allow 4 sigma.
    W = np.linalg.inv(np.linalg.cholesky(predicted))
    assert np.allclose(np.linalg.eigvalsh(W @ empirical @ W.T), 1.0, atol=0.15)


def line_models(lateral: float, sigma: float, seed: int) -> list[LaserMeasurement]:
    """20 reflectors on a 0.2 m line, +-``lateral`` [m] off it, measured with ``sigma`` [m]."""
    rng = np.random.default_rng(seed)
    T_true = PAPER_T_PLANNED_ACTUAL.pose3()
    x = np.linspace(-0.1, 0.1, 20)
    offsets = lateral * rng.choice([-1.0, 1.0], size=(20, 2))
    reflectors = np.column_stack([x + 0.3, offsets])
    identity = gtsam.Pose3()
    return [
        LaserMeasurement(
            identity, r, T_true.transformFrom(r) + sigma * rng.normal(size=3), sigma, index=i
        )
        for i, r in enumerate(reflectors)
    ]


def test_lm_finds_the_closed_form_where_newton_wanders_on_a_nearly_collinear_grid():
    # 0.1 mm lateral spread under 0.5 mm noise: the roll about the line is barely fixed
    # (the closed form is 0.3 rad off the truth) and Gauss-Newton's residual curvature
    # dominates the small J^T J eigenvalue, so pure Newton (beta 0.75 or 1) never settles.
    models = line_models(lateral=1e-4, sigma=5e-4, seed=15)
    reference = closed_form(models).T_planned_actual
    lm = newton(models, method="lm", tol=1e-12, max_iterations=400)
    assert lm.converged
    assert pose_difference(lm.T_planned_actual, reference) <= 1e-6
    for beta in (0.75, 1.0):
        wandering = newton(models, beta=beta, tol=1e-12, max_iterations=300)
        assert not wandering.converged
        assert pose_difference(wandering.T_planned_actual, reference) > 0.1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_newton_is_not_worse_than_lm_while_the_lateral_spread_exceeds_the_noise(seed):
    models = line_models(lateral=1e-4, sigma=1e-5, seed=seed)
    reference = closed_form(models).T_planned_actual
    for kwargs in ({"beta": 0.75}, {"beta": 1.0}, {"method": "lm"}):
        estimate = newton(models, tol=1e-12, max_iterations=200, **kwargs)
        assert estimate.converged
        assert pose_difference(estimate.T_planned_actual, reference) <= 1e-6


# --- the basin of Newton from identity ---------------------------------------------------


def misplaced_config(T: gtsam.Pose3):
    base = preset("paper-experiment")
    return replace(
        base,
        noise_scale=0.0,
        grid=replace(base.grid, relative_to="actual"),
        T_planned_actual=PoseRecord.from_pose3(T),
    )


def simulated_pairs(T: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray]:
    cs = simulate(misplaced_config(T)).calibration_set
    p_planned, p_actual, _ = stack_pairs(point_pairs(build_models(cs))[1])
    return p_planned, p_actual


@pytest.fixture(scope="module")
def actual_points() -> np.ndarray:
    """p_actual of the noise-free paper-experiment pairs, grid placed relative to the base.

    With the grid where the actual base reaches it, the arm makes the same motions and
    the base-mounted camera sees the same pixels whatever the misplacement T, so p_actual
    is the same and p_planned = T p_actual (the laser's reflectors too): one simulation.
    """
    return simulated_pairs(gtsam.Pose3())[1]


def planned_for(T: gtsam.Pose3, p_actual: np.ndarray) -> np.ndarray:
    return p_actual @ T.rotation().matrix().T + T.translation()


@pytest.mark.parametrize("k", [0, 1, 2])
def test_misplaced_pairs_are_the_identity_pairs_moved_by_the_truth(actual_points, k):
    T = [*random_misplacements(2, seed=5), gtsam.Pose3(gtsam.Rot3.Rz(2.6), [0.3, -0.4, 0.1])][k]
    p_planned, p_actual = simulated_pairs(T)
    np.testing.assert_allclose(p_actual, actual_points, atol=1e-12)
    np.testing.assert_allclose(p_planned, planned_for(T, actual_points), atol=1e-12)


BINS = [(30 * k, 30 * (k + 1)) for k in range(6)]


def basin_fractions(p_actual, misplacements, **kwargs) -> dict[tuple[int, int], tuple]:
    """Per rotation-angle bin [deg]: (runs, fraction recovered to 1e-6 from x0 = 0)."""
    found: dict[tuple[int, int], list[bool]] = {b: [] for b in BINS}
    for T in misplacements:
        angle = rotation_angle(gtsam.Rot3(), T.rotation()) / DEG
        run = iterate(planned_for(T, p_actual), p_actual, np.zeros(6), **kwargs)
        ok = run.converged and pose_difference(pose_of(run.x), T) <= 1e-6
        found[BINS[min(int(angle // 30), 5)]].append(ok)
    return {b: (len(v), float(np.mean(v))) for b, v in found.items()}


def test_newton_from_identity_converges_for_every_misplacement_up_to_180_deg(actual_points):
    misplacements = random_misplacements(720, seed=11)  # angle uniform in [0, 180] deg
    table = basin_fractions(actual_points, misplacements, beta=BETA, tol=1e-12, max_iterations=200)
    assert all(n >= 90 for n, _ in table.values())
    assert all(fraction == 1.0 for _, fraction in table.values()), table


def test_with_the_default_tol_the_error_left_is_the_stop_precision(actual_points):
    # Beyond 120 deg |x| grows (angles near pi), and so does what tol = 1e-6 leaves:
    # up to 1.2 x (1 - beta) / beta * tol * |x| measured over 3000 misplacements.
    for T in random_misplacements(300, seed=3):
        run = iterate(planned_for(T, actual_points), actual_points, np.zeros(6))
        bound = (1 - BETA) / BETA * 1e-6 * np.linalg.norm(x_of(T))
        assert run.converged and pose_difference(pose_of(run.x), T) <= 2 * bound


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_a_half_turn_about_a_principal_axis_stops_undamped_newton_at_a_saddle(actual_points, axis):
    # About a principal axis of the points, identity is a stationary point of the cost:
    # beta = 1 lands on it exactly and its relative step is 0, "converged" 180 deg off.
    direction = np.linalg.svd(actual_points - actual_points.mean(axis=0))[2][axis]
    T = gtsam.Pose3(gtsam.Rot3.AxisAngle(direction, np.pi), [0.1, -0.2, 0.05])
    p_planned = planned_for(T, actual_points)
    trapped = iterate(p_planned, actual_points, np.zeros(6), beta=1.0)
    assert trapped.converged and trapped.iterations <= 3
    assert rotation_angle(pose_of(trapped.x).rotation(), T.rotation()) > 3.0
    # Damped (beta 0.75, ~85 iterations) and LM (16..43) are not stopped there: the
    # rounding error grows along the unstable direction until they leave it.
    for kwargs in ({"beta": BETA, "max_iterations": 200}, {"method": "lm"}):
        run = iterate(p_planned, actual_points, np.zeros(6), tol=1e-12, **kwargs)
        assert run.converged and pose_difference(pose_of(run.x), T) <= 1e-6


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2])
def test_a_truth_at_gimbal_lock_makes_newton_raise_and_lm_recover(actual_points, pitch):
    T = gtsam.Pose3(gtsam.Rot3.Ry(pitch), [0.1, -0.2, 0.05])
    p_planned = planned_for(T, actual_points)
    with pytest.raises(DegenerateGrid, match="gimbal lock"):
        iterate(p_planned, actual_points, np.zeros(6), tol=1e-12)
    run = iterate(p_planned, actual_points, np.zeros(6), tol=1e-12, method="lm")
    assert run.converged and pose_difference(pose_of(run.x), T) <= 1e-9


@settings(max_examples=8, deadline=None)
@given(
    axis=unit_vectors(),
    angle=st.floats(0.0, 60 * DEG),
    translation=st.tuples(*[st.floats(-0.5, 0.5)] * 3),
)
def test_newton_recovers_noise_free_misplacements_within_60_deg(axis, angle, translation):
    T = gtsam.Pose3(gtsam.Rot3.AxisAngle(axis, angle), np.array(translation))
    models = build_models(simulate(misplaced_config(T)).calibration_set)
    estimate = newton(models, tol=1e-12)
    assert estimate.converged and estimate.iterations <= 25
    assert pose_difference(estimate.T_planned_actual, T) <= 1e-9


# --- degenerate grids and bad options ----------------------------------------------------


def reflector_models(points: np.ndarray) -> list[LaserMeasurement]:
    T = PAPER_T_PLANNED_ACTUAL.pose3()
    return [
        LaserMeasurement(gtsam.Pose3(), p, T.transformFrom(p), 1e-4, index=i)
        for i, p in enumerate(points)
    ]


@pytest.mark.parametrize(
    "points",
    [
        np.zeros((0, 3)),
        np.array([[0.3, 0.0, 0.0], [0.4, 0.1, 0.0]]),  # two points
        np.column_stack([np.linspace(0.3, 0.5, 6), np.linspace(0, 0.1, 6), np.zeros(6)]),
    ],
    ids=["none", "two", "collinear"],
)
def test_too_few_or_collinear_points_are_a_degenerate_grid(points):
    for method in ("newton", "lm"):
        with pytest.raises(DegenerateGrid):
            newton(reflector_models(points), method=method)


@pytest.mark.parametrize(
    "kwargs",
    [{"method": "gauss"}, {"beta": 0.0}, {"tol": 0.0}, {"max_iterations": 0}, {"lm_lambda": -1}],
)
def test_bad_options_are_usage_errors(noisy_models, kwargs):
    with pytest.raises(UsageError):
        newton(noisy_models, **kwargs)
