"""Sensor registration as an unknown (``--unknowns sensors``): the Jacobians of every
model in where its sensor stands (finite differences on the manifold, near-identity and
large-angle), the priors a set states (format version 2), and the graph that estimates a
misplaced sensor with the base."""

from __future__ import annotations

import json
from dataclasses import replace

import gtsam
import numpy as np
import pinocchio as pin
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion.cli import main
from fusion.data import models_dir
from fusion.estimators.joint import joint_graph
from fusion.evaluation.synthesis import default_camera_spec
from fusion.format import read_calibration_set, write_calibration_result, write_calibration_set
from fusion.format.records import PoseRecord
from fusion.sensors import build_models
from fusion.sensors.camera import Camera, CameraMeasurement
from fusion.sensors.laser import LaserMeasurement
from fusion.sensors.trackers import PointTrackerMeasurement, PoseTrackerMeasurement
from tests.conftest import poses
from tests.jacobians import assert_jacobian_close, numerical_pose_jacobian
from tests.poses import pose_difference, pose_distance
from tests.test_trackers import JOINTS, point_target, pose_target


def registration_jacobian_check(model, T: gtsam.Pose3, T_sensor: gtsam.Pose3, rel=1e-5):
    name = next(u.name for u in model.unknowns if u.option == "sensors")

    def residual(T_moved: gtsam.Pose3) -> np.ndarray:
        return model.residual_and_jacobians(T, {name: T_moved})[0]

    _, _, J = model.residual_and_jacobians(T, {name: T_sensor})
    assert_jacobian_close(J[name], numerical_pose_jacobian(residual, T_sensor), rel=rel)


@settings(max_examples=30)
@given(T=poses(), T_laser=poses(2.0), reflector=st.tuples(*[st.floats(-0.5, 0.5)] * 3))
def test_laser_registration_jacobian_matches_finite_differences(T, T_laser, reflector):
    model = LaserMeasurement(T_laser, reflector, [0.3, -0.2, 1.1], 1e-4)
    registration_jacobian_check(model, T, T_laser)


@settings(max_examples=30)
@given(
    T=poses(),
    T_camera=poses(),
    p_camera=st.tuples(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.floats(0.5, 1.5)),
)
def test_camera_mount_jacobian_matches_finite_differences(T, T_camera, p_camera):
    """The grid point sits in front of the camera at ``p_camera`` for the mount tried."""
    camera = replace(Camera.from_spec(default_camera_spec()), T_actual_camera=T_camera)
    p_planned = T.transformFrom(T_camera.transformFrom(np.array(p_camera)))
    model = CameraMeasurement(camera, [300.0, 200.0], 1100.0, p_planned)
    registration_jacobian_check(model, T, T_camera)


@settings(max_examples=30)
@given(T=poses(), T_tracker=poses(2.0), T_target=poses(0.2), q=JOINTS)
def test_tracker_registration_jacobians_match_finite_differences(zebra, T, T_tracker, T_target, q):
    seen = T_tracker.between(T.compose(zebra.T_actual_tip(q)).compose(T_target))
    off = gtsam.Pose3(gtsam.Rot3.Ry(0.4), np.array([0.01, -0.02, 0.0]))
    pose = PoseTrackerMeasurement(
        zebra, q, T_tracker, seen.compose(off), np.eye(6), pose_target(T_target)
    )
    point = PointTrackerMeasurement(
        zebra, q, T_tracker, [0.1, 0.2, 0.3], np.eye(3), point_target([0.02, 0.0, 0.03])
    )
    for model in (pose, point):
        registration_jacobian_check(model, T, T_tracker)


def test_a_registration_at_its_stated_value_changes_nothing(paper_experiment):
    """Evaluated at the stated pose, every model gives the residual and base Jacobian of
    the model without the unknown."""
    T = paper_experiment.calibration_set.truth.pose3()
    for model in build_models(paper_experiment.calibration_set):
        stated = {u.name: u.nominal for u in model.unknowns if u.option == "sensors"}
        r, J, _ = model.residual_and_jacobians(T, stated)
        np.testing.assert_allclose(r, model.residual(T), atol=1e-12)
        np.testing.assert_allclose(J, model.jacobian(T), atol=1e-12)


# -- priors stated in the set ---------------------------------------------------------


def with_priors(cs):
    sensors = dict(cs.sensors)
    sensors["laser"] = replace(
        sensors["laser"], registration_sigma_position=0.02, registration_sigma_rotation=0.03
    )
    robot = replace(
        cs.robot, joint_offset_sigma=0.004, origin_sigma_position=2e-4, origin_sigma_rotation=7e-4
    )
    return replace(cs, sensors=sensors, robot=robot)


def test_stated_priors_round_trip_and_reach_the_unknowns(paper_experiment, tmp_path):
    cs = replace(with_priors(paper_experiment.calibration_set), base_dir=tmp_path)
    path = tmp_path / "priors.json"
    write_calibration_set(cs, path)
    doc = json.loads(path.read_text())
    assert doc["version"] == 2
    assert doc["sensors"]["laser"]["registration"] == {
        "sigma_position": 0.02,
        "sigma_rotation": 0.03,
    }
    assert doc["robot"]["joint_offsets"] == {"sigma": 0.004}
    back = read_calibration_set(path)
    assert back.robot == cs.robot and back.sensors == cs.sensors
    unknowns = {u.name: u for m in build_models(back) for u in m.unknowns}
    np.testing.assert_array_equal(
        unknowns["registration:laser"].prior_sigma, [0.03] * 3 + [0.02] * 3
    )
    np.testing.assert_array_equal(unknowns["joint-offsets"].prior_sigma, [0.004] * 6)
    np.testing.assert_array_equal(
        unknowns["joint-origins"].prior_sigma[:6], [7e-4] * 3 + [2e-4] * 3
    )
    # the defaults the docs state, where the set says nothing
    np.testing.assert_array_equal(unknowns["registration:camera"].prior_sigma, [0.05] * 6)


@pytest.mark.parametrize(
    ("mutation", "path", "fragment"),
    [
        (
            lambda d: d.__setitem__("version", 1),
            "sensors.laser.registration",
            "version 2",
        ),
        (
            lambda d: d["robot"]["joint_offsets"].__setitem__("sigma", [0.1, 0.1]),
            "robot.joint_offsets.sigma",
            "6 numbers",
        ),
        (
            lambda d: d["robot"]["joint_origins"].__setitem__("sigma_position", -1.0),
            "robot.joint_origins.sigma_position",
            "out of range",
        ),
        (
            lambda d: d["sensors"]["laser"]["registration"].pop("sigma_rotation"),
            "sensors.laser.registration.sigma_rotation",
            "missing",
        ),
    ],
    ids=["prior-in-v1", "offset-sigma-count", "negative-origin-sigma", "half-a-registration"],
)
def test_bad_priors_are_one_line_exit_2(
    paper_experiment, tmp_path, capsys, mutation, path, fragment
):
    good = tmp_path / "good.json"
    write_calibration_set(
        replace(with_priors(paper_experiment.calibration_set), base_dir=tmp_path), good
    )
    doc = json.loads(good.read_text())
    mutation(doc)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    assert main(["validate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{bad}: {path}: " in err and fragment in err, err


# -- a misplaced laser, found -----------------------------------------------------------


def misplaced_laser(cs, step=(0.004, -0.003, 0.002, 0.01, -0.008, 0.005)):
    """The set as if the laser's pose had been written down wrong by ``step``."""
    laser = cs.sensors["laser"]
    stated = laser.T_planned_laser.pose3().compose(gtsam.Pose3.Expmap(np.array(step)))
    sensors = dict(cs.sensors) | {
        "laser": replace(laser, T_planned_laser=PoseRecord.from_pose3(stated))
    }
    return replace(cs, sensors=sensors)


def test_a_misplaced_laser_is_flagged_then_estimated_with_the_base(paper_experiment):
    """Encoders fix the base through the grid; the laser's readings then say where it
    stands. Base only, the laser's residuals fail the chi-square test; with ``sensors``
    unknown, the laser's pose and the base come back within 3 sigma of the truth."""
    clean = paper_experiment.calibration_set
    truth_laser = clean.sensors["laser"].T_planned_laser.pose3()
    T_true = clean.truth.pose3()
    models = build_models(misplaced_laser(clean))
    base_only = joint_graph(models, unknowns=("base",))
    assert base_only.diagnostics["adequacy"]["laser"]["consistent"] is False
    estimate = joint_graph(models, unknowns=("base", "sensors"))
    laser = estimate.unknowns["registration:laser"]
    error = gtsam.Pose3.Logmap(laser.value.between(truth_laser))
    assert error @ np.linalg.solve(laser.covariance, error) < 22.5  # chi2(6) 0.999
    base_error = gtsam.Pose3.Logmap(estimate.T_planned_actual.between(T_true))
    assert base_error @ np.linalg.solve(estimate.covariance, base_error) < 22.5
    stated = next(m for m in models if m.sensor == "laser").unknowns[0].nominal
    assert pose_distance(laser.value, truth_laser)[0] < pose_distance(stated, truth_laser)[0] / 5
    assert estimate.diagnostics["adequacy"]["laser"]["consistent"]


@pytest.mark.parametrize("form", ["urdf", "tf-yaml"])
def test_estimated_sensor_poses_are_exported_as_fixed_frames(paper_experiment, tmp_path, form):
    """The laser hangs from the planned frame, the camera from the robot's base: in the
    exported URDF (Pinocchio's frame placements) and in the tf YAML, each at its estimate."""
    cs = replace(misplaced_laser(paper_experiment.calibration_set), base_dir=tmp_path)
    urdf = tmp_path / "zebra_zero.urdf"
    urdf.write_text((models_dir() / "zebra_zero.urdf").read_text())
    estimate = joint_graph(build_models(cs), unknowns=("base", "sensors"))
    result = tmp_path / "r.json"
    write_calibration_result(estimate.to_result(cs), result)
    out = tmp_path / "out"
    assert main(["export", str(result), "--urdf", str(urdf), "-o", str(out), "--format", form]) == 0
    T = estimate.T_planned_actual
    expected = {
        "laser": ("planned", estimate.unknowns["registration:laser"].value),
        "camera": ("base_link", estimate.unknowns["registration:camera"].value),
    }
    if form == "tf-yaml":
        transforms = {t["child"]: t for t in yaml.safe_load(out.read_text())["transforms"]}
        for sensor, (parent, pose) in expected.items():
            t = transforms[sensor]
            assert t["parent"] == parent
            position = [t["translation"][k] for k in "xyz"]
            np.testing.assert_allclose(position, pose.translation(), atol=1e-12)
        return
    model = pin.buildModelFromUrdf(str(out))
    data = model.createData()
    pin.framesForwardKinematics(model, data, pin.neutral(model))
    for sensor, (parent, pose) in expected.items():
        in_planned = pose if parent == "planned" else T.compose(pose)
        placement = data.oMf[model.getFrameId(sensor)]
        found = gtsam.Pose3(gtsam.Rot3(placement.rotation), placement.translation)
        assert pose_difference(found, in_planned) <= 1e-9
