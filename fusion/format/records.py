"""In-memory calibration sets and results (the file formats' content, versions 1 and 2).

These immutable records hold exactly what ``shared/docs/calibration-set-format.md``
defines, in SI units, as plain tuples of floats, so that reading and writing a
file is lossless and two sets compare equal field by field. Poses are kept as
:class:`PoseRecord` (position + unit quaternion ``[w, x, y, z]``) and turned into
the library's pose type with :meth:`PoseRecord.pose3`. :mod:`fusion.format` reads and
writes them; :mod:`fusion.sensors` builds measurement models from them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import gtsam

from fusion.data import ROBOT_SCHEME, RobotNotFound, models_dir, robot_urdf
from fusion.errors import ModelError
from fusion.files import referenced_file
from fusion.geometry import pose, quaternion_wxyz_from_rot, rot_from_quaternion_wxyz

Vector = tuple[float, ...]

#: An expected noise ``v`` (a set's ``expected_noise``, ``--expected-noise S=v``) admits
#: ``v / EXPECTED_FACTOR .. v * EXPECTED_FACTOR``.
EXPECTED_FACTOR = 3.0

#: An expected noise as written: one number ``v`` (``v / 3 .. 3 v``) or ``(low, high)``.
ExpectedNoise = float | tuple[float, float]


def expected_range(value: ExpectedNoise) -> tuple[float, float]:
    """The ``(low, high)`` range an expected noise admits: ``value`` itself when a pair,
    else ``value / EXPECTED_FACTOR .. value * EXPECTED_FACTOR``."""
    if isinstance(value, tuple):
        return (float(value[0]), float(value[1]))
    return (float(value) / EXPECTED_FACTOR, float(value) * EXPECTED_FACTOR)


@dataclass(frozen=True)
class PoseRecord:
    """A pose as stored in files: position [m] and unit quaternion ``[w, x, y, z]``."""

    position: Vector
    orientation_wxyz: Vector = (1.0, 0.0, 0.0, 0.0)

    def pose3(self) -> gtsam.Pose3:
        """The pose as the library's pose type."""
        return pose(self.position, rot_from_quaternion_wxyz(self.orientation_wxyz))

    @classmethod
    def from_pose3(cls, T: gtsam.Pose3) -> PoseRecord:
        return cls(
            tuple(float(c) for c in T.translation()),
            tuple(float(c) for c in quaternion_wxyz_from_rot(T.rotation())),
        )


@dataclass(frozen=True)
class RobotSpec:
    """``robot``: the URDF (as written in the file), its tip frame and the joint order.

    Version 2 may state the priors of the kinematic unknowns (None: the documented
    defaults): ``joint_offset_sigma`` [rad], one number or one per joint, the 1-sigma of
    each encoder's zero offset; ``origin_sigma_position`` [m] and ``origin_sigma_rotation``
    [rad], the 1-sigma per axis of each joint origin's correction. Both are centred on
    the recorded joints and the URDF: a known correction belongs there.
    ``locked_joints``: ``(name, value)`` of joints off the chain to the tip, locked at
    ``value`` [rad or m] (the others off the chain at 0).
    """

    urdf: str
    tip_frame: str
    joint_names: tuple[str, ...]
    joint_offset_sigma: float | Vector | None = None
    origin_sigma_position: float | None = None
    origin_sigma_rotation: float | None = None
    locked_joints: tuple[tuple[str, float], ...] = ()

    @property
    def states_priors(self) -> bool:
        """Whether any version 2 field (a prior, a locked joint) is given."""
        priors = (self.joint_offset_sigma, self.origin_sigma_position) != (None, None)
        return priors or bool(self.locked_joints)


@dataclass(frozen=True)
class GridPoint:
    """A calibration point known in the planned frame.

    ``orientation_wxyz`` is the tool orientation with which the point is touched
    (``R_planned_tip``), or None. ``sigma`` is the survey 1-sigma of the position [m].
    """

    id: str
    position: Vector
    orientation_wxyz: Vector | None = None
    sigma: float = 0.0


@dataclass(frozen=True)
class EncoderSpec:
    """Joint encoders; ``sigma`` [rad] is one number for all joints or one per joint."""

    sigma: float | Vector
    type: str = field(default="encoders", init=False)
    #: The format version that brought the type.
    since_version: ClassVar[int] = 1

    def sigmas(self, dof: int) -> Vector:
        """The 1-sigma of each joint [rad], in ``robot.joint_names`` order."""
        if isinstance(self.sigma, tuple):
            return self.sigma
        return (float(self.sigma),) * dof


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera on the actual base, seeing a target on the tool tip.

    Intrinsics in pixels; ``distortion`` is OpenCV's ``(k1, k2, p1, p2, k3)``;
    ``image_size`` is ``(width, height)`` [px]. The target shows ``area_ref`` [px^2] at
    depth ``depth_ref`` [m] (paper eq. 17). Sigmas are 1-sigma in px and px^2.
    """

    T_actual_camera: PoseRecord
    fx: float
    fy: float
    cx: float
    cy: float
    image_size: tuple[int, int]
    area_ref: float
    depth_ref: float
    sigma_pixel: float
    sigma_area: float
    distortion: Vector = (0.0, 0.0, 0.0, 0.0, 0.0)
    registration_sigma_position: float | None = None
    registration_sigma_rotation: float | None = None
    type: str = field(default="camera", init=False)
    #: The format version that brought the type.
    since_version: ClassVar[int] = 1


@dataclass(frozen=True)
class LaserSpec:
    """A laser tracker fixed in the world; ``sigma`` [m] is 1-sigma per axis."""

    T_planned_laser: PoseRecord
    sigma: float
    registration_sigma_position: float | None = None
    registration_sigma_rotation: float | None = None
    type: str = field(default="laser", init=False)
    #: The format version that brought the type.
    since_version: ClassVar[int] = 1


@dataclass(frozen=True)
class PointTrackerSpec:
    """A tracker fixed in the world measuring a reflector on the tool (format version 2).

    ``T_planned_tracker`` is where it stands; ``sigma`` [m] its 1-sigma per axis (None: not
    stated, estimated from the residuals). ``target`` is the reflector's position [m] in the
    tip frame as known before calibration, ``target_sigma`` [m] that knowledge's 1-sigma.
    """

    T_planned_tracker: PoseRecord
    sigma: float | None = None
    target: Vector = (0.0, 0.0, 0.0)
    target_sigma: float | None = None
    registration_sigma_position: float | None = None
    registration_sigma_rotation: float | None = None
    type: str = field(default="point-tracker", init=False)
    #: The format version that brought the type.
    since_version: ClassVar[int] = 2


@dataclass(frozen=True)
class PoseTrackerSpec:
    """A tracker fixed in the world measuring the 6-DoF pose of a target on the tool
    (a camera's marker board, motion capture, a 6-DoF probe; format version 2).

    ``sigma_position`` [m] and ``sigma_rotation`` [rad] are 1-sigma per axis of the measured
    pose (None: not stated, estimated). ``T_tip_target`` is the target on the tool as known
    before calibration, with the 1-sigma of that knowledge.
    """

    T_planned_tracker: PoseRecord
    sigma_position: float | None = None
    sigma_rotation: float | None = None
    T_tip_target: PoseRecord = PoseRecord((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    target_sigma_position: float | None = None
    target_sigma_rotation: float | None = None
    registration_sigma_position: float | None = None
    registration_sigma_rotation: float | None = None
    type: str = field(default="pose-tracker", init=False)
    #: The format version that brought the type.
    since_version: ClassVar[int] = 2


SensorSpec = EncoderSpec | CameraSpec | LaserSpec | PointTrackerSpec | PoseTrackerSpec


@dataclass(frozen=True)
class EncoderReading:
    """Encoder readings ``joints`` [rad] while the tip touches grid point ``point``."""

    sensor: str
    point: str
    joints: Vector


@dataclass(frozen=True)
class CameraReading:
    """The target seen at grid point ``point``: ``pixel`` + ``area``, or an ``image`` path.

    ``image`` is kept as written in the file (relative to the set's folder).
    """

    sensor: str
    point: str
    pixel: tuple[float, float] | None = None
    area: float | None = None
    image: str | None = None


@dataclass(frozen=True)
class LaserReading:
    """A reflector at ``reflector`` (actual frame) measured at ``position`` (laser frame) [m]."""

    sensor: str
    reflector: Vector
    position: Vector


@dataclass(frozen=True)
class PointTrackerReading:
    """The reflector measured at ``position`` [m, tracker frame] with the robot at ``joints``.

    ``covariance`` (3x3 [m^2], tracker frame) when the tracker reported one.
    """

    sensor: str
    joints: Vector
    position: Vector
    covariance: tuple[Vector, ...] | None = None


@dataclass(frozen=True)
class PoseTrackerReading:
    """The target measured at ``pose`` (``T_tracker_target``) with the robot at ``joints``.

    ``covariance`` (6x6 over ``[omega (rad), v (m)]``, ``T_measured = T_true Exp(n)``) when
    the tracker reported one.
    """

    sensor: str
    joints: Vector
    pose: PoseRecord
    covariance: tuple[Vector, ...] | None = None


Reading = EncoderReading | CameraReading | LaserReading | PointTrackerReading | PoseTrackerReading


@dataclass(frozen=True)
class CalibrationSet:
    """A calibration set (format version 1, or 2 with tool trackers).

    ``base_dir`` is the folder relative paths (URDF, images) resolve against: the set
    file's folder, or the current one for a set built in memory. ``source`` is the file
    it was read from, if any; neither takes part in equality.

    ``expected_noise`` (format version 2; the sensors' ``expected_noise`` objects) is
    keyed ``"<sensor>.<quantity>"`` (a quantity of
    :data:`fusion.format.sensor_types.NOISE_QUANTITIES`) and holds each value as written:
    one number ``v`` [SI: m, rad, px], or ``(low, high)``. It is kept so, not expanded,
    so that a set writes back what its author wrote;
    :meth:`expected_ranges` (and :func:`expected_range`) give the ranges they admit.
    """

    name: str
    robot: RobotSpec
    grid: tuple[GridPoint, ...]
    sensors: Mapping[str, SensorSpec]
    measurements: tuple[Reading, ...]
    description: str = ""
    truth: PoseRecord | None = None
    base_dir: Path = field(default=Path("."), compare=False)
    source: Path | None = field(default=None, compare=False)
    expected_noise: Mapping[str, ExpectedNoise] = field(default_factory=dict)

    def expected_ranges(self) -> dict[str, tuple[float, float]]:
        """:attr:`expected_noise` as ``(low, high)`` ranges, by ``"<sensor>.<quantity>"``."""
        return {key: expected_range(value) for key, value in self.expected_noise.items()}

    def grid_point(self, point_id: str) -> GridPoint:
        """The grid point with this id (KeyError if none)."""
        for point in self.grid:
            if point.id == point_id:
                return point
        raise KeyError(point_id)

    def urdf_path(self) -> Path:
        """``robot.urdf`` resolved: first next to the set, then in the package's models/."""
        return resolve_urdf(self.robot.urdf, self.base_dir, file=self.source)

    def image_path(self, reading: CameraReading) -> Path:
        """A camera reading's image file, resolved against the set's folder."""
        if reading.image is None:
            raise ModelError("camera reading has no image", value=reading)
        index = next((i for i, r in enumerate(self.measurements) if r is reading), None)
        field = "image" if index is None else f"measurements[{index}].image"
        return referenced_file(self.base_dir, reading.image, "image", file=self.source, field=field)

    @property
    def version(self) -> int:
        """The format version the set needs: 2 with a tool tracker, a stated prior or an
        expected noise, else 1."""
        trackers = any(s.since_version > 1 for s in self.sensors.values())
        registration = any(
            getattr(s, "registration_sigma_position", None) is not None
            for s in self.sensors.values()
        )
        v2 = trackers or registration or self.robot.states_priors or bool(self.expected_noise)
        return 2 if v2 else 1

    def sensors_of_type(self, sensor_type: str) -> list[str]:
        """Names of the sensor instances of one type, in file order."""
        return [name for name, spec in self.sensors.items() if spec.type == sensor_type]


@dataclass(frozen=True)
class SensorResiduals:
    """Residual statistics of one sensor instance, in the sensor's own unit (m or px)."""

    n: int
    rms: float


@dataclass(frozen=True)
class HistoryEntry:
    """One iterate: position [m] and ZYX Euler angles [rad] (paper Fig. 4)."""

    position: Vector
    rpy_zyx: Vector


@dataclass(frozen=True)
class UnknownRecord:
    """An estimated unknown beyond the base (result version 2): ``value`` is a
    :class:`PoseRecord` for a pose, a position [m] for a point, n numbers for a vector (the
    joint offsets [rad], ``axes`` naming each); ``sigma`` its 1-sigma per tangent axis
    (``[omega (rad), v (m)]`` for a pose); ``frame`` the frame a pose or point is in
    (``tip``, ``planned`` or ``actual``; empty for a vector)."""

    name: str
    kind: str
    value: PoseRecord | Vector
    sigma: Vector
    axes: tuple[str, ...] = ()
    frame: str = ""


@dataclass(frozen=True)
class CalibrationResult:
    """A calibration result; ``covariance`` is 6x6 over ``[omega, v]``.

    ``robot`` is the robot the estimate was computed for (format version 2; None for a
    result read from a version 1 file); ``base_dir`` is where its relative URDF path
    resolves (the result file's folder, or the set's for a result made in memory).
    """

    set: str
    estimator: str
    sensors: tuple[str, ...]
    T_planned_actual: PoseRecord
    covariance: tuple[Vector, ...]
    converged: bool
    iterations: int
    history: tuple[HistoryEntry, ...]
    residuals: Mapping[str, SensorResiduals]
    outliers: tuple[int, ...]
    elapsed_s: float
    error_vs_truth: tuple[float, float] | None = None
    robot: RobotSpec | None = None
    unknowns: tuple[UnknownRecord, ...] = ()
    noise: Mapping[str, Mapping[str, float | bool]] = field(default_factory=dict)
    fit: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    identifiability: Mapping[str, Any] | None = None
    adequacy: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    verdict: Mapping[str, Any] | None = None
    base_dir: Path = field(default=Path("."), compare=False)

    def urdf_path(self) -> Path | None:
        """``robot.urdf`` resolved (as a set's), or None without a robot."""
        # A result names the URDF it was computed with, wherever the set was: our output,
        # read only by ``fusion export`` (size-capped there), so not held to one folder.
        if self.robot is None:
            return None
        return resolve_urdf(self.robot.urdf, self.base_dir, trusted=True)


def resolve_urdf(
    urdf: str, base_dir: Path, *, file: str | Path | None = None, trusted: bool = False
) -> Path:
    """A URDF path as files write it: relative to ``base_dir``, else in the package models/;
    ``robot:<name>`` a packaged robot (:data:`fusion.data.ROBOTS`).

    A set's URDF must stay inside its folder (:func:`fusion.files.referenced_file`) unless
    ``trusted`` (the user named it on the command line) or the policy allows external
    files; a name found in the package's models/ is one of ours.

    Raises:
        FileRefused: the path leads out of the set's folder, or the file is not a regular
            file or too large.
    """
    if urdf.startswith(ROBOT_SCHEME):
        try:
            return robot_urdf(urdf[len(ROBOT_SCHEME) :])[0]
        except RobotNotFound as exc:  # named in a file, not by an option
            raise ModelError(
                exc.problem, path="robot.urdf", value=urdf, expected=exc.expected
            ) from None
    local, shipped = base_dir / urdf, models_dir() / urdf
    if not _is_file(local) and _is_file(shipped) and _inside(shipped, models_dir()):
        return shipped
    if trusted:
        return local
    return referenced_file(base_dir, urdf, "urdf", file=file, field="robot.urdf")


def _is_file(path: Path) -> bool:
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def _inside(path: Path, folder: Path) -> bool:
    try:
        return path.resolve().is_relative_to(folder.resolve())
    except (OSError, RuntimeError, ValueError):  # a link loop, a NUL byte
        return False
