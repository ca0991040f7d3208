"""One measurement model per sensor type, shared by every estimator.

:func:`build_models` turns a calibration set's readings into models: encoders +
forward kinematics (paper §3.1), a camera with area-derived depth (§3.2), a laser
tracker. Camera images are reduced to pixel + area by the target detector.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from fusion.errors import UsageError
from fusion.format.records import (
    REGISTRATION_FIELDS,
    SENSOR_TYPES,
    CalibrationSet,
    CameraReading,
    EncoderReading,
    LaserReading,
    PointTrackerReading,
    PointTrackerSpec,
    PoseTrackerReading,
    PoseTrackerSpec,
    Reading,
    RobotSpec,
    SensorSpec,
)
from fusion.geometry import rot_from_quaternion_wxyz
from fusion.robot import Robot
from fusion.sensors.base import (
    DEFAULT_REGISTRATION_SIGMA_POSITION,
    DEFAULT_REGISTRATION_SIGMA_ROTATION,
    MeasurementModel,
    PointPair,
    Readings,
    Unknown,
    registration_unknown,
)
from fusion.sensors.camera import Camera, CameraMeasurement
from fusion.sensors.encoders import EncoderMeasurement
from fusion.sensors.laser import LaserMeasurement
from fusion.sensors.trackers import PointTrackerMeasurement, PoseTrackerMeasurement

__all__ = [
    "DEFAULT_REGISTRATION_SIGMA_POSITION",
    "DEFAULT_REGISTRATION_SIGMA_ROTATION",
    "SENSOR_TYPES",
    "Camera",
    "CameraMeasurement",
    "EncoderMeasurement",
    "LaserMeasurement",
    "MeasurementModel",
    "PointPair",
    "PointTrackerMeasurement",
    "PoseTrackerMeasurement",
    "Unknown",
    "build_models",
    "cameras_of",
    "check_joints",
    "load_robot",
    "model_of",
    "registration_of",
    "target_of",
]


def load_robot(cs: CalibrationSet) -> Robot:
    """The set's robot: ``robot.urdf`` with its tip frame and joint order; the set's joint
    readings are checked against its limits (:func:`check_joints`).

    Raises:
        ModelError: the URDF, tip frame or joint names cannot be used.
        JointReadingError: a reading's joint outside its limits.
    """
    robot = Robot(
        cs.urdf_path(),
        cs.robot.tip_frame,
        cs.robot.joint_names,
        source=cs.source,
        locked=dict(cs.robot.locked_joints),
    )
    check_joints(cs, robot)
    return robot


#: Readings that hold the robot's joints.
JOINT_READINGS = (EncoderReading, PointTrackerReading, PoseTrackerReading)
#: What a set's readings that look like degrees are told (:meth:`Robot.limit_violation`).
DEGREES_IN_A_SET = "the set's joints are in radians"


def check_joints(
    cs: CalibrationSet, robot: Robot, readings: Sequence[tuple[int, Reading]] | None = None
) -> None:
    """Every reading's joints within the robot's URDF limits, to the tolerance
    (:meth:`~fusion.robot.Robot.limit_violation`): the set's readings, or ``readings``
    (``(index in measurements, reading)`` pairs: a stream's line).

    Raises:
        JointReadingError: naming the first value outside (``measurements[i].joints[j]``),
            its joint, the limits in rad (m) and, when the readings look like degrees, so.
    """
    pairs = enumerate(cs.measurements) if readings is None else readings
    held = [
        (index, reading.joints)
        for index, reading in pairs
        if isinstance(reading, JOINT_READINGS) and len(reading.joints) == robot.dof
    ]  # a wrong joint count is the model's error, with its own message
    if not held:
        return
    violation = robot.limit_violation(np.array([joints for _, joints in held], dtype=float))
    if violation is not None:
        index = held[violation.reading][0]
        raise violation.error(
            file=cs.source,
            path=f"measurements[{index}].joints[{violation.joint}]",
            degrees_note=DEGREES_IN_A_SET,
        )


def build_models(
    cs: CalibrationSet,
    *,
    robot: Robot | None = None,
    sensors: Iterable[str] | None = None,
) -> Readings:
    """Measurement models for the set's readings, in recording order (a tuple that
    remembers what estimators derive from it: :class:`~fusion.sensors.base.Readings`).

    Args:
        cs: the calibration set.
        robot: the set's robot, if already loaded (the set's joints are checked against
            its limits either way: :func:`check_joints`).
        sensors: sensor instance names or types to keep (all when None).
    """
    keep = _sensor_filter(cs, sensors)
    if robot is None:
        robot = load_robot(cs)
    else:
        check_joints(cs, robot)
    cameras = cameras_of(cs)
    kinematics = (joint_offsets_of(robot, cs.robot), joint_origins_of(robot, cs.robot))
    models = []
    for index, reading in enumerate(cs.measurements):
        if reading.sensor in keep:
            model = _model(cs, robot, cameras, index, reading)
            if isinstance(
                model, PointTrackerMeasurement | PoseTrackerMeasurement | EncoderMeasurement
            ):
                model.with_kinematic_unknowns(*kinematics)
            models.append(model)
    return Readings(models)


def joint_origins_of(robot: Robot, spec: RobotSpec | None = None) -> Unknown:
    """The unknown ``joint-origins``: per joint, a correction ``[omega, v]`` of its URDF
    origin (``origin Exp(delta)``), nominal zero (:meth:`Robot.tip_with_corrections`),
    with the prior the set's ``robot.joint_origins`` states (else the defaults)."""
    sigma_p = (spec and spec.origin_sigma_position) or DEFAULT_ORIGIN_SIGMA_POSITION
    sigma_r = (spec and spec.origin_sigma_rotation) or DEFAULT_ORIGIN_SIGMA_ROTATION
    per_joint = [sigma_r] * 3 + [sigma_p] * 3
    axes = tuple(
        f"{joint}.{axis}"
        for joint in robot.joint_names
        for axis in ("omega_x", "omega_y", "omega_z", "v_x", "v_y", "v_z")
    )
    return Unknown(
        "joint-origins",
        "vector",
        np.zeros(6 * robot.dof),
        np.tile(per_joint, robot.dof),
        axes=axes,
    )


def joint_offsets_of(robot: Robot, spec: RobotSpec | None = None) -> Unknown:
    """The unknown ``joint-offsets``: each encoder's zero offset [rad], nominal zero, with
    the prior the set's ``robot.joint_offsets`` states (else the default)."""
    sigma = spec.joint_offset_sigma if spec is not None else None
    return Unknown(
        "joint-offsets",
        "vector",
        np.zeros(robot.dof),
        np.broadcast_to(
            np.asarray(DEFAULT_JOINT_OFFSET_SIGMA if sigma is None else sigma, float), robot.dof
        ).copy(),
        axes=tuple(robot.joint_names),
    )


def registration_of(name: str, spec: SensorSpec) -> Unknown:
    """The unknown ``registration:<name>``: the sensor's pose as the set states it
    (:data:`~fusion.format.records.REGISTRATION_FIELDS`) and its prior."""
    return registration_unknown(
        name,
        getattr(spec, REGISTRATION_FIELDS[spec.type]).pose3(),
        spec.registration_sigma_position,
        spec.registration_sigma_rotation,
        frame="actual" if spec.type == "camera" else "planned",
    )


def cameras_of(cs: CalibrationSet) -> dict[str, Camera]:
    """The set's cameras by sensor name."""
    return {
        name: Camera.from_spec(spec) for name, spec in cs.sensors.items() if spec.type == "camera"
    }


def model_of(
    cs: CalibrationSet,
    reading: Reading,
    index: int,
    *,
    robot: Robot,
    cameras: dict[str, Camera],
) -> MeasurementModel:
    """The model of one reading of the set (index: its place in the measurements); its
    joints are checked against the robot's limits (:func:`check_joints`)."""
    check_joints(cs, robot, [(index, reading)])
    return _model(cs, robot, cameras, index, reading)


def _sensor_filter(cs: CalibrationSet, sensors: Iterable[str] | None) -> set[str]:
    if sensors is None:
        return set(cs.sensors)
    keep: set[str] = set()
    for wanted in sensors:
        names = [n for n, spec in cs.sensors.items() if wanted in (n, spec.type)]
        if not names:
            choices = sorted(set(cs.sensors) | {s.type for s in cs.sensors.values()})
            raise UsageError(
                "no such sensor in the set",
                file=cs.source,
                path="sensors",
                value=wanted,
                expected=f"one of {choices}",
            )
        keep.update(names)
    return keep


#: Prior 1-sigma of a tracker's target when the set states none: a weak prior, there only
#: to keep the problem proper; the readings determine the target [m, rad].
DEFAULT_TARGET_SIGMA_POSITION = 1.0
DEFAULT_TARGET_SIGMA_ROTATION = np.pi
#: Prior 1-sigma of each encoder's zero offset [rad] when estimated (--unknowns
#: joint-offsets): loose enough for any mounted encoder, tight enough to hold an offset
#: the readings cannot tell from the base (it then stays near zero and is reported).
DEFAULT_JOINT_OFFSET_SIGMA = 0.1
#: Prior 1-sigma of each joint origin's correction when estimated (--unknowns
#: joint-origins) [rad, m]: a machined origin is off by millimetres, not centimetres.
DEFAULT_ORIGIN_SIGMA_ROTATION = 0.005
DEFAULT_ORIGIN_SIGMA_POSITION = 0.005
#: Provisional 1-sigma of a tracker whose noise the set does not state, until the graph
#: estimates it from the residuals [m, rad].
PROVISIONAL_SIGMA_POSITION = 1e-3
PROVISIONAL_SIGMA_ROTATION = 1e-3


def target_of(name: str, spec: PointTrackerSpec | PoseTrackerSpec) -> Unknown:
    """The unknown ``target:<name>`` of a tracker: its nominal value and prior sigma."""
    if isinstance(spec, PointTrackerSpec):
        sigma = spec.target_sigma or DEFAULT_TARGET_SIGMA_POSITION
        target = np.array(spec.target)
        return Unknown(f"target:{name}", "point", target, np.full(3, sigma), frame="tip")
    sigma_p = spec.target_sigma_position or DEFAULT_TARGET_SIGMA_POSITION
    sigma_r = spec.target_sigma_rotation or DEFAULT_TARGET_SIGMA_ROTATION
    sigma = np.array([sigma_r] * 3 + [sigma_p] * 3)
    return Unknown(f"target:{name}", "pose", spec.T_tip_target.pose3(), sigma, frame="tip")


def noise_stated(spec: SensorSpec, reading: Reading) -> bool:
    """Whether the set states the noise of this reading (else the graph estimates it)."""
    if isinstance(reading, PointTrackerReading | PoseTrackerReading):
        return reading.covariance is not None or (
            spec.sigma is not None
            if isinstance(spec, PointTrackerSpec)
            else spec.sigma_position is not None
        )
    return True


def _tracker_covariance(spec, reading) -> np.ndarray:
    if reading.covariance is not None:
        return np.array(reading.covariance, dtype=float)
    if isinstance(spec, PointTrackerSpec):
        return (spec.sigma or PROVISIONAL_SIGMA_POSITION) ** 2 * np.eye(3)
    sigma_p = spec.sigma_position or PROVISIONAL_SIGMA_POSITION
    sigma_r = spec.sigma_rotation or PROVISIONAL_SIGMA_ROTATION
    return np.diag([sigma_r**2] * 3 + [sigma_p**2] * 3)


def _model(cs, robot, cameras, index: int, reading: Reading) -> MeasurementModel:
    spec = cs.sensors[reading.sensor]
    if isinstance(reading, PointTrackerReading | PoseTrackerReading):
        model_class, measured = (
            (PointTrackerMeasurement, reading.position)
            if isinstance(reading, PointTrackerReading)
            else (PoseTrackerMeasurement, reading.pose.pose3())
        )
        model = model_class(
            robot,
            reading.joints,
            spec.T_planned_tracker.pose3(),
            measured,
            _tracker_covariance(spec, reading),
            target_of(reading.sensor, spec),
            sensor=reading.sensor,
            index=index,
            registration=registration_of(reading.sensor, spec),
        )
        model.noise_stated = noise_stated(spec, reading)
        return model
    if isinstance(reading, EncoderReading):
        point = cs.grid_point(reading.point)
        R_grid = (
            rot_from_quaternion_wxyz(point.orientation_wxyz) if point.orientation_wxyz else None
        )
        return EncoderMeasurement(
            robot,
            reading.joints,
            spec.sigmas(robot.dof),
            point.position,
            R_grid,
            point.sigma,
            sensor=reading.sensor,
            index=index,
            point_id=point.id,
        )
    if isinstance(reading, CameraReading):
        point = cs.grid_point(reading.point)
        camera = cameras[reading.sensor]
        pixel, area = _camera_observation(cs, camera, index, reading)
        return CameraMeasurement(
            camera,
            pixel,
            area,
            point.position,
            point.sigma,
            sensor=reading.sensor,
            index=index,
            point_id=point.id,
            registration=registration_of(reading.sensor, spec),
        )
    if isinstance(reading, LaserReading):
        return LaserMeasurement(
            spec.T_planned_laser.pose3(),
            reading.reflector,
            reading.position,
            spec.sigma,
            sensor=reading.sensor,
            index=index,
            registration=registration_of(reading.sensor, spec),
        )
    raise TypeError(f"unknown reading type {type(reading).__name__}")


def _camera_observation(cs, camera: Camera, index: int, reading: CameraReading):
    if reading.image is None:
        return reading.pixel, reading.area
    from fusion.sensors.images import measure_target, read_target_image

    path = cs.image_path(reading)
    detection = measure_target(read_target_image(path), camera, source=path)
    return detection.pixel, detection.area
