"""The table of sensor types (architecture issue): every type has a reader, a writer, a
schema, a model with both campaign hooks, and a ``fusion compare --trials`` run.

The hooks are checked against independent truth: a noise-free reading has a zero
residual at the truth it was predicted at (the model's residual is written separately
from its prediction), and redrawn readings scatter as the model's covariance says.
"""

from __future__ import annotations

import inspect
import json
from dataclasses import dataclass, replace

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from fusion.cli import main
from fusion.data import datasets_dir
from fusion.errors import SetFormatError
from fusion.estimators.registry import EstimatorSpec, SensorSubset
from fusion.evaluation.kinematic import remeasure
from fusion.evaluation.montecarlo import nees_interval, noise_free_set, run_campaign
from fusion.format import read_calibration_set, reading_to_dict, write_calibration_set
from fusion.format.schema import json_schema
from fusion.format.sensor_types import SENSOR_FORMATS, format_of_spec
from fusion.robot import Robot
from fusion.sensors import MODELS, load_robot, prepare
from fusion.sensors.base import MeasurementModel
from fusion.sensors.noise import Outliers
from tests.conftest import ZEBRA_URDF
from tests.test_kinematic_campaign import T_TRUE, observable_design

#: A shipped preset holding each sensor type (the pose tracker has none: a design).
SHIPPED = {
    "encoders": "paper-experiment",
    "camera": "paper-experiment",
    "laser": "paper-experiment-kinematic",
    "point-tracker": "ur5-tracker",
}


def test_every_sensor_type_has_a_reader_a_writer_a_schema_and_a_model():
    schema = json_schema("calibration-set")["$defs"]
    assert set(SENSOR_FORMATS) == set(MODELS)
    for name, entry in SENSOR_FORMATS.items():
        assert entry.type == name
        assert entry.spec.__dataclass_fields__["type"].default == name
        assert f"{name}_sensor" in schema and f"{name}_reading" in schema
        model = MODELS[name]
        assert not inspect.isabstract(model), model.__abstractmethods__
        assert model.from_reading.__func__ is not MeasurementModel.from_reading.__func__, name
        # A model evaluated in blocks can build them; the others stand alone.
        if model.block_graph:
            assert model.block.__func__ is not MeasurementModel.block.__func__, name
    assert len({e.spec for e in SENSOR_FORMATS.values()}) == len(SENSOR_FORMATS)
    assert len({e.reading for e in SENSOR_FORMATS.values()}) == len(SENSOR_FORMATS)


def test_the_writer_refuses_a_record_of_no_sensor_type():
    """Formerly any unknown record was written as a camera reading."""

    @dataclass(frozen=True)
    class ThermometerReading:
        sensor: str
        kelvin: float

    with pytest.raises(SetFormatError, match="no sensor type") as raised:
        reading_to_dict(ThermometerReading("t", 300.0))
    assert raised.value.value == "ThermometerReading"
    with pytest.raises(SetFormatError, match="no sensor type"):
        format_of_spec(object())


@pytest.fixture(scope="module")
def design_set(tmp_path_factory):
    """A pose tracker, a point tracker and a laser on the Zebra ZERO, re-measured at a
    truth (tests/test_kinematic_campaign.py's design), written as a file."""
    robot = Robot(ZEBRA_URDF, "tool_tip")
    design = observable_design(robot, ZEBRA_URDF.name, "tool_tip", [0, 0.6, 0.9, 0, 0.5, 0])
    cs = remeasure(design, robot, T_TRUE, {}, np.random.default_rng(3))
    path = tmp_path_factory.mktemp("design") / "design.json"
    write_calibration_set(cs, path)
    return read_calibration_set(path)


def sets_with_every_type(design_set):
    names = sorted(set(SHIPPED.values()))
    return [*(read_calibration_set(datasets_dir() / f"{n}.json") for n in names), design_set]


def test_a_noise_free_reading_has_zero_residual_at_its_truth(design_set):
    seen = set()
    for cs in sets_with_every_type(design_set):
        clean = noise_free_set(cs)
        T_true = clean.truth.pose3()
        for model in prepare(clean).models:
            seen.add(model.reading and clean.sensors[model.sensor].type)
            assert np.abs(model.residual(T_true)).max() <= 1e-9, (cs.name, model.label())
    assert seen == set(SENSOR_FORMATS)


def test_a_noise_free_reading_follows_the_truth_of_its_unknowns(design_set):
    """Predicted with a moved target and registration, the readings fit those values and
    not the stated ones."""
    models = prepare(design_set).models
    T = design_set.truth.pose3()
    step = gtsam.Pose3.Expmap(np.array([0.01, -0.02, 0.01, 0.003, 0.002, -0.004]))
    values = {}
    for model in models:
        for unknown in model.unknowns:
            if unknown.kind == "pose":
                values[unknown.name] = unknown.nominal.compose(step)
            elif unknown.name.startswith("target"):
                values[unknown.name] = np.asarray(unknown.nominal) + np.array(
                    [0.004, -0.002, 0.003]
                )
    clean = replace(design_set, measurements=tuple(m.noise_free(T, values) for m in models))
    for model in prepare(clean).models:
        residual = model.residual_and_jacobians(T, values)[0]
        assert np.abs(residual).max() <= 1e-9, model.label()
        assert np.abs(model.residual(T)).max() > 1e-4, model.label()


def test_redrawn_readings_scatter_as_the_covariance_states(design_set):
    """Over 400 redraws the mean whitened square of each sensor's residual at the truth is
    its dimension (a chi-square mean, 99.9 % interval)."""
    rng = np.random.default_rng(11)
    draws = 400
    for cs in sets_with_every_type(design_set):
        clean = noise_free_set(cs)
        clean = replace(clean, grid=tuple(replace(p, sigma=0.0) for p in clean.grid))
        prepared = prepare(clean)
        T = clean.truth.pose3()
        picked = {}
        for model in prepared.models:  # the first reading of each sensor
            picked.setdefault(model.sensor, model)
        for model in picked.values():
            squares = []
            for _ in range(draws):
                reading, _ = model.redraw(rng, Outliers())
                noisy = model_of(prepared, model, reading)
                w = noisy.whitening(T) @ noisy.residual(T)
                squares.append(float(w @ w))
            low, high = chi2.ppf([0.0005, 0.9995], model.dim * draws) / draws
            assert low <= np.mean(squares) <= high, (cs.name, model.sensor, np.mean(squares))


def model_of(prepared, model, reading):
    return prepared.model(model.index, reading)


@pytest.mark.parametrize("sensor_type", sorted(SENSOR_FORMATS))
def test_compare_runs_a_monte_carlo_on_a_set_of_every_type(sensor_type, design_set, tmp_path):
    path = (
        datasets_dir() / f"{SHIPPED[sensor_type]}.json"
        if sensor_type in SHIPPED
        else design_set.source
    )
    out = tmp_path / "report"
    argv = ["compare", str(path), "--trials", "2", "--serial", "--estimators", "graph"]
    assert main([*argv, "--report", str(out)]) == 0
    runs = json.loads((out / "results.json").read_text())["sets"][0]["montecarlo"]["runs"]
    assert [r["status"] for r in runs] == ["ok"]
    assert runs[0]["successes"] == 2


# -- campaigns over every estimated unknown ----------------------------------------------


def tracker_campaign(trials: int):
    cs = read_calibration_set(datasets_dir() / "ur5-tracker.json")
    combos = [(EstimatorSpec.parse("graph"), SensorSubset())]
    return run_campaign(cs, combos, trials, seed=0, unknowns=("base", "target"), progress=False)


def test_a_campaign_estimating_the_target_reports_every_parameter():
    campaign = tracker_campaign(6)
    names = campaign.parameters[0]
    assert names[:6] == ("omega_x", "omega_y", "omega_z", "v_x", "v_y", "v_z")
    assert names[6:] == ("target:tracker.x", "target:tracker.y", "target:tracker.z")
    stats = campaign.statistics[0]
    assert stats.successes == 6
    assert len(stats.rmse) == len(stats.crlb_sigma) == len(stats.efficiency) == 9
    # The target is known to the readings' precision, far better than its 5 mm prior.
    assert np.all(stats.crlb_sigma[6:] < 1e-4)
    assert np.all(np.isfinite(stats.efficiency))
    # The errors are the truth (the stated target) less the estimate, one per trial.
    assert campaign.errors.shape == (6, 1, 9)
    assert stats.nees_interval == pytest.approx(nees_interval(6, 9))


@pytest.mark.slow
def test_the_tracker_presets_nees_over_base_and_target_is_consistent_at_200_trials():
    stats = tracker_campaign(200).statistics[0]
    low, high = nees_interval(200, 9)
    assert low <= stats.mean_nees <= high, stats.mean_nees
    assert stats.nees_verdict == "consistent"
    # An efficient estimator: RMSE within sampling noise of the Cramér-Rao bound.
    assert np.all(np.abs(stats.rmse / stats.crlb_sigma - 1) < 0.2), stats.rmse / stats.crlb_sigma


def test_a_campaign_refuses_a_tracker_whose_noise_is_not_stated():
    cs = read_calibration_set(datasets_dir() / "ur5-tracker.json")
    tracker = replace(cs.sensors["tracker"], sigma=None)
    from fusion.errors import UsageError

    with pytest.raises(UsageError, match="stated sigma") as raised:
        noise_free_set(replace(cs, sensors={"tracker": tracker}))
    assert raised.value.path == "sensors.tracker"


def test_a_sensor_subset_reuses_the_prepared_models():
    cs = read_calibration_set(datasets_dir() / "paper-experiment.json")
    prepared = prepare(cs, robot=load_robot(cs))
    assert prepared.models_of(["laser"]) == tuple(m for m in prepared.models if m.sensor == "laser")
    assert prepared.models_of(["laser"])[0] is next(
        m for m in prepared.models if m.sensor == "laser"
    )


def test_compare_reports_every_estimated_parameter_of_a_campaign(tmp_path):
    path = datasets_dir() / "ur5-tracker.json"
    argv = ["compare", str(path), "--trials", "3", "--serial", "--unknowns", "base,target"]
    assert main([*argv, "--report", str(tmp_path)]) == 0
    runs = json.loads((tmp_path / "results.json").read_text())["sets"][0]["montecarlo"]["runs"]
    graph = next(r for r in runs if r["estimator"] == "graph")
    assert graph["parameters"][6:] == ["target:tracker.x", "target:tracker.y", "target:tracker.z"]
    assert len(graph["rmse"]) == len(graph["crlb_sigma"]) == 9
    assert all(len(e) == 9 for e in graph["trial_errors"])
    # Base-only estimators cannot take part, and say so.
    newton = next(r for r in runs if r["estimator"] == "newton")
    assert newton["status"] == "unavailable" and "base alone" in newton["message"]
    report = (tmp_path / "report.md").read_text()
    assert "| ur5-tracker | graph | all | target:tracker.z |" in report


def test_every_field_of_the_results_document_is_documented(tmp_path):
    """docs/results-format.md names every key a comparison writes (a campaign over the
    target included), and poses are spelt as in every other file."""
    from pathlib import Path

    path = datasets_dir() / "ur5-tracker.json"
    argv = ["compare", str(path), "--trials", "2", "--serial", "--unknowns", "base,target"]
    assert main([*argv, "--cross-validate", "0", "--report", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["version"] == 2
    pose = next(r for r in doc["sets"][0]["runs"] if r["status"] == "ok")["pose"]
    assert set(pose) == {"position", "orientation_wxyz", "rpy_zyx"}
    text = (Path(__file__).parents[1] / "docs" / "results-format.md").read_text()

    def keys(value):
        if isinstance(value, dict):
            for key, item in value.items():
                if key not in ("residuals", "adequacy", "fit"):  # keyed by sensor / result's
                    yield key
                    yield from keys(item)
        elif isinstance(value, list):
            for item in value:
                yield from keys(item)

    missing = sorted({k for k in keys(doc) if f'"{k}"' not in text})
    assert missing == []


def test_a_campaign_subset_without_the_unknown_is_reported_unavailable(tmp_path):
    """A subset none of whose readings depends on an asked unknown (encoders and the laser
    registration) is one unavailable row, not the end of the comparison."""
    path = datasets_dir() / "paper-simulation.json"
    argv = ["compare", str(path), "--trials", "2", "--serial", "--estimators", "graph"]
    argv += ["--unknowns", "base,sensors", "--sensors", "encoders;all"]
    assert main([*argv, "--report", str(tmp_path)]) == 0
    runs = json.loads((tmp_path / "results.json").read_text())["sets"][0]["montecarlo"]["runs"]
    by_subset = {r["sensors_requested"]: r for r in runs}
    assert by_subset["encoders"]["status"] == "unavailable"
    assert "no reading depends on this unknown" in by_subset["encoders"]["message"]
    assert by_subset["all"]["status"] == "ok"


def test_a_campaign_draws_the_unknowns_truth_from_their_priors():
    """Each trial's truth of an estimated unknown is a draw from its prior (a truth at the
    prior mean would make a prior-held parameter's error zero); base-only campaigns draw
    nothing, so their numbers are those of the set's truth alone."""
    from fusion.evaluation.montecarlo import trial_rng, trial_truth

    cs = read_calibration_set(datasets_dir() / "ur5-tracker.json")
    clean = noise_free_set(cs)
    prepared = prepare(clean)
    same, _ = trial_truth(clean, prepared, ("base",), trial_rng(0, 0))
    assert same is clean
    targets = []
    for trial in range(200):
        moved, truth = trial_truth(clean, prepared, ("base", "target"), trial_rng(0, trial))
        targets.append(truth["target:tracker"])
    unknown = prepared.target("tracker")
    z = (np.array(targets) - unknown.nominal) / unknown.prior_sigma
    assert abs(z.mean()) < 4 / np.sqrt(z.size) and abs(z.std() - 1) < 0.1
    # The drawn truth is what the noise-free readings show.
    for model in prepare(moved).models:
        assert np.abs(model.residual_and_jacobians(clean.truth.pose3(), truth)[0]).max() < 1e-9


@pytest.mark.slow
def test_a_campaign_over_encoder_offsets_is_consistent():
    """The kinematic preset with its loose default offset prior (0.1 rad): truths drawn
    from it, those whose readings would pass a stop drawn again; NEES over base and the
    six offsets inside its interval at 40 trials, every trial converged."""
    cs = read_calibration_set(datasets_dir() / "paper-experiment-kinematic.json")
    combos = [(EstimatorSpec.parse("graph"), SensorSubset())]
    unknowns = ("base", "joint-offsets")
    campaign = run_campaign(cs, combos, 40, seed=0, unknowns=unknowns, progress=False)
    stats = campaign.statistics[0]
    assert stats.successes == 40
    low, high = nees_interval(40, 12)
    assert low <= stats.mean_nees <= high, stats.mean_nees
