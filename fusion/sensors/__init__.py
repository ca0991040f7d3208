"""One measurement model per sensor type, shared by every estimator.

:func:`prepare` turns a calibration set into its models once (:class:`PreparedSet`):
encoders + forward kinematics (paper §3.1), a camera with area-derived depth (§3.2), a
laser tracker, point and pose trackers on the tool; each type's model class is in
:data:`~fusion.sensors.types.MODELS`, the priors of the unknowns in
:mod:`fusion.sensors.priors`, the noise draws in :mod:`fusion.sensors.noise`. Camera
images are reduced to pixel + area by the target detector.
"""

from __future__ import annotations

from fusion.format.sensor_types import SENSOR_TYPES
from fusion.sensors.base import MeasurementModel, PointPair, Unknown
from fusion.sensors.camera import Camera, CameraMeasurement
from fusion.sensors.encoders import EncoderMeasurement
from fusion.sensors.laser import LaserMeasurement
from fusion.sensors.prepared import (
    DEGREES_IN_A_SET,
    PreparedSet,
    build_models,
    cameras_of,
    check_joints,
    load_robot,
    prepare,
)
from fusion.sensors.priors import (
    DEFAULT_REGISTRATION_SIGMA_POSITION,
    DEFAULT_REGISTRATION_SIGMA_ROTATION,
    joint_offsets_of,
    joint_origins_of,
    registration_of,
    target_of,
)
from fusion.sensors.trackers import PointTrackerMeasurement, PoseTrackerMeasurement
from fusion.sensors.types import MODELS

__all__ = [
    "DEFAULT_REGISTRATION_SIGMA_POSITION",
    "DEFAULT_REGISTRATION_SIGMA_ROTATION",
    "DEGREES_IN_A_SET",
    "MODELS",
    "SENSOR_TYPES",
    "Camera",
    "CameraMeasurement",
    "EncoderMeasurement",
    "LaserMeasurement",
    "MeasurementModel",
    "PointPair",
    "PointTrackerMeasurement",
    "PoseTrackerMeasurement",
    "PreparedSet",
    "Unknown",
    "build_models",
    "cameras_of",
    "check_joints",
    "joint_offsets_of",
    "joint_origins_of",
    "load_robot",
    "prepare",
    "registration_of",
    "target_of",
]
