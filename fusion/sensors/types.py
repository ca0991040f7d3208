"""The table of sensor types' measurement models.

Each sensor type of the set format (:data:`fusion.format.sensor_types.SENSOR_FORMATS`) has
one model class here: it builds a reading's model (``from_reading``), predicts the
reading without noise and redraws its noise (the Monte Carlo's hooks), and says which
block its readings are evaluated in (``block_key``). Solvers and campaigns ask the model,
never the reading's type; adding a sensor type is its module, an entry in both tables and
its schema (``tests/test_sensor_types.py`` checks each type has them all).
"""

from __future__ import annotations

from fusion.errors import SetFormatError
from fusion.format.sensor_types import SENSOR_TYPES
from fusion.sensors.base import MeasurementModel
from fusion.sensors.camera import CameraMeasurement
from fusion.sensors.encoders import EncoderMeasurement
from fusion.sensors.laser import LaserMeasurement
from fusion.sensors.trackers import PointTrackerMeasurement, PoseTrackerMeasurement

#: The model class of each sensor type, by the set format's ``type``.
MODELS: dict[str, type[MeasurementModel]] = {
    "encoders": EncoderMeasurement,
    "camera": CameraMeasurement,
    "laser": LaserMeasurement,
    "point-tracker": PointTrackerMeasurement,
    "pose-tracker": PoseTrackerMeasurement,
}


def model_class(sensor_type: str) -> type[MeasurementModel]:
    """The model class of a sensor type.

    Raises:
        SetFormatError: a type with no model (one of :data:`SENSOR_TYPES` expected).
    """
    found = MODELS.get(sensor_type)
    if found is None:
        raise SetFormatError(
            "a sensor type with no measurement model",
            path="sensors",
            value=sensor_type,
            expected=f"one of {list(SENSOR_TYPES)}",
        )
    return found
