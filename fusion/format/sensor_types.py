"""The set format's table of sensor types: how each is read and written.

A sensor type of the calibration-set format (``docs/calibration-set-format.md``) is one
entry of :data:`SENSOR_FORMATS`: its spec and reading records, the functions that build
them from a ``sensors.<name>`` object and a ``measurements[i]`` object (after the JSON
Schema's ``<type>`` and ``<type>_reading`` definitions passed), the functions that write
them back, and the facts other modules ask of a type (the format version that brought
it, its noise quantities, the field that places it, whether its readings hold joints).
The readers and writers of :mod:`fusion.format.calibration_set` only consult the table, so
an unknown record raises instead of being written as some other type.

Its measurement model is the matching entry of :data:`fusion.sensors.types.MODELS` (one
layer up: a model needs the robot); ``tests/test_sensor_types.py`` keeps both in step.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fusion.errors import SetFormatError
from fusion.files import referenced_file
from fusion.format.records import (
    CameraReading,
    CameraSpec,
    EncoderReading,
    EncoderSpec,
    LaserReading,
    LaserSpec,
    PointTrackerReading,
    PointTrackerSpec,
    PoseTrackerReading,
    PoseTrackerSpec,
    Reading,
    SensorSpec,
    Vector,
)
from fusion.format.schema import (
    Parts,
    floats,
    format_error,
    json_path,
    pose_record,
    pose_to_dict,
)


@dataclass(frozen=True)
class ReadContext:
    """What the checks of one set's sensors and readings need to know about it."""

    file: str | Path | None
    base_dir: Path
    joint_names: tuple[str, ...] = ()
    grid_ids: frozenset[str] = frozenset()


@dataclass(frozen=True)
class WriteContext:
    """Where a set is written: ``image_path(reading)`` finds a reading's image on disk and
    ``relocate(written, target)`` says how the new folder names it (None: as written)."""

    image_path: Callable[[CameraReading], Path] | None = None
    relocate: Callable[[str, Path], str] | None = None


@dataclass(frozen=True)
class SensorFormat:
    """One sensor type of the set format.

    Attributes:
        type: the ``type`` a ``sensors.<name>`` object gives.
        spec: the spec record it reads into; ``reading`` the reading record.
        read_spec: ``(object, JSON path, context) -> spec``, after the schema passed.
        write_spec: ``spec -> object`` (the fields of the type; the set writer adds the
            ``registration`` prior and the ``expected_noise`` every type may have).
        read_reading: ``(object, JSON path, spec, context) -> reading``.
        write_reading: ``(reading, context) -> object``.
        noise_quantities: the spec fields that are noise sigmas (SI units): those
            ``expected_noise`` may give a range for.
        registration_field: the spec's pose field that places the sensor (an unknown
            under ``--unknowns sensors``), or None.
        holds_joints: its readings record the robot's joints (checked against limits).
        tool_target: it sees a target on the tool (``--unknowns target``).
        check_reading: extra structure checks of a raw reading object the schema cannot
            say (``(object, JSON path, file)``), or None.
    """

    type: str
    spec: type
    reading: type
    read_spec: Callable[[dict, Parts, ReadContext], SensorSpec]
    write_spec: Callable[[Any], dict[str, Any]]
    read_reading: Callable[[dict, Parts, Any, ReadContext], Reading]
    write_reading: Callable[[Any, WriteContext], dict[str, Any]]
    noise_quantities: tuple[str, ...]
    registration_field: str | None = None
    holds_joints: bool = False
    tool_target: bool = False
    check_reading: Callable[[dict, Parts, str | Path | None], None] | None = None

    @property
    def since_version(self) -> int:
        """The format version that brought the type (its spec record says)."""
        return self.spec.since_version


# -- fields shared by several types ----------------------------------------------------


def registration_prior(obj: dict) -> dict[str, float]:
    """A sensor's ``registration`` prior as spec fields (none when not stated)."""
    if "registration" not in obj:
        return {}
    prior = obj["registration"]
    return {
        "registration_sigma_position": float(prior["sigma_position"]),
        "registration_sigma_rotation": float(prior["sigma_rotation"]),
    }


def optional_float(obj: dict, key: str) -> float | None:
    return float(obj[key]) if key in obj else None


def _with_optional(obj: dict[str, Any], **values: float | None) -> dict[str, Any]:
    return obj | {key: float(value) for key, value in values.items() if value is not None}


def _check_point(obj: dict, parts: Parts, ctx: ReadContext) -> None:
    if obj["point"] not in ctx.grid_ids:
        known = sorted(ctx.grid_ids)
        shown = f"{known[:10]} and {len(known) - 10} more" if len(known) > 10 else str(known)
        raise format_error(
            "unknown grid point", ctx.file, (*parts, "point"), obj["point"], f"one of {shown}"
        )


def _joints(obj: dict, parts: Parts, ctx: ReadContext) -> Vector:
    joints = obj["joints"]
    if len(joints) != len(ctx.joint_names):
        raise format_error(
            f"wrong number of joint values ({len(joints)})",
            ctx.file,
            (*parts, "joints"),
            joints,
            f"{len(ctx.joint_names)} values [rad] in the order {list(ctx.joint_names)}",
        )
    return floats(joints)


def _covariance(obj: dict, parts: Parts, ctx: ReadContext) -> tuple[Vector, ...] | None:
    """A reading's ``covariance``: symmetric (to 1e-9 relative) and positive definite."""
    if "covariance" not in obj:
        return None
    C = np.array(obj["covariance"], dtype=float)
    where = (*parts, "covariance")
    scale = float(np.abs(C).max())
    if not np.allclose(C, C.T, rtol=0.0, atol=1e-9 * scale):
        i, j = np.unravel_index(int(np.argmax(np.abs(C - C.T))), C.shape)
        raise format_error(
            "covariance is not symmetric",
            ctx.file,
            (*where, int(i), int(j)),
            float(C[i, j]),
            f"covariance[{j}][{i}] = {float(C[j, i])!r}",
        )
    eigenvalues = np.linalg.eigvalsh(0.5 * (C + C.T))
    if not eigenvalues[0] > 0.0:
        raise format_error(
            "covariance is not positive definite",
            ctx.file,
            where,
            [float(f"{e:.6g}") for e in eigenvalues],
            "a covariance with positive eigenvalues",
        )
    return tuple(floats(row) for row in obj["covariance"])


def _tracker_reading_to_dict(reading, measured: dict[str, Any]) -> dict[str, Any]:
    obj: dict[str, Any] = {"sensor": reading.sensor, "joints": list(floats(reading.joints))}
    obj |= measured
    if reading.covariance is not None:
        obj["covariance"] = [list(floats(row)) for row in reading.covariance]
    return obj


# -- encoders ------------------------------------------------------------------------------


def _encoders(obj: dict, parts: Parts, ctx: ReadContext) -> EncoderSpec:
    sigma = obj["sigma"]
    if not isinstance(sigma, list):
        return EncoderSpec(float(sigma))
    dof = len(ctx.joint_names)
    if len(sigma) != dof:
        raise format_error(
            f"wrong number of encoder sigmas ({len(sigma)})",
            ctx.file,
            (*parts, "sigma"),
            sigma,
            f"one number, or {dof} numbers (one per robot.joint_names)",
        )
    return EncoderSpec(floats(sigma))


def _encoders_to_dict(spec: EncoderSpec) -> dict[str, Any]:
    sigma = spec.sigma
    return {
        "type": "encoders",
        "sigma": list(floats(sigma)) if isinstance(sigma, tuple) else float(sigma),
    }


def _encoder_reading(obj: dict, parts: Parts, spec: EncoderSpec, ctx: ReadContext):
    _check_point(obj, parts, ctx)
    return EncoderReading(obj["sensor"], obj["point"], _joints(obj, parts, ctx))


def _encoder_reading_to_dict(reading: EncoderReading, ctx: WriteContext) -> dict[str, Any]:
    return {
        "sensor": reading.sensor,
        "point": reading.point,
        "joints": list(floats(reading.joints)),
    }


# -- camera --------------------------------------------------------------------------------


def _camera(obj: dict, parts: Parts, ctx: ReadContext) -> CameraSpec:
    intrinsics, target = obj["intrinsics"], obj["target"]
    width, height = obj["image_size"]
    return CameraSpec(
        T_actual_camera=pose_record(obj["T_actual_camera"], (*parts, "T_actual_camera"), ctx.file),
        fx=float(intrinsics["fx"]),
        fy=float(intrinsics["fy"]),
        cx=float(intrinsics["cx"]),
        cy=float(intrinsics["cy"]),
        image_size=(int(width), int(height)),
        area_ref=float(target["area_ref"]),
        depth_ref=float(target["depth_ref"]),
        sigma_pixel=float(obj["sigma_pixel"]),
        sigma_area=float(obj["sigma_area"]),
        distortion=floats(obj.get("distortion", (0.0,) * 5)),
        **registration_prior(obj),
    )


def _camera_to_dict(spec: CameraSpec) -> dict[str, Any]:
    return {
        "type": "camera",
        "T_actual_camera": pose_to_dict(spec.T_actual_camera),
        "intrinsics": {
            "fx": float(spec.fx),
            "fy": float(spec.fy),
            "cx": float(spec.cx),
            "cy": float(spec.cy),
        },
        "distortion": list(floats(spec.distortion)),
        "image_size": [int(n) for n in spec.image_size],
        "target": {"area_ref": float(spec.area_ref), "depth_ref": float(spec.depth_ref)},
        "sigma_pixel": float(spec.sigma_pixel),
        "sigma_area": float(spec.sigma_area),
    }


def _check_camera_keys(reading: dict, parts: Parts, file: str | Path | None) -> None:
    """A camera reading has ``pixel`` + ``area``, or ``image``, never both."""
    given = [k for k in ("pixel", "area", "image") if k in reading]
    expected = 'either "pixel" + "area" or "image"'
    if "image" in reading and len(given) > 1:
        raise format_error("both an image and pixel/area given", file, parts, given, expected)
    if "image" not in reading and len(given) < 2:
        if given:
            missing = "area" if given == ["pixel"] else "pixel"
            raise format_error(
                f"{given[0]} without {missing}",
                file,
                (*parts, missing),
                None,
                expected,
                show_value=False,
            )
        raise format_error(
            "camera reading has no observation", file, parts, list(reading), expected
        )


def _camera_reading(obj: dict, parts: Parts, spec: CameraSpec, ctx: ReadContext):
    _check_point(obj, parts, ctx)
    if "image" in obj:
        image = obj["image"]
        field = json_path((*parts, "image"))
        if not referenced_file(ctx.base_dir, image, "image", file=ctx.file, field=field).is_file():
            raise format_error(
                "image file not found",
                ctx.file,
                (*parts, "image"),
                image,
                f"an image file relative to the set's folder ({ctx.base_dir / image})",
            )
        return CameraReading(obj["sensor"], obj["point"], image=image)
    u, v = floats(obj["pixel"])
    width, height = spec.image_size
    if not (-0.5 <= u <= width - 0.5 and -0.5 <= v <= height - 0.5):
        raise format_error(
            "pixel outside the image",
            ctx.file,
            (*parts, "pixel"),
            obj["pixel"],
            f"u in [-0.5, {width - 0.5}] and v in [-0.5, {height - 0.5}] "
            f"(image_size [{width}, {height}] of sensor {obj['sensor']!r})",
        )
    return CameraReading(obj["sensor"], obj["point"], pixel=(u, v), area=float(obj["area"]))


def _camera_reading_to_dict(reading: CameraReading, ctx: WriteContext) -> dict[str, Any]:
    obj: dict[str, Any] = {"sensor": reading.sensor, "point": reading.point}
    if reading.pixel is not None:
        obj["pixel"] = list(floats(reading.pixel))
    if reading.area is not None:
        obj["area"] = float(reading.area)
    if reading.image is not None:
        image = reading.image
        if ctx.relocate is not None and ctx.image_path is not None:
            image = ctx.relocate(image, ctx.image_path(reading))
        obj["image"] = image
    return obj


# -- laser ---------------------------------------------------------------------------------


def _laser(obj: dict, parts: Parts, ctx: ReadContext) -> LaserSpec:
    T_planned_laser = pose_record(obj["T_planned_laser"], (*parts, "T_planned_laser"), ctx.file)
    return LaserSpec(T_planned_laser, float(obj["sigma"]), **registration_prior(obj))


def _laser_to_dict(spec: LaserSpec) -> dict[str, Any]:
    return {
        "type": "laser",
        "T_planned_laser": pose_to_dict(spec.T_planned_laser),
        "sigma": float(spec.sigma),
    }


def _laser_reading(obj: dict, parts: Parts, spec: LaserSpec, ctx: ReadContext) -> LaserReading:
    return LaserReading(obj["sensor"], floats(obj["reflector"]), floats(obj["position"]))


def _laser_reading_to_dict(reading: LaserReading, ctx: WriteContext) -> dict[str, Any]:
    return {
        "sensor": reading.sensor,
        "reflector": list(floats(reading.reflector)),
        "position": list(floats(reading.position)),
    }


# -- point tracker -------------------------------------------------------------------------


def _point_tracker(obj: dict, parts: Parts, ctx: ReadContext) -> PointTrackerSpec:
    target = obj.get("target", {})
    return PointTrackerSpec(
        T_planned_tracker=pose_record(
            obj["T_planned_tracker"], (*parts, "T_planned_tracker"), ctx.file
        ),
        sigma=optional_float(obj, "sigma"),
        target=floats(target.get("position", (0.0, 0.0, 0.0))),
        target_sigma=optional_float(target, "sigma"),
        **registration_prior(obj),
    )


def _point_tracker_to_dict(spec: PointTrackerSpec) -> dict[str, Any]:
    target = _with_optional({"position": list(floats(spec.target))}, sigma=spec.target_sigma)
    obj = {"type": spec.type, "T_planned_tracker": pose_to_dict(spec.T_planned_tracker)}
    return _with_optional(obj, sigma=spec.sigma) | {"target": target}


def _point_tracker_reading(obj: dict, parts: Parts, spec: PointTrackerSpec, ctx: ReadContext):
    return PointTrackerReading(
        obj["sensor"],
        _joints(obj, parts, ctx),
        floats(obj["position"]),
        _covariance(obj, parts, ctx),
    )


def _point_tracker_reading_to_dict(reading: PointTrackerReading, ctx: WriteContext):
    return _tracker_reading_to_dict(reading, {"position": list(floats(reading.position))})


# -- pose tracker --------------------------------------------------------------------------


def _pose_tracker(obj: dict, parts: Parts, ctx: ReadContext) -> PoseTrackerSpec:
    if ("sigma_position" in obj) != ("sigma_rotation" in obj):
        missing = "sigma_rotation" if "sigma_position" in obj else "sigma_position"
        raise format_error(
            "a pose tracker states both of its sigmas or neither",
            ctx.file,
            (*parts, missing),
            expected="sigma_position and sigma_rotation, or neither (estimated from the residuals)",
            show_value=False,
        )
    target = obj.get("target", {})
    T_tip_target = (
        pose_record(target["T_tip_target"], (*parts, "target", "T_tip_target"), ctx.file)
        if "T_tip_target" in target
        else PoseTrackerSpec.__dataclass_fields__["T_tip_target"].default
    )
    return PoseTrackerSpec(
        T_planned_tracker=pose_record(
            obj["T_planned_tracker"], (*parts, "T_planned_tracker"), ctx.file
        ),
        sigma_position=optional_float(obj, "sigma_position"),
        sigma_rotation=optional_float(obj, "sigma_rotation"),
        T_tip_target=T_tip_target,
        target_sigma_position=optional_float(target, "sigma_position"),
        target_sigma_rotation=optional_float(target, "sigma_rotation"),
        **registration_prior(obj),
    )


def _pose_tracker_to_dict(spec: PoseTrackerSpec) -> dict[str, Any]:
    target = _with_optional(
        {"T_tip_target": pose_to_dict(spec.T_tip_target)},
        sigma_position=spec.target_sigma_position,
        sigma_rotation=spec.target_sigma_rotation,
    )
    obj = {"type": spec.type, "T_planned_tracker": pose_to_dict(spec.T_planned_tracker)}
    return _with_optional(
        obj, sigma_position=spec.sigma_position, sigma_rotation=spec.sigma_rotation
    ) | {"target": target}


def _pose_tracker_reading(obj: dict, parts: Parts, spec: PoseTrackerSpec, ctx: ReadContext):
    return PoseTrackerReading(
        obj["sensor"],
        _joints(obj, parts, ctx),
        pose_record(obj["pose"], (*parts, "pose"), ctx.file),
        _covariance(obj, parts, ctx),
    )


def _pose_tracker_reading_to_dict(reading: PoseTrackerReading, ctx: WriteContext):
    return _tracker_reading_to_dict(reading, {"pose": pose_to_dict(reading.pose)})


# -- the table -----------------------------------------------------------------------------

#: Every sensor type of the set format, by its ``type`` (module docstring).
SENSOR_FORMATS: dict[str, SensorFormat] = {
    entry.type: entry
    for entry in (
        SensorFormat(
            "encoders", EncoderSpec, EncoderReading, _encoders, _encoders_to_dict,
            _encoder_reading, _encoder_reading_to_dict,
            noise_quantities=("sigma",), holds_joints=True,
        ),
        SensorFormat(
            "camera", CameraSpec, CameraReading, _camera, _camera_to_dict, _camera_reading,
            _camera_reading_to_dict, noise_quantities=("sigma_pixel",),
            registration_field="T_actual_camera", check_reading=_check_camera_keys,
        ),
        SensorFormat(
            "laser", LaserSpec, LaserReading, _laser, _laser_to_dict, _laser_reading,
            _laser_reading_to_dict, noise_quantities=("sigma",),
            registration_field="T_planned_laser",
        ),
        SensorFormat(
            "point-tracker", PointTrackerSpec, PointTrackerReading, _point_tracker,
            _point_tracker_to_dict, _point_tracker_reading, _point_tracker_reading_to_dict,
            noise_quantities=("sigma",),
            registration_field="T_planned_tracker", holds_joints=True, tool_target=True,
        ),
        SensorFormat(
            "pose-tracker", PoseTrackerSpec, PoseTrackerReading, _pose_tracker,
            _pose_tracker_to_dict, _pose_tracker_reading, _pose_tracker_reading_to_dict,
            noise_quantities=("sigma_position", "sigma_rotation"),
            registration_field="T_planned_tracker", holds_joints=True, tool_target=True,
        ),
    )
}  # fmt: skip

#: The sensor types a set may hold, in the format's order.
SENSOR_TYPES = tuple(SENSOR_FORMATS)
#: The types that see a target on the tool (format version 2).
TRACKER_TYPES = tuple(t for t, entry in SENSOR_FORMATS.items() if entry.tool_target)
#: Each type's noise quantities (:attr:`SensorFormat.noise_quantities`).
NOISE_QUANTITIES = {t: entry.noise_quantities for t, entry in SENSOR_FORMATS.items()}
#: The field that places each sensor that can be registered (``--unknowns sensors``);
#: ``registration_sigma_*`` (format version 2) is the 1-sigma of that statement [m, rad].
REGISTRATION_FIELDS = {
    t: entry.registration_field
    for t, entry in SENSOR_FORMATS.items()
    if entry.registration_field is not None
}
_BY_SPEC = {entry.spec: entry for entry in SENSOR_FORMATS.values()}
_BY_READING = {entry.reading: entry for entry in SENSOR_FORMATS.values()}


def format_of_spec(spec: Any) -> SensorFormat:
    """The table entry of a sensor spec record.

    Raises:
        SetFormatError: the record is of no sensor type of the format.
    """
    return _entry(_BY_SPEC, spec, "sensors")


def format_of_reading(reading: Any) -> SensorFormat:
    """The table entry of a reading record.

    Raises:
        SetFormatError: the record is of no sensor type of the format.
    """
    return _entry(_BY_READING, reading, "measurements")


def _entry(table: dict[type, SensorFormat], record: Any, path: str) -> SensorFormat:
    entry = table.get(type(record))
    if entry is None:
        raise SetFormatError(
            "a record of no sensor type of the set format",
            path=path,
            value=type(record).__name__,
            expected=f"a record of one of {list(SENSOR_TYPES)}",
        )
    return entry


def holds_joints(reading: Any) -> bool:
    """Whether a reading records the robot's joints (:attr:`SensorFormat.holds_joints`)."""
    return format_of_reading(reading).holds_joints
