"""Read, validate and write calibration sets (file format versions 1 and 2).

The format is ``docs/calibration-set-format.md``; other people's tools read and write
these files without our code, so this module follows it to the letter. Reading runs the
shared steps of :mod:`fusion.format.schema` (file, header, values, JSON Schema), then:

4. structure the schema cannot say well: one orientation per pose, each reading's keys
   fit the type of the sensor it names, a camera reading has ``pixel`` + ``area`` or
   ``image``;
5. meaning: unit quaternions, unique grid ids, known grid points, joint counts (against
   ``robot.joint_names``), pixels inside the image, images on disk, under ``truth`` every
   camera-measured point in front of its camera; in version 2, tool trackers only there,
   reading covariances symmetric positive definite, and each ``expected_noise`` pair
   ``[low, high]`` with ``low <= high``.

Whether the robot's URDF loads, and has the tip frame and joints named, and whether every
reading's joints lie within its limits, is checked when the robot is built
(:func:`fusion.sensors.load_robot`): a file is read without Pinocchio.

Writing is atomic, floats are written with ``repr`` (exact round trip), and a set is
validated before it is written, so this module never writes a file it would refuse to
read.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from fusion.data import ROBOT_SCHEME, models_dir
from fusion.errors import CheiralityError, OutputError, SetFormatError
from fusion.files import (
    check_size,
    file_policy,
    load_json,
    make_folder,
    refuse_overwrite,
    same_file,
    using_file_policy,
    write_bytes_atomic,
    write_json_atomic,
)
from fusion.format.records import (
    CalibrationSet,
    CameraReading,
    CameraSpec,
    ExpectedNoise,
    GridPoint,
    Reading,
    RobotSpec,
    SensorSpec,
)
from fusion.format.schema import (
    SET_FORMAT,
    Parts,
    check_document,
    check_header,
    check_values,
    floats,
    format_error,
    orientation,
    pose_record,
    pose_to_dict,
)
from fusion.format.sensor_types import (
    NOISE_QUANTITIES,
    SENSOR_FORMATS,
    ReadContext,
    WriteContext,
    format_of_reading,
    format_of_spec,
    optional_float,
)

__all__ = [
    "calibration_set_from_dict",
    "calibration_set_to_dict",
    "portable_urdf",
    "read_calibration_set",
    "reading_from_dict",
    "reading_to_dict",
    "relocated_path",
    "write_calibration_set",
]

_ORIENTATION_KEYS = ("orientation_wxyz", "rpy_zyx")
#: The set versions read; version 2 brings the tool trackers.
SET_VERSIONS = (1, 2)


# -- calibration set: structure beyond the schema ----------------------------------


def _check_orientation_keys(
    obj: dict, parts: Parts, file: str | Path | None, *, required: bool
) -> None:
    """A pose has exactly one of orientation_wxyz / rpy_zyx; a grid point at most one."""
    given = [k for k in _ORIENTATION_KEYS if k in obj]
    if len(given) == 2:
        raise format_error(
            "both orientation_wxyz and rpy_zyx given",
            file,
            parts,
            list(obj),
            "exactly one of orientation_wxyz, rpy_zyx"
            if required
            else "at most one of orientation_wxyz, rpy_zyx",
        )
    if required and not given:
        raise format_error(
            "pose has no orientation", file, parts, list(obj), "one of orientation_wxyz, rpy_zyx"
        )


def _check_reading_keys(
    reading: dict, parts: Parts, sensors: dict, file: str | Path | None
) -> None:
    """The reading names a known sensor and has exactly the keys of that sensor's type."""
    name = reading["sensor"]
    if not isinstance(name, str) or name not in sensors:
        raise format_error(
            "unknown sensor", file, (*parts, "sensor"), name, f"one of the sensors {list(sensors)}"
        )
    kind = sensors[name]["type"]
    check_document(SET_FORMAT, reading, file, f"{kind}_reading", parts)
    check = SENSOR_FORMATS[kind].check_reading
    if check is not None:
        check(reading, parts, file)


def _needs_version_2(
    file: str | Path | None,
    parts: Parts,
    what: str = "a prior or a locked joint",
    otherwise: str = "no prior (the documented defaults)",
) -> None:
    raise format_error(
        f"{what} needs format version 2",
        file,
        parts,
        expected=f'"version": 2, or {otherwise}',
        show_value=False,
    )


def _check_set_structure(doc: dict, file: str | Path | None) -> None:
    for i, point in enumerate(doc["grid"]):
        _check_orientation_keys(point, ("grid", i), file, required=False)
    for name, sensor in doc["sensors"].items():
        key = SENSOR_FORMATS[sensor["type"]].registration_field
        if key is not None:
            _check_orientation_keys(sensor[key], ("sensors", name, key), file, required=True)
        if SENSOR_FORMATS[sensor["type"]].since_version > doc["version"]:
            raise format_error(
                "a tool tracker needs format version 2",
                file,
                ("sensors", name, "type"),
                sensor["type"],
                '"version": 2, or one of encoders, camera, laser',
            )
        if "registration" in sensor and doc["version"] == 1:
            _needs_version_2(file, ("sensors", name, "registration"))
        if "expected_noise" in sensor and doc["version"] == 1:
            parts = ("sensors", name, "expected_noise")
            otherwise = "no expected_noise (the sensor kinds' plausible ranges)"
            _needs_version_2(file, parts, "an expected noise", otherwise)
        target = sensor.get("target", {})
        if "T_tip_target" in target:
            parts = ("sensors", name, "target", "T_tip_target")
            _check_orientation_keys(target["T_tip_target"], parts, file, required=True)
    for key in ("joint_offsets", "joint_origins", "locked_joints"):
        if key in doc["robot"] and doc["version"] == 1:
            _needs_version_2(file, ("robot", key))
    if doc["version"] == 1 and not doc["grid"]:
        raise format_error("empty list", file, ("grid",), [], "a non-empty list of grid points")
    for i, reading in enumerate(doc["measurements"]):
        _check_reading_keys(reading, ("measurements", i), doc["sensors"], file)
        if "pose" in reading:
            parts = ("measurements", i, "pose")
            _check_orientation_keys(reading["pose"], parts, file, required=True)
    if "truth" in doc:
        parts = ("truth", "T_planned_actual")
        _check_orientation_keys(doc["truth"]["T_planned_actual"], parts, file, required=True)


# -- calibration set: meaning, while building the records --------------------------


def _robot(obj: dict, file: str | Path | None) -> RobotSpec:
    """``robot`` as written; whether the URDF loads is the robot model's question
    (:func:`fusion.sensors.load_robot`, run by ``fusion validate`` and every estimator)."""
    joint_names = tuple(obj["joint_names"])
    offsets = obj.get("joint_offsets", {}).get("sigma")
    if isinstance(offsets, list):
        if len(offsets) != len(joint_names):
            raise format_error(
                f"wrong number of offset sigmas ({len(offsets)})",
                file,
                ("robot", "joint_offsets", "sigma"),
                offsets,
                f"one number, or {len(joint_names)} numbers (one per robot.joint_names)",
            )
        offsets = floats(offsets)
    origins = obj.get("joint_origins", {})
    return RobotSpec(
        obj["urdf"],
        obj["tip_frame"],
        joint_names,
        joint_offset_sigma=float(offsets) if isinstance(offsets, int | float) else offsets,
        origin_sigma_position=optional_float(origins, "sigma_position"),
        origin_sigma_rotation=optional_float(origins, "sigma_rotation"),
        locked_joints=tuple((k, float(v)) for k, v in obj.get("locked_joints", {}).items()),
    )


def _robot_to_dict(robot: RobotSpec, urdf: str) -> dict[str, Any]:
    obj: dict[str, Any] = {
        "urdf": urdf,
        "tip_frame": robot.tip_frame,
        "joint_names": list(robot.joint_names),
    }
    sigma = robot.joint_offset_sigma
    if sigma is not None:
        obj["joint_offsets"] = {"sigma": list(floats(sigma)) if isinstance(sigma, tuple) else sigma}
    if robot.locked_joints:
        obj["locked_joints"] = dict(robot.locked_joints)
    if robot.origin_sigma_position is not None:
        obj["joint_origins"] = {
            "sigma_position": robot.origin_sigma_position,
            "sigma_rotation": robot.origin_sigma_rotation,
        }
    return obj


def _grid(items: list[dict], ctx: ReadContext) -> tuple[GridPoint, ...]:
    first: dict[str, int] = {}
    points = []
    for i, obj in enumerate(items):
        point_id = obj["id"]
        if point_id in first:
            raise format_error(
                "duplicate grid id",
                ctx.file,
                ("grid", i, "id"),
                point_id,
                f"unique ids (first used by grid[{first[point_id]}])",
            )
        first[point_id] = i
        q = orientation(obj, ("grid", i), ctx.file)
        sigma = float(obj.get("sigma", 0.0))
        points.append(GridPoint(point_id, floats(obj["position"]), q, sigma))
    return tuple(points)


def _expected_noise(sensors: dict, file: str | Path | None) -> dict[str, ExpectedNoise]:
    """The sensors' ``expected_noise`` as :attr:`CalibrationSet.expected_noise`: keyed
    ``"<sensor>.<quantity>"``, each value as written (a number, or a ``(low, high)`` pair
    with ``low <= high``)."""
    found: dict[str, ExpectedNoise] = {}
    for name, obj in sensors.items():
        for quantity, value in obj.get("expected_noise", {}).items():
            if not isinstance(value, list):
                found[f"{name}.{quantity}"] = float(value)
                continue
            low, high = floats(value)
            if not low <= high:
                raise format_error(
                    "expected noise range with low above high",
                    file,
                    ("sensors", name, "expected_noise", quantity),
                    value,
                    "[low, high] with 0 < low <= high, or one number v > 0 (v/3 .. 3 v)",
                )
            found[f"{name}.{quantity}"] = (low, high)
    return found


def _readings(
    items: list[dict], sensors: dict[str, SensorSpec], ctx: ReadContext
) -> tuple[Reading, ...]:
    readings = []
    for i, obj in enumerate(items):
        spec = sensors[obj["sensor"]]
        read = SENSOR_FORMATS[spec.type].read_reading
        readings.append(read(obj, ("measurements", i), spec, ctx))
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
        raise format_error("a measurement must be an object", file, parts, obj, "a JSON object")
    check_values(obj, file)
    sensors, grid_ids = _lookups(cs)
    if "sensor" not in obj:
        raise format_error("missing field", file, (*parts, "sensor"), None, "the sensor's name")
    _check_reading_keys(obj, parts, sensors, file)
    ctx = ReadContext(file, cs.base_dir, cs.robot.joint_names, grid_ids)
    spec = cs.sensors[obj["sensor"]]
    return SENSOR_FORMATS[spec.type].read_reading(obj, parts, spec, ctx)


_LOOKUPS: dict[int, tuple[CalibrationSet, dict, frozenset]] = {}


def _lookups(cs: CalibrationSet) -> tuple[dict, frozenset]:
    """The set's sensor types and grid ids, built once per set (a stream asks per line)."""
    found = _LOOKUPS.get(id(cs))
    if found is None or found[0] is not cs:
        if len(_LOOKUPS) > 64:
            _LOOKUPS.clear()
        sensors = {name: {"type": spec.type} for name, spec in cs.sensors.items()}
        found = _LOOKUPS[id(cs)] = (cs, sensors, frozenset(p.id for p in cs.grid))
    return found[1], found[2]


def reading_to_dict(reading: Reading, context: WriteContext | None = None) -> dict[str, Any]:
    """A reading as the set format's measurement object (paths as they are, unless
    ``context`` says where the set goes).

    Raises:
        SetFormatError: a record of no sensor type of the format.
    """
    return format_of_reading(reading).write_reading(reading, context or WriteContext())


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
            raise format_error(
                f"grid point {reading.point!r} is behind camera {reading.sensor!r} under truth "
                f"(depth {depth:.6g} m in the camera frame)",
                file,
                ("measurements", i, "point"),
                reading.point,
                "a point in front of the camera (z > 0 in the camera frame)",
                cls=CheiralityError,
            )


def _build_set(doc: dict, ctx: ReadContext) -> CalibrationSet:
    robot = _robot(doc["robot"], ctx.file)
    ctx = ReadContext(ctx.file, ctx.base_dir, robot.joint_names)
    grid = _grid(doc["grid"], ctx)
    sensors = {
        name: SENSOR_FORMATS[obj["type"]].read_spec(obj, ("sensors", name), ctx)
        for name, obj in doc["sensors"].items()
    }
    expected_noise = _expected_noise(doc["sensors"], ctx.file)
    ctx = ReadContext(ctx.file, ctx.base_dir, robot.joint_names, frozenset(p.id for p in grid))
    measurements = _readings(doc["measurements"], sensors, ctx)
    truth = None
    if "truth" in doc:
        truth = pose_record(
            doc["truth"]["T_planned_actual"], ("truth", "T_planned_actual"), ctx.file
        )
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
        expected_noise=expected_noise,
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
    check_header(doc, file, SET_FORMAT, versions=SET_VERSIONS)
    check_values(doc, file)
    check_document(SET_FORMAT, doc, file)
    _check_set_structure(doc, file)
    return _build_set(doc, ReadContext(file, Path(base_dir)))


def read_calibration_set(path: str | Path) -> CalibrationSet:
    """Read and validate a calibration set file; the file is never modified.

    ``base_dir`` of the result is the file's folder and ``source`` the path.
    Raises the errors of :func:`calibration_set_from_dict`, naming the file.
    """
    path = Path(path)
    return calibration_set_from_dict(load_json(path), file=path, base_dir=path.parent)


def portable_urdf(urdf: Path, folder: Path) -> str:
    """How a set written into ``folder`` names a URDF the user gave (``--urdf``), so that
    the set stands on its own (it reads back without ``--allow-external-files``): the
    file's name in the package's models/, its path inside ``folder``, or else a copy of
    it written into ``folder`` under its own name.

    Raises:
        OutputError: another file of that name is already in ``folder``.
    """
    check_size(Path(urdf), "urdf", field="--urdf")  # a missing or odd file: one line
    urdf, folder = Path(urdf).resolve(), Path(folder).resolve()
    if urdf.is_relative_to(models_dir().resolve()):
        name = urdf.relative_to(models_dir().resolve()).as_posix()
        if not (folder / name).exists():
            return name
    if urdf.is_relative_to(folder):
        return urdf.relative_to(folder).as_posix()
    copy = folder / urdf.name
    content = urdf.read_bytes()
    if copy.exists() and copy.read_bytes() != content:
        raise OutputError(
            "another file of the URDF's name is next to the set",
            path="--urdf",
            value=str(copy),
            expected="a new output folder, or --urdf with that file",
        )
    write_bytes_atomic(content, copy)
    return urdf.name


def relocated_path(written: str, target: Path, new_base: Path, fallback: Path | None = None) -> str:
    """How to write a relative path in a file in ``new_base`` so it resolves to ``target``.

    The string is kept when it already resolves to the same file from ``new_base``
    (or, failing that, from ``fallback``: the package models/ folder for URDFs), and
    when it names a packaged robot (``robot:<name>``).
    """
    if Path(written).is_absolute() or written.startswith(ROBOT_SCHEME):
        return written
    if fallback is not None and target.resolve().is_relative_to(fallback.resolve()):
        # One of the package's files: its name there, unless the new folder has its own.
        name = target.resolve().relative_to(fallback.resolve()).as_posix()
        if not (new_base / name).exists():
            return name
    candidate = new_base / written
    if fallback is not None and not candidate.is_file():
        candidate = fallback / written
    if same_file(candidate, target):
        return written
    try:
        return Path(os.path.relpath(target.resolve(), new_base.resolve())).as_posix()
    except ValueError:  # another drive (Windows): no relative path exists
        return str(target.resolve())


def _grid_point_to_dict(point: GridPoint) -> dict[str, Any]:
    obj: dict[str, Any] = {"id": point.id, "position": list(floats(point.position))}
    if point.orientation_wxyz is not None:
        obj["orientation_wxyz"] = list(floats(point.orientation_wxyz))
    if point.sigma != 0.0:
        obj["sigma"] = float(point.sigma)
    return obj


def _sensor_to_dict(spec: SensorSpec, expected: dict[str, Any] | None = None) -> dict[str, Any]:
    obj = format_of_spec(spec).write_spec(spec)
    if getattr(spec, "registration_sigma_position", None) is not None:
        obj["registration"] = {
            "sigma_position": float(spec.registration_sigma_position),
            "sigma_rotation": float(spec.registration_sigma_rotation),
        }
    if expected:
        obj["expected_noise"] = expected
    return obj


def _expected_noise_by_sensor(cs: CalibrationSet) -> dict[str, dict[str, Any]]:
    """:attr:`CalibrationSet.expected_noise` as each sensor's ``expected_noise`` object,
    the values as they were given (a number stays a number, a pair a pair).

    Raises:
        SetFormatError: a key that is no ``"<sensor>.<quantity>"`` of the set's sensors
            (it could not be written anywhere).
    """
    where = {
        f"{name}.{quantity}": (name, quantity)
        for name, spec in cs.sensors.items()
        for quantity in NOISE_QUANTITIES.get(spec.type, ())
    }
    by_sensor: dict[str, dict[str, Any]] = {}
    for key, value in cs.expected_noise.items():
        if key not in where:
            raise SetFormatError(
                "an expected noise for no sensor quantity of the set",
                path="expected_noise",
                value=key,
                expected=f"one of {sorted(where)}",
            )
        name, quantity = where[key]
        written = list(floats(value)) if isinstance(value, tuple | list) else float(value)
        by_sensor.setdefault(name, {})[quantity] = written
    return by_sensor


def _write_context(cs: CalibrationSet, base_dir: str | Path | None) -> WriteContext:
    if base_dir is None:
        return WriteContext()
    folder = Path(base_dir)
    return WriteContext(
        cs.image_path, lambda written, target: relocated_path(written, target, folder)
    )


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
        urdf = relocated_path(urdf, cs.urdf_path(), Path(base_dir), models_dir())
    expected = _expected_noise_by_sensor(cs)
    doc: dict[str, Any] = {
        "format": SET_FORMAT,
        "version": cs.version,
        "name": cs.name,
        "description": cs.description,
        "robot": _robot_to_dict(cs.robot, urdf),
        "grid": [_grid_point_to_dict(point) for point in cs.grid],
        "sensors": {
            name: _sensor_to_dict(spec, expected.get(name)) for name, spec in cs.sensors.items()
        },
        "measurements": [reading_to_dict(r, _write_context(cs, base_dir)) for r in cs.measurements],
    }
    if cs.truth is not None:
        doc["truth"] = {"T_planned_actual": pose_to_dict(cs.truth)}
    return doc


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
    refuse_overwrite(path, [cs.source], "the file the set was read from")
    make_folder(path.parent)  # relative paths through it must resolve
    doc = calibration_set_to_dict(cs, base_dir=path.parent)
    # The format is checked here; where its paths lead is for whoever reads it to allow.
    with using_file_policy(replace(file_policy(), allow_external=True)):
        calibration_set_from_dict(doc, file=path, base_dir=path.parent)
    write_json_atomic(doc, path)
