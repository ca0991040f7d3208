"""A calibration set prepared once: its robot, cameras, priors and measurement models.

:func:`prepare` loads the robot (checking every reading's joints against its limits),
builds the cameras and the unknowns' priors once, and each reading's model by its sensor
type's class (:data:`fusion.sensors.types.MODELS`). Calibration, cross-validation,
comparison, campaigns and the online calibrator take the prepared set rather than build
these again (a stream line reuses the priors; a sensor subset reuses the models).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from functools import cached_property

import numpy as np

from fusion.errors import UsageError
from fusion.format.records import CalibrationSet, Reading
from fusion.format.sensor_types import holds_joints
from fusion.robot import Robot
from fusion.sensors.base import MeasurementModel, Readings, Unknown
from fusion.sensors.camera import Camera
from fusion.sensors.priors import joint_offsets_of, joint_origins_of, registration_of, target_of
from fusion.sensors.types import model_class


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
        if holds_joints(reading) and len(reading.joints) == robot.dof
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


class PreparedSet:
    """A set with what its models are built from, each built once.

    Attributes:
        cs: the calibration set.
        robot: its robot (:func:`load_robot`).
        cameras: its cameras by sensor name.
        kinematics: the robot's unknowns ``joint-offsets`` and ``joint-origins`` with the
            priors the set states (:mod:`fusion.sensors.priors`).
    """

    def __init__(self, cs: CalibrationSet, robot: Robot | None = None) -> None:
        self.cs = cs
        if robot is None:
            robot = load_robot(cs)
        else:
            check_joints(cs, robot)
        self.robot = robot
        self.cameras = cameras_of(cs)
        self.kinematics = (joint_offsets_of(robot, cs.robot), joint_origins_of(robot, cs.robot))
        self._registrations: dict[str, Unknown] = {}
        self._targets: dict[str, Unknown] = {}
        self._subsets: dict[frozenset[str], Readings] = {}
        self._built: dict[int, MeasurementModel] = {}

    def registration(self, sensor: str) -> Unknown:
        """The unknown ``registration:<sensor>`` and its prior (built once per sensor)."""
        if sensor not in self._registrations:
            self._registrations[sensor] = registration_of(sensor, self.cs.sensors[sensor])
        return self._registrations[sensor]

    def target(self, sensor: str) -> Unknown:
        """The unknown ``target:<sensor>`` of a tracker and its prior (built once)."""
        if sensor not in self._targets:
            self._targets[sensor] = target_of(sensor, self.cs.sensors[sensor])
        return self._targets[sensor]

    def model(self, index: int, reading: Reading | None = None) -> MeasurementModel:
        """The model of ``measurements[index]`` (or of ``reading`` arriving as that index,
        a stream's line, its joints checked against the limits first)."""
        if reading is None:
            reading = self.cs.measurements[index]
        else:
            check_joints(self.cs, self.robot, [(index, reading)])
        model = model_class(self.cs.sensors[reading.sensor].type).from_reading(reading, index, self)
        model.reading = reading
        return model

    @cached_property
    def models(self) -> Readings:
        """Every reading's model, in recording order."""
        return Readings(self._recorded(i) for i in range(len(self.cs.measurements)))

    def models_of(self, sensors: Iterable[str] | None = None) -> Readings:
        """The models of the readings of ``sensors`` (names or types; all when None), each
        built once whatever subsets ask for it (a subset builds only its own readings: a
        laser subset detects no camera image), the subset remembered."""
        keep = frozenset(_sensor_filter(self.cs, sensors))
        if keep == frozenset(self.cs.sensors):
            return self.models
        if keep not in self._subsets:
            indices = [i for i, r in enumerate(self.cs.measurements) if r.sensor in keep]
            self._subsets[keep] = Readings(self._recorded(i) for i in indices)
        return self._subsets[keep]

    def _recorded(self, index: int) -> MeasurementModel:
        if index not in self._built:
            self._built[index] = self.model(index)
        return self._built[index]


def prepare(cs: CalibrationSet, *, robot: Robot | None = None) -> PreparedSet:
    """The set prepared (:class:`PreparedSet`); ``robot`` if already loaded."""
    return PreparedSet(cs, robot)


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
    _sensor_filter(cs, sensors)  # an unknown sensor is refused before the robot loads
    return prepare(cs, robot=robot).models_of(sensors)


def cameras_of(cs: CalibrationSet) -> dict[str, Camera]:
    """The set's cameras by sensor name."""
    return {
        name: Camera.from_spec(spec) for name, spec in cs.sensors.items() if spec.type == "camera"
    }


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
