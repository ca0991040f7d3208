"""``fusion import``: recorded data from other tools into a calibration set (format version 2).

- ``rosbag``: ROS 1 / ROS 2 (sqlite3, MCAP) recordings of joint states and tool trackers
  (:mod:`fusion.recordings`), tracker readings paired with the joints where the robot
  stood still.

- ``industrial-calibration``: ROS-Industrial industrial_calibration's kinematic-measurement
  YAML — observations keyed by time stamp, each with ``target_joints`` (the robot's
  joints [rad]), ``camera_joints`` (empty: a fixed camera) and ``pose``, the target's pose
  in the camera frame (``x y z`` [m], unit quaternion ``qw qx qy qz``) — and its guesses
  file (``target_mount_to_target_guess``, ``camera_mount_to_camera_guess``).

  The camera is a ``pose-tracker`` and the planned frame is the camera's own
  (``T_planned_tracker`` = identity), the actual base is the robot's URDF root, the target
  the measured board on the tool with ``T_tip_target`` = ``target_mount_to_target_guess``.
  The camera's noise is not stated (the format has none): the factor graph estimates it.
  ``camera_mount_to_camera_guess`` is ``T_planned_actual^-1``'s guess; the estimators
  start from the closed form instead, so it is recorded in the set's description only.

Every import checks each reading's joints against the URDF's limits
(:meth:`fusion.robot.Robot.limit_violation`, docs/calibration-set-format.md "Joint
vectors") before the set is written: a value outside is a
:class:`~fusion.errors.JointReadingError` naming the source's field (a CSV's line and
column, an observation's key, the joint topic and the reading's stamp), and saying when
the values look like degrees.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gtsam
import numpy as np
import yaml

from fusion.data import ROBOT_SCHEME, robot_urdf
from fusion.errors import FusionError, OutputError, SetFormatError, UsageError
from fusion.files import check_size, refuse_existing, write_text_atomic
from fusion.format import write_calibration_set
from fusion.format.calibration_set import portable_urdf
from fusion.format.records import (
    CalibrationSet,
    LaserReading,
    LaserSpec,
    PointTrackerSpec,
    PoseRecord,
    PoseTrackerReading,
    PoseTrackerSpec,
    RobotSpec,
    resolve_urdf,
)
from fusion.format.schema import json_path
from fusion.geometry import rpy_zyx_from_rot
from fusion.recordings.pairing import PairingRules
from fusion.recordings.reflectors import identify
from fusion.recordings.rosbag import (
    TrackerReading,
    bag_joint_names,
    bag_robot_description,
    check_joint_names,
    read_recording,
    sensor_name,
)
from fusion.recordings.tables import ANGLE_UNITS, LENGTH_UNITS, read_tracker_csv
from fusion.robot import Robot
from fusion.tools.options import (
    CsvOptions,
    IndustrialCalibrationOptions,
    PairingOptions,
    RosbagOptions,
    comma_list,
)
from fusion.tools.simulate import parse_pose


#: The shipped URDF of the source's example robot (the two-axis positioner).
def _copy_removed_on_failure(build):
    """An import that fails leaves no URDF copied next to the set (:func:`portable_urdf`)."""

    @functools.wraps(build)
    def wrapper(source, output: Path, **options):
        urdf = options.get("urdf")
        copy = output.parent / Path(urdf).name if urdf is not None else None
        existed = copy is not None and copy.exists()
        try:
            return build(source, output, **options)
        except BaseException:
            if copy is not None and not existed:
                copy.unlink(missing_ok=True)
            raise

    return wrapper


POSITIONER_URDF = "two_axis_positioner.urdf"
POSITIONER_TIP = "tool0"
POSE_KEYS = ("x", "y", "z", "qw", "qx", "qy", "qz")


def read_yaml(path: Path) -> Any:
    """A YAML document, read safely; one-line errors naming the file."""
    if path.exists():  # a missing one is "cannot read", below
        check_size(path, "table")
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise FusionError(
            f"cannot read the file ({exc.strerror})", file=path, show_value=False
        ) from None
    except UnicodeDecodeError:
        raise SetFormatError("not UTF-8 text", file=path, show_value=False) from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or "not YAML"
        raise SetFormatError(
            f"malformed YAML{where}: {problem}", file=path, show_value=False, expected="YAML"
        ) from None


def _pose(obj: Any, file: Path, parts: tuple) -> gtsam.Pose3:
    if not isinstance(obj, dict):
        raise SetFormatError(
            "not a pose", file=file, path=json_path(parts), value=obj,
            expected=f"a mapping with {', '.join(POSE_KEYS)}",
        )  # fmt: skip
    values = []
    for key in POSE_KEYS:
        value = obj.get(key)
        if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
            raise SetFormatError(
                "missing or non-numeric pose value" if value is None else "bad pose value",
                file=file,
                path=json_path((*parts, key)),
                value=value,
                expected="a finite number (m for x y z, a unit quaternion qw qx qy qz)",
            )
        values.append(float(value))
    x, y, z, qw, qx, qy, qz = values
    norm = float(np.linalg.norm([qw, qx, qy, qz]))
    if abs(norm - 1.0) > 1e-6:
        raise SetFormatError(
            f"quaternion norm {norm:.9g} is not 1",
            file=file,
            path=json_path(parts),
            value=[qw, qx, qy, qz],
            expected="a unit quaternion qw qx qy qz (|norm - 1| <= 1e-06)",
        )
    return gtsam.Pose3(gtsam.Rot3.Quaternion(qw, qx, qy, qz), np.array([x, y, z]))


def _joints(obj: Any, file: Path, parts: tuple, dof: int | None) -> tuple[float, ...]:
    if not isinstance(obj, list) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v) for v in obj
    ):
        raise SetFormatError(
            "bad joint values", file=file, path=json_path(parts), value=obj,
            expected="a list of finite numbers (rad)",
        )  # fmt: skip
    if dof is not None and len(obj) != dof:
        raise SetFormatError(
            f"wrong number of joint values ({len(obj)})",
            file=file,
            path=json_path(parts),
            value=obj,
            expected=f"{dof} values, as the other observations",
        )
    return tuple(float(v) for v in obj)


def industrial_calibration_set(
    measurements: Path,
    guesses: Path,
    *,
    urdf: str = POSITIONER_URDF,
    tip_frame: str = POSITIONER_TIP,
    joint_names: tuple[str, ...] = ("j1", "j2"),
    name: str | None = None,
    base_dir: Path | None = None,
) -> CalibrationSet:
    """The calibration set of an industrial_calibration kinematic recording (module doc).
    ``urdf`` is found as the set will find it: in ``base_dir`` (the folder the set is
    written to; default the current one), else in the package's models/.

    Raises:
        SetFormatError: a file that is not such a recording (the message names the key).
        JointReadingError: an observation's joint outside the URDF's limits.
        ModelError: the URDF, tip frame or joint names cannot be used.
    """
    doc = read_yaml(Path(measurements))
    if not isinstance(doc, dict) or not doc:
        raise SetFormatError(
            "not a kinematic-measurement file", file=measurements, value=type(doc).__name__,
            expected="a mapping of observations {target_joints, camera_joints, pose}",
        )  # fmt: skip
    guess_doc = read_yaml(Path(guesses))
    if not isinstance(guess_doc, dict) or "target_mount_to_target_guess" not in guess_doc:
        raise SetFormatError(
            "missing required key", file=guesses, path="target_mount_to_target_guess",
            show_value=False, expected="the guesses file of the recording",
        )  # fmt: skip
    T_tip_target = _pose(
        guess_doc["target_mount_to_target_guess"], guesses, ("target_mount_to_target_guess",)
    )
    readings, keys, dof = [], [], None
    for key in sorted(doc, key=str):
        entry = doc[key]
        parts = (str(key),)
        if not isinstance(entry, dict):
            raise SetFormatError(
                "not an observation", file=measurements, path=json_path(parts), value=entry,
                expected="a mapping {target_joints, camera_joints, pose}",
            )  # fmt: skip
        if entry.get("camera_joints"):
            raise SetFormatError(
                "a moving camera is not supported", file=measurements,
                path=json_path((*parts, "camera_joints")), value=entry["camera_joints"],
                expected="[] (a camera fixed in the world)",
            )  # fmt: skip
        joints = _joints(entry.get("target_joints"), measurements, (*parts, "target_joints"), dof)
        dof = len(joints)
        pose = _pose(entry.get("pose"), measurements, (*parts, "pose"))
        readings.append(PoseTrackerReading("camera", joints, PoseRecord.from_pose3(pose)))
        keys.append(str(key))
    if dof != len(joint_names):
        raise SetFormatError(
            f"the observations have {dof} joints", file=measurements, value=dof,
            expected=f"{len(joint_names)} joints, one per {list(joint_names)}",
        )  # fmt: skip
    chain = Robot(
        resolve_urdf(urdf, Path(".") if base_dir is None else base_dir, trusted=True),
        tip_frame,
        joint_names,
        source=measurements,
    )
    violation = chain.limit_violation(np.array([r.joints for r in readings]))
    if violation is not None:
        raise violation.error(
            file=measurements,
            path=json_path((keys[violation.reading], "target_joints", violation.joint)),
            degrees_note="industrial_calibration's target_joints are in radians",
        )
    spec = PoseTrackerSpec(
        T_planned_tracker=PoseRecord.from_pose3(gtsam.Pose3()),
        T_tip_target=PoseRecord.from_pose3(T_tip_target),
    )
    return CalibrationSet(
        name=name or Path(measurements).parent.name or "industrial-calibration",
        description=_description(measurements, guess_doc, guesses, len(readings)),
        robot=RobotSpec(urdf, tip_frame, tuple(joint_names)),
        grid=(),
        sensors={"camera": spec},
        measurements=tuple(readings),
    )


def _description(measurements: Path, guess_doc: dict, guesses: Path, n: int) -> str:
    text = f"{n} observations imported from {Path(measurements).name} (industrial_calibration)"
    camera = guess_doc.get("camera_mount_to_camera_guess")
    if camera is None:
        return text + "."
    T = _pose(camera, guesses, ("camera_mount_to_camera_guess",))
    p = ", ".join(f"{c:.4g}" for c in T.translation())
    rpy = ", ".join(f"{c:.4g}" for c in rpy_zyx_from_rot(T.rotation()))
    return text + f"; camera_mount_to_camera guess p = [{p}] m, rpy_zyx = [{rpy}] rad."


def industrial_calibration_command(
    measurements: Path,
    guesses: Path,
    output: Path,
    options: IndustrialCalibrationOptions,
    *,
    force: bool = False,
) -> str:
    """``fusion import industrial-calibration``: the set written to ``output``; returns
    the line to print.

    Raises:
        OutputError: ``output`` exists and ``force`` is not given.
        SetFormatError, JointReadingError, ModelError: as
            :func:`industrial_calibration_set`.
    """
    refuse_existing(output, force)
    cs = industrial_calibration_set(
        measurements,
        guesses,
        urdf=f"{ROBOT_SCHEME}{options.robot}" if options.robot else options.urdf,
        tip_frame=options.tip_frame,
        joint_names=tuple(comma_list(options.joints)),
        name=output.stem,
        base_dir=output.parent,
    )
    write_calibration_set(cs, output)
    return f"wrote {output}: {len(cs.measurements)} pose-tracker readings"


# -- ROS recordings -----------------------------------------------------------------------


@_copy_removed_on_failure
def rosbag_set(
    bags: Sequence[Path],
    output: Path,
    *,
    tip_frame: str,
    joint_topic: str,
    point_tracker: str | None = None,
    pose_tracker: str | None = None,
    urdf: Path | None = None,
    robot: str | None = None,
    tracker_frame_pose: gtsam.Pose3 | None = None,
    rules: PairingRules | None = None,
    laser: LaserImport | None = None,
) -> tuple[CalibrationSet, list[str]]:
    """A calibration set (version 2) from ROS recordings (:mod:`fusion.recordings.rosbag`),
    to be written at ``output``, and the lines to print: per tracker, how many readings
    were paired and why the others were dropped; the locked joints.

    The robot: ``robot`` (a packaged one), else ``urdf``, else the recording's
    ``/robot_description``, written next to ``output`` as ``<name>.urdf``. The planned
    frame is the tracker's own unless ``tracker_frame_pose`` places the tracker in it.
    A ``laser`` on base reflectors adds a laser sensor (its readings' reflectors found by
    :mod:`fusion.recordings.reflectors`).

    Raises:
        UsageError: no tracker topic, a robot named twice, nothing paired.
        BagError: the recording cannot be read or lacks what is asked (see there).
        ModelError: the URDF cannot be used.
    """
    trackers = {t: k for t, k in ((point_tracker, "point"), (pose_tracker, "pose")) if t}
    if not trackers and laser is None:
        raise UsageError(
            "no tracker topic given",
            path="--point-tracker",
            show_value=False,
            expected="--point-tracker TOPIC, --pose-tracker TOPIC and/or --laser TOPIC",
        )
    if laser is not None and trackers and laser.T_planned_laser is None:
        raise UsageError(
            "with a tracker, the laser's place in the planned frame must be given",
            path="--laser-pose",
            show_value=False,
            expected="--laser-pose x,y,z,phi,theta,psi (the planned frame is the tracker's)",
        )
    urdf_path, urdf_text = _recording_urdf(bags, output, urdf, robot)
    chain = Robot(urdf_path, tip_frame, source=bags[0])
    check_joint_names(bag_joint_names(bags, joint_topic), chain.all_joint_names, bags[0])
    recording = read_recording(
        bags,
        chain.joint_names,
        joint_topic=joint_topic,
        trackers=trackers,
        rules=rules or PairingRules(),
        laser=laser.topic if laser else None,
    )
    _check_bag_joints(chain, recording, bags[0], joint_topic)
    T_planned_tracker = PoseRecord.from_pose3(tracker_frame_pose or gtsam.Pose3())
    sensors, readings, lines = {}, [], []
    for topic, kind in trackers.items():
        name = sensor_name(topic, "tracker")
        sensors[name] = (
            PointTrackerSpec(T_planned_tracker)
            if kind == "point"
            else PoseTrackerSpec(T_planned_tracker)
        )
        readings += [r.to_record(name, kind) for r in recording.readings[topic]]
        lines.append(
            recording.pairing[topic].describe(
                f"{kind}-tracker ({topic}, frame {recording.frames[topic]!r})"
            )
        )
    if laser is not None:
        name, spec, laser_readings = _laser_import(laser, recording, bags[0])
        sensors[name] = spec
        readings += laser_readings
        lines.append(
            recording.pairing[laser.topic].describe(
                f"laser ({laser.topic}, frame {recording.frames[laser.topic]!r})"
            )
        )
    if not readings:
        raise UsageError(
            "no tracker reading was taken while the robot stood still",
            file=bags[0],
            value="; ".join(lines),
            expected="static poses in the recording, or a larger --max-joint-speed or "
            "--sync-tolerance, or a shorter --static-window",
        )
    if chain.locked_joints:
        lines.append(
            "locked off the chain to "
            f"{tip_frame}: {', '.join(f'{n} = {v:g}' for n, v in chain.locked_joints.items())}"
        )
    cs = CalibrationSet(
        name=output.stem,
        description=f"Imported from {', '.join(str(b) for b in bags)}. " + "; ".join(lines),
        robot=RobotSpec(urdf_text, tip_frame, chain.joint_names),
        grid=(),
        sensors=sensors,
        measurements=tuple(readings),
        base_dir=output.parent,
    )
    return cs, lines


def rosbag_command(
    bags: Sequence[Path],
    output: Path,
    options: RosbagOptions,
    pairing: PairingOptions,
    *,
    force: bool = False,
) -> str:
    """``fusion import rosbag``: the set written to ``output``; returns the lines to
    print (per tracker, what was paired and dropped; then what was written).

    Raises:
        OutputError: ``output`` exists and ``force`` is not given.
        UsageError: a laser without its reflectors or sigma, a malformed pose, or as
            :func:`rosbag_set`.
    """
    refuse_existing(output, force)
    laser = _laser_option(options)
    cs, lines = rosbag_set(
        bags,
        output,
        tip_frame=options.tip,
        joint_topic=options.joint_topic,
        point_tracker=options.point_tracker,
        pose_tracker=options.pose_tracker,
        urdf=options.urdf,
        robot=options.robot,
        tracker_frame_pose=parse_pose(options.tracker_frame_pose, "--tracker-frame-pose"),
        rules=pairing.rules(),
        laser=laser,
    )
    write_calibration_set(cs, output)
    return "\n".join([*lines, f"wrote {output}: {len(cs.measurements)} tracker readings"])


def _laser_option(options: RosbagOptions) -> LaserImport | None:
    """``--laser`` with its reflectors (read), sigma and pose; None without ``--laser``."""
    if options.laser is None:
        return None
    if options.reflectors is None or not options.laser_sigma:
        raise UsageError(
            "a laser needs its reflectors and its sigma",
            path="--reflectors" if options.reflectors is None else "--laser-sigma",
            show_value=False,
            expected="--reflectors FILE and --laser-sigma M (> 0) with --laser",
        )
    return LaserImport(
        options.laser,
        read_reflectors(options.reflectors),
        options.laser_sigma,
        parse_pose(options.laser_pose, "--laser-pose"),
        options.reflectors,
    )


#: What a recording's joints that look like degrees are told (:meth:`Robot.limit_violation`).
DEGREES_IN_A_BAG = "sensor_msgs/JointState positions are in radians"


def _check_bag_joints(chain: Robot, recording, bag: Path, joint_topic: str) -> None:
    """Every paired reading's joints (the mean over its static window) within the chain's
    limits; a value outside is named by the joint topic and the reading's stamp."""
    paired = [r for readings in recording.readings.values() for r in readings]
    if not paired:
        return
    violation = chain.limit_violation(np.array([r.joints for r in paired]))
    if violation is not None:
        raise violation.error(
            file=bag,
            path=f"{joint_topic} at {paired[violation.reading].stamp:.9f} s",
            degrees_note=DEGREES_IN_A_BAG,
        )


@dataclass(frozen=True)
class LaserImport:
    """A laser tracker on base reflectors in a recording: its PointStamped ``topic``, the
    ``reflectors`` [m, actual frame] by name, its 1-sigma ``sigma`` [m] (the set format
    needs one; a recording has none) and its pose in the planned frame (None: the planned
    frame is the laser's)."""

    topic: str
    reflectors: dict[str, np.ndarray]
    sigma: float
    T_planned_laser: gtsam.Pose3 | None = None
    source: Path | None = None


def read_reflectors(path: Path) -> dict[str, np.ndarray]:
    """``name: [x, y, z]`` [m, actual frame] from a YAML (or JSON) file."""
    doc = read_yaml(path)
    if not isinstance(doc, dict) or not doc:
        raise SetFormatError(
            "not a mapping of reflectors", file=path, show_value=False,
            expected="name: [x, y, z] (m, actual frame) per reflector",
        )  # fmt: skip
    reflectors = {}
    for name, position in doc.items():
        value = np.asarray(position, dtype=float) if isinstance(position, list) else None
        if value is None or value.shape != (3,) or not np.all(np.isfinite(value)):
            raise SetFormatError(
                "not a position", file=path, path=str(name), value=position,
                expected="[x, y, z] in metres",
            )  # fmt: skip
        reflectors[str(name)] = value
    return reflectors


def _laser_import(laser: LaserImport, recording, bag: Path):
    points = recording.laser_points[laser.topic]
    names = identify(points, laser.reflectors, source=laser.source or bag)
    name = sensor_name(laser.topic, "laser")
    T = PoseRecord.from_pose3(laser.T_planned_laser or gtsam.Pose3())
    readings = [
        LaserReading(
            name, tuple(float(c) for c in laser.reflectors[reflector]), tuple(map(float, p))
        )
        for reflector, p in zip(names, points, strict=True)
    ]
    return name, LaserSpec(T, laser.sigma), readings


def _recording_urdf(sources, output: Path, urdf: Path | None, robot: str | None):
    """The URDF file to load and how the set names it."""
    if robot is not None and urdf is not None:
        raise UsageError(
            "the robot is named twice", path="--robot", value=robot, expected="--robot or --urdf"
        )
    if robot is not None:
        return robot_urdf(robot)[0], f"{ROBOT_SCHEME}{robot}"
    if urdf is not None:
        return urdf, portable_urdf(urdf, output.parent)
    written = output.with_suffix(".urdf")
    text = bag_robot_description(sources)
    if written.exists() and written.read_text(encoding="utf-8", errors="replace") != text:
        raise OutputError(
            "the recording's URDF would overwrite another file",
            path="-o",
            value=str(written),
            expected="a new output name, or --urdf with that file",
        )
    write_text_atomic(text, written)
    return written, written.name


# -- tracker exports (CSV) -------------------------------------------------------------------


def _check_csv_joints(
    chain: Robot, rows: list[dict], table: Path, length_unit: str, angle_unit: str
) -> None:
    """Every row's joints within the chain's limits (:meth:`Robot.limit_violation`), the
    value, limits and tolerance shown in the file's units; rows are lines 2, 3, ..."""
    if not rows:
        return
    violation = chain.limit_violation(np.array([row["joints"] for row in rows]))
    if violation is None:
        return
    unit = length_unit if violation.prismatic else angle_unit
    scale = LENGTH_UNITS[unit] if violation.prismatic else ANGLE_UNITS[unit]
    note = f"the file was read with --angle-unit {angle_unit}"
    raise violation.error(
        file=table,
        path=f"line {violation.reading + 2}, column {violation.name}",
        degrees_note=note + ("; import it with --angle-unit deg" if angle_unit == "rad" else ""),
        scale=scale,
        unit=unit,
    )


@_copy_removed_on_failure
def csv_set(
    table: Path,
    output: Path,
    *,
    tip_frame: str,
    length_unit: str,
    angle_unit: str,
    urdf: Path | None = None,
    robot: str | None = None,
    tracker_frame_pose: gtsam.Pose3 | None = None,
) -> CalibrationSet:
    """A calibration set (version 2) from a tracker export (:mod:`fusion.recordings.tables`):
    one tracker, ``tracker``, whose frame is the planned one unless ``tracker_frame_pose``
    places it.

    Raises:
        UsageError: no robot named, or named twice.
        SetFormatError: the file does not have the columns or numbers it should.
    """
    if robot is None and urdf is None:
        raise UsageError(
            "no robot given", path="--urdf", show_value=False, expected="--urdf or --robot"
        )
    urdf_path, urdf_text = _recording_urdf([table], output, urdf, robot)
    chain = Robot(urdf_path, tip_frame, source=table)
    kind, rows = read_tracker_csv(
        table, chain.joint_names, chain.prismatic, length_unit=length_unit, angle_unit=angle_unit
    )
    _check_csv_joints(chain, rows, table, length_unit, angle_unit)
    T_planned_tracker = PoseRecord.from_pose3(tracker_frame_pose or gtsam.Pose3())
    spec = (
        PointTrackerSpec(T_planned_tracker)
        if kind == "point"
        else PoseTrackerSpec(T_planned_tracker)
    )
    readings = tuple(
        TrackerReading(
            row["time"] or 0.0,
            row["joints"],
            row["position"],
            row["orientation_wxyz"],
            row["covariance"],
        ).to_record("tracker", kind)
        for row in rows
    )
    return CalibrationSet(
        name=output.stem,
        description=f"Imported from {table} ({len(rows)} {kind}-tracker rows, lengths in "
        f"{length_unit}, angles in {angle_unit}).",
        robot=RobotSpec(urdf_text, tip_frame, chain.joint_names),
        grid=(),
        sensors={"tracker": spec},
        measurements=readings,
        base_dir=output.parent,
    )


def csv_command(table: Path, output: Path, options: CsvOptions, *, force: bool = False) -> str:
    """``fusion import csv``: the set written to ``output``; returns the line to print.

    Raises:
        OutputError: ``output`` exists and ``force`` is not given.
        UsageError, SetFormatError: a malformed pose, or as :func:`csv_set`.
    """
    refuse_existing(output, force)
    cs = csv_set(
        table,
        output,
        tip_frame=options.tip,
        length_unit=str(options.length_unit),
        angle_unit=str(options.angle_unit),
        urdf=options.urdf,
        robot=options.robot,
        tracker_frame_pose=parse_pose(options.tracker_frame_pose, "--tracker-frame-pose"),
    )
    write_calibration_set(cs, output)
    return f"wrote {output}: {len(cs.measurements)} tracker readings ({options.format})"
