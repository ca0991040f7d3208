"""Tool trackers: the point and pose tracker models, their Jacobians in the base and the
target (finite differences on the manifold, near-identity and large-angle), the file format
version 2 that carries them, and the graph that estimates the target with the base."""

from __future__ import annotations

import json
from dataclasses import replace

import gtsam
import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

from fusion.cli import main
from fusion.data import models_dir
from fusion.errors import UsageError
from fusion.estimators.graph import graph
from fusion.estimators.registry import EstimateOptions, EstimatorSpec, run_estimator
from fusion.evaluation.crossval import cross_validate, fold_of
from fusion.evaluation.synthesis import preset, simulate
from fusion.format import read_calibration_set, write_calibration_result, write_calibration_set
from fusion.format.records import (
    CalibrationSet,
    PointTrackerReading,
    PointTrackerSpec,
    PoseRecord,
    PoseTrackerReading,
    PoseTrackerSpec,
    RobotSpec,
)
from fusion.robot import Robot
from fusion.sensors import build_models
from fusion.sensors.base import Unknown
from fusion.sensors.trackers import PointTrackerMeasurement, PoseTrackerMeasurement
from fusion.tools.calibrate import cross_validate_set
from tests.conftest import poses
from tests.jacobians import assert_jacobian_close, numerical_jacobian, numerical_pose_jacobian
from tests.poses import pose_difference
from tests.test_estimators import ESTIMATORS

JOINTS = st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6).map(np.array)


def pose_target(T_tip_target: gtsam.Pose3) -> Unknown:
    return Unknown("target:board", "pose", T_tip_target, np.full(6, 0.1))


def point_target(p: np.ndarray) -> Unknown:
    return Unknown("target:reflector", "point", np.asarray(p, float), np.full(3, 0.1))


RESIDUAL_ANGLES = st.one_of(st.floats(1e-9, 1e-4), st.floats(1e-4, 3.0))


@settings(max_examples=30)
@given(
    T=poses(),
    T_tracker=poses(),
    T_target=poses(0.2),
    q=JOINTS,
    axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda a: np.linalg.norm(a) > 0.1),
    angle=RESIDUAL_ANGLES,
)
def test_pose_tracker_jacobians_match_finite_differences(
    zebra, T, T_tracker, T_target, q, axis, angle
):
    """The measured pose is off the prediction by a rotation from 1e-9 rad to 3 rad."""
    predicted = T_tracker.between(T.compose(zebra.T_actual_tip(q)).compose(T_target))
    axis = np.array(axis) / np.linalg.norm(axis)
    off = gtsam.Pose3(gtsam.Rot3.AxisAngle(axis, angle), np.array([0.01, -0.02, 0.03]))
    model = PoseTrackerMeasurement(
        zebra, q, T_tracker, predicted.compose(off), np.eye(6), pose_target(T_target)
    )
    name = model.target.name
    r, J_base, J_unknowns = model.residual_and_jacobians(T, {name: T_target})
    np.testing.assert_allclose(np.linalg.norm(r[:3]), angle, rtol=1e-6, atol=1e-12)
    base = numerical_pose_jacobian(
        lambda X: model.residual_and_jacobians(X, {name: T_target})[0], T
    )
    target = numerical_pose_jacobian(
        lambda X: model.residual_and_jacobians(T, {name: X})[0], T_target
    )
    assert_jacobian_close(J_base, base, rel=1e-5)
    assert_jacobian_close(J_unknowns[name], target, rel=1e-5)
    np.testing.assert_allclose(model.residual(T), r)


@settings(max_examples=30)
@given(T=poses(), T_tracker=poses(), q=JOINTS, p=st.tuples(*[st.floats(-0.2, 0.2)] * 3))
def test_point_tracker_jacobians_match_finite_differences(zebra, T, T_tracker, q, p):
    model = PointTrackerMeasurement(
        zebra, q, T_tracker, [0.1, 0.2, 0.3], np.eye(3), point_target(p)
    )
    name = model.target.name
    p = np.array(p)
    _, J_base, J_unknowns = model.residual_and_jacobians(T, {name: p})
    base = numerical_pose_jacobian(lambda X: model.residual_and_jacobians(X, {name: p})[0], T)
    target = numerical_jacobian(lambda x: model.residual_and_jacobians(T, {name: x})[0], p)
    assert_jacobian_close(J_base, base)
    assert_jacobian_close(J_unknowns[name], target)


@pytest.mark.parametrize("angle", [1e-7, 0.5, 3.0])
def test_pose_tracker_residual_is_zero_at_the_truth_and_the_jacobian_holds_at_any_angle(
    zebra, angle
):
    """Near identity and near a half turn: the prediction through FK and the target."""
    q = np.array([0.3, 0.6, 1.2, -0.4, 0.8, 0.2])
    T = gtsam.Pose3(
        gtsam.Rot3.AxisAngle(np.array([1.0, 2.0, -1.0]) / np.sqrt(6), angle), [0.1, -0.2, 0.05]
    )
    T_tracker = gtsam.Pose3(gtsam.Rot3.Rz(angle), [1.0, 0.5, 0.2])
    T_target = gtsam.Pose3(gtsam.Rot3.Ry(angle / 2), [0.02, 0.0, 0.1])
    measured = T_tracker.between(T.compose(zebra.T_actual_tip(q)).compose(T_target))
    model = PoseTrackerMeasurement(zebra, q, T_tracker, measured, np.eye(6), pose_target(T_target))
    np.testing.assert_allclose(model.residual(T), 0.0, atol=1e-12)
    moved = T.compose(gtsam.Pose3.Expmap(np.full(6, 0.01)))
    base = numerical_pose_jacobian(model.residual, moved)
    assert_jacobian_close(model.jacobian(moved), base, rel=1e-6)


# -- sets with tool trackers: simulated, on the Zebra ZERO --------------------------------

ZEBRA_JOINTS = ("waist", "shoulder", "elbow", "wrist_roll", "wrist_pitch", "tool_roll")
T_TRUE = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, -0.05, 0.02), np.array([0.8, -0.3, 0.1]))
TARGET_TRUE = gtsam.Pose3(gtsam.Rot3.Ypr(0.2, 0.1, -0.3), np.array([0.01, -0.02, 0.05]))
REFLECTOR_TRUE = np.array([0.02, 0.03, 0.04])
SIGMA_P, SIGMA_R, SIGMA_POINT = 2e-4, 1e-3, 1e-4


def tracker_set(zebra, seed: int, *, stated: bool = True, n: int = 40) -> CalibrationSet:
    """Pose- and point-tracker readings of the Zebra ZERO at n random configurations, noise
    drawn from the stated sigmas; the targets' nominal values are off the truth."""
    rng = np.random.default_rng(seed)
    T_tracker = gtsam.Pose3(gtsam.Rot3.Rz(0.5), np.array([1.5, 0.5, 0.3]))
    readings = []
    for _ in range(n):
        q = rng.uniform(-1.0, 1.0, size=6) + np.array([0, 0.6, 0.9, 0, 0.5, 0])
        q = np.clip(q, zebra.lower, zebra.upper)  # readings the arm can give (elbow <= 100 deg)
        T_tip = zebra.T_actual_tip(q)
        seen = T_tracker.between(T_TRUE.compose(T_tip).compose(TARGET_TRUE))
        noise = np.concatenate([SIGMA_R * rng.normal(size=3), SIGMA_P * rng.normal(size=3)])
        measured = seen.compose(gtsam.Pose3.Expmap(noise))
        readings.append(PoseTrackerReading("board", tuple(q), PoseRecord.from_pose3(measured)))
        p = T_tracker.transformTo(T_TRUE.transformFrom(T_tip.transformFrom(REFLECTOR_TRUE)))
        p = p + SIGMA_POINT * rng.normal(size=3)
        readings.append(PointTrackerReading("laser", tuple(q), tuple(p)))
    nominal = TARGET_TRUE.compose(
        gtsam.Pose3.Expmap(np.array([0.05, -0.03, 0.02, 0.01, 0.01, -0.01]))
    )
    board = PoseTrackerSpec(
        PoseRecord.from_pose3(T_tracker),
        sigma_position=SIGMA_P if stated else None,
        sigma_rotation=SIGMA_R if stated else None,
        T_tip_target=PoseRecord.from_pose3(nominal),
    )
    laser = PointTrackerSpec(
        PoseRecord.from_pose3(T_tracker),
        sigma=SIGMA_POINT if stated else None,
        target=tuple(REFLECTOR_TRUE + 0.01),
    )
    return CalibrationSet(
        "trackers", RobotSpec("zebra_zero.urdf", "tool_tip", ZEBRA_JOINTS), (),
        {"board": board, "laser": laser}, tuple(readings), truth=PoseRecord.from_pose3(T_TRUE),
    )  # fmt: skip


def state_error(estimate) -> tuple[np.ndarray, np.ndarray]:
    """The whole state's error (base, board target, reflector) and its covariance diagonal."""
    board = estimate.unknowns["target:board"]
    laser = estimate.unknowns["target:laser"]
    error = np.concatenate(
        [
            estimate.error_to(T_TRUE),
            gtsam.Pose3.Logmap(board.value.between(TARGET_TRUE)),
            REFLECTOR_TRUE - laser.value,
        ]
    )
    variances = np.concatenate(
        [np.diag(estimate.covariance), np.diag(board.covariance), np.diag(laser.covariance)]
    )
    return error, variances


@pytest.mark.parametrize("stated", [True, False], ids=["sigmas-stated", "sigmas-estimated"])
def test_base_and_targets_are_consistent_over_seeds(zebra, stated):
    """30 seeds: every parameter inside 3 sigma, the per-axis NEES mean near 1 — with the
    sigmas stated, and withheld (then estimated from the residuals)."""
    normalised = []
    for seed in range(30):
        models = build_models(tracker_set(zebra, seed, stated=stated), robot=zebra)
        estimate = graph(models, unknowns=("base", "target"))
        error, variances = state_error(estimate)
        normalised.append(error**2 / variances)
        if not stated:
            noise = estimate.diagnostics["noise"]
            assert noise["board"]["estimated"] and noise["laser"]["estimated"]
            assert 0.7 < noise["board"]["sigma_position"] / SIGMA_P < 1.3
            assert 0.7 < noise["laser"]["sigma"] / SIGMA_POINT < 1.3
    z2 = np.array(normalised)  # (seeds, 15): chi-square with 1 dof each when consistent
    assert np.mean(z2 <= 9.0) >= 0.99 - 1e-12 or np.mean(z2 <= 9.0) >= 0.985
    low, high = chi2.ppf([0.005, 0.995], z2.size) / z2.size
    assert low <= z2.mean() <= high, z2.mean()


def test_base_only_estimators_refuse_unknown_noise_and_name_the_graph(zebra):
    models = build_models(tracker_set(zebra, 0, stated=False), robot=zebra)
    with pytest.raises(UsageError, match="--estimator graph"):
        run_estimator(models, EstimatorSpec("newton"))
    with pytest.raises(UsageError, match="--estimator graph"):
        run_estimator(models, EstimatorSpec("ekf"), EstimateOptions(("base", "target")))


def test_a_target_no_reading_sees_is_refused(paper_experiment):
    models = build_models(paper_experiment.calibration_set)
    with pytest.raises(UsageError, match="no reading depends on this unknown"):
        graph(models, unknowns=("base", "target"))


def test_noise_free_trackers_give_the_truth_to_every_estimator(zebra):
    """With the targets known exactly and no noise, every estimator recovers the base to
    1e-9 from tracker readings alone."""
    cs = tracker_set(zebra, 1)
    cs = replace(
        cs,
        sensors={
            "board": replace(cs.sensors["board"], T_tip_target=PoseRecord.from_pose3(TARGET_TRUE)),
            "laser": replace(cs.sensors["laser"], target=tuple(REFLECTOR_TRUE)),
        },
        measurements=tuple(_noise_free(zebra, cs)),
    )
    models = build_models(cs, robot=zebra)
    estimates = {name: run(models) for name, run in ESTIMATORS.items()}
    for name, estimate in estimates.items():
        assert pose_difference(estimate.T_planned_actual, T_TRUE) <= 1e-9, name
        reference = estimates["graph"].T_planned_actual
        assert pose_difference(estimate.T_planned_actual, reference) <= 1e-9, name


def _noise_free(zebra, cs):
    T_tracker = cs.sensors["board"].T_planned_tracker.pose3()
    for reading in cs.measurements:
        T_tip = zebra.T_actual_tip(np.array(reading.joints))
        if isinstance(reading, PoseTrackerReading):
            seen = T_tracker.between(T_TRUE.compose(T_tip).compose(TARGET_TRUE))
            yield replace(reading, pose=PoseRecord.from_pose3(seen))
        else:
            p = T_tracker.transformTo(T_TRUE.transformFrom(T_tip.transformFrom(REFLECTOR_TRUE)))
            yield replace(reading, position=tuple(p))


def test_a_tracker_set_is_format_version_2_and_round_trips(zebra, tmp_path):
    cs = replace(tracker_set(zebra, 2, stated=False), base_dir=tmp_path)
    path = tmp_path / "trackers.json"
    write_calibration_set(cs, path)
    doc = json.loads(path.read_text())
    assert doc["version"] == 2 and doc["grid"] == []
    assert doc["sensors"]["board"]["type"] == "pose-tracker"
    assert "sigma_position" not in doc["sensors"]["board"]  # not stated: estimated
    again = read_calibration_set(path)
    assert again == cs


NOT_POSITIVE = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, -1.0])
ASYMMETRIC = [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]


@pytest.mark.parametrize(
    ("mutation", "path", "fragment"),
    [
        (lambda d: d["measurements"][0].pop("joints"), "measurements[0].joints", "missing"),
        (
            lambda d: d["measurements"][0].__setitem__("covariance", NOT_POSITIVE.tolist()),
            "measurements[0].covariance",
            "not positive definite",
        ),
        (
            lambda d: d["measurements"][1].__setitem__("covariance", ASYMMETRIC),
            "measurements[1].covariance[0][1]",
            "not symmetric",
        ),
        (lambda d: d.__setitem__("version", 1), "sensors.board.type", "version 2"),
        (
            lambda d: d["sensors"]["board"]["target"].__setitem__("sigma_position", 0.0),
            "sensors.board.target.sigma_position",
            "out of range",
        ),
    ],
    ids=[
        "no-joints",
        "covariance-not-pd",
        "covariance-asymmetric",
        "tracker-in-v1",
        "zero-prior-sigma",
    ],
)
def test_bad_tracker_input_is_one_line_exit_2(zebra, tmp_path, capsys, mutation, path, fragment):
    good = tmp_path / "good.json"
    write_calibration_set(replace(tracker_set(zebra, 3), base_dir=tmp_path), good)
    doc = json.loads(good.read_text())
    mutation(doc)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    assert main(["validate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{bad}: {path}: " in err and fragment in err, err


# -- cross-validation -------------------------------------------------------------------


@given(n=st.integers(2, 300), folds=st.integers(2, 10), seed=st.integers(0, 2**32 - 1))
def test_every_reading_is_in_exactly_one_fold_and_the_folds_are_even(n, folds, seed):
    assignment = fold_of(n, folds, seed)
    counts = np.bincount(assignment, minlength=folds)
    assert assignment.shape == (n,) and counts.max() - counts.min() <= 1
    assert np.array_equal(assignment, fold_of(n, folds, seed))


def test_held_out_pose_errors_are_the_tracker_noise(zebra):
    """The held-out translation of T_pred^-1 T_meas is the measurement noise plus a little
    estimation error: its mean is near the Maxwell mean 2 sqrt(2/pi) sigma = 1.60 sigma."""
    models = build_models(tracker_set(zebra, 7, n=60), robot=zebra)
    options = EstimateOptions(("base", "target"))
    cv = cross_validate(models, EstimatorSpec("graph"), folds=5, seed=3, options=options)
    assert cv["n"] == 60 and len(cv["per_fold"]) == 5 and sum(f["n"] for f in cv["per_fold"]) == 60
    assert 1.35 * SIGMA_P <= cv["position_mean_m"] <= 1.9 * SIGMA_P
    in_sample = graph(models, unknowns=("base", "target")).diagnostics["fit"]
    assert in_sample["position_mean_m"] < cv["position_mean_m"]  # held out is harder


def test_cross_validation_needs_pose_readings_for_every_fold(paper_experiment):
    models = build_models(paper_experiment.calibration_set)
    with pytest.raises(UsageError, match="pose-tracker"):
        cross_validate(models, EstimatorSpec("graph"), folds=5)


# -- identifiability and adequacy ----------------------------------------------------------


def one_configuration(zebra, seed: int = 4):
    """Every reading at the same joints: the base and the board target are seen only as
    their product, so six directions are unobservable."""
    cs = tracker_set(zebra, seed, n=12)
    q = cs.measurements[0].joints
    readings = tuple(
        replace(r, joints=q) for r in cs.measurements if isinstance(r, PoseTrackerReading)
    )
    readings = tuple(_noise_free(zebra, replace(cs, measurements=readings)))
    board_only = replace(cs, measurements=readings, sensors={"board": cs.sensors["board"]})
    return build_models(board_only, robot=zebra)


@pytest.mark.parametrize("rows", [30, 700, 1230])
def test_the_blockwise_triangular_factor_is_numpys(rows):
    """R by blocks of rows equals NumPy's QR factor up to the signs of its rows; with a
    column the others determine, the singular values are A's (round-off stays round-off)."""
    from fusion.estimators.identifiability import _triangular_factor

    rng = np.random.default_rng(rows)
    A = rng.normal(size=(rows, 24))
    R, R_numpy = _triangular_factor(A), np.linalg.qr(A, mode="r")
    np.testing.assert_allclose(np.abs(R), np.abs(R_numpy), atol=1e-11 * np.abs(R_numpy).max())
    A[:, 5] = A[:, 2] - 2.0 * A[:, 7]
    s = np.linalg.svd(_triangular_factor(A), compute_uv=False)
    s_A = np.linalg.svd(A, compute_uv=False)
    np.testing.assert_allclose(s, s_A, rtol=1e-12, atol=1e-12 * s_A[0])
    assert s[-1] < 1e-13 * s[0]


def test_unobservable_directions_are_named_in_parameter_terms(zebra):
    estimate = graph(one_configuration(zebra), unknowns=("base", "target"))
    found = estimate.diagnostics["identifiability"]
    assert found["rank"] == 6
    (subspace,) = found["unobservable"]
    assert subspace["dimension"] == 6
    owners = {p.split(".")[0] for p in subspace["parameters"]}
    assert owners == {"base", "target:board"}, subspace
    assert "6 combinations of them are free" in subspace["explanation"]


def test_the_unobservable_policy_error_refuses_and_fix_holds_the_target(zebra):
    models = one_configuration(zebra)
    with pytest.raises(UsageError, match="cannot determine every parameter"):
        graph(models, unknowns=("base", "target"), unobservable="error")
    fixed = graph(models, unknowns=("base", "target"), unobservable="fix")
    assert fixed.diagnostics["identifiability"]["held_at_prior"] == ["target:board"]
    nominal = models[0].target.nominal
    assert pose_difference(fixed.unknowns["target:board"].value, nominal) <= 1e-6


def test_a_well_posed_design_is_full_rank_with_a_moderate_condition_number(zebra):
    models = build_models(tracker_set(zebra, 5), robot=zebra)
    found = graph(models, unknowns=("base", "target")).diagnostics["identifiability"]
    assert found["rank"] == 15 and not found["unobservable"] and found["condition_number"] < 1e4


# -- joint offsets -------------------------------------------------------------------------


def offsets_unknown(dof: int = 6) -> Unknown:
    return Unknown("joint-offsets", "vector", np.zeros(dof), np.full(dof, 0.1))


@settings(max_examples=20)
@given(
    T=poses(),
    T_target=poses(0.2),
    q=JOINTS,
    o=st.lists(st.floats(-0.05, 0.05), min_size=6, max_size=6),
)
def test_tracker_jacobians_in_the_joint_offsets_match_finite_differences(zebra, T, T_target, q, o):
    o = np.array(o)
    T_tracker = gtsam.Pose3(gtsam.Rot3.Rz(0.3), np.array([1.0, 0.2, 0.1]))
    predicted = T_tracker.between(T.compose(zebra.T_actual_tip(q)).compose(T_target))
    off = gtsam.Pose3(gtsam.Rot3.Rx(0.7), np.array([0.01, 0.0, -0.02]))
    pose = PoseTrackerMeasurement(
        zebra, q, T_tracker, predicted.compose(off), np.eye(6), pose_target(T_target)
    )
    point = PointTrackerMeasurement(
        zebra, q, T_tracker, [0.1, 0.2, 0.3], np.eye(3), point_target([0.02, 0.0, 0.03])
    )
    for model in (pose, point):
        model.with_kinematic_unknowns(offsets_unknown())

        def residual(x, model=model):
            return model.residual_and_jacobians(T, {"joint-offsets": x})[0]

        _, _, J = model.residual_and_jacobians(T, {"joint-offsets": o})
        assert_jacobian_close(J["joint-offsets"], numerical_jacobian(residual, o), rel=1e-5)


def test_offsets_the_readings_cannot_tell_from_the_base_are_named_and_held(zebra):
    """A pose tracker on the Zebra ZERO: the waist offset turns the whole arm about the
    waist axis, which a base yaw does too; the report names the pair and the prior holds
    the offset near zero instead of letting it drift."""
    cs = tracker_set(zebra, 6)
    board_only = replace(
        cs,
        sensors={"board": cs.sensors["board"]},
        measurements=tuple(r for r in cs.measurements if isinstance(r, PoseTrackerReading)),
    )
    models = build_models(board_only, robot=zebra)
    estimate = graph(models, unknowns=("base", "target", "joint-offsets"))
    found = estimate.diagnostics["identifiability"]
    named = [d["parameters"] for d in found["unobservable"] + found["weak"]]
    assert any(
        "joint-offsets.waist" in p and any(n.startswith("base.") for n in p) for p in named
    ), named
    offsets = estimate.unknowns["joint-offsets"].value
    assert abs(offsets[0]) < 0.05  # held by its 0.1 rad prior, not drifted


def test_encoders_alone_cannot_tell_the_waist_offset_from_base_yaw_and_the_laser_can(
    paper_experiment,
):
    """The paper's §6.1 gap: a waist encoder offset turns the arm as a base yaw does, so
    encoder touches alone determine only their sum; a laser on base reflectors sees the
    base itself and separates them."""

    def unobservable(sensors):
        models = build_models(paper_experiment.calibration_set, sensors=sensors)
        estimate = graph(models, unknowns=("base", "joint-offsets"))
        found = estimate.diagnostics["identifiability"]
        return {p for d in found["unobservable"] for p in d["parameters"]}

    alone = unobservable(["encoders"])
    assert {"joint-offsets.waist", "base.omega_z"} <= alone
    assert "joint-offsets.waist" not in unobservable(["encoders", "laser"])


@settings(max_examples=15)
@given(T=poses(), T_target=poses(0.2), q=JOINTS, scale=st.sampled_from([1e-7, 0.2]))
def test_tracker_jacobians_in_the_joint_origins_match_finite_differences(
    zebra, T, T_target, q, scale
):
    origins = Unknown("joint-origins", "vector", np.zeros(36), np.full(36, 0.005))
    corrections = scale * np.random.default_rng(0).normal(size=36)
    T_tracker = gtsam.Pose3(gtsam.Rot3.Rz(0.3), np.array([1.0, 0.2, 0.1]))
    predicted = T_tracker.between(T.compose(zebra.T_actual_tip(q)).compose(T_target))
    measured = predicted.compose(gtsam.Pose3(gtsam.Rot3.Ry(0.4), np.array([0.0, 0.01, 0.0])))
    models = (
        PoseTrackerMeasurement(zebra, q, T_tracker, measured, np.eye(6), pose_target(T_target)),
        PointTrackerMeasurement(
            zebra, q, T_tracker, [0.1, 0.2, 0.3], np.eye(3), point_target([0.02, 0.0, 0.03])
        ),
    )
    for model in models:
        model.with_kinematic_unknowns(origins)

        def residual(x, model=model):
            return model.residual_and_jacobians(T, {"joint-origins": x})[0]

        _, _, J = model.residual_and_jacobians(T, {"joint-origins": corrections})
        assert_jacobian_close(
            J["joint-origins"], numerical_jacobian(residual, corrections), rel=1e-5
        )


# -- export ----------------------------------------------------------------------------------


def exported_result(zebra, tmp_path, unknowns):
    """The graph's estimate of ``unknowns`` from a tracker set, written as ``r.json`` with
    the Zebra's URDF beside it: ``(estimate, models, result path, export argv without
    --format)``."""
    cs = replace(tracker_set(zebra, 9), base_dir=tmp_path)
    (tmp_path / "zebra_zero.urdf").write_text((models_dir() / "zebra_zero.urdf").read_text())
    models = build_models(cs, robot=zebra)
    estimate = graph(models, unknowns=unknowns)
    result_path = tmp_path / "r.json"
    write_calibration_result(estimate.to_result(cs), result_path)
    argv = ["export", str(result_path), "--urdf", str(tmp_path / "zebra_zero.urdf")]
    return estimate, models, result_path, argv


def test_the_exported_description_predicts_what_the_calibrated_model_does(zebra, tmp_path):
    """FK of the exported URDF (from the new 'planned' root to each target frame) at the
    recorded joints equals the calibrated model's prediction to 1e-9: base, encoder
    offsets, origin corrections and targets all folded in."""
    unknowns = ("base", "target", "joint-offsets", "joint-origins")
    estimate, models, _, argv = exported_result(zebra, tmp_path, unknowns)
    out = tmp_path / "calibrated.urdf"
    assert main([*argv, "-o", str(out), "--format", "urdf"]) == 0
    values = {name: u.value for name, u in estimate.unknowns.items()}
    for sensor in ("board", "laser"):
        exported = Robot(out, f"{sensor}_target", ZEBRA_JOINTS)
        for model in [m for m in models if m.sensor == sensor][:5]:
            T_planned_target = exported.T_actual_tip(model.joints)
            if sensor == "board":
                predicted = model.T_planned_tracker.compose(
                    model.predicted(estimate.T_planned_actual, values)
                )
                assert pose_difference(T_planned_target, predicted) <= 1e-9
            else:
                r = model.residual_and_jacobians(estimate.T_planned_actual, values)[0]
                seen = model.T_planned_tracker.transformFrom(r + model.position_tracker)
                np.testing.assert_allclose(T_planned_target.translation(), seen, atol=1e-9)


@pytest.mark.parametrize("unknowns", [("base",), ("base", "target")])
def test_tf_yaml_exports_a_base_and_target_result(zebra, tmp_path, unknowns):
    """No joint corrections: the base from 'planned' to the URDF's root and each estimated
    target on the tip, at the estimate."""
    estimate, _, _, argv = exported_result(zebra, tmp_path, unknowns)
    out = tmp_path / "calibrated.yaml"
    assert main([*argv, "-o", str(out), "--format", "tf-yaml"]) == 0
    transforms = {t["child"]: t for t in yaml.safe_load(out.read_text())["transforms"]}
    expected = {"base_link": ("planned", estimate.T_planned_actual.translation())}
    if "target" in unknowns:
        board, laser = estimate.unknowns["target:board"], estimate.unknowns["target:laser"]
        expected["board_target"] = ("tool_tip", board.value.translation())
        expected["laser_target"] = ("tool_tip", laser.value)
    assert set(transforms) == set(expected)
    for child, (parent, position) in expected.items():
        t = transforms[child]
        assert t["parent"] == parent
        # 1e-12 m: the round trip through the result file and YAML (repr of each float)
        # loses at most a few ulp of a metre-scale position.
        found = [t["translation"][k] for k in "xyz"]
        np.testing.assert_allclose(found, position, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "unknowns",
    [("base", "joint-offsets"), ("base", "joint-origins"), ("base", "target", "joint-origins")],
)
def test_tf_yaml_refuses_a_result_with_joint_corrections(zebra, tmp_path, capsys, unknowns):
    """Static transforms cannot hold joint corrections: exit 2, one line naming the result,
    the unknown's JSON path and --format urdf, and no output written."""
    _, _, result_path, argv = exported_result(zebra, tmp_path, unknowns)
    out = tmp_path / "calibrated.yaml"
    assert main([*argv, "-o", str(out), "--format", "tf-yaml"]) == 2
    err = capsys.readouterr().err
    names = [u["name"] for u in json.loads(result_path.read_text())["unknowns"]]
    first = next(i for i, name in enumerate(names) if name.startswith("joint-"))
    assert err.count("\n") == 1 and err.startswith("fusion: error: ")
    assert str(result_path) in err
    assert f"unknowns[{first}].name" in err and repr(names[first]) in err
    assert "--format urdf" in err
    assert not out.exists()
    assert sorted(f.name for f in tmp_path.iterdir()) == ["r.json", "zebra_zero.urdf"]


def test_export_refuses_a_result_without_a_robot(tmp_path, capsys):
    from tests.test_io import example_result

    result = tmp_path / "v1.json"
    write_calibration_result(example_result(), result)  # no robot: version 1
    argv = ["export", str(result), "--urdf", str(models_dir() / "zebra_zero.urdf")]
    assert main([*argv, "-o", str(tmp_path / "x.urdf")]) == 2
    assert "robot" in capsys.readouterr().err


def test_the_paper_gap_base_only_finds_038_and_the_laser_finds_the_truth():
    """Preset paper-experiment-kinematic: the yaw measured on site (pi/9) and a waist
    offset of 0.031 rad. Base only from encoders: the paper's 0.38; with offsets and the
    laser: pi/9 and the waist offset, each within 3 sigma."""
    config = preset("paper-experiment-kinematic")
    cs = simulate(config).calibration_set
    yaw_true = cs.truth.pose3().rotation().ypr()[0]

    def yaw_of(estimate):
        return estimate.T_planned_actual.rotation().ypr()[0]

    base_only = graph(build_models(cs, sensors=["encoders"]))
    assert abs(yaw_of(base_only) - 0.38) < 0.002
    both = graph(
        build_models(cs, sensors=["encoders", "laser"]), unknowns=("base", "joint-offsets")
    )
    assert abs(yaw_of(both) - yaw_true) <= 3 * np.sqrt(both.covariance[2, 2])
    offsets = both.unknowns["joint-offsets"]
    assert abs(offsets.value[0] - config.joint_offsets[0]) <= 3 * offsets.sigma()[0]


def test_the_online_filter_refuses_readings_whose_noise_is_not_stated(zebra):
    from fusion.errors import SetFormatError
    from fusion.estimators.online import OnlineCalibrator

    cs = tracker_set(zebra, 10, stated=False)
    calibrator = OnlineCalibrator(cs)
    with pytest.raises(SetFormatError, match="noise is not stated") as info:
        calibrator.update(cs.measurements[0])
    assert info.value.path == "sensors.board" and calibrator.readings_seen == 0
    stated = OnlineCalibrator(tracker_set(zebra, 10))
    assert stated.update(cs.measurements[0]).status == "buffered"


def test_compare_reports_the_cross_validation_calibrate_computes(zebra, tmp_path, capsys):
    """``fusion compare --unknowns base,target --cross-validate 4``: the graph's held-out
    statistics in results.json are those ``calibrate --cross-validate 4`` computes on the
    same set and seed, the report shows the table, and the base-only estimators are
    reported unavailable, naming the graph."""
    path = tmp_path / "trackers.json"
    write_calibration_set(replace(tracker_set(zebra, 8), base_dir=tmp_path), path)
    report = tmp_path / "report"
    argv = ["compare", str(path), "--report", str(report), "--estimators", "graph,newton"]
    assert main([*argv, "--unknowns", "base,target", "--cross-validate", "4", "--seed", "3"]) == 0
    doc = json.loads((report / "results.json").read_text())
    graph_run, newton_run = doc["sets"][0]["runs"]
    expected = cross_validate_set(
        read_calibration_set(path), folds=4, seed=3, unknowns=("base", "target")
    )
    cv = graph_run["cross_validation"]
    assert cv["folds"] == 4 and cv["n"] == expected["n"] == 40
    assert cv["position_mean_m"] == pytest.approx(expected["position_mean_m"], rel=1e-12)
    assert graph_run["fit"]["position_mean_m"] < cv["position_mean_m"]  # held out is harder
    assert newton_run["status"] == "unavailable" and "graph" in newton_run["message"]
    assert "cross-validation" in doc["tables"]
    html = (report / "report.html").read_text()
    assert 'id="cross-validation"' in html
    assert f"{cv['position_mean_m'] * 1e3:.4g}"[:5] in html
    assert "cross-validated (4 folds)" in capsys.readouterr().out


@settings(max_examples=15)
@given(T=poses(), T_target=poses(0.2), T_tracker=poses(2.0), seed=st.integers(0, 2**16))
def test_a_pose_tracker_block_gives_each_readings_residual_and_jacobians(
    zebra, T, T_target, T_tracker, seed
):
    """The vectorised blocks (the factor graph's) equal the single models, pose and point
    trackers, for the base and every unknown: target, registration, joint offsets and
    origin corrections."""
    from fusion.sensors import joint_offsets_of, joint_origins_of
    from fusion.sensors.trackers import PointTrackerBlock, PoseTrackerBlock

    rng = np.random.default_rng(seed)
    kinematics = (joint_offsets_of(zebra), joint_origins_of(zebra))
    models = []
    for _ in range(5):
        q = rng.uniform(-1, 1, 6)
        measured = gtsam.Pose3.Expmap(rng.normal(scale=0.3, size=6))
        model = PoseTrackerMeasurement(
            zebra, q, T_tracker, measured, np.eye(6), pose_target(T_target)
        )
        model.with_kinematic_unknowns(*kinematics)
        models.append(model)
    values = {
        "target:board": T_target.compose(gtsam.Pose3.Expmap(rng.normal(scale=0.05, size=6))),
        models[0].registration.name: T_tracker.compose(
            gtsam.Pose3.Expmap(rng.normal(scale=0.05, size=6))
        ),
        "joint-offsets": rng.normal(scale=0.02, size=6),
        "joint-origins": rng.normal(scale=0.01, size=36),
    }
    _assert_block_is_its_models(PoseTrackerBlock(models), models, T, values)
    points = []
    for model in models:
        point = PointTrackerMeasurement(
            zebra,
            model.joints,
            T_tracker,
            rng.normal(size=3),
            np.eye(3),
            point_target([0.02, 0.0, 0.03]),
        )
        point.with_kinematic_unknowns(*kinematics)
        points.append(point)
    values["target:reflector"] = np.array([0.021, -0.003, 0.028])
    values[points[0].registration.name] = values.pop(models[0].registration.name)
    _assert_block_is_its_models(PointTrackerBlock(points), points, T, values)


def _assert_block_is_its_models(block, models, T, values):
    r, J_base, J_unknowns = block.residuals_and_jacobians(T, values)
    for i, model in enumerate(models):
        ri, Ji, Jui = model.residual_and_jacobians(T, values)
        np.testing.assert_allclose(r[i], ri, atol=1e-12)
        np.testing.assert_allclose(J_base[i], Ji, atol=1e-10)
        for name, J in Jui.items():
            np.testing.assert_allclose(J_unknowns[name][i], J, atol=1e-10)


def test_a_block_remembers_only_its_last_point(zebra):
    """Residuals, then Jacobians, then another point, then the first again, and the same
    values with an unknown left out: each answer is the single models' at that point (a
    block remembers its last point, never a neighbour's), and read-only."""
    from fusion.sensors import joint_origins_of
    from fusion.sensors.trackers import PoseTrackerBlock

    rng = np.random.default_rng(11)
    T_target = gtsam.Pose3.Expmap(rng.normal(scale=0.1, size=6))
    models = []
    for _ in range(4):
        measured = gtsam.Pose3.Expmap(rng.normal(scale=0.3, size=6))
        model = PoseTrackerMeasurement(
            zebra, rng.uniform(-1, 1, 6), gtsam.Pose3(), measured, np.eye(6), pose_target(T_target)
        )
        model.with_kinematic_unknowns(joint_origins_of(zebra))
        models.append(model)
    block = PoseTrackerBlock(models)
    T = gtsam.Pose3.Expmap(rng.normal(scale=0.1, size=6))
    fixed = {"target:board": T_target, models[0].registration.name: gtsam.Pose3()}
    first = {**fixed, "joint-origins": rng.normal(scale=0.01, size=36)}
    second = {**first, "joint-origins": first["joint-origins"] + 1e-3}
    moved = T.compose(gtsam.Pose3.Expmap(np.full(6, 1e-3)))
    points = ((T, first), (T, first), (T, second), (T, first), (moved, first), (T, fixed))
    for T_at, values in points:
        r = block.residuals(T_at, values)
        for i, model in enumerate(models):
            np.testing.assert_allclose(
                r[i], model.residual_and_jacobians(T_at, values)[0], atol=1e-12
            )
        _assert_block_is_its_models(block, models, T_at, values)
        assert set(block.residuals_and_jacobians(T_at, values)[2]) == set(values)
        assert not r.flags.writeable


@pytest.mark.parametrize("correlated", [False, True])
def test_a_blocks_scaled_whitening_is_the_factor_of_its_scaled_covariances(zebra, correlated):
    """The graph's whitening of a block with variance factors (unstated readings scaled,
    stated ones not) whitens exactly the covariances :func:`_covariance` gives, as a row
    scaling for diagonal noise and a matrix product otherwise."""
    from fusion.estimators.joint import _block_whitener, _covariance, _Problem
    from fusion.sensors.trackers import PoseTrackerBlock

    rng = np.random.default_rng(2)
    A = rng.normal(size=(6, 6)) if correlated else np.diag(rng.uniform(0.5, 2.0, 6))
    models = []
    for i in range(5):
        measured = gtsam.Pose3.Expmap(rng.normal(scale=0.1, size=6))
        model = PoseTrackerMeasurement(
            zebra,
            rng.uniform(-1, 1, 6),
            gtsam.Pose3(),
            measured,
            1e-6 * A @ A.T,
            pose_target(gtsam.Pose3()),
        )
        model.noise_stated = i % 2 == 0
        models.append(model)
    block = PoseTrackerBlock(models)
    sensor = models[0].sensor
    problem = _Problem(models, {}, {}, {(sensor, 0): 2.5, (sensor, 1): 0.3})
    whiten = _block_whitener(problem, block)
    W = whiten(np.broadcast_to(np.eye(6), (5, 6, 6)))
    for i, model in enumerate(models):
        C = _covariance(problem, model, gtsam.Pose3())
        np.testing.assert_allclose(W[i] @ C @ W[i].T, np.eye(6), atol=1e-12)
        reference = np.linalg.inv(np.linalg.cholesky(C))
        np.testing.assert_allclose(W[i], reference, atol=1e-12 * np.abs(reference).max())
    assert (block.whitening_diagonal is None) == correlated
    J = rng.normal(size=(5, 6, 4))
    np.testing.assert_array_equal(whiten(J), W @ J)
