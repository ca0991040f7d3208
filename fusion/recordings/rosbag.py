"""ROS 1 bags, ROS 2 bags (sqlite3 and MCAP) as calibration readings, with ``rosbags``
(no ROS install needed).

Messages read (by the topics the user names):

- ``sensor_msgs/msg/JointState``: the joint track, matched by joint *name* whatever the
  message's order;
- ``geometry_msgs/msg/PointStamped``: a point tracker's reading (a reflector on the tool);
- ``geometry_msgs/msg/PoseStamped`` and ``PoseWithCovarianceStamped``: a pose tracker's
  reading (a target on the tool); the covariance becomes the reading's, converted from
  ROS's ``[x, y, z, rot_x, rot_y, rot_z]`` in the header frame (``p' = p + dp``,
  ``R' = Exp(dtheta) R``) to the set's ``[omega, v]`` right perturbation:
  ``omega = R^T dtheta``, ``v = R^T dp``;
- ``std_msgs/msg/String`` on ``/robot_description``: the URDF, when none is given.

Stamps are the messages' ``header.stamp`` (the clocks that took them, not the recorder's).
A tracker's frame is its first message's ``header.frame_id``; readings in another frame
are dropped ("unknown frame"). Every reading is paired with the joints by
:mod:`fusion.recordings.pairing`.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fusion.errors import FusionError, UsageError
from fusion.files import check_size
from fusion.format.records import PointTrackerReading, PoseRecord, PoseTrackerReading
from fusion.recordings.pairing import (
    NOT_FINITE,
    UNKNOWN_FRAME,
    JointTrack,
    Pairing,
    PairingRules,
    pair_static,
)

JOINT_STATE = "sensor_msgs/msg/JointState"
POINT = "geometry_msgs/msg/PointStamped"
POSES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped")
STRING = "std_msgs/msg/String"
ROBOT_DESCRIPTION = "/robot_description"


class BagError(FusionError):
    """A recording that cannot be read, or lacks what was asked of it."""


@dataclass(frozen=True)
class TrackerReading:
    """One paired reading: ``joints`` (the window's mean, robot order), the measured
    ``position`` [m] or ``pose`` (position, quaternion ``wxyz``), its ``covariance`` (None:
    not reported), and the stamp [s]."""

    stamp: float
    joints: np.ndarray
    position: np.ndarray
    orientation_wxyz: np.ndarray | None = None
    covariance: np.ndarray | None = None

    def to_record(self, sensor: str, kind: str) -> PointTrackerReading | PoseTrackerReading:
        """The reading as a set's reading of ``sensor`` (``kind`` ``point`` or ``pose``)."""
        joints = tuple(float(q) for q in self.joints)
        covariance = (
            None
            if self.covariance is None
            else tuple(tuple(float(c) for c in row) for row in self.covariance)
        )
        position = tuple(float(c) for c in self.position)
        if kind == "point":
            return PointTrackerReading(sensor, joints, position, covariance)
        pose = PoseRecord(position, tuple(float(c) for c in self.orientation_wxyz))
        return PoseTrackerReading(sensor, joints, pose, covariance)


@dataclass
class Recording:
    """What a recording gave: per tracker topic, its kind (``point`` or ``pose``), frame and
    paired readings, and the pairing statistics."""

    readings: dict[str, list[TrackerReading]] = field(default_factory=dict)
    laser_points: dict[str, np.ndarray] = field(default_factory=dict)  # (n, 3), its frame
    kinds: dict[str, str] = field(default_factory=dict)
    frames: dict[str, str] = field(default_factory=dict)
    pairing: dict[str, Pairing] = field(default_factory=dict)


@contextmanager
def open_reader(paths: Sequence[Path]) -> Iterator:
    """An opened ``AnyReader`` of the bag(s), closed after; one line naming the bag when it
    cannot be read."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error

    paths = [Path(p) for p in paths]
    for path in paths:
        if not path.exists():
            raise BagError("no such recording", file=path, show_value=False)
        for part in sorted(path.rglob("*")) if path.is_dir() else [path]:
            if part.is_file():  # a ROS 2 bag is a folder: each of its files is capped
                check_size(part, "bag")
    try:
        reader = AnyReader(paths)
        reader.open()
    except Exception as exc:
        ours = isinstance(exc, AnyReaderError | Reader1Error | Reader2Error | OSError)
        why = " ".join((str(exc) if ours else f"{type(exc).__name__}: {exc}").split())
        raise BagError(
            f"cannot read the recording ({why})",
            file=paths[0],
            show_value=False,
            expected="a ROS 1 bag, or a ROS 2 bag folder (sqlite3 or MCAP)",
        ) from None
    try:
        yield reader
    finally:
        reader.close()


def topics_of(reader) -> dict[str, str]:
    """Topic -> message type."""
    return {topic: info.msgtype for topic, info in reader.topics.items()}


def read_recording(
    paths: Sequence[Path],
    joint_names: Sequence[str],
    *,
    joint_topic: str,
    trackers: dict[str, str],
    rules: PairingRules,
    laser: str | None = None,
) -> Recording:
    """Read the joint track and the tracker topics (``{topic: "point" | "pose"}``) and pair
    them; ``joint_names`` are the robot's chain joints. A ``laser`` topic (points of base
    reflectors, PointStamped) needs no pairing: the base does not move; its points in its
    frame are kept (others dropped as "unknown frame").

    Raises:
        BagError: the bag cannot be read, lacks a topic (the message lists those it has and
            their types), a topic has the wrong type, or the joints do not match.
    """
    with open_reader(paths) as reader:
        available = topics_of(reader)
        wanted = {joint_topic: (JOINT_STATE,)}
        wanted |= {t: (POINT,) if kind == "point" else POSES for t, kind in trackers.items()}
        wanted |= {laser: (POINT,)} if laser else {}
        _check_topics(paths[0], available, wanted)
        recording = Recording(kinds=dict(trackers))
        raw_joints = _read_joint_states(reader, joint_topic)
        stamped = {topic: _read_tracker(reader, topic) for topic in trackers}
        if laser:
            frame, messages = _read_tracker(reader, laser)
            in_frame = [m for m in messages if m[1] == frame]
            recording.laser_points[laser] = np.array([m[2] for m in in_frame]).reshape(-1, 3)
            recording.frames[laser] = frame
            pairing = Pairing(kept=list(range(len(in_frame))))
            pairing.dropped[UNKNOWN_FRAME] += len(messages) - len(in_frame)
            recording.pairing[laser] = pairing
    track = _joint_track(raw_joints, joint_names, paths[0], joint_topic)
    for topic, (frame, messages) in stamped.items():
        pairing = Pairing()
        in_frame = [m for m in messages if m[1] == frame]
        pairing.dropped[UNKNOWN_FRAME] += len(messages) - len(in_frame)
        finite = [m for m in in_frame if _finite(m)]
        pairing.dropped[NOT_FINITE] += len(in_frame) - len(finite)
        in_frame = finite
        stamps = np.array([m[0] for m in in_frame])
        pair_static(stamps, track, rules, pairing)
        recording.frames[topic] = frame
        recording.pairing[topic] = pairing
        recording.readings[topic] = [
            TrackerReading(in_frame[i][0], joints, *in_frame[i][2:])
            for i, joints in zip(pairing.kept, pairing.joints, strict=True)
        ]
    return recording


def _check_topics(bag: Path, available: dict[str, str], wanted: dict[str, tuple[str, ...]]):
    listing = ", ".join(f"{t} ({m})" for t, m in sorted(available.items())) or "none"
    for topic, types in wanted.items():
        if topic not in available:
            raise BagError(
                "no such topic in the recording",
                file=bag,
                value=topic,
                expected=f"one of its topics: {listing}",
            )
        if available[topic] not in types:
            raise BagError(
                f"topic {topic} carries {available[topic]}",
                file=bag,
                value=topic,
                expected=" or ".join(types),
            )


def bag_robot_description(paths: Sequence[Path]) -> str:
    """The URDF a recording carries on ``/robot_description``."""
    with open_reader(paths) as reader:
        return _robot_description(reader, topics_of(reader), Path(paths[0]))


def _robot_description(reader, available: dict[str, str], bag: Path) -> str:
    if available.get(ROBOT_DESCRIPTION) != STRING:
        raise BagError(
            "no URDF given and none in the recording",
            file=bag,
            value=ROBOT_DESCRIPTION,
            expected=f"--urdf, --robot or a {STRING} on {ROBOT_DESCRIPTION}",
        )
    for message in _messages(reader, ROBOT_DESCRIPTION):
        return message.data
    raise BagError("the robot description topic is empty", file=bag, value=ROBOT_DESCRIPTION)


def _messages(reader, topic: str) -> Iterator:
    """The topic's messages, deserialised, in time order.

    Raises:
        BagError: the recording is damaged past its header (rosbags' own errors, and the
            assertion, key and decoding errors its readers raise on broken bytes).
    """
    connections = [c for c in reader.connections if c.topic == topic]
    messages = iter(reader.messages(connections=connections))
    while True:
        try:
            connection, _, raw = next(messages)
            message = reader.deserialize(raw, connection.msgtype)
        except StopIteration:
            return
        except Exception as exc:
            raise BagError(
                f"the recording is damaged ({type(exc).__name__}: {' '.join(str(exc).split())})",
                file=getattr(reader, "paths", ["?"])[0],
                path=topic,
                show_value=False,
                expected="a complete ROS 1 bag, or a ROS 2 bag folder (sqlite3 or MCAP)",
            ) from None
        yield message


def _stamp(header) -> float:
    return header.stamp.sec + 1e-9 * header.stamp.nanosec


def _read_joint_states(reader, topic: str) -> list:
    states = []
    for message in _messages(reader, topic):
        states.append(
            (
                _stamp(message.header),
                tuple(message.name),
                np.asarray(message.position, dtype=float),
                np.asarray(message.velocity, dtype=float),
            )
        )
    return states


def _joint_track(states: list, names: Sequence[str], bag: Path, topic: str) -> JointTrack:
    """The states in the robot's joint order, sorted by stamp."""
    if not states:
        raise BagError("no joint states in the recording", file=bag, value=topic)
    seen = states[0][1]
    missing = [n for n in names if n not in seen]
    if missing:
        raise BagError(
            "the joint states and the robot's joints differ",
            file=bag,
            value=f"{topic} has {list(seen)}",
            expected=f"the robot's joints {list(names)} (missing {missing})",
        )
    orders: dict[tuple, np.ndarray] = {}
    times, positions, velocities, with_velocity = [], [], [], True
    for stamp, message_names, position, velocity in states:
        order = orders.get(message_names)
        if order is None:
            lacking = [n for n in names if n not in message_names]
            if lacking:
                raise BagError(
                    f"a joint state lacks joints {lacking}",
                    file=bag,
                    value=list(message_names),
                    expected=f"every message to name {list(names)}",
                )
            order = orders[message_names] = np.array([message_names.index(n) for n in names])
        if position.size != len(message_names):
            raise BagError(
                f"a joint state has {position.size} positions for {len(message_names)} names",
                file=bag,
                value=f"{topic} at {stamp:.9f} s",
                expected="one position per joint name",
            )
        times.append(stamp)
        positions.append(position[order])
        has = velocity.size == len(message_names)
        with_velocity &= has
        velocities.append(velocity[order] if has else np.zeros(len(names)))
    sort = np.argsort(times, kind="stable")
    return JointTrack(
        np.asarray(times)[sort],
        np.asarray(positions)[sort],
        np.asarray(velocities)[sort] if with_velocity else None,
    )


def bag_joint_names(paths: Sequence[Path], topic: str) -> tuple[str, ...]:
    """The joint names of the first joint state on ``topic``."""
    with open_reader(paths) as reader:
        _check_topics(paths[0], topics_of(reader), {topic: (JOINT_STATE,)})
        for message in _messages(reader, topic):
            return tuple(message.name)
    raise BagError("no joint states in the recording", file=paths[0], value=topic)


def _read_tracker(reader, topic: str) -> tuple[str, list]:
    """The tracker's frame (its first message's) and its messages as
    ``(stamp, frame_id, position, orientation_wxyz | None, covariance | None)``."""
    msgtype = next(c.msgtype for c in reader.connections if c.topic == topic)
    messages = [_tracker_message(message, msgtype) for message in _messages(reader, topic)]
    frame = messages[0][1] if messages else ""
    return frame, messages


def _tracker_message(message, msgtype: str) -> tuple:
    stamp, frame = _stamp(message.header), message.header.frame_id
    if msgtype == POINT:
        p = message.point
        return stamp, frame, np.array([p.x, p.y, p.z]), None, None
    pose = message.pose.pose if msgtype.endswith("WithCovarianceStamped") else message.pose
    q = pose.orientation
    wxyz = np.array([q.w, q.x, q.y, q.z])
    wxyz /= np.linalg.norm(wxyz)
    position = np.array([pose.position.x, pose.position.y, pose.position.z])
    covariance = None
    if msgtype.endswith("WithCovarianceStamped"):
        covariance = _reported_covariance(np.asarray(message.pose.covariance, float), wxyz)
    return stamp, frame, position, wxyz, covariance


def _finite(message: tuple) -> bool:
    """A tracker message with finite numbers (a lost target is NaN, a zero quaternion)."""
    _, _, position, wxyz, covariance = message
    parts = [position, *(x for x in (wxyz, covariance) if x is not None)]
    return all(np.all(np.isfinite(x)) for x in parts)


def _reported_covariance(covariance_ros: np.ndarray, wxyz: np.ndarray) -> np.ndarray | None:
    """The reading's covariance, or None where the publisher reports none: all zeros
    (many do), a negative diagonal (ROS's "unknown"), or not positive definite; the
    tracker's noise is then estimated from the residuals."""
    C = covariance_ros.reshape(6, 6)
    if not np.all(np.isfinite(C)) or not np.any(C) or np.any(np.diag(C) <= 0):
        return None
    tangent = ros_covariance_to_tangent(C.ravel(), wxyz)
    return tangent if np.all(np.linalg.eigvalsh(tangent) > 0) else None


def ros_covariance_to_tangent(covariance_ros: np.ndarray, wxyz: np.ndarray) -> np.ndarray:
    """A ROS pose covariance (36 numbers, ``[x, y, z, rot_x, rot_y, rot_z]`` in the header
    frame) as the set's 6x6 over ``[omega, v]``, right perturbation (module docstring)."""
    from fusion.geometry import rot_from_quaternion_wxyz

    R = rot_from_quaternion_wxyz(wxyz).matrix()
    J = np.zeros((6, 6))
    J[:3, 3:] = R.T  # omega from the rotation part
    J[3:, :3] = R.T  # v from the position part
    C = J @ np.asarray(covariance_ros, dtype=float).reshape(6, 6) @ J.T
    return 0.5 * (C + C.T)


def sensor_name(topic: str, fallback: str) -> str:
    """The set's sensor name for a topic: ``/tracker/point`` is ``tracker_point``."""
    return topic.strip("/").replace("/", "_") or fallback


def check_joint_names(bag_names: Sequence[str], urdf_names: Sequence[str], bag: Path) -> None:
    """The bag's joints are the URDF's (both lists in the message when not)."""
    extra = [n for n in bag_names if n not in urdf_names]
    if extra:
        raise UsageError(
            f"the recording's joints {extra} are not in the URDF",
            file=bag,
            value=list(bag_names),
            expected=f"the URDF's joints {list(urdf_names)}",
        )
