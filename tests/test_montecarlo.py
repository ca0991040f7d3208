"""Monte Carlo campaigns: the noise re-draw, seeding, failure counting, dask = serial."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import psutil
import pytest

from fusion.errors import DegenerateGrid, UsageError
from fusion.estimators.base import Estimate
from fusion.estimators.registry import EstimatorSpec, SensorSubset
from fusion.evaluation import montecarlo
from fusion.evaluation.montecarlo import (
    combo_statistics,
    nees_interval,
    noise_free_set,
    redraw_noise,
    run_campaign,
    trial_rng,
)
from fusion.evaluation.runners import DaskRunner, SerialRunner, trial_runner
from fusion.evaluation.synthesis import preset, simulate
from fusion.format.records import CameraReading, EncoderReading, LaserReading
from fusion.sensors import build_models
from fusion.sensors.noise import Outliers
from tests.conftest import check_sources_unchanged

GRAPH_ALL = (EstimatorSpec("graph"), SensorSubset())


@pytest.fixture(scope="module")
def recorded(paper_experiment):
    """The paper experiment as recorded (noisy), with its truth."""
    return paper_experiment.calibration_set


@pytest.fixture(scope="module")
def clean(recorded):
    return noise_free_set(recorded)


def test_noise_free_set_is_the_noise_free_simulation(clean):
    direct = simulate(replace(preset("paper-experiment"), noise_scale=0.0)).calibration_set
    T_true = clean.truth.pose3()
    for ours, theirs, model in zip(
        clean.measurements, direct.measurements, build_models(clean), strict=True
    ):
        if isinstance(ours, CameraReading):
            np.testing.assert_allclose(ours.pixel, theirs.pixel, atol=1e-9)
            assert ours.area == pytest.approx(theirs.area, rel=1e-12)
        elif isinstance(ours, LaserReading):
            np.testing.assert_allclose(ours.position, theirs.position, atol=1e-12)
        else:
            # Position-only touches leave the arm's null space free: the joints differ from
            # the simulator's, the touch does not.
            assert isinstance(ours, EncoderReading)
            np.testing.assert_allclose(ours.joints, theirs.joints, atol=5e-3)
        np.testing.assert_allclose(model.residual(T_true), 0.0, atol=1e-9)


def test_noise_free_set_with_grid_orientations_touches_the_pose(paper_simulation):
    cs = paper_simulation.calibration_set  # noise-free, with orientations
    clean = noise_free_set(cs)
    for ours, theirs in zip(clean.measurements, cs.measurements, strict=True):
        if isinstance(ours, EncoderReading):  # a full pose fixes the joints (away from limits)
            np.testing.assert_allclose(ours.joints, theirs.joints, atol=1e-8)
    T_true = cs.truth.pose3()
    for model in build_models(clean):
        np.testing.assert_allclose(model.residual(T_true), 0.0, atol=1e-9)


def test_a_set_without_truth_has_no_campaign(recorded):
    with pytest.raises(UsageError, match="needs a set with a truth"):
        noise_free_set(replace(recorded, truth=None))


def test_trial_seeds_are_spawned_children():
    children = np.random.SeedSequence(11).spawn(5)
    for i, child in enumerate(children):
        expected = np.random.default_rng(child).normal(size=4)
        np.testing.assert_array_equal(trial_rng(11, i).normal(size=4), expected)


def _values(cs) -> np.ndarray:
    parts = []
    for r in cs.measurements:
        parts.append(
            r.joints
            if isinstance(r, EncoderReading)
            else (*r.pixel, r.area)
            if isinstance(r, CameraReading)
            else r.position
        )
    return np.concatenate([np.asarray(p, float) for p in parts])


def test_redraw_is_deterministic_per_seed_and_trial(clean):
    a = redraw_noise(clean, trial_rng(3, 7)).calibration_set
    b = redraw_noise(clean, trial_rng(3, 7)).calibration_set
    c = redraw_noise(clean, trial_rng(3, 8)).calibration_set
    d = redraw_noise(clean, trial_rng(4, 7)).calibration_set
    assert a == b
    assert not np.array_equal(_values(a), _values(c))
    assert not np.array_equal(_values(a), _values(d))


def test_redrawn_noise_has_the_sensor_sigmas(clean):
    deviations = {"encoders": [], "pixel": [], "area": [], "laser": []}
    for trial in range(30):
        noisy = redraw_noise(clean, trial_rng(0, trial)).calibration_set
        for true, drawn in zip(clean.measurements, noisy.measurements, strict=True):
            if isinstance(true, EncoderReading):
                deviations["encoders"] += list(np.subtract(drawn.joints, true.joints))
            elif isinstance(true, CameraReading):
                deviations["pixel"] += list(np.subtract(drawn.pixel, true.pixel))
                deviations["area"].append(drawn.area - true.area)
            else:
                deviations["laser"] += list(np.subtract(drawn.position, true.position))
    sigmas = {
        "encoders": clean.sensors["encoders"].sigma,
        "pixel": clean.sensors["camera"].sigma_pixel,
        "area": clean.sensors["camera"].sigma_area,
        "laser": clean.sensors["laser"].sigma,
    }
    for name, values in deviations.items():
        values = np.asarray(values)
        # >= 1000 draws each: the sample sigma is within 10 % (about 3 standard errors).
        assert len(values) >= 1000, name
        assert np.std(values) == pytest.approx(sigmas[name], rel=0.1), name
        assert abs(np.mean(values)) < 4 * sigmas[name] / np.sqrt(len(values)), name


def test_injected_outliers_are_gross_and_reported(clean):
    redrawn = redraw_noise(clean, trial_rng(0, 0), outliers=Outliers(0.3))
    assert redrawn.outliers
    T_true = clean.truth.pose3()
    models = build_models(redrawn.calibration_set)
    for model in models:
        whitened = np.linalg.norm(model.whitened(T_true)[0])
        if model.index in redrawn.outliers:
            assert whitened > 8, model.label()
        else:
            assert whitened < 6, model.label()
    kinds = {type(clean.measurements[i]) for i in redrawn.outliers}
    assert kinds <= {EncoderReading, CameraReading}


def test_campaign_counts_failures_and_leaves_them_out(recorded, monkeypatch):
    real = montecarlo.run_estimator

    def flaky(models, spec, options):
        estimate: Estimate = real(models, spec, options)
        # Trials are told apart by their noise: the first laser reading's x position.
        x = next(m for m in models if m.sensor == "laser").position_laser[0]
        bucket = int(abs(x) * 1e9) % 3
        if bucket == 0:
            raise DegenerateGrid("made up")
        if bucket == 1:
            return replace(estimate, converged=False)
        return estimate

    monkeypatch.setattr(montecarlo, "run_estimator", flaky)
    campaign = run_campaign(recorded, [GRAPH_ALL], 12, seed=5)
    raised = np.array([row[0] is not None for row in campaign.failures])
    not_converged = ~campaign.converged[:, 0] & ~raised
    stats = campaign.statistics[0]
    assert raised.any() and not_converged.any() and campaign.ok()[:, 0].any()
    assert stats.failures == raised.sum() + not_converged.sum()
    assert stats.successes == 12 - stats.failures
    ok = campaign.ok()[:, 0]
    np.testing.assert_array_equal(stats.rmse, np.sqrt(np.mean(campaign.errors[ok, 0] ** 2, axis=0)))
    assert np.all(np.isnan(campaign.errors[raised, 0]))
    assert all("DegenerateGrid: made up" in row[0] for row in campaign.failures if row[0])


def test_a_degenerate_subset_is_refused_before_the_trials(recorded):
    single_reflector = replace(
        recorded,
        measurements=tuple(
            r
            for r in recorded.measurements
            if not isinstance(r, LaserReading) or r.reflector == recorded.measurements[-1].reflector
        ),
    )
    with pytest.raises(DegenerateGrid):
        run_campaign(single_reflector, [(EstimatorSpec("graph"), SensorSubset(("laser",)))], 2)


def test_campaign_size_and_seed_are_checked(recorded):
    with pytest.raises(UsageError):
        run_campaign(recorded, [GRAPH_ALL], 0)
    with pytest.raises(UsageError):
        run_campaign(recorded, [GRAPH_ALL], 3, seed=-1)


ARRAYS = (
    "errors",
    "covariances",
    "nees",
    "position_error",
    "rotation_error",
    "converged",
    "iterations",
    "outliers_found",
    "outliers_hit",
    "outliers_injected",
    "crlb",
)


def test_dask_campaign_equals_the_serial_one_bit_for_bit(recorded):
    from dask.distributed import Client, LocalCluster

    combos = [
        (EstimatorSpec(name), subset)
        for subset in (SensorSubset(), SensorSubset(("camera",)))
        for name in ("newton", "closed-form", "graph", "ekf")
    ]
    trials, seed = 10, 123
    outliers = Outliers(0.1)
    serial = run_campaign(recorded, combos, trials, seed, outliers=outliers, runner=SerialRunner())
    before = {p.pid for p in psutil.Process().children(recursive=True)}
    with (
        LocalCluster(
            n_workers=2,
            processes=True,
            threads_per_worker=1,
            host="127.0.0.1",
            protocol="tcp",
            dashboard_address=None,
        ) as cluster,
        Client(cluster) as client,
    ):
        assert len(client.scheduler_info()["workers"]) == 2
        # As `fusion compare --scheduler ADDRESS` does: a client of a running cluster.
        with trial_runner(scheduler=cluster.scheduler_address) as runner:
            distributed = run_campaign(
                recorded, combos, trials, seed, outliers=outliers, runner=runner
            )
        # Another seed changes the numbers (the comparison below is not vacuous).
        other = run_campaign(recorded, combos[:1], 2, seed + 1, runner=DaskRunner(client))
    check_sources_unchanged()
    assert distributed.runner == "dask" and serial.runner == "serial"
    for name in ARRAYS:
        a, b = getattr(serial, name), getattr(distributed, name)
        assert a.shape == b.shape, name
        same = (a == b) | (np.isnan(a) & np.isnan(b)) if a.dtype.kind == "f" else a == b
        assert same.all(), name
    assert serial.failures == distributed.failures
    assert not np.array_equal(other.errors[:, 0], serial.errors[:2, 0])
    assert serial.outliers_injected.sum() > 0
    # No worker or nanny outlives the cluster (multiprocessing's resource tracker, one
    # per interpreter, may stay: it is not a worker).
    left = [
        p
        for p in psutil.Process().children(recursive=True)
        if p.pid not in before
        and p.is_running()
        and p.status() != psutil.STATUS_ZOMBIE
        and "resource_tracker" not in " ".join(p.cmdline())
    ]
    assert not left, left


@pytest.mark.parametrize("fraction", [0.0, 0.2])
def test_the_redraw_is_the_simulators_own_noise(fraction):
    """Re-drawing a simulated set's noise-free readings with the simulator's generator gives
    back the simulator's readings: the campaign draws noise exactly as the simulator does."""
    config = replace(
        preset("paper-experiment"), survey_sigma=1e-4, outliers=Outliers(fraction), seed=5
    )
    simulated = simulate(config)
    clean_config = replace(config, noise_scale=0.0, outliers=Outliers())
    clean = noise_free_set(simulate(clean_config).calibration_set)
    rng = np.random.default_rng(config.seed)  # the preset's truth is given: no pose draws
    redrawn = redraw_noise(clean, rng, outliers=Outliers(fraction))
    assert redrawn.outliers == simulated.outliers and (fraction == 0) == (not redrawn.outliers)
    expected = simulated.calibration_set
    for a, b in zip(redrawn.calibration_set.grid, expected.grid, strict=True):
        np.testing.assert_allclose(a.position, b.position, rtol=0, atol=1e-12)
    for a, b in zip(redrawn.calibration_set.measurements, expected.measurements, strict=True):
        for field in ("joints", "pixel", "area", "position"):
            if hasattr(a, field):
                np.testing.assert_allclose(getattr(a, field), getattr(b, field), atol=1e-9)


@pytest.mark.parametrize("scale", [1.0, 100.0])
def test_simulated_encoders_at_a_stop_read_no_further_than_the_set_format_admits(scale):
    """Readings at the elbow's upper stop and the shoulder's lower one, every reading a gross
    error (0.05 .. 0.15 rad on one joint): each stays within the URDF's limits to the
    tolerance (0.01 rad) — a gross error that would leave them goes the other way, at its
    full size — so a simulated set is never one ``fusion validate`` refuses; 100 times the
    noise is held at the stop."""
    from fusion.data import models_dir
    from fusion.robot import Robot
    from fusion.sensors.noise import encoder_noise

    robot = Robot(models_dir() / "zebra_zero.urdf", "tool_tip")
    q_true = np.array([0.0, np.deg2rad(-30), np.deg2rad(100), 0.0, 0.5, 0.0])
    lower = np.deg2rad([-180, -30, -30, -180, -180, -180]) - 0.01
    upper = np.deg2rad([180, 200, 100, 180, 180, 180]) + 0.01
    rng = np.random.default_rng(0)
    sigmas = np.full(6, 5e-4)
    for _ in range(300):
        q, gross = encoder_noise(
            q_true, sigmas, rng, outliers=Outliers(1.0), robot=robot, scale=scale
        )
        assert gross and np.all(q >= lower) and np.all(q <= upper)
        if scale == 1.0:  # the gross error kept its size (to 5 sigma of the noise)
            assert np.max(np.abs(q - q_true)) >= 0.05 - 5 * 5e-4


# -- tool trackers ----------------------------------------------------------------------------


def test_a_point_tracker_campaign_is_consistent_at_200_trials():
    """The shipped UR5 tracker preset (a point tracker only; the campaign estimates the base
    at the stated target): it ran into an internal error (exit 70) before. At 200 trials
    the mean NEES lies in its chi-square 95 % interval, and the graph is efficient."""
    pytest.importorskip("cmeel", reason="the UR5 comes from example-robot-data")
    cs = simulate(preset("ur5-tracker")).calibration_set
    campaign = run_campaign(cs, [GRAPH_ALL], 200, seed=3)
    stats = combo_statistics(campaign, 0)
    low, high = nees_interval(200)
    assert stats.failures == 0 and low <= stats.mean_nees <= high, stats.mean_nees
    assert np.all(np.asarray(stats.efficiency) > 0.85), stats.efficiency


def test_a_pose_tracker_campaign_draws_from_the_stated_sigmas_and_refuses_unstated(zebra):
    """Pose and point trackers (the Zebra ZERO's tracker set, targets as stated): each
    trial's pose readings scatter by the stated sigmas around the truth's prediction, the
    NEES over 100 trials is consistent; a set that leaves a tracker's noise to be
    estimated is refused in one line naming the sensor."""
    from dataclasses import replace

    from tests.test_trackers import SIGMA_P, SIGMA_R, tracker_set

    cs = tracker_set(zebra, 0)
    clean = noise_free_set(cs)
    noisy = redraw_noise(clean, np.random.default_rng(1)).calibration_set
    steps = [
        gtsam.Pose3.Logmap(a.pose.pose3().between(b.pose.pose3()))
        for a, b in zip(clean.measurements, noisy.measurements, strict=True)
        if a.sensor == "board"
    ]
    spread = np.std(np.array(steps), axis=0)
    np.testing.assert_allclose(spread[:3], SIGMA_R, rtol=0.3)
    np.testing.assert_allclose(spread[3:], SIGMA_P, rtol=0.3)
    campaign = run_campaign(cs, [GRAPH_ALL], 100, seed=2)
    stats = combo_statistics(campaign, 0)
    low, high = nees_interval(100)
    assert stats.failures == 0 and low <= stats.mean_nees <= high, stats.mean_nees
    unstated = replace(
        cs,
        sensors={
            **cs.sensors,
            "board": replace(cs.sensors["board"], sigma_position=None, sigma_rotation=None),
        },
    )
    with pytest.raises(UsageError, match="stated sigma") as raised:
        run_campaign(unstated, [GRAPH_ALL], 2)
    assert "sensors.board" in str(raised.value)
