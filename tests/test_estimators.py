"""Estimators against simulated truth: agreement, efficiency, consistency, robustness."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
import pytest

from fusion.data import datasets_dir
from fusion.errors import DegenerateGrid, UsageError
from fusion.estimators.base import fisher_information
from fusion.estimators.closed_form import closed_form
from fusion.estimators.ekf import ekf
from fusion.estimators.graph import graph
from fusion.estimators.graph_common import BASE_KEY
from fusion.estimators.newton import newton
from fusion.estimators.reference_graph import reference_graph
from fusion.evaluation.synthesis import (
    ZEBRA_ZERO_HOME,
    GridLayout,
    LaserSetup,
    Outliers,
    SimulationConfig,
    preset,
    random_misplacements,
    relocate,
    simulate,
)
from fusion.format import read_calibration_set
from fusion.format.records import PoseRecord
from fusion.geometry import pose_from_rpy_zyx
from fusion.sensors import build_models

DATA = Path(__file__).parent / "data"
ESTIMATORS = {
    # the paper's beta = 0.75 contracts the error by 4x per step: ask for a tight stop
    "newton": lambda models: newton(models, tol=1e-12),
    "closed-form": closed_form,
    "graph": graph,
    "ekf": ekf,
}


def scara_config(**changes) -> SimulationConfig:
    return replace(
        SimulationConfig(
            urdf="scara6.urdf",
            tip_frame="probe_tip",
            joint_names=("lift", "base_yaw", "flange_roll", "arm_yaw", "wrist_b", "wrist_a"),
            grid=GridLayout(rows=4, cols=5, centre=(0.4, 0, 0.1), spacing=(0.03, 0.03)),
            T_planned_actual=PoseRecord.from_pose3(
                pose_from_rpy_zyx([0.03, -0.05, 0.01], [-0.4, 0.05, -0.03])
            ),
            seed=3,
        ),
        **changes,
    )


NOISE_FREE = {
    "zebra-experiment": lambda: simulate(replace(preset("paper-experiment"), noise_scale=0.0)),
    "zebra-simulation-orientations": "paper_simulation",  # the session fixture
    "scara6": lambda: simulate(scara_config(noise_scale=0.0), base_dir=DATA),
    "scara6-orientations": lambda: simulate(
        scara_config(noise_scale=0.0, grid=replace(scara_config().grid, orientations=True)),
        base_dir=DATA,
    ),
}


def tangent_error(T_est: gtsam.Pose3, T_true: gtsam.Pose3) -> np.ndarray:
    return gtsam.Pose3.Logmap(T_est.between(T_true))


@pytest.mark.parametrize("scenario", NOISE_FREE)
def test_every_estimator_recovers_noise_free_truth_and_they_agree(scenario, request):
    make = NOISE_FREE[scenario]
    simulated = request.getfixturevalue(make) if isinstance(make, str) else make()
    cs = simulated.calibration_set
    models = build_models(cs)
    T_true = cs.truth.pose3()
    estimates = {name: fn(models) for name, fn in ESTIMATORS.items()}
    for name, estimate in estimates.items():
        assert estimate.converged, name
        assert np.abs(tangent_error(estimate.T_planned_actual, T_true)).max() <= 1e-9, name
    reference = estimates["graph"].T_planned_actual
    for name, estimate in estimates.items():
        assert np.abs(tangent_error(estimate.T_planned_actual, reference)).max() <= 1e-9, name


def monte_carlo(n_seeds: int, sensors=None, estimator=graph):
    errors, nees, crlb = [], [], None
    for seed in range(n_seeds):
        cs = simulate(replace(preset("paper-experiment"), seed=1000 + seed)).calibration_set
        models = build_models(cs, sensors=sensors)
        T_true = cs.truth.pose3()
        if crlb is None:  # the geometry is the same for every seed; noise differs
            crlb = np.linalg.inv(fisher_information(models, T_true))
        estimate = estimator(models)
        errors.append(estimate.error_to(T_true))
        nees.append(estimate.nees(T_true))
    return np.array(errors), np.array(nees), crlb


@pytest.fixture(scope="module")
def fused_monte_carlo():
    return monte_carlo(200)


def test_graph_is_efficient_per_axis(fused_monte_carlo):
    errors, _, crlb = fused_monte_carlo
    rmse = np.sqrt(np.mean(errors**2, axis=0))
    bound = np.sqrt(np.diag(crlb))
    assert np.all(rmse <= 1.1 * bound), rmse / bound
    assert np.all(rmse >= 0.8 * bound), rmse / bound  # and the bound is a real bound


def test_graph_covariance_is_consistent(fused_monte_carlo):
    _, nees, _ = fused_monte_carlo
    assert 5.4 <= np.mean(nees) <= 6.6


def test_fusion_beats_every_single_sensor():
    fused, _, _ = monte_carlo(40)
    fused_mse = np.mean(np.sum(fused**2, axis=1))
    for sensor in ("encoders", "camera", "laser"):
        single, _, _ = monte_carlo(40, sensors=[sensor])
        assert fused_mse < np.mean(np.sum(single**2, axis=1)), sensor


def test_graph_converges_from_any_misplacement():
    """1000 misplacements, rotations up to 180 deg, translations up to 0.5 m."""
    config = replace(
        preset("paper-experiment"),
        T_planned_actual=PoseRecord((0.0, 0.0, 0.0)),
        grid=replace(preset("paper-experiment").grid, relative_to="actual"),
        seed=77,
    )
    cs = simulate(config).calibration_set
    worst = 0.0
    for T_true in random_misplacements(1000, seed=5, max_angle=np.pi, max_translation=0.5):
        moved = relocate(cs, T_true)
        estimate = graph(build_models(moved))
        assert estimate.converged
        worst = max(worst, estimate.nees(T_true))
    assert worst < 40  # chi-square(6) beyond 40 has probability 3e-7: no false minimum


def test_relocate_is_the_same_as_simulating_again():
    base = replace(
        preset("paper-experiment"),
        T_planned_actual=PoseRecord((0.0, 0.0, 0.0)),
        grid=GridLayout(rows=2, cols=3, relative_to="actual"),
        noise_scale=0.0,
    )
    T_new = pose_from_rpy_zyx([0.2, -0.3, 0.1], [2.0, -0.5, 1.0])
    moved = relocate(simulate(base).calibration_set, T_new)
    direct = simulate(replace(base, T_planned_actual=PoseRecord.from_pose3(T_new))).calibration_set
    for a, b in zip(moved.grid, direct.grid, strict=True):
        np.testing.assert_allclose(a.position, b.position, atol=1e-12)
    for a, b in zip(moved.measurements, direct.measurements, strict=True):
        for name in ("joints", "pixel", "position"):
            if getattr(a, name, None) is not None:
                np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-9)


def test_gnc_rejects_gross_outliers():
    flagged = injected = false_flags = clean_readings = 0
    gnc_sq, clean_sq = [], []
    for seed in range(12):
        config = replace(preset("paper-experiment"), seed=seed)
        dirty = simulate(replace(config, outliers=Outliers(0.2)))
        models = build_models(dirty.calibration_set)
        T_true = dirty.calibration_set.truth.pose3()
        estimate = graph(models, robust="gnc")
        truth_outliers = set(dirty.outliers)
        found = set(estimate.outliers)
        injected += len(truth_outliers)
        flagged += len(found & truth_outliers)
        false_flags += len(found - truth_outliers)
        clean_readings += len(models) - len(truth_outliers)
        gnc_sq.append(np.sum(estimate.error_to(T_true) ** 2))
        clean = graph(build_models(simulate(config).calibration_set))
        clean_sq.append(np.sum(clean.error_to(T_true) ** 2))
    assert flagged >= 0.95 * injected
    assert false_flags <= 0.02 * clean_readings
    assert np.sqrt(np.mean(gnc_sq)) <= 1.5 * np.sqrt(np.mean(clean_sq))


def test_without_a_robust_loss_outliers_ruin_the_estimate():
    """The outlier test above would be meaningless if outliers did no harm."""
    dirty = simulate(replace(preset("paper-experiment"), outliers=Outliers(0.2), seed=1))
    estimate = graph(build_models(dirty.calibration_set))
    assert estimate.nees(dirty.calibration_set.truth.pose3()) > 100


@pytest.mark.parametrize("name", ["closed-form", "graph", "newton", "ekf"])
def test_a_collinear_grid_is_a_named_error(name):
    config = replace(
        preset("paper-experiment"), grid=GridLayout(rows=1, cols=6), camera=None, laser=None
    )
    models = build_models(simulate(config).calibration_set)
    with pytest.raises(DegenerateGrid, match=r"collinear|cannot determine"):
        ESTIMATORS[name](models)


@pytest.mark.parametrize("name", ["closed-form", "graph", "newton", "ekf"])
def test_laser_with_one_reflector_cannot_determine_the_pose(name):
    config = replace(
        preset("paper-experiment"),
        encoder_sigma=None,
        camera=None,
        laser=LaserSetup(reflectors=((0.1, 0.1, 0.02),), repeats=5),
    )
    models = build_models(simulate(config).calibration_set)
    with pytest.raises(DegenerateGrid):
        ESTIMATORS[name](models)


def test_too_few_points_is_a_named_error():
    config = replace(
        preset("paper-experiment"), grid=GridLayout(rows=1, cols=2), camera=None, laser=None
    )
    with pytest.raises(DegenerateGrid, match="at least 3"):
        closed_form(build_models(simulate(config).calibration_set))


def test_graph_history_starts_at_the_closed_form_and_ends_at_the_estimate(paper_experiment):
    models = build_models(paper_experiment.calibration_set)
    estimate = graph(models)
    assert estimate.history[0].equals(closed_form(models).T_planned_actual, 1e-12)
    assert estimate.history[-1].equals(estimate.T_planned_actual, 1e-15)


def test_reported_residuals_match_the_models(paper_experiment):
    cs = paper_experiment.calibration_set
    models = build_models(cs)
    estimate = graph(models)
    T = estimate.T_planned_actual
    for sensor, stats in estimate.residuals.items():
        chosen = [m for m in models if m.sensor == sensor]
        expected = np.sqrt(np.mean(np.concatenate([m.unit_residual(T) ** 2 for m in chosen])))
        assert stats.n == len(chosen)
        assert stats.rms == pytest.approx(expected, rel=1e-9)


def test_zebra_home_is_used_by_the_presets():
    assert preset("paper-experiment").q_home == ZEBRA_ZERO_HOME


def test_adequacy_passes_the_stated_noise_and_fails_a_sigma_stated_ten_times_too_small(
    paper_experiment, capsys
):
    from fusion.tools.calibrate import estimate_set, summary

    cs = paper_experiment.calibration_set
    adequacy = estimate_set(cs).diagnostics["adequacy"]
    assert set(adequacy) == {"encoders", "camera", "laser"}
    assert all(test["consistent"] for test in adequacy.values()), adequacy
    assert all(0.5 < test["chi2_ratio"] < 1.5 for test in adequacy.values())
    laser = replace(cs.sensors["laser"], sigma=cs.sensors["laser"].sigma / 10)
    optimistic = replace(cs, sensors={**cs.sensors, "laser": laser})
    estimate = estimate_set(optimistic)
    assert not estimate.diagnostics["adequacy"]["laser"]["consistent"]
    assert estimate.diagnostics["adequacy"]["laser"]["chi2_ratio"] > 20
    assert "ADEQUACY  laser" in summary(estimate, optimistic)


_BLOCK_POSES = {  # where the graph's blocks are checked: near the truth, and far from it
    "near identity step": np.array([1e-7, -2e-7, 1e-7, 1e-7, 0.0, -1e-7]),
    "large angle": np.array([0.3, -2.6, 0.9, 0.05, -0.02, 0.01]),
}


@pytest.mark.parametrize("where", list(_BLOCK_POSES))
def test_graph_blocks_jacobians_are_central_differences(paper_experiment, where):
    """The point block, its compressed form and the camera block: analytic Jacobians of the
    whitened rows against central differences on the manifold (noise fixed at the truth)."""
    from fusion.estimators.graph import (
        _camera_block,
        _compressed_point_block,
        _point_block,
        _PointStack,
    )
    from fusion.sensors.camera import CameraBatch
    from tests.jacobians import assert_jacobian_close, numerical_pose_jacobian

    models = build_models(paper_experiment.calibration_set)
    T_true = paper_experiment.calibration_set.truth.pose3()
    T = T_true.compose(gtsam.Pose3.Expmap(_BLOCK_POSES[where]))
    stack = _PointStack.of(models)
    blocks = {
        "points": _point_block(stack, T_true),
        "compressed points": _compressed_point_block(stack, T_true),
    }
    if where == "near identity step":  # the grid stays in front of the camera
        cameras = CameraBatch([m for m in models if m.sensor == "camera"])
        blocks["camera"] = _camera_block(cameras, T_true)
    for name, block in blocks.items():
        numeric = numerical_pose_jacobian(lambda pose, b=block: b(pose)[0], T)
        try:
            assert_jacobian_close(block(T)[1], numeric, rel=1e-6)
        except AssertionError as error:
            raise AssertionError(f"{name}: {error}") from error


@pytest.mark.parametrize("where", list(_BLOCK_POSES))
def test_compressed_point_rows_have_the_cost_and_normal_equations_of_all_rows(
    paper_experiment, where
):
    """13 rows for any number of point readings: the same cost, gradient and information
    as the 3n rows, at the noise pose and away from it."""
    from fusion.estimators.graph import _compressed_point_block, _point_block, _PointStack

    models = build_models(paper_experiment.calibration_set)
    T_noise = paper_experiment.calibration_set.truth.pose3()
    stack = _PointStack.of(models)
    full, compressed = _point_block(stack, T_noise), _compressed_point_block(stack, T_noise)
    T = T_noise.compose(gtsam.Pose3.Expmap(_BLOCK_POSES[where]))
    r, J = full(T)
    r_c, J_c = compressed(T)
    assert len(r) == 3 * len(stack.indices) > 13 == len(r_c)
    assert r_c @ r_c == pytest.approx(r @ r, rel=1e-10)
    np.testing.assert_allclose(J_c.T @ r_c, J.T @ r, rtol=1e-9, atol=1e-9 * np.abs(J.T @ r).max())
    np.testing.assert_allclose(J_c.T @ J_c, J.T @ J, rtol=1e-10, atol=1e-12 * np.abs(J.T @ J).max())


def test_fused_graph_equals_per_reading_gtsam_factors(paper_experiment):
    """The vectorised factor (points and cameras in one) against the reference, one GTSAM
    factor per reading solved by GTSAM's own LM, whose covariance is GTSAM's Marginals: the
    same estimate and covariance; a plain list of the models (nothing remembered) too."""
    models = build_models(paper_experiment.calibration_set)
    reference = reference_graph(models)
    covariance_reference = gtsam.Marginals(reference.graph, reference.values).marginalCovariance(
        BASE_KEY
    )
    np.testing.assert_allclose(reference.covariance, covariance_reference, rtol=1e-9)
    for readings in (models, list(models)):
        estimate = graph(readings)
        error = tangent_error(estimate.T_planned_actual, reference.T_planned_actual)
        assert np.abs(error).max() < 1e-9
        np.testing.assert_allclose(estimate.covariance, covariance_reference, rtol=1e-6)


@pytest.mark.parametrize("n_points", [1, 3, 4, 5])
def test_few_point_readings_with_the_cameras_equal_per_reading_gtsam_factors(
    paper_experiment, n_points
):
    """Below, at and above the point count where the point rows are compressed (more than
    13 rows), with the camera's readings: the estimate of one GTSAM factor per reading."""
    models = build_models(paper_experiment.calibration_set)
    lasers = [m for m in models if m.sensor == "laser"][:n_points]
    readings = [m for m in models if m.sensor == "camera"] + lasers
    reference = reference_graph(readings)
    estimate = graph(readings)
    assert np.abs(tangent_error(estimate.T_planned_actual, reference.T_planned_actual)).max() < 1e-9


@pytest.mark.parametrize("robust", ["huber", "cauchy"])
def test_robust_weights_inside_the_fused_factor_equal_one_robust_factor_per_reading(
    paper_experiment, robust
):
    """Huber and Cauchy weigh each reading inside the vectorised factor: the estimate,
    covariance and per-reading weights of one GTSAM Robust factor per reading."""
    from fusion.estimators.graph_common import CAUCHY_K, HUBER_K, robust_loss, robust_weight

    cs = paper_experiment.calibration_set
    bad = next(i for i, r in enumerate(cs.measurements) if r.sensor == "encoders")
    joints = list(cs.measurements[bad].joints)
    joints[1] += 0.02  # a gross error: its weight drops
    readings = list(cs.measurements)
    readings[bad] = replace(readings[bad], joints=tuple(joints))
    models = build_models(replace(cs, measurements=tuple(readings)))
    kernel = (
        gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K)
        if robust == "huber"
        else gtsam.noiseModel.mEstimator.Cauchy.Create(CAUCHY_K)
    )
    u = np.array([0.0, 0.3, 1.0, 1.345, 2.0, 7.5, 40.0])
    np.testing.assert_allclose(robust_loss(u, robust), [kernel.loss(x) for x in u], rtol=1e-12)
    np.testing.assert_allclose(robust_weight(u, robust), [kernel.weight(x) for x in u], rtol=1e-12)
    reference = reference_graph(models, robust=robust)
    estimate = graph(models, robust=robust)
    error = tangent_error(estimate.T_planned_actual, reference.T_planned_actual)
    assert np.abs(error).max() < 1e-8
    np.testing.assert_allclose(estimate.covariance, reference.covariance, rtol=1e-5)
    weights, reference_weights = estimate.diagnostics["weights"], reference.weights
    for i, model in enumerate(models):
        factor = reference.graph.at(i)
        whitened = factor.noiseModel().noise().whiten(factor.unwhitenedError(reference.values))
        expected = kernel.weight(float(np.linalg.norm(whitened)))
        assert reference_weights[model.index] == pytest.approx(expected, rel=1e-12)
        assert weights[model.index] == pytest.approx(expected, rel=2e-5, abs=1e-9)
    assert weights[bad] < 0.1 and bad in estimate.outliers


SHIPPED_SETS = sorted(path.stem for path in datasets_dir().glob("*.json"))


@pytest.mark.parametrize("name", SHIPPED_SETS)
def test_the_fast_graph_is_the_reference_on_every_shipped_set(name):
    """Every set in datasets/, as recorded and without its noise (each reading predicted at
    the set's truth): the fast graph's estimate and covariance are those of the reference,
    one GTSAM factor per reading; without noise both are the truth."""
    from fusion.evaluation.montecarlo import noise_free_set

    cs = read_calibration_set(datasets_dir() / f"{name}.json")
    T_true = cs.truth.pose3()
    for kind, readings in (("recorded", cs), ("noise-free", noise_free_set(cs))):
        models = build_models(readings)
        reference = reference_graph(models)
        estimate = graph(models)
        error = tangent_error(estimate.T_planned_actual, reference.T_planned_actual)
        assert np.abs(error).max() < 1e-9, kind
        np.testing.assert_allclose(estimate.covariance, reference.covariance, rtol=1e-9)
        if kind == "noise-free":
            for T in (estimate.T_planned_actual, reference.T_planned_actual):
                assert np.abs(tangent_error(T, T_true)).max() < 1e-9


def test_the_reference_graph_refuses_what_only_the_fast_graph_does():
    """GNC, and noise left to be estimated, are the fast graph's alone: named errors."""
    import json

    from fusion.format import calibration_set_from_dict

    doc = json.loads((datasets_dir() / "ur5-tracker.json").read_text())
    models = build_models(calibration_set_from_dict(doc, base_dir=datasets_dir()))
    with pytest.raises(UsageError, match="losses") as raised:
        reference_graph(models, robust="gnc")
    assert raised.value.path == "robust"
    del doc["sensors"]["tracker"]["sigma"]
    models = build_models(calibration_set_from_dict(doc, base_dir=datasets_dir()))
    with pytest.raises(UsageError, match="noise") as raised:
        reference_graph(models)
    assert raised.value.path == "sensors.tracker"


def test_residual_statistics_cover_every_reading_when_some_have_an_orientation():
    """One encoder point with an orientation: the sensor's statistics still cover all of
    its readings (the point block holds only the others), as computed model by model."""
    import json

    from fusion.estimators.base import residual_statistics
    from fusion.format import calibration_set_from_dict

    doc = json.loads((datasets_dir() / "paper-experiment.json").read_text())
    doc["grid"][0]["orientation_wxyz"] = [1.0, 0.0, 0.0, 0.0]
    models = build_models(calibration_set_from_dict(doc, base_dir=datasets_dir()))
    estimate = graph(models)
    expected = residual_statistics(list(models), estimate.T_planned_actual)
    assert list(estimate.residuals) == list(expected)
    for sensor, statistics in expected.items():  # the laser's rows differ by a rotation
        assert estimate.residuals[sensor].n == statistics.n
        assert estimate.residuals[sensor].rms == pytest.approx(statistics.rms, rel=1e-12)
    assert estimate.residuals["encoders"].n == 50


def test_gnc_in_the_fused_factor_rejects_gross_errors_and_is_least_squares_on_the_rest(
    paper_experiment,
):
    """GNC's per-reading weights inside the vectorised factor: the readings given gross
    errors get weight 0, the others 1, and the estimate is the plain graph's without them."""
    cs = paper_experiment.calibration_set
    readings = list(cs.measurements)
    bad = [i for i, r in enumerate(readings) if r.sensor == "encoders"][3:30:9]
    for i in bad:
        joints = list(readings[i].joints)
        joints[2] += 0.05
        readings[i] = replace(readings[i], joints=tuple(joints))
    models = build_models(replace(cs, measurements=tuple(readings)))
    estimate = graph(models, robust="gnc")
    assert list(estimate.outliers) == bad
    weights = estimate.diagnostics["weights"]
    assert all(weights[i] < 1e-3 for i in bad)
    assert all(w > 1 - 1e-3 for i, w in weights.items() if i not in bad)
    clean = graph([m for m in models if m.index not in bad])
    error = tangent_error(estimate.T_planned_actual, clean.T_planned_actual)
    assert np.abs(error).max() < 1e-7


def test_estimate_options_are_checked_when_made():
    """One record for every estimate: a wrong unknown, a missing base or an unknown
    policy is refused where the options are made, naming the option."""
    from fusion.errors import UsageError
    from fusion.estimators.registry import EstimateOptions

    options = EstimateOptions(("base", "target", "base"), "fix")
    assert options.unknowns == ("base", "target")
    assert options.beyond_base == ("target",)
    for unknowns, unobservable, path in (
        (("base", "tip"), "prior", "--unknowns"),
        (("target",), "prior", "--unknowns"),
        (("base",), "ignore", "--unobservable"),
    ):
        with pytest.raises(UsageError) as raised:
            EstimateOptions(unknowns, unobservable)
        assert raised.value.path == path
