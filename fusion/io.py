"""Read, validate and write calibration sets and results (file format version 1).

The format is ``shared/docs/calibration-set-format.md``; other people's tools read
and write these files without our code, so this module follows it to the letter.
Reading is a pipeline that reports the *first* problem, in this order:

1. the file: readable, UTF-8, well-formed JSON (line and column of a syntax error);
2. the header: a JSON object with the right ``format`` and ``version``;
3. values: no NaN / Infinity (Python's json accepts them, JSON does not), no key
   given twice;
4. structure: the JSON Schema in ``fusion/schemas/`` (types, required keys, unknown
   keys, vector lengths, sign of sigmas and intrinsics), then the rules a schema
   cannot say well: one orientation per pose, each reading's keys fit the type of
   the sensor it names, a camera reading has ``pixel`` + ``area`` or ``image``;
5. meaning: the robot loads (URDF, tip frame, joint names), unit quaternions, unique
   grid ids, known grid points, joint counts, pixels inside the image, images on
   disk, and under ``truth`` every camera-measured point in front of its camera.

Every failure is a :class:`~fusion.errors.FusionError` naming the file, the JSON
path (``measurements[12].joints``), the value found and what was expected.

Writing is atomic (a temporary file in the target's folder, then ``os.replace``),
floats are written with ``repr`` (exact round trip), non-finite numbers are never
written, and a set or result is validated before it is written, so this module
never writes a file it would refuse to read.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import re
import stat
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import IO, Any

import numpy as np
from jsonschema import Draft202012Validator, validators

from fusion.calibration import (
    CalibrationResult,
    CalibrationSet,
    CameraReading,
    CameraSpec,
    EncoderReading,
    EncoderSpec,
    GridPoint,
    HistoryEntry,
    LaserReading,
    LaserSpec,
    PoseRecord,
    Reading,
    RobotSpec,
    SensorResiduals,
    SensorSpec,
    Vector,
)
from fusion.data import models_dir
from fusion.errors import CheiralityError, FusionError, OutputError, SetFormatError
from fusion.geometry import (
    quaternion_wxyz_from_rot,
    rot_from_quaternion_wxyz,
    rot_from_rpy_zyx,
    rotation_angle,
    rpy_zyx_from_rot,
)
from fusion.robot import Robot

__all__ = [
    "FORMAT_VERSION",
    "RESULT_FORMAT",
    "SET_FORMAT",
    "calibration_result_from_dict",
    "calibration_result_to_dict",
    "calibration_set_from_dict",
    "calibration_set_to_dict",
    "json_path",
    "json_schema",
    "read_calibration_result",
    "read_calibration_set",
    "write_bytes_atomic",
    "write_calibration_result",
    "write_calibration_set",
    "write_json_atomic",
]

SET_FORMAT = "calibration-set"
RESULT_FORMAT = "calibration-result"
FORMAT_VERSION = 1

QUATERNION_TOLERANCE = 1e-6
"""A quaternion whose norm is off 1 by more than this is an error, not normalised."""
RPY_AGREEMENT = 1e-9
"""[rad] Largest angle between a result's ``orientation_wxyz`` and its ``rpy_zyx``."""
SYMMETRY_TOLERANCE = 1e-9
"""Largest ``|C_ij - C_ji|`` of a result covariance, relative to its largest entry."""

# A quaternion this close to unit norm is kept bit for bit, so that reading a file
# this module wrote gives back exactly the same numbers (normalising again could
# change the last bit).
_UNIT_EXACT = 1e-14

_ORIENTATION_KEYS = ("orientation_wxyz", "rpy_zyx")
_POSE_KEY = {"camera": "T_actual_camera", "laser": "T_planned_laser"}
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*")

Parts = tuple[str | int, ...]


# -- errors and JSON paths ---------------------------------------------------------


def json_path(parts: Iterable[str | int]) -> str:
    """A JSON path as shown in messages: ``measurements[12].joints``, ``sensors.camera.sigma_area``.

    Keys that are not identifier-like are quoted: ``sensors["my camera"].type``.
    """
    text = ""
    for part in parts:
        if isinstance(part, int):
            text += f"[{part}]"
        elif _IDENTIFIER.fullmatch(part):
            text += f".{part}" if text else part
        else:
            text += f"[{json.dumps(part)}]"
    return text


def _error(
    problem: str,
    file: str | Path | None,
    parts: Parts,
    value: Any = None,
    expected: str | None = None,
    *,
    cls: type[FusionError] = SetFormatError,
    show_value: bool = True,
) -> FusionError:
    return cls(
        problem,
        file=file,
        path=json_path(parts) or None,
        value=value,
        expected=expected,
        show_value=show_value,
    )


# -- parsing -----------------------------------------------------------------------


class _JSONObject(dict):
    """A parsed JSON object that remembers keys given more than once (json keeps the last)."""

    duplicates: tuple[str, ...] = ()


def _object_from_pairs(pairs: list[tuple[str, Any]]) -> _JSONObject:
    obj = _JSONObject(pairs)
    if len(obj) != len(pairs):
        keys = [key for key, _ in pairs]
        obj.duplicates = tuple(dict.fromkeys(k for i, k in enumerate(keys) if k in keys[:i]))
    return obj


def parse_json(text: str, *, file: str | Path | None = None) -> Any:
    """A JSON document from text, remembering duplicate keys for validation.

    Raises:
        SetFormatError: the text is not JSON.
    """
    try:
        return json.loads(text, object_pairs_hook=_object_from_pairs)
    except json.JSONDecodeError as exc:
        # A one-line text (a stream's line) is placed by its caller; a file by line here.
        where = (
            f"line {exc.lineno}, column {exc.colno}"
            if "\n" in text.strip() or file
            else f"column {exc.colno}"
        )
        problem = f"malformed JSON at {where}: {exc.msg}"
        raise SetFormatError(problem, file=file, show_value=False, expected="valid JSON") from None
    except (ValueError, RecursionError) as exc:
        raise SetFormatError(
            f"malformed JSON ({exc})", file=file, show_value=False, expected="valid JSON"
        ) from None


def _load_json(path: Path) -> Any:
    """The JSON document in ``path``; the file is only read, never modified."""
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except OSError as exc:
        raise FusionError(
            f"cannot read the file ({exc.strerror})",
            file=path,
            show_value=False,
            expected="a readable JSON file",
        ) from None
    except UnicodeDecodeError as exc:
        raise SetFormatError(
            f"not UTF-8 text (bad byte at offset {exc.start})",
            file=path,
            show_value=False,
            expected="a UTF-8 encoded JSON file",
        ) from None
    return parse_json(text, file=path)


def _walk(doc: Any) -> Iterator[tuple[Parts, Any]]:
    """Every node of a JSON document with its path, in document order (no recursion)."""
    stack: list[tuple[Parts, Any]] = [((), doc)]
    while stack:
        parts, node = stack.pop()
        yield parts, node
        if isinstance(node, dict):
            children = [((*parts, k), v) for k, v in node.items()]
        elif isinstance(node, list):
            children = [((*parts, i), v) for i, v in enumerate(node)]
        else:
            continue
        stack.extend(reversed(children))


def _check_values(doc: Any, file: str | Path | None) -> None:
    """No key twice in one object, no NaN / Infinity, no integer too large for a float."""
    for parts, node in _walk(doc):
        for key in getattr(node, "duplicates", ()):
            raise _error("key given more than once", file, (*parts, key), key, "each key once")
        if isinstance(node, float) and not math.isfinite(node):
            raise _error(
                "non-finite number",
                file,
                parts,
                node,
                "a finite number (NaN and Infinity are not JSON)",
            )
        if isinstance(node, int) and not isinstance(node, bool) and not _fits_float(node):
            raise _error("number too large", file, parts, node, "a number within float range")


def _fits_float(n: int) -> bool:
    try:
        float(n)
    except OverflowError:
        return False
    return True


def _check_header(doc: Any, file: str | Path | None, fmt: str) -> None:
    """The document is an object with ``"format": fmt`` and ``"version": 1``."""
    if not isinstance(doc, dict):
        raise _error(
            "the top level is not a JSON object",
            file,
            (),
            doc,
            f'an object {{"format": "{fmt}", "version": {FORMAT_VERSION}, ...}}',
        )
    for key, wanted in (("format", fmt), ("version", FORMAT_VERSION)):
        if key not in doc:
            raise _error(
                "missing required key", file, (key,), None, json.dumps(wanted), show_value=False
            )
        got = doc[key]
        if type(got) is not type(wanted) or got != wanted:
            problem = f"not a {fmt} file" if key == "format" else "unsupported format version"
            raise _error(problem, file, (key,), got, json.dumps(wanted))


# -- JSON Schema -------------------------------------------------------------------


def _is_integer(checker: Any, instance: Any) -> bool:
    """JSON integers only: ``640``, not ``640.0`` nor ``true``."""
    return isinstance(instance, int) and not isinstance(instance, bool)


_Validator = validators.extend(
    Draft202012Validator,
    type_checker=Draft202012Validator.TYPE_CHECKER.redefine("integer", _is_integer),
)

# Ties at one path: the unknown key first (a misspelt key also makes a key "missing").
_PRIORITY = {"type": 0, "additionalProperties": 1, "required": 2}


@cache
def _schema(name: str) -> dict[str, Any]:
    path = Path(__file__).resolve().parent / "schemas" / f"{name}.schema.json"
    return json.loads(path.read_text(encoding="utf-8"))


def json_schema(name: str) -> dict[str, Any]:
    """A copy of the JSON Schema ``fusion/schemas/<name>.schema.json``.

    ``name`` is ``"calibration-set"`` or ``"calibration-result"``. The schema covers the
    structure only; its description lists the rules :mod:`fusion.io` checks on top.
    """
    return copy.deepcopy(_schema(name))


@cache
def _validator(name: str, definition: str | None = None) -> Any:
    """A validator for a schema, or for one of its ``$defs`` (a reading type)."""
    root = _schema(name)
    if definition is not None:
        # Inlined: jsonschema resolves each $ref on every validation, which costs more
        # than the checks when readings arrive one by one (fusion stream).
        return _Validator(_inline_refs(root["$defs"][definition], root["$defs"]))
    return _Validator(root)


@cache
def _fast_validator(name: str, definition: str) -> Callable[[Any], Any]:
    """A compiled (fastjsonschema) check of one definition: the fast path for valid input.

    Only its yes is used; any no is re-checked by jsonschema, whose errors name the path
    and the rule, so the messages never depend on this compiler.
    """
    import fastjsonschema

    root = _schema(name)
    return fastjsonschema.compile(_inline_refs(root["$defs"][definition], root["$defs"]))


def _inline_refs(node: Any, definitions: dict[str, Any]) -> Any:
    """The schema with every local ``{"$ref": "#/$defs/x"}`` replaced by its definition."""
    if isinstance(node, dict):
        ref = node.get("$ref", "")
        if len(node) == 1 and ref.startswith("#/$defs/"):
            return _inline_refs(definitions[ref.removeprefix("#/$defs/")], definitions)
        return {key: _inline_refs(value, definitions) for key, value in node.items()}
    if isinstance(node, list):
        return [_inline_refs(value, definitions) for value in node]
    return node


def _document_order(instance: Any, error: Any) -> tuple[list[int], int]:
    key = []
    node = instance
    for part in error.absolute_path:
        key.append(list(node).index(part) if isinstance(node, dict) else part)
        node = node[part]
    return key, _PRIORITY.get(error.validator, len(_PRIORITY))


def _check_schema(validator: Any, instance: Any, file: str | Path | None, base: Parts = ()) -> None:
    """Raise the first schema violation, in document order."""
    errors = list(validator.iter_errors(instance))
    if errors:
        first = min(errors, key=lambda e: _document_order(instance, e))
        raise _schema_error(first, file, base)


def _schema_error(error: Any, file: str | Path | None, base: Parts) -> FusionError:
    """A jsonschema error as a SetFormatError with the JSON path, value and expectation."""
    parts: Parts = (*base, *error.absolute_path)
    keyword, instance, sub = error.validator, error.instance, error.schema
    expected = sub.get("description")
    if keyword == "additionalProperties":
        allowed = list(sub.get("properties", {}))
        extra = next(k for k in instance if k not in allowed)
        return _error("unknown key", file, (*parts, extra), extra, f"one of the keys {allowed}")
    if keyword == "required":
        missing = next(k for k in error.validator_value if k not in instance)
        return _error(
            "missing required key",
            file,
            (*parts, missing),
            expected=f"the required keys {sub['required']}",
            show_value=False,
        )
    if keyword in ("minItems", "maxItems"):
        problem = "empty list" if not instance else f"wrong length ({len(instance)} items)"
        return _error(problem, file, parts, instance, expected)
    problems = {
        "type": "wrong type",
        "const": "unsupported value",
        "enum": "unsupported value",
        "exclusiveMinimum": "out of range",
        "minimum": "out of range",
        "minLength": "empty string",
    }
    problem = problems.get(keyword, f"invalid value ({keyword})")
    return _error(
        problem, file, parts, instance, expected or f"{keyword} {error.validator_value!r}"
    )


# -- calibration set: structure beyond the schema ----------------------------------


def _check_orientation_keys(
    obj: dict, parts: Parts, file: str | Path | None, *, required: bool
) -> None:
    """A pose has exactly one of orientation_wxyz / rpy_zyx; a grid point at most one."""
    given = [k for k in _ORIENTATION_KEYS if k in obj]
    if len(given) == 2:
        raise _error(
            "both orientation_wxyz and rpy_zyx given",
            file,
            parts,
            list(obj),
            "exactly one of orientation_wxyz, rpy_zyx"
            if required
            else "at most one of orientation_wxyz, rpy_zyx",
        )
    if required and not given:
        raise _error(
            "pose has no orientation", file, parts, list(obj), "one of orientation_wxyz, rpy_zyx"
        )


def _check_camera_keys(reading: dict, parts: Parts, file: str | Path | None) -> None:
    """A camera reading has ``pixel`` + ``area``, or ``image``, never both."""
    given = [k for k in ("pixel", "area", "image") if k in reading]
    expected = 'either "pixel" + "area" or "image"'
    if "image" in reading and len(given) > 1:
        raise _error("both an image and pixel/area given", file, parts, given, expected)
    if "image" not in reading and len(given) < 2:
        if given:
            missing = "area" if given == ["pixel"] else "pixel"
            raise _error(
                f"{given[0]} without {missing}",
                file,
                (*parts, missing),
                None,
                expected,
                show_value=False,
            )
        raise _error("camera reading has no observation", file, parts, list(reading), expected)


def _passes(fast_check: Callable[[Any], Any], instance: Any) -> bool:
    import fastjsonschema

    try:
        fast_check(instance)
    except fastjsonschema.JsonSchemaException:
        return False
    return True


def _check_reading_keys(
    reading: dict, parts: Parts, sensors: dict, file: str | Path | None
) -> None:
    """The reading names a known sensor and has exactly the keys of that sensor's type."""
    name = reading["sensor"]
    if name not in sensors:
        raise _error(
            "unknown sensor", file, (*parts, "sensor"), name, f"one of the sensors {list(sensors)}"
        )
    kind = sensors[name]["type"]
    if not _passes(_fast_validator(SET_FORMAT, f"{kind}_reading"), reading):
        _check_schema(_validator(SET_FORMAT, f"{kind}_reading"), reading, file, parts)
    if kind == "camera":
        _check_camera_keys(reading, parts, file)


def _check_set_structure(doc: dict, file: str | Path | None) -> None:
    for i, point in enumerate(doc["grid"]):
        _check_orientation_keys(point, ("grid", i), file, required=False)
    for name, sensor in doc["sensors"].items():
        key = _POSE_KEY.get(sensor["type"])
        if key is not None:
            _check_orientation_keys(sensor[key], ("sensors", name, key), file, required=True)
    for i, reading in enumerate(doc["measurements"]):
        _check_reading_keys(reading, ("measurements", i), doc["sensors"], file)
    if "truth" in doc:
        parts = ("truth", "T_planned_actual")
        _check_orientation_keys(doc["truth"]["T_planned_actual"], parts, file, required=True)


# -- calibration set: meaning, while building the records --------------------------


@dataclass(frozen=True)
class _Context:
    """What the checks of one set need to know about it."""

    file: str | Path | None
    base_dir: Path
    joint_names: tuple[str, ...] = ()
    grid_ids: frozenset[str] = frozenset()


def _floats(values: Iterable[Any]) -> Vector:
    return tuple(float(v) for v in values)


def _unit_quaternion(values: Sequence[float], parts: Parts, file: str | Path | None) -> Vector:
    """``[w, x, y, z]`` normalised; a norm off 1 by more than QUATERNION_TOLERANCE is an error."""
    q = _floats(values)
    norm = math.hypot(*q)
    if not abs(norm - 1.0) <= QUATERNION_TOLERANCE:
        raise _error(
            f"quaternion norm {norm:.9g} is not 1",
            file,
            parts,
            list(values),
            f"a unit quaternion [w, x, y, z] (|norm - 1| <= {QUATERNION_TOLERANCE:g})",
        )
    if abs(norm - 1.0) <= _UNIT_EXACT:
        return q
    return tuple(c / norm for c in q)


def _orientation(obj: dict, parts: Parts, file: str | Path | None) -> Vector | None:
    """The unit quaternion ``[w, x, y, z]`` of ``orientation_wxyz`` or ``rpy_zyx``, or None."""
    if "orientation_wxyz" in obj:
        return _unit_quaternion(obj["orientation_wxyz"], (*parts, "orientation_wxyz"), file)
    if "rpy_zyx" in obj:  # R = Rz(phi) Ry(theta) Rx(psi), paper eq. (2)
        return _floats(quaternion_wxyz_from_rot(rot_from_rpy_zyx(obj["rpy_zyx"])))
    return None


def _pose(obj: dict, parts: Parts, file: str | Path | None) -> PoseRecord:
    orientation = _orientation(obj, parts, file)
    assert orientation is not None  # _check_orientation_keys ran; not input validation
    return PoseRecord(_floats(obj["position"]), orientation)


def _robot(obj: dict, ctx: _Context) -> RobotSpec:
    """``robot``, after loading it (ModelError for the URDF, tip frame or joint names)."""
    spec = RobotSpec(obj["urdf"], obj["tip_frame"], tuple(obj["joint_names"]))
    probe = CalibrationSet("", spec, (), {}, (), base_dir=ctx.base_dir)
    Robot(probe.urdf_path(), spec.tip_frame, spec.joint_names, source=ctx.file)
    return spec


def _grid(items: list[dict], ctx: _Context) -> tuple[GridPoint, ...]:
    first: dict[str, int] = {}
    points = []
    for i, obj in enumerate(items):
        point_id = obj["id"]
        if point_id in first:
            raise _error(
                "duplicate grid id",
                ctx.file,
                ("grid", i, "id"),
                point_id,
                f"unique ids (first used by grid[{first[point_id]}])",
            )
        first[point_id] = i
        orientation = _orientation(obj, ("grid", i), ctx.file)
        sigma = float(obj.get("sigma", 0.0))
        points.append(GridPoint(point_id, _floats(obj["position"]), orientation, sigma))
    return tuple(points)


def _encoders(obj: dict, parts: Parts, ctx: _Context) -> EncoderSpec:
    sigma = obj["sigma"]
    if not isinstance(sigma, list):
        return EncoderSpec(float(sigma))
    dof = len(ctx.joint_names)
    if len(sigma) != dof:
        raise _error(
            f"wrong number of encoder sigmas ({len(sigma)})",
            ctx.file,
            (*parts, "sigma"),
            sigma,
            f"one number, or {dof} numbers (one per robot.joint_names)",
        )
    return EncoderSpec(_floats(sigma))


def _camera(obj: dict, parts: Parts, ctx: _Context) -> CameraSpec:
    intrinsics, target = obj["intrinsics"], obj["target"]
    width, height = obj["image_size"]
    return CameraSpec(
        T_actual_camera=_pose(obj["T_actual_camera"], (*parts, "T_actual_camera"), ctx.file),
        fx=float(intrinsics["fx"]),
        fy=float(intrinsics["fy"]),
        cx=float(intrinsics["cx"]),
        cy=float(intrinsics["cy"]),
        image_size=(int(width), int(height)),
        area_ref=float(target["area_ref"]),
        depth_ref=float(target["depth_ref"]),
        sigma_pixel=float(obj["sigma_pixel"]),
        sigma_area=float(obj["sigma_area"]),
        distortion=_floats(obj.get("distortion", (0.0,) * 5)),
    )


def _laser(obj: dict, parts: Parts, ctx: _Context) -> LaserSpec:
    T_planned_laser = _pose(obj["T_planned_laser"], (*parts, "T_planned_laser"), ctx.file)
    return LaserSpec(T_planned_laser, float(obj["sigma"]))


_SENSOR_BUILDERS: dict[str, Callable[[dict, Parts, _Context], SensorSpec]] = {
    "encoders": _encoders,
    "camera": _camera,
    "laser": _laser,
}


def _check_point(obj: dict, parts: Parts, ctx: _Context) -> None:
    if obj["point"] not in ctx.grid_ids:
        known = sorted(ctx.grid_ids)
        shown = f"{known[:10]} and {len(known) - 10} more" if len(known) > 10 else str(known)
        raise _error(
            "unknown grid point", ctx.file, (*parts, "point"), obj["point"], f"one of {shown}"
        )


def _encoder_reading(obj: dict, parts: Parts, spec: SensorSpec, ctx: _Context) -> EncoderReading:
    _check_point(obj, parts, ctx)
    joints = obj["joints"]
    if len(joints) != len(ctx.joint_names):
        raise _error(
            f"wrong number of joint values ({len(joints)})",
            ctx.file,
            (*parts, "joints"),
            joints,
            f"{len(ctx.joint_names)} values [rad] in the order {list(ctx.joint_names)}",
        )
    return EncoderReading(obj["sensor"], obj["point"], _floats(joints))


def _camera_reading(obj: dict, parts: Parts, spec: SensorSpec, ctx: _Context) -> CameraReading:
    _check_point(obj, parts, ctx)
    if "image" in obj:
        image = obj["image"]
        if not (ctx.base_dir / image).is_file():
            raise _error(
                "image file not found",
                ctx.file,
                (*parts, "image"),
                image,
                f"an image file relative to the set's folder ({ctx.base_dir / image})",
            )
        return CameraReading(obj["sensor"], obj["point"], image=image)
    assert isinstance(spec, CameraSpec)  # _check_reading_keys ran; not input validation
    u, v = _floats(obj["pixel"])
    width, height = spec.image_size
    if not (-0.5 <= u <= width - 0.5 and -0.5 <= v <= height - 0.5):
        raise _error(
            "pixel outside the image",
            ctx.file,
            (*parts, "pixel"),
            obj["pixel"],
            f"u in [-0.5, {width - 0.5}] and v in [-0.5, {height - 0.5}] "
            f"(image_size [{width}, {height}] of sensor {obj['sensor']!r})",
        )
    return CameraReading(obj["sensor"], obj["point"], pixel=(u, v), area=float(obj["area"]))


def _laser_reading(obj: dict, parts: Parts, spec: SensorSpec, ctx: _Context) -> LaserReading:
    return LaserReading(obj["sensor"], _floats(obj["reflector"]), _floats(obj["position"]))


_READING_BUILDERS: dict[str, Callable[[dict, Parts, SensorSpec, _Context], Reading]] = {
    "encoders": _encoder_reading,
    "camera": _camera_reading,
    "laser": _laser_reading,
}


def _readings(
    items: list[dict], sensors: dict[str, SensorSpec], ctx: _Context
) -> tuple[Reading, ...]:
    readings = []
    for i, obj in enumerate(items):
        spec = sensors[obj["sensor"]]
        readings.append(_READING_BUILDERS[spec.type](obj, ("measurements", i), spec, ctx))
    return tuple(readings)


def reading_from_dict(
    obj: Any, cs: CalibrationSet, *, file: str | Path | None = None, index: int = 0
) -> Reading:
    """One measurement object of the set format, validated against a set's sensors and grid.

    For measurements that arrive one at a time (``fusion stream``): the same checks as a
    set's ``measurements[index]``, with errors naming ``file`` and that path.

    Raises:
        SetFormatError: the object is not a valid measurement of this set.
    """
    parts: Parts = ("measurements", index)
    if not isinstance(obj, dict):
        raise _error("a measurement must be an object", file, parts, obj, "a JSON object")
    _check_values(obj, file)
    sensors = {name: {"type": spec.type} for name, spec in cs.sensors.items()}
    if "sensor" not in obj:
        raise _error("missing field", file, (*parts, "sensor"), None, "the sensor's name")
    _check_reading_keys(obj, parts, sensors, file)
    ctx = _Context(file, cs.base_dir, cs.robot.joint_names, frozenset(p.id for p in cs.grid))
    spec = cs.sensors[obj["sensor"]]
    return _READING_BUILDERS[spec.type](obj, parts, spec, ctx)


def reading_to_dict(reading: Reading) -> dict[str, Any]:
    """A reading as the set format's measurement object (paths as they are)."""
    return _reading_to_dict(reading, None, None)


def _check_cheirality(cs: CalibrationSet, file: str | Path | None) -> None:
    """Under ``truth``, every camera-measured grid point has depth z > 0 in its camera's frame."""
    assert cs.truth is not None
    T_planned_actual = cs.truth.pose3()
    grid = {point.id: point for point in cs.grid}
    for i, reading in enumerate(cs.measurements):
        if not isinstance(reading, CameraReading):
            continue
        camera = cs.sensors[reading.sensor]
        assert isinstance(camera, CameraSpec)
        p_planned = np.asarray(grid[reading.point].position)
        p_actual = T_planned_actual.transformTo(p_planned)
        p_camera = camera.T_actual_camera.pose3().transformTo(p_actual)
        depth = float(p_camera[2])
        if not depth > 0.0:
            raise _error(
                f"grid point {reading.point!r} is behind camera {reading.sensor!r} under truth "
                f"(depth {depth:.6g} m in the camera frame)",
                file,
                ("measurements", i, "point"),
                reading.point,
                "a point in front of the camera (z > 0 in the camera frame)",
                cls=CheiralityError,
            )


def _build_set(doc: dict, ctx: _Context) -> CalibrationSet:
    robot = _robot(doc["robot"], ctx)
    ctx = _Context(ctx.file, ctx.base_dir, robot.joint_names)
    grid = _grid(doc["grid"], ctx)
    sensors = {
        name: _SENSOR_BUILDERS[obj["type"]](obj, ("sensors", name), ctx)
        for name, obj in doc["sensors"].items()
    }
    ctx = _Context(ctx.file, ctx.base_dir, robot.joint_names, frozenset(p.id for p in grid))
    measurements = _readings(doc["measurements"], sensors, ctx)
    truth = None
    if "truth" in doc:
        truth = _pose(doc["truth"]["T_planned_actual"], ("truth", "T_planned_actual"), ctx.file)
    cs = CalibrationSet(
        name=doc["name"],
        robot=robot,
        grid=grid,
        sensors=sensors,
        measurements=measurements,
        description=doc.get("description", ""),
        truth=truth,
        base_dir=ctx.base_dir,
        source=Path(ctx.file) if ctx.file is not None else None,
    )
    if truth is not None:
        _check_cheirality(cs, ctx.file)
    return cs


# -- calibration set: public API ---------------------------------------------------


def calibration_set_from_dict(
    doc: Any, *, file: str | Path | None = None, base_dir: str | Path = Path(".")
) -> CalibrationSet:
    """Validate a parsed calibration-set document and build the :class:`CalibrationSet`.

    Args:
        doc: the JSON document (as from ``json.load``); it is not modified.
        file: the file it came from, for messages; becomes ``CalibrationSet.source``.
        base_dir: the folder relative paths (URDF, images) resolve against.

    Raises:
        SetFormatError: the document does not follow the format (first problem found).
        ModelError: the robot's URDF, tip frame or joint names cannot be used.
        CheiralityError: under ``truth``, a camera-measured grid point is behind the camera.
    """
    _check_header(doc, file, SET_FORMAT)
    _check_values(doc, file)
    _check_schema(_validator(SET_FORMAT), doc, file)
    _check_set_structure(doc, file)
    return _build_set(doc, _Context(file, Path(base_dir)))


def read_calibration_set(path: str | Path) -> CalibrationSet:
    """Read and validate a calibration set file; the file is never modified.

    ``base_dir`` of the result is the file's folder and ``source`` the path.
    Raises the errors of :func:`calibration_set_from_dict`, naming the file.
    """
    path = Path(path)
    return calibration_set_from_dict(_load_json(path), file=path, base_dir=path.parent)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _relocated(written: str, target: Path, new_base: Path, fallback: Path | None = None) -> str:
    """How to write a relative path in a file in ``new_base`` so it resolves to ``target``.

    The string is kept when it already resolves to the same file from ``new_base``
    (or, failing that, from ``fallback``: the package models/ folder for URDFs).
    """
    if Path(written).is_absolute():
        return written
    candidate = new_base / written
    if fallback is not None and not candidate.is_file():
        candidate = fallback / written
    if _same_file(candidate, target):
        return written
    try:
        return Path(os.path.relpath(target.resolve(), new_base.resolve())).as_posix()
    except ValueError:  # another drive (Windows): no relative path exists
        return str(target.resolve())


def _pose_to_dict(pose: PoseRecord) -> dict[str, Any]:
    return {
        "position": list(_floats(pose.position)),
        "orientation_wxyz": list(_floats(pose.orientation_wxyz)),
    }


def _grid_point_to_dict(point: GridPoint) -> dict[str, Any]:
    obj: dict[str, Any] = {"id": point.id, "position": list(_floats(point.position))}
    if point.orientation_wxyz is not None:
        obj["orientation_wxyz"] = list(_floats(point.orientation_wxyz))
    if point.sigma != 0.0:
        obj["sigma"] = float(point.sigma)
    return obj


def _sensor_to_dict(spec: SensorSpec) -> dict[str, Any]:
    if isinstance(spec, EncoderSpec):
        sigma = spec.sigma
        return {
            "type": "encoders",
            "sigma": list(_floats(sigma)) if isinstance(sigma, tuple) else float(sigma),
        }
    if isinstance(spec, LaserSpec):
        return {
            "type": "laser",
            "T_planned_laser": _pose_to_dict(spec.T_planned_laser),
            "sigma": float(spec.sigma),
        }
    return {
        "type": "camera",
        "T_actual_camera": _pose_to_dict(spec.T_actual_camera),
        "intrinsics": {
            "fx": float(spec.fx),
            "fy": float(spec.fy),
            "cx": float(spec.cx),
            "cy": float(spec.cy),
        },
        "distortion": list(_floats(spec.distortion)),
        "image_size": [int(n) for n in spec.image_size],
        "target": {"area_ref": float(spec.area_ref), "depth_ref": float(spec.depth_ref)},
        "sigma_pixel": float(spec.sigma_pixel),
        "sigma_area": float(spec.sigma_area),
    }


def _reading_to_dict(reading: Reading, cs: CalibrationSet, base_dir: Path | None) -> dict[str, Any]:
    if isinstance(reading, EncoderReading):
        return {
            "sensor": reading.sensor,
            "point": reading.point,
            "joints": list(_floats(reading.joints)),
        }
    if isinstance(reading, LaserReading):
        return {
            "sensor": reading.sensor,
            "reflector": list(_floats(reading.reflector)),
            "position": list(_floats(reading.position)),
        }
    obj: dict[str, Any] = {"sensor": reading.sensor, "point": reading.point}
    if reading.pixel is not None:
        obj["pixel"] = list(_floats(reading.pixel))
    if reading.area is not None:
        obj["area"] = float(reading.area)
    if reading.image is not None:
        image = reading.image
        if base_dir is not None:
            image = _relocated(image, cs.image_path(reading), base_dir)
        obj["image"] = image
    return obj


def calibration_set_to_dict(
    cs: CalibrationSet, *, base_dir: str | Path | None = None
) -> dict[str, Any]:
    """The calibration-set document of ``cs`` (poses as position + ``orientation_wxyz``).

    Args:
        base_dir: the folder the file will be written to. Relative paths (URDF, images)
            are rewritten so they resolve from there to the same files; a path that
            already does (e.g. a URDF found in the package models/ folder) is kept as
            written. None keeps every path as written.
    """
    urdf = cs.robot.urdf
    if base_dir is not None:
        urdf = _relocated(urdf, cs.urdf_path(), Path(base_dir), models_dir())
    doc: dict[str, Any] = {
        "format": SET_FORMAT,
        "version": FORMAT_VERSION,
        "name": cs.name,
        "description": cs.description,
        "robot": {
            "urdf": urdf,
            "tip_frame": cs.robot.tip_frame,
            "joint_names": list(cs.robot.joint_names),
        },
        "grid": [_grid_point_to_dict(point) for point in cs.grid],
        "sensors": {name: _sensor_to_dict(spec) for name, spec in cs.sensors.items()},
        "measurements": [
            _reading_to_dict(r, cs, Path(base_dir) if base_dir is not None else None)
            for r in cs.measurements
        ],
    }
    if cs.truth is not None:
        doc["truth"] = {"T_planned_actual": _pose_to_dict(cs.truth)}
    return doc


def _refuse_overwrite(path: Path, protected: Iterable[str | Path | None], what: str) -> None:
    for other in protected:
        if other is None:
            continue
        other = Path(other)
        if path.resolve() == other.resolve() or _same_file(path, other):
            raise OutputError(
                f"refusing to overwrite {what}",
                file=path,
                value=str(other),
                expected="an output path different from the input files",
            )


def write_calibration_set(cs: CalibrationSet, path: str | Path) -> None:
    """Write ``cs`` to ``path`` atomically, creating parent folders.

    Relative paths are rewritten for the new folder (:func:`calibration_set_to_dict`),
    and the document is validated before anything is written.

    Raises:
        OutputError: ``path`` is the set's own source file (or the same file by
            another name), or cannot be written.
        SetFormatError, ModelError, CheiralityError: ``cs`` is not a valid set.
    """
    path = Path(path)
    _refuse_overwrite(path, [cs.source], "the file the set was read from")
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = calibration_set_to_dict(cs, base_dir=path.parent)
    calibration_set_from_dict(doc, file=path, base_dir=path.parent)
    write_json_atomic(doc, path)


# -- calibration result ------------------------------------------------------------


def _result_pose(obj: dict, file: str | Path | None) -> PoseRecord:
    """``T_planned_actual`` of a result; its rpy_zyx must agree with orientation_wxyz."""
    parts = ("T_planned_actual",)
    q = _unit_quaternion(obj["orientation_wxyz"], (*parts, "orientation_wxyz"), file)
    R = rot_from_quaternion_wxyz(q)
    angle = rotation_angle(R, rot_from_rpy_zyx(obj["rpy_zyx"]))
    if not angle <= RPY_AGREEMENT:
        rpy = [float(f"{a:.12g}") for a in rpy_zyx_from_rot(R)]
        raise _error(
            f"rpy_zyx and orientation_wxyz differ by {angle:.3g} rad",
            file,
            (*parts, "rpy_zyx"),
            obj["rpy_zyx"],
            f"the rotation of orientation_wxyz to {RPY_AGREEMENT:g} rad, i.e. rpy_zyx {rpy}",
        )
    return PoseRecord(_floats(obj["position"]), q)


def _covariance(rows: list[list[float]], file: str | Path | None) -> tuple[Vector, ...]:
    """The 6x6 covariance over ``[omega, v]``, checked symmetric."""
    C = tuple(_floats(row) for row in rows)
    scale = max(abs(c) for row in C for c in row)
    for i in range(6):
        for j in range(i + 1, 6):
            if abs(C[i][j] - C[j][i]) > SYMMETRY_TOLERANCE * scale:
                raise _error(
                    "covariance is not symmetric",
                    file,
                    ("covariance", i, j),
                    C[i][j],
                    f"covariance[{j}][{i}] = {C[j][i]!r}",
                )
    return C


def calibration_result_from_dict(doc: Any, *, file: str | Path | None = None) -> CalibrationResult:
    """Validate a parsed calibration-result document and build the :class:`CalibrationResult`.

    Raises:
        SetFormatError: the document does not follow the format (first problem found).
    """
    _check_header(doc, file, RESULT_FORMAT)
    _check_values(doc, file)
    _check_schema(_validator(RESULT_FORMAT), doc, file)
    error = doc.get("error_vs_truth")
    return CalibrationResult(
        set=doc["set"],
        estimator=doc["estimator"],
        sensors=tuple(doc["sensors"]),
        T_planned_actual=_result_pose(doc["T_planned_actual"], file),
        covariance=_covariance(doc["covariance"], file),
        converged=doc["converged"],
        iterations=doc["iterations"],
        history=tuple(
            HistoryEntry(_floats(h["position"]), _floats(h["rpy_zyx"])) for h in doc["history"]
        ),
        residuals={
            k: SensorResiduals(v["n"], float(v["rms"])) for k, v in doc["residuals"].items()
        },
        outliers=tuple(doc["outliers"]),
        elapsed_s=float(doc["elapsed_s"]),
        error_vs_truth=None
        if error is None
        else (float(error["position"]), float(error["rotation"])),
    )


def read_calibration_result(path: str | Path) -> CalibrationResult:
    """Read and validate a calibration result file; the file is never modified."""
    path = Path(path)
    return calibration_result_from_dict(_load_json(path), file=path)


def calibration_result_to_dict(result: CalibrationResult) -> dict[str, Any]:
    """The calibration-result document; ``T_planned_actual`` gets position, quaternion and rpy."""
    T = result.T_planned_actual
    rpy = rpy_zyx_from_rot(rot_from_quaternion_wxyz(T.orientation_wxyz))
    doc: dict[str, Any] = {
        "format": RESULT_FORMAT,
        "version": FORMAT_VERSION,
        "set": result.set,
        "estimator": result.estimator,
        "sensors": list(result.sensors),
        "T_planned_actual": {**_pose_to_dict(T), "rpy_zyx": list(_floats(rpy))},
        "covariance": [list(_floats(row)) for row in result.covariance],
        "converged": bool(result.converged),
        "iterations": int(result.iterations),
        "history": [
            {"position": list(_floats(h.position)), "rpy_zyx": list(_floats(h.rpy_zyx))}
            for h in result.history
        ],
        "residuals": {k: {"n": int(r.n), "rms": float(r.rms)} for k, r in result.residuals.items()},
        "outliers": [int(i) for i in result.outliers],
        "elapsed_s": float(result.elapsed_s),
    }
    if result.error_vs_truth is not None:
        position, rotation = result.error_vs_truth
        doc["error_vs_truth"] = {"position": float(position), "rotation": float(rotation)}
    return doc


def write_calibration_result(
    result: CalibrationResult, path: str | Path, *, input_sets: Iterable[str | Path] = ()
) -> None:
    """Write ``result`` to ``path`` atomically (validated first), creating parent folders.

    Raises:
        OutputError: ``path`` is one of ``input_sets`` (or the same file), or cannot be written.
        SetFormatError: ``result`` does not make a valid result document.
    """
    path = Path(path)
    _refuse_overwrite(path, input_sets, "an input calibration set")
    doc = calibration_result_to_dict(result)
    calibration_result_from_dict(doc, file=path)
    write_json_atomic(doc, path)


# -- atomic writing ----------------------------------------------------------------


def _fsync_folder(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _write_atomic(path: Path, write: Callable[[IO[Any]], Any], *, binary: bool) -> None:
    """Write through ``write`` into a temporary file next to ``path``, then ``os.replace``.

    On any failure the temporary file is removed and an existing ``path`` is untouched.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
        if path.exists():
            os.chmod(tmp, stat.S_IMODE(path.stat().st_mode))
        mode, options = ("wb", {}) if binary else ("w", {"encoding": "utf-8", "newline": "\n"})
        with os.fdopen(fd, mode, **options) as stream:
            write(stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise OutputError(
                f"cannot write the file ({exc})", file=path, show_value=False
            ) from exc
        if isinstance(exc, (ValueError, TypeError)):
            raise OutputError(
                f"cannot write the document as JSON ({exc})",
                file=path,
                show_value=False,
                expected="finite numbers and JSON types only",
            ) from exc
        raise
    _fsync_folder(path.parent)


def write_json_atomic(doc: Any, path: str | Path) -> None:
    """Write a JSON document atomically: indent 2, floats by ``repr``, UTF-8, final newline.

    Raises:
        OutputError: the document holds NaN / Infinity or a non-JSON value, or the
            file cannot be written; an existing file at ``path`` is then untouched.
    """

    def dump(stream: IO[str]) -> None:
        json.dump(doc, stream, indent=2, allow_nan=False, ensure_ascii=False)
        stream.write("\n")

    _write_atomic(Path(path), dump, binary=False)


def write_bytes_atomic(data: bytes, path: str | Path) -> None:
    """Write bytes (e.g. a PNG from ``cv2.imencode``) atomically, creating parent folders.

    Raises:
        OutputError: the file cannot be written; an existing file is then untouched.
    """
    _write_atomic(Path(path), lambda stream: stream.write(data), binary=True)
