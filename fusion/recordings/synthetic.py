"""Synthetic ROS recordings: a robot moving between static poses, read by a point tracker.

What a real calibration run records, with known truth, so that the importer can be tested
end to end and timed: the robot dwells at each pose and moves at constant joint speed
between them; ``sensor_msgs/msg/JointState`` at ``joint_rate`` (names in a shuffled
order, position noise, the driver's velocity), a ``geometry_msgs/msg/PointStamped`` point
tracker at ``tracker_rate`` during dwells *and* motion (stamped by its own clock,
``clock_offset`` ahead), a few tracker messages in another frame, and a gap in the joint
states. Written as ROS 2 sqlite3, ROS 2 MCAP or ROS 1 with the ``rosbags`` writers.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from fusion.robot import Robot

STORAGES = ("sqlite3", "mcap", "ros1")
TRACKER_FRAME = "tracker"


@dataclass(frozen=True)
class RecordingPlan:
    """The run: ``poses`` (n, dof) dwelt at for ``dwell`` [s], moved between at
    ``speed`` [rad/s] per joint (the slowest joint sets the time); rates [Hz]; noise
    [rad, m]; the truth ``T_planned_actual`` (planned = the tracker's frame) and reflector
    ``target`` [m, tip frame]."""

    poses: np.ndarray
    T_planned_actual: gtsam.Pose3
    target: np.ndarray
    dwell: float = 1.0
    speed: float = 0.5
    joint_rate: float = 200.0
    tracker_rate: float = 20.0
    joint_noise: float = 2e-5
    tracker_noise: float = 5e-5
    clock_offset: float = 0.02
    other_frame_every: int = 97  # every so many tracker messages is in another frame
    joint_gap: tuple[float, float] | None = None  # no joint states in [start, end) [s]
    seed: int = 0
    epoch: float = 1.7e9  # where the clocks start [s, Unix time]

    def schedule(self) -> tuple[np.ndarray, list[tuple[float, float]]]:
        """Segment start times and the dwell intervals ``[start, end]`` [s]."""
        t, starts, dwells = 0.0, [], []
        for k, q in enumerate(self.poses):
            dwells.append((t, t + self.dwell))
            starts.append(t)
            t += self.dwell
            if k + 1 < len(self.poses):
                t += float(np.max(np.abs(self.poses[k + 1] - q))) / self.speed
        return np.array(starts), dwells

    def joints_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True positions and velocities (len(t), dof) at times ``t`` [s]."""
        _, dwells = self.schedule()
        q = np.empty((len(t), self.poses.shape[1]))
        v = np.zeros_like(q)
        for i, time in enumerate(t):
            k = max(0, np.searchsorted([d[0] for d in dwells], time, side="right") - 1)
            end = dwells[k][1]
            if time <= end or k + 1 == len(dwells):
                q[i] = self.poses[k]
                continue
            duration = dwells[k + 1][0] - end
            step = self.poses[k + 1] - self.poses[k]
            q[i] = self.poses[k] + step * (time - end) / duration
            v[i] = step / duration
        return q, v


@dataclass(frozen=True)
class LaserPlan:
    """A laser tracker at ``T_planned_laser`` measuring base ``reflectors`` [m, actual
    frame] in turn at ``rate`` [Hz], with noise ``sigma`` [m]."""

    T_planned_laser: gtsam.Pose3
    reflectors: tuple[tuple[float, float, float], ...] = (
        (0.12, 0.12, 0.02),
        (0.12, -0.12, 0.02),
        (-0.12, 0.12, 0.06),
        (-0.12, -0.16, 0.10),
    )
    rate: float = 5.0
    sigma: float = 5e-5


def ur5_plan(robot: Robot, n_poses: int = 40, seed: int = 0, **options) -> RecordingPlan:
    """A UR5 run: poses drawn around a home configuration; the truth drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    home = np.array([0.0, -1.4, 1.6, -1.8, -1.57, 0.0])
    poses = np.clip(home + rng.uniform(-0.6, 0.6, (n_poses, robot.dof)), robot.lower, robot.upper)
    T = gtsam.Pose3(
        gtsam.Rot3.Ypr(
            *(rng.uniform(-0.3, 0.3), rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05))
        ),
        np.array([2.0, 0.3, -0.4]) + rng.uniform(-0.05, 0.05, 3),
    )
    target = np.array([0.01, -0.02, 0.05]) + rng.uniform(-0.005, 0.005, 3)
    return RecordingPlan(poses, T, target, seed=seed, **options)


def write_recording(
    plan: RecordingPlan,
    robot: Robot,
    path: Path,
    storage: str,
    *,
    robot_description: str | None = None,
    laser: LaserPlan | None = None,
) -> Path:
    """The run as a bag at ``path`` (a folder for ROS 2, a ``.bag`` file for ROS 1), with
    the URDF text on ``/robot_description`` when given, and a laser tracker on base
    reflectors on ``/laser/point`` when ``laser`` is given."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = storage == "ros1"
    typestore = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    rng = np.random.default_rng(plan.seed + 1)
    _, dwells = plan.schedule()
    end = dwells[-1][1]
    joint_times = np.arange(0.0, end, 1.0 / plan.joint_rate)
    if plan.joint_gap is not None:
        lo, hi = plan.joint_gap
        joint_times = joint_times[(joint_times < lo) | (joint_times >= hi)]
    q, v = plan.joints_at(joint_times)
    q = q + plan.joint_noise * rng.normal(size=q.shape)
    v = v + 1e-4 * rng.normal(size=v.shape)
    order = np.arange(robot.dof)[::-1]  # the driver's order is not the URDF's
    names = [robot.joint_names[i] for i in order]
    tracker_true_times = np.arange(0.0, end, 1.0 / plan.tracker_rate)
    q_tracker, _ = plan.joints_at(tracker_true_times)
    messages = []
    for t, qi, vi in zip(joint_times, q, v, strict=True):
        stamp = plan.epoch + t
        joint_state = _joint_state(typestore, stamp, names, qi[order], vi[order], ros1)
        messages.append((stamp, "/joint_states", joint_state))
    for k, (t, qi) in enumerate(zip(tracker_true_times, q_tracker, strict=True)):
        p_actual = robot.T_actual_tip(qi).transformFrom(plan.target)
        p = plan.T_planned_actual.transformFrom(p_actual) + plan.tracker_noise * rng.normal(size=3)
        frame = (
            "elsewhere"
            if k % plan.other_frame_every == plan.other_frame_every - 1
            else TRACKER_FRAME
        )
        stamp = plan.epoch + t + plan.clock_offset  # the tracker's clock runs ahead
        messages.append((stamp, "/tracker/point", _point(typestore, stamp, frame, p, ros1)))
    if laser is not None:
        times = np.arange(0.0, end, 1.0 / laser.rate)
        for k, t in enumerate(times):
            reflector = np.asarray(laser.reflectors[k % len(laser.reflectors)])
            seen = laser.T_planned_laser.transformTo(plan.T_planned_actual.transformFrom(reflector))
            seen = seen + laser.sigma * rng.normal(size=3)
            stamp = plan.epoch + t
            messages.append((stamp, "/laser/point", _point(typestore, stamp, "laser", seen, ros1)))
    if robot_description is not None:
        String = typestore.types["std_msgs/msg/String"]
        message = ("std_msgs/msg/String", String(data=robot_description))
        messages.append((plan.epoch, "/robot_description", message))
    messages.sort(key=lambda m: m[0])
    return _write(path, storage, typestore, messages)


def _time(typestore, t: float):
    Time = typestore.types["builtin_interfaces/msg/Time"]
    sec = int(np.floor(t))
    return Time(sec=sec, nanosec=round((t - sec) * 1e9) % 1_000_000_000)


def _header(typestore, t: float, frame: str, ros1: bool):
    Header = typestore.types["std_msgs/msg/Header"]
    if ros1:
        return Header(seq=0, stamp=_time(typestore, t), frame_id=frame)
    return Header(stamp=_time(typestore, t), frame_id=frame)


def _joint_state(typestore, t, names, q, v, ros1):
    JointState = typestore.types["sensor_msgs/msg/JointState"]
    return "sensor_msgs/msg/JointState", JointState(
        header=_header(typestore, t, "", ros1),
        name=list(names),
        position=np.asarray(q, dtype=np.float64),
        velocity=np.asarray(v, dtype=np.float64),
        effort=np.zeros(0, dtype=np.float64),
    )


def _point(typestore, t, frame, p, ros1):
    PointStamped = typestore.types["geometry_msgs/msg/PointStamped"]
    Point = typestore.types["geometry_msgs/msg/Point"]
    return "geometry_msgs/msg/PointStamped", PointStamped(
        header=_header(typestore, t, frame, ros1),
        point=Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
    )


def _write(path: Path, storage: str, typestore, messages) -> Path:
    if storage == "ros1":
        from rosbags.rosbag1 import Writer

        writer, serialize = Writer(path), typestore.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer, serialize = Writer(path, version=9, storage_plugin=plugin), typestore.serialize_cdr
    with writer:
        connections = {}
        for t, topic, (msgtype, message) in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=typestore)
            # the recorder's receive time: a little after the stamp
            writer.write(connections[topic], int((t + 0.001) * 1e9), serialize(message, msgtype))
    return path
