"""ROS recordings in: bags written with the ``rosbags`` writers (ROS 2 sqlite3, ROS 2 MCAP,
ROS 1) of a simulated UR5 moving between 40 static poses, read by a point tracker whose
clock runs 20 ms ahead, with readings taken while moving, a gap in the joint states and
messages in a foreign frame (:mod:`fusion.recordings.synthetic`)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from fusion.cli import main
from fusion.estimators.joint import joint_graph
from fusion.format import read_calibration_result, read_calibration_set, write_calibration_set
from fusion.recordings.pairing import MOVING, NO_JOINTS, UNKNOWN_FRAME, PairingRules
from fusion.recordings.rosbag import read_recording, ros_covariance_to_tangent
from fusion.recordings.synthetic import STORAGES, ur5_plan, write_recording
from fusion.robot import Robot
from fusion.sensors import build_models
from fusion.tools.imports import rosbag_set
from tests.jacobians import numerical_jacobian

pytest.importorskip("cmeel", reason="the UR5 comes from example-robot-data (the robots extra)")


@pytest.fixture(scope="module")
def ur5() -> Robot:
    from fusion.data import robot_urdf

    return Robot(*robot_urdf("ur5"))


@pytest.fixture(scope="module")
def recorded(ur5, tmp_path_factory):
    """One run written in each storage, and its plan."""
    folder = tmp_path_factory.mktemp("bags")
    plan = ur5_plan(ur5, seed=3, joint_gap=(5.0, 5.6), joint_rate=250.0, tracker_rate=30.0)
    bags = {
        storage: write_recording(
            plan, ur5, folder / ("run.bag" if storage == "ros1" else f"run_{storage}"), storage
        )
        for storage in STORAGES
    }
    return plan, bags, folder


def imported(bag: Path, folder: Path, **options):
    return rosbag_set(
        [bag],
        folder / f"{bag.stem}.json",
        tip_frame="tool0",
        joint_topic="/joint_states",
        point_tracker="/tracker/point",
        robot="ur5",
        **options,
    )


def test_every_storage_gives_the_same_set(recorded):
    plan, bags, folder = recorded
    sets = {storage: imported(bag, folder)[0] for storage, bag in bags.items()}
    first = sets["sqlite3"]
    for cs in sets.values():
        assert cs.measurements == first.measurements and cs.sensors == first.sensors
    assert len(first.measurements) > 5 * len(plan.poses)


def test_only_the_static_readings_are_kept_with_the_joints_they_were_taken_at(recorded, ur5):
    """A kept reading was taken (on the true clock) while the robot stood still, and its
    joints are that pose's to the encoders' noise; every reading whose window lies well
    inside a dwell (and clear of the joint-state gap) is kept; the drop reasons count what
    the recording holds."""
    plan, bags, _ = recorded
    rules = PairingRules()
    recording = read_recording(
        [bags["mcap"]],
        ur5.joint_names,
        joint_topic="/joint_states",
        trackers={"/tracker/point": "point"},
        rules=rules,
    )
    _, dwells = plan.schedule()
    true_times = np.arange(0.0, dwells[-1][1], 1.0 / plan.tracker_rate)
    foreign = [
        k
        for k in range(len(true_times))
        if k % plan.other_frame_every == plan.other_frame_every - 1
    ]
    margin = rules.static_window / 2 + rules.sync_tolerance + plan.clock_offset + 0.01
    must, may = set(), set()
    for k, t in enumerate(true_times):
        if k in foreign:
            continue
        for start, end in dwells:
            if start <= t <= end:
                may.add(k)
                clear = t + margin < plan.joint_gap[0] or t - margin > plan.joint_gap[1]
                if start + margin <= t <= end - margin and clear:
                    must.add(k)
    readings = recording.readings["/tracker/point"]
    kept = {round((r.stamp - plan.epoch - plan.clock_offset) * plan.tracker_rate) for r in readings}
    assert len(must) > 200 and must <= kept <= may
    pairing = recording.pairing["/tracker/point"]
    assert pairing.dropped[UNKNOWN_FRAME] == len(foreign)
    assert pairing.dropped[NO_JOINTS] > 0 and pairing.dropped[MOVING] > 0
    assert len(readings) + sum(pairing.dropped.values()) == len(true_times)
    for r in readings:
        k = round((r.stamp - plan.epoch - plan.clock_offset) * plan.tracker_rate)
        q_true, _ = plan.joints_at(np.array([true_times[k]]))
        assert np.abs(q_true[0] - r.joints).max() < 1e-5  # the mean over the window


def test_the_counts_are_printed_and_written_into_the_set(recorded, tmp_path, capsys):
    _, bags, _ = recorded
    out = tmp_path / "set.json"
    argv = ["import", "rosbag", str(bags["sqlite3"]), "--robot", "ur5", "--tip", "tool0"]
    assert main([*argv, "--point-tracker", "/tracker/point", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    cs = read_calibration_set(out)
    for reason in (MOVING, NO_JOINTS, UNKNOWN_FRAME):
        assert reason in printed and reason in cs.description
    assert cs.robot.urdf == "robot:ur5" and cs.version == 2


@pytest.mark.slow
def test_calibrating_the_import_recovers_the_truth_over_50_seeds(ur5, tmp_path):
    """``--unknowns base,target`` on the imported recording (the tracker's noise not
    stated: estimated): the base error's NEES over 50 recordings is inside the chi-square
    95 % interval, and each target is inside its 3 sigma."""
    nees, target_inside = [], 0
    for seed in range(50):
        plan = ur5_plan(ur5, seed=100 + seed, joint_rate=100.0, tracker_rate=10.0)
        bag = write_recording(plan, ur5, tmp_path / f"run{seed}", "sqlite3")
        cs, _ = imported(bag, tmp_path)
        estimate = joint_graph(build_models(cs, robot=ur5), unknowns=("base", "target"))
        error = gtsam.Pose3.Logmap(estimate.T_planned_actual.between(plan.T_planned_actual))
        nees.append(error @ np.linalg.solve(estimate.covariance, error))
        target = estimate.unknowns["target:tracker_point"]
        miss = plan.target - target.value
        target_inside += bool(np.all(np.abs(miss) <= 3 * target.sigma()))
    low, high = chi2.ppf([0.025, 0.975], 6 * 50) / 50
    assert low <= np.mean(nees) <= high, np.mean(nees)
    assert target_inside >= 48


# -- what goes wrong, said in one line -------------------------------------------------------


def test_a_missing_topic_lists_the_topics_the_bag_has(recorded, tmp_path, capsys):
    _, bags, _ = recorded
    argv = ["import", "rosbag", str(bags["ros1"]), "--robot", "ur5", "--tip", "tool0"]
    assert main([*argv, "--point-tracker", "/laser/point", "-o", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "/laser/point" in err
    assert "/joint_states (sensor_msgs/msg/JointState)" in err
    assert "/tracker/point (geometry_msgs/msg/PointStamped)" in err


def test_an_unreadable_bag_is_one_line_naming_it(tmp_path, capsys):
    bad = tmp_path / "broken.bag"
    bad.write_bytes(b"not a bag at all")
    argv = ["import", "rosbag", str(bad), "--robot", "ur5", "--tip", "tool0"]
    assert main([*argv, "--point-tracker", "/p", "-o", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(bad) in err and "cannot read" in err
    assert not (tmp_path / "x.json").exists()


def test_joints_the_urdf_lacks_give_both_name_lists(recorded, tmp_path, capsys):
    _, bags, _ = recorded
    argv = ["import", "rosbag", str(bags["mcap"]), "--robot", "panda", "--tip", "panda_hand_tcp"]
    assert main([*argv, "--point-tracker", "/tracker/point", "-o", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "shoulder_pan_joint" in err and "panda_joint1" in err


def test_joint_states_in_degrees_are_refused_saying_so(ur5, tmp_path, capsys):
    """A driver that publishes degrees: the import stops at the first paired reading with a
    joint outside its limits, naming the joint topic and the reading's stamp, the joint, its
    value (the pose's, in degrees, to the encoders' noise) and its limits in rad."""
    plan = ur5_plan(ur5, n_poses=4, seed=3)
    plan = replace(plan, poses=np.rad2deg(plan.poses), speed=60.0)
    bag = write_recording(plan, ur5, tmp_path / "degrees", "mcap")
    out = tmp_path / "degrees.json"
    argv = ["import", "rosbag", str(bag), "--robot", "ur5", "--tip", "tool0"]
    assert main([*argv, "--point-tracker", "/tracker/point", "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and not out.exists()
    assert err.startswith(f"fusion: error: {bag}: /joint_states at ")
    assert err.endswith(
        "; these look like degrees: sensor_msgs/JointState positions are in radians\n"
    )
    joint = err.split("joint '")[1].split("'")[0]
    j = ur5.joint_names.index(joint)
    value = float(err.split("; got ")[1].split(";")[0])
    assert np.min(np.abs(plan.poses[:, j] - value)) < 1e-3  # a pose's value, in degrees
    assert not ur5.lower[j] - 0.01 <= value <= ur5.upper[j] + 0.01
    assert f"[{ur5.lower[j]:.6g}, {ur5.upper[j]:.6g}] rad" in err


def test_the_urdf_can_come_from_the_recording(ur5, tmp_path):
    plan = ur5_plan(ur5, n_poses=12, seed=9)
    bag = write_recording(
        plan, ur5, tmp_path / "described", "mcap", robot_description=ur5.urdf_path.read_text()
    )
    out = tmp_path / "from_bag.json"
    cs, _ = rosbag_set(
        [bag], out, tip_frame="tool0", joint_topic="/joint_states", point_tracker="/tracker/point"
    )
    assert cs.robot.urdf == "from_bag.urdf" and (tmp_path / "from_bag.urdf").is_file()
    assert cs.urdf_path().read_text() == ur5.urdf_path.read_text()


def test_a_ros_pose_covariance_becomes_the_right_perturbation_covariance():
    """To first order a ROS perturbation (dp, dtheta: p + dp, Exp(dtheta) R) is the right
    perturbation n = Log(T^-1 T'); the conversion is its Jacobian (finite differences)."""
    R = gtsam.Rot3.Ypr(0.7, -0.3, 1.1)
    T = gtsam.Pose3(R, np.array([0.3, -0.2, 1.4]))

    def tangent(d):
        moved = gtsam.Pose3(gtsam.Rot3.Expmap(d[3:]).compose(R), T.translation() + d[:3])
        return gtsam.Pose3.Logmap(T.between(moved))

    J = numerical_jacobian(tangent, np.zeros(6))
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    covariance_ros = A @ A.T
    wxyz = R.toQuaternion()
    converted = ros_covariance_to_tangent(
        covariance_ros.ravel(), np.array([wxyz.w(), wxyz.x(), wxyz.y(), wxyz.z()])
    )
    np.testing.assert_allclose(converted, J @ covariance_ros @ J.T, atol=1e-8)


def test_streaming_a_recording_ends_at_the_batch_ekf_on_its_import(recorded, tmp_path, capsys):
    """``fusion stream --set SET --bag BAG``: the online EKF fed the recording's paired
    readings ends where the batch EKF on the imported set does (the tracker's noise and
    reflector stated in the set, as the EKF needs)."""
    from fusion.estimators.ekf import ekf

    plan, bags, _ = recorded
    cs, _ = imported(bags["ros1"], tmp_path)
    stated = replace(
        cs.sensors["tracker_point"], sigma=plan.tracker_noise, target=tuple(plan.target)
    )
    cs = replace(cs, sensors={"tracker_point": stated})
    set_path = tmp_path / "site.json"
    write_calibration_set(cs, set_path)
    result = tmp_path / "online.json"
    argv = ["stream", "--set", str(set_path), "--bag", str(bags["ros1"])]
    assert main([*argv, "--point-tracker", "/tracker/point", "-o", str(result)]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(lines) == len(cs.measurements)
    batch = ekf(build_models(read_calibration_set(set_path)))
    online = read_calibration_result(result)
    T = online.T_planned_actual.pose3()
    assert gtsam.Pose3.Logmap(T.between(batch.T_planned_actual)) == pytest.approx(
        np.zeros(6), abs=1e-9
    )


# -- a laser tracker on base reflectors ------------------------------------------------------


def test_laser_points_are_matched_to_their_reflectors_and_fix_the_base(ur5, tmp_path):
    """The laser publishes bare points; the import finds which reflector each is by the
    reflectors' distances, and the set's laser readings then name the right ones: with
    the tracker, base and target come back within 3 sigma."""
    from fusion.recordings.synthetic import LaserPlan

    plan = ur5_plan(ur5, n_poses=20, seed=11)
    T_planned_laser = gtsam.Pose3(gtsam.Rot3.Rz(2.5), np.array([-1.0, 1.5, 0.3]))
    laser = LaserPlan(T_planned_laser)
    bag = write_recording(plan, ur5, tmp_path / "laser_run", "sqlite3", laser=laser)
    reflectors = tmp_path / "reflectors.yaml"
    reflectors.write_text(
        "\n".join(f"r{i}: [{x}, {y}, {z}]" for i, (x, y, z) in enumerate(laser.reflectors)) + "\n"
    )
    out = tmp_path / "laser.json"
    pose = ",".join(repr(float(c)) for c in [*T_planned_laser.translation(), 2.5, 0.0, 0.0])
    argv = ["import", "rosbag", str(bag), "--robot", "ur5", "--tip", "tool0", "-o", str(out)]
    argv += ["--point-tracker", "/tracker/point", "--laser", "/laser/point"]
    argv += ["--reflectors", str(reflectors), "--laser-sigma", "5e-5", "--laser-pose", pose]
    assert main(argv) == 0
    cs = read_calibration_set(out)
    lasers = [r for r in cs.measurements if r.sensor == "laser_point"]
    assert len(lasers) > 50
    for reading in lasers:  # the reflector the laser really saw, seen where it is
        seen = T_planned_laser.transformTo(plan.T_planned_actual.transformFrom(reading.reflector))
        assert np.linalg.norm(seen - reading.position) < 5e-4
    estimate = joint_graph(build_models(cs, robot=ur5), unknowns=("base", "target"))
    error = gtsam.Pose3.Logmap(estimate.T_planned_actual.between(plan.T_planned_actual))
    assert error @ np.linalg.solve(estimate.covariance, error) < 22.5


def test_a_symmetric_reflector_layout_is_refused():
    from fusion.errors import UsageError
    from fusion.recordings.reflectors import identify

    square = {
        f"r{i}": np.array(p)
        for i, p in enumerate([[0, 0, 0], [0.2, 0, 0], [0.2, 0.2, 0], [0, 0.2, 0]])
    }
    points = np.array(list(square.values())) + np.array([1.0, 2.0, 0.5])
    with pytest.raises(UsageError, match="symmetric"):
        identify(points, square)
