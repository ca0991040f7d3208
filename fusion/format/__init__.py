"""The file formats users depend on (``docs/calibration-set-format.md``).

- :mod:`fusion.format.records`: the immutable in-memory records (sets, readings, results);
- :mod:`fusion.format.schema`: header, values, JSON Schema and JSON paths shared by readers;
- :mod:`fusion.format.calibration_set`: calibration sets (version 1; 2 adds the tool trackers);
- :mod:`fusion.format.result`: calibration results (version 2 names the robot; 1 is read).

The readers and writers are re-exported here: ``from fusion.format import
read_calibration_set``.
"""

from fusion.format.calibration_set import (
    calibration_set_from_dict,
    calibration_set_to_dict,
    read_calibration_set,
    reading_from_dict,
    reading_to_dict,
    write_calibration_set,
)
from fusion.format.result import (
    calibration_result_from_dict,
    calibration_result_to_dict,
    read_calibration_result,
    write_calibration_result,
)
from fusion.format.schema import json_path, json_schema

__all__ = [
    "calibration_result_from_dict",
    "calibration_result_to_dict",
    "calibration_set_from_dict",
    "calibration_set_to_dict",
    "json_path",
    "json_schema",
    "read_calibration_result",
    "read_calibration_set",
    "reading_from_dict",
    "reading_to_dict",
    "write_calibration_result",
    "write_calibration_set",
]
