"""The error-state EKF: gtsam agreement, exactness, Monte Carlo consistency, gate, process noise.

The reference is gtsam's ``ExtendedKalmanFilterPose3`` fed the same readings
(:func:`fusion.estimators.ekf.gtsam_ekf`); the statistics are checked against the
Cramér-Rao bound ``(sum J^T Sigma^-1 J)^-1`` at the truth.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

from fusion.errors import DegenerateGrid, UsageError
from fusion.estimators.base import fisher_information
from fusion.estimators.closed_form import closed_form
from fusion.estimators.ekf import PoseErrorStateEKF, ekf, gtsam_ekf, initial_state
from fusion.evaluation.synthesis import preset, simulate
from fusion.format.records import PoseRecord
from fusion.geometry import local, retract
from fusion.sensors import build_models
from fusion.sensors.noise import Outliers
from tests.poses import pose_difference

#: Monte Carlo seeds (the acceptance runs over >= 200).
SEEDS = 200
#: Random walk per reading used where process noise is on [rad, rad, rad, m, m, m].
WALK = np.array([2e-5, 2e-5, 2e-5, 5e-6, 5e-6, 5e-6])


def models_of(name: str = "paper-experiment", **changes):
    cs = simulate(replace(preset(name), **changes)).calibration_set
    return build_models(cs), cs.truth.pose3()


@pytest.fixture(scope="module")
def experiment():
    return models_of()


def relative_difference(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.abs(A - B).max() / np.abs(B).max())


# -- agreement with gtsam's ExtendedKalmanFilterPose3 -----------------------------------


@pytest.mark.parametrize("gate_probability", [None, 0.999])
@pytest.mark.parametrize("process_sigma", [None, WALK], ids=["static", "walk"])
@pytest.mark.parametrize("name", ["paper-experiment", "paper-simulation"])
def test_agrees_with_gtsam_extended_kalman_filter(name, process_sigma, gate_probability):
    """Same start, same readings: every iterate, the final pose and P agree to 1e-9."""
    models, _ = models_of(name, noise_scale=1.0)  # paper-simulation is noise-free otherwise
    ours = ekf(models, process_sigma=process_sigma, gate_probability=gate_probability)
    reference = gtsam_ekf(models, process_sigma=process_sigma, gate_probability=gate_probability)
    assert ours.diagnostics["init_indices"] == reference.diagnostics["init_indices"]
    assert ours.outliers == reference.outliers
    assert len(ours.outliers) <= 2  # clean sets: the gate should hardly ever fire
    assert ours.iterations == reference.iterations > 20
    assert pose_difference(ours.T_planned_actual, reference.T_planned_actual) < 1e-9
    assert relative_difference(ours.covariance, reference.covariance) < 1e-9
    assert len(ours.history) == len(reference.history) == ours.iterations + 1
    assert (
        max(pose_difference(a, b) for a, b in zip(ours.history, reference.history, strict=True))
        < 1e-9
    )
    np.testing.assert_allclose(ours.diagnostics["nis"], reference.diagnostics["nis"], rtol=1e-6)


def test_gtsam_agreement_is_not_trivial(experiment):
    """The filters do move the estimate: the agreement above is not of two idle filters."""
    models, _ = experiment
    estimate = ekf(models, process_sigma=WALK)
    moved = pose_difference(estimate.history[0], estimate.T_planned_actual)
    assert moved > 1e-6
    # A different process noise gives a different answer well beyond the 1e-9 tolerance.
    other = gtsam_ekf(models, process_sigma=2 * WALK)
    assert pose_difference(estimate.T_planned_actual, other.T_planned_actual) > 1e-8


# -- exactness ---------------------------------------------------------------------


@pytest.mark.parametrize("name", ["paper-experiment", "paper-simulation"])
def test_noise_free_sets_give_the_truth_and_the_closed_form(name):
    models, T_true = models_of(name, noise_scale=0.0)
    estimate = ekf(models, process_sigma=WALK)
    assert estimate.estimator == "ekf"
    assert estimate.converged and estimate.outliers == ()
    assert pose_difference(estimate.T_planned_actual, T_true) < 1e-9
    assert pose_difference(estimate.T_planned_actual, closed_form(models).T_planned_actual) < 1e-9


# -- initialisation ----------------------------------------------------------------


def test_the_initial_prefix_ends_where_the_grid_leaves_its_first_row(experiment):
    """The first row is collinear: the rotation about it is open until a point leaves it."""
    models, _ = experiment
    estimate = ekf(models)
    init = estimate.diagnostics["init_indices"]
    assert init == tuple(m.index for m in models[: len(init)])
    assert models[len(init) - 1].label() == "g10"
    updates = estimate.diagnostics["update_indices"]
    assert not set(init) & set(updates), "initialisation readings fed again"
    assert sorted((*init, *updates)) == [m.index for m in models]
    assert estimate.iterations == len(updates) == len(models) - len(init)


def test_a_collinear_fixed_prefix_is_refused():
    models, _ = models_of(noise_scale=0.0)
    with pytest.raises(DegenerateGrid):
        ekf(models, init_points=3)  # g00 twice (encoders, camera) and g01: a line


def test_a_fixed_prefix_is_used_as_given(experiment):
    models, T_true = experiment
    estimate = ekf(models, init_points=40)
    assert estimate.diagnostics["init_indices"] == tuple(m.index for m in models[:40])
    assert estimate.nees(T_true) < chi2.ppf(0.999, 6)


def test_a_prior_makes_every_reading_an_update(experiment):
    models, T_true = experiment
    sigma = np.array([1e-3] * 3 + [1e-3] * 3)
    T_prior = retract(T_true, sigma * np.array([1, -1, 0.5, -0.5, 1, 1]))
    estimate = ekf(models, prior=(T_prior, np.diag(sigma**2)))
    assert estimate.diagnostics["init_indices"] == ()
    assert estimate.diagnostics["update_indices"] == tuple(m.index for m in models)
    assert estimate.iterations == len(models) and len(estimate.history) == len(models) + 1
    assert estimate.history[0].equals(T_prior, 0.0)
    assert estimate.outliers == ()
    assert estimate.nees(T_true) < chi2.ppf(0.999, 6)


def test_bad_arguments_are_refused(experiment):
    models, T_true = experiment
    with pytest.raises(UsageError, match="process_sigma"):
        ekf(models, process_sigma=[1e-3] * 3)
    with pytest.raises(UsageError, match="gate_probability"):
        ekf(models, gate_probability=1.0)
    with pytest.raises(UsageError, match="init_points"):
        ekf(models, init_points=2)
    with pytest.raises(UsageError, match="positive definite"):
        ekf(models, prior=(T_true, np.diag([1.0] * 5 + [0.0])))


# -- the filter class ----------------------------------------------------------------


def test_a_rejected_update_leaves_the_state_as_it_was(experiment):
    models, T_true = experiment
    start = initial_state(models)
    filt = PoseErrorStateEKF(start.T_planned_actual, start.covariance, gate_probability=0.999)
    far = retract(T_true, np.array([0.0, 0.0, 0.05, 0.02, 0.0, 0.0]))
    wrong = PoseErrorStateEKF(far, start.covariance, gate_probability=0.999)
    P_before = wrong.covariance
    record = wrong.update(models[-1])
    assert not record.accepted and record.nis > chi2.ppf(0.999, 3)
    assert record.index == models[-1].index and record.dim == 3
    assert wrong.pose.equals(far, 0.0)
    np.testing.assert_array_equal(wrong.covariance, P_before)
    accepted = filt.update(models[-1])
    assert accepted.accepted
    assert np.trace(filt.covariance) < np.trace(start.covariance)


def test_predict_adds_the_random_walk_and_nothing_when_static(experiment):
    models, _ = experiment
    start = initial_state(models)
    walking = PoseErrorStateEKF(start.T_planned_actual, start.covariance, process_sigma=WALK)
    walking.predict()
    np.testing.assert_allclose(walking.covariance, start.covariance + np.diag(WALK**2))
    assert walking.pose.equals(start.T_planned_actual, 0.0)
    static = PoseErrorStateEKF(start.T_planned_actual, start.covariance)
    static.predict()
    np.testing.assert_array_equal(static.covariance, start.covariance)


# -- Monte Carlo: consistency and efficiency -------------------------------------------


@functools.cache
def monte_carlo(name: str, seeds: int) -> dict:
    """Mean NEES and RMSE / CRLB per axis over noisy sets of a preset, gate off and on.

    The CRLB is the seed average of ``(sum J^T Sigma^-1 J)^-1`` at the truth.
    """
    errors: dict = {None: [], 0.999: []}
    nees: dict = {None: [], 0.999: []}
    bounds = []
    for seed in range(seeds):
        models, T_true = models_of(name, seed=seed, noise_scale=1.0)
        bounds.append(np.linalg.inv(fisher_information(models, T_true)))
        for gate in errors:
            estimate = ekf(models, gate_probability=gate)
            errors[gate].append(estimate.error_to(T_true))
            nees[gate].append(estimate.nees(T_true))
    crlb_sigma = np.sqrt(np.diag(np.mean(bounds, axis=0)))
    return {
        gate: (np.mean(nees[gate]), np.sqrt(np.mean(np.square(errors[gate]), axis=0)) / crlb_sigma)
        for gate in errors
    }


@pytest.mark.parametrize("gate", [None, 0.999], ids=["gate-off", "gate-on"])
@pytest.mark.parametrize(
    ("name", "seeds"),
    [("paper-experiment", SEEDS), ("paper-simulation", SEEDS // 2)],
    ids=["experiment", "simulation-oriented"],
)
def test_monte_carlo_nees_and_rmse_against_the_cramer_rao_bound(name, seeds, gate):
    """Consistent (NEES ~ chi-square 6) and efficient (RMSE ~ CRLB) on every axis.

    paper-simulation's grid points carry orientations: its encoder readings measure the
    rotation too, which a point-pair closed form alone would leave out of the start.
    """
    mean_nees, rmse_over_crlb = monte_carlo(name, seeds)[gate]
    print(f"{name} gate {gate}: mean NEES {mean_nees:.3f}, RMSE/CRLB {np.round(rmse_over_crlb, 3)}")
    # chi-square(6) has mean 6; over n runs its standard error is sqrt(12 / n) (0.24, 0.35).
    assert 4.5 <= mean_nees <= 8.0
    assert np.all(rmse_over_crlb <= 1.25)
    assert np.all(rmse_over_crlb >= 0.75)  # a covariance this far too large is wrong too


# -- gate ----------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_gate_rejects_gross_outliers(seed):
    simulated = simulate(replace(preset("paper-experiment"), outliers=Outliers(0.2), seed=seed))
    models = build_models(simulated.calibration_set)
    T_true = simulated.calibration_set.truth.pose3()
    injected = set(simulated.outliers)
    assert len(injected) >= 10
    gated = ekf(models)
    ungated = ekf(models, gate_probability=None)
    caught = injected & set(gated.outliers)
    assert len(caught) >= 0.9 * len(injected)
    assert len(set(gated.outliers) - injected) <= 3
    assert set(gated.diagnostics["rejected"]) == set(gated.outliers)
    assert gated.nees(T_true) < chi2.ppf(0.999, 6)
    assert ungated.nees(T_true) > 100 * chi2.ppf(0.999, 6)
    assert np.linalg.norm(gated.error_to(T_true)) < 0.1 * np.linalg.norm(ungated.error_to(T_true))
    assert len(gated.diagnostics["nis"]) == gated.iterations
    assert gated.diagnostics["mean_nis"] == pytest.approx(np.mean(gated.diagnostics["nis"]))


@pytest.mark.parametrize("name", ["paper-experiment", "paper-simulation"])
def test_without_outliers_the_gate_rejects_about_one_in_a_thousand(name):
    models, _ = models_of(name, noise_scale=1.0)
    estimate = ekf(models)
    assert len(estimate.outliers) <= 2
    assert estimate.diagnostics["init_rejected"] == ()
    assert 0.7 < estimate.diagnostics["mean_nis_per_dof"] < 1.3


# -- process noise -------------------------------------------------------------------


def test_with_a_random_walk_late_readings_weigh_more():
    """The base settles between two halves of the readings: the walk follows it."""
    config = preset("paper-experiment")
    T_before = config.T_planned_actual.pose3()
    T_after = retract(T_before, np.array([0.0, 0.0, 3e-3, 1e-3, -1e-3, 5e-4]))
    settled = replace(config, T_planned_actual=PoseRecord.from_pose3(T_after), seed=config.seed + 1)
    sensors = ["encoders", "laser"]  # one camera instance per set: keep the halves comparable
    models = build_models(simulate(config).calibration_set, sensors=sensors) + build_models(
        simulate(settled).calibration_set, sensors=sensors
    )
    static = ekf(models, gate_probability=None)
    walking = ekf(models, process_sigma=[3e-4] * 3 + [1e-4] * 3, gate_probability=None)

    def distance(estimate, T):
        return np.linalg.norm(estimate.error_to(T)[:3]) + np.linalg.norm(estimate.error_to(T)[3:])

    # The static filter averages the halves; the walking one ends near the settled base.
    assert 0.3 < distance(static, T_after) / distance(static, T_before) < 3.0
    assert distance(walking, T_after) < 0.25 * distance(static, T_after)
    assert distance(walking, T_after) < 0.25 * distance(walking, T_before)
    assert walking.nees(T_after) < chi2.ppf(0.999, 6)
    assert np.all(walking.sigma() > static.sigma())


def test_without_process_noise_it_is_the_batch_information_form(experiment):
    models, _ = experiment
    estimate = ekf(models, gate_probability=None)
    batch = np.linalg.inv(fisher_information(models, estimate.T_planned_actual))
    scale = np.sqrt(np.outer(np.diag(batch), np.diag(batch)))
    assert np.abs((estimate.covariance - batch) / scale).max() < 1e-3
    # ... and the pose is the batch maximum likelihood to a fraction of a sigma.
    T = estimate.T_planned_actual
    for _ in range(4):  # Gauss-Newton on all readings, from the filter's answer
        information, gradient = np.zeros((6, 6)), np.zeros(6)
        for model in models:
            r, J = model.whitened(T)
            information += J.T @ J
            gradient += J.T @ r
        T = retract(T, -np.linalg.solve(information, gradient))
    assert np.all(np.abs(local(T, estimate.T_planned_actual)) < 0.3 * estimate.sigma())
