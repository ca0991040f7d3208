"""Read, validate and write calibration results (format versions 1 and 2).

A result is what ``fusion calibrate`` writes: the estimate ``T_planned_actual``, its
covariance, the iterates and residual statistics. Version 2 adds ``robot`` (URDF, tip
frame, joint names: the robot the estimate was computed for, so that ``fusion replan``
replans with that robot); version 1 files are read as before and have no robot.
The rules beyond the JSON Schema: ``orientation_wxyz`` is unit, ``rpy_zyx`` agrees with
it to :data:`RPY_AGREEMENT`, the covariance is symmetric to :data:`SYMMETRY_TOLERANCE`.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from fusion.data import models_dir
from fusion.files import load_json, refuse_overwrite, write_json_atomic
from fusion.format.calibration_set import relocated_path
from fusion.format.records import (
    CalibrationResult,
    HistoryEntry,
    PoseRecord,
    RobotSpec,
    SensorResiduals,
    UnknownRecord,
    Vector,
)
from fusion.format.schema import (
    RESULT_FORMAT,
    check_document,
    check_header,
    check_values,
    finite_number,
    floats,
    format_error,
    pose_to_dict,
    unit_quaternion,
)
from fusion.geometry import (
    rot_from_quaternion_wxyz,
    rot_from_rpy_zyx,
    rotation_angle,
    rpy_zyx_from_rot,
)

__all__ = [
    "RESULT_VERSION",
    "calibration_result_from_dict",
    "calibration_result_to_dict",
    "read_calibration_result",
    "write_calibration_result",
]

#: The version written; :data:`RESULT_VERSIONS` are read.
RESULT_VERSION = 2
RESULT_VERSIONS = (1, 2)
RPY_AGREEMENT = 1e-9
"""[rad] Largest angle between a result's ``orientation_wxyz`` and its ``rpy_zyx``."""
SYMMETRY_TOLERANCE = 1e-9
"""Largest ``|C_ij - C_ji|`` of a result covariance, relative to its largest entry."""


def _result_pose(
    obj: dict, file: str | Path | None, parts: tuple = ("T_planned_actual",)
) -> PoseRecord:
    """A result's pose (``T_planned_actual``); its rpy_zyx must agree with orientation_wxyz."""
    for key, size in (("position", 3), ("orientation_wxyz", 4), ("rpy_zyx", 3)):
        if key not in obj:
            raise format_error(
                "missing required key",
                file,
                (*parts, key),
                expected='a pose {"position", "orientation_wxyz", "rpy_zyx"}',
                show_value=False,
            )
        value = obj[key]
        numbers = isinstance(value, list) and all(finite_number(v) for v in value)
        if not (numbers and len(value) == size):
            raise format_error(
                "wrong type" if not isinstance(value, list) else f"wrong length ({len(value)})",
                file,
                (*parts, key),
                value,
                f"{size} numbers",
            )
    q = unit_quaternion(obj["orientation_wxyz"], (*parts, "orientation_wxyz"), file)
    R = rot_from_quaternion_wxyz(q)
    angle = rotation_angle(R, rot_from_rpy_zyx(obj["rpy_zyx"]))
    if not angle <= RPY_AGREEMENT:
        rpy = [float(f"{a:.12g}") for a in rpy_zyx_from_rot(R)]
        raise format_error(
            f"rpy_zyx and orientation_wxyz differ by {angle:.3g} rad",
            file,
            (*parts, "rpy_zyx"),
            obj["rpy_zyx"],
            f"the rotation of orientation_wxyz to {RPY_AGREEMENT:g} rad, i.e. rpy_zyx {rpy}",
        )
    return PoseRecord(floats(obj["position"]), q)


def _covariance(rows: list[list[float]], file: str | Path | None) -> tuple[Vector, ...]:
    """The 6x6 covariance over ``[omega, v]``, checked symmetric."""
    C = tuple(floats(row) for row in rows)
    scale = max(abs(c) for row in C for c in row)
    for i in range(6):
        for j in range(i + 1, 6):
            if abs(C[i][j] - C[j][i]) > SYMMETRY_TOLERANCE * scale:
                raise format_error(
                    "covariance is not symmetric",
                    file,
                    ("covariance", i, j),
                    C[i][j],
                    f"covariance[{j}][{i}] = {C[j][i]!r}",
                )
    return C


def calibration_result_from_dict(
    doc: Any, *, file: str | Path | None = None, base_dir: str | Path | None = None
) -> CalibrationResult:
    """Validate a parsed calibration-result document and build the :class:`CalibrationResult`.

    Version 1 (no ``robot``) and version 2 documents are read; ``base_dir`` (the file's
    folder by default) is where a relative ``robot.urdf`` resolves.

    Raises:
        SetFormatError: the document does not follow the format (first problem found).
    """
    check_header(doc, file, RESULT_FORMAT, versions=RESULT_VERSIONS)
    check_values(doc, file)
    check_document(RESULT_FORMAT, doc, file)
    robot = _robot(doc, file)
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
            HistoryEntry(floats(h["position"]), floats(h["rpy_zyx"])) for h in doc["history"]
        ),
        residuals={
            k: SensorResiduals(v["n"], float(v["rms"])) for k, v in doc["residuals"].items()
        },
        outliers=tuple(doc["outliers"]),
        elapsed_s=float(doc["elapsed_s"]),
        error_vs_truth=None
        if error is None
        else (float(error["position"]), float(error["rotation"])),
        robot=robot,
        unknowns=tuple(
            _unknown(u, ("unknowns", i), file) for i, u in enumerate(doc.get("unknowns", []))
        ),
        noise={k: dict(v) for k, v in doc.get("noise", {}).items()},
        fit={k: dict(v) for k, v in doc.get("fit", {}).items()},
        identifiability=doc.get("identifiability"),
        adequacy={k: dict(v) for k, v in doc.get("adequacy", {}).items()},
        verdict=doc.get("verdict"),
        base_dir=Path(base_dir) if base_dir is not None else _folder(file),
    )


def _unknown(obj: dict, parts: tuple, file: str | Path | None) -> UnknownRecord:
    """One estimated unknown: a pose value checked as ``T_planned_actual`` is, a point's
    three numbers; sigmas one per tangent axis."""
    size = {"pose": 6, "point": 3}.get(obj["kind"], len(obj["value"]))
    if len(obj["sigma"]) != size:
        raise format_error(
            f"wrong number of sigmas ({len(obj['sigma'])})",
            file,
            (*parts, "sigma"),
            obj["sigma"],
            f"{size} numbers for a {obj['kind']} (one per axis)",
        )
    value = obj["value"]
    if obj["kind"] == "pose":
        if not isinstance(value, dict):
            raise format_error(
                "a pose unknown's value is not a pose",
                file,
                (*parts, "value"),
                value,
                'a pose {"position", "orientation_wxyz", "rpy_zyx"}',
            )
        record = _result_pose(value, file, (*parts, "value"))
    else:
        numbers = isinstance(value, list) and all(finite_number(v) for v in value)
        if not (numbers and len(value) == size):
            raise format_error(
                f"a {obj['kind']} unknown's value is not {size} numbers",
                file,
                (*parts, "value"),
                value,
                "3 numbers [x, y, z] (m)" if obj["kind"] == "point" else "one number per axis",
            )
        record = floats(value)
    axes = tuple(obj.get("axes", ()))
    return UnknownRecord(
        obj["name"], obj["kind"], record, floats(obj["sigma"]), axes, obj.get("frame", "")
    )


def _unknown_to_dict(unknown: UnknownRecord) -> dict[str, Any]:
    if isinstance(unknown.value, PoseRecord):
        value: Any = pose_to_dict(unknown.value, rpy=True)
    else:
        value = list(floats(unknown.value))
    doc = {
        "name": unknown.name,
        "kind": unknown.kind,
        "value": value,
        "sigma": list(floats(unknown.sigma)),
    }
    if unknown.axes:
        doc["axes"] = list(unknown.axes)
    if unknown.frame:
        doc["frame"] = unknown.frame
    return doc


def _folder(file: str | Path | None) -> Path:
    return Path(file).parent if file is not None else Path(".")


#: The keys version 2 added.
VERSION_2_KEYS = ("robot", "unknowns", "noise", "fit", "identifiability", "adequacy", "verdict")


def _robot(doc: dict, file: str | Path | None) -> RobotSpec | None:
    """``robot``: required from version 2 on, unknown to version 1 (as every key it added)."""
    if doc["version"] == 1:
        for key in VERSION_2_KEYS:
            if key in doc:
                raise format_error(
                    "unknown key in a version 1 result",
                    file,
                    (key,),
                    key,
                    f'version 2 for a result with "{key}" (or no "{key}" key)',
                )
        return None
    if "robot" not in doc:
        raise format_error(
            "missing required key",
            file,
            ("robot",),
            expected='the robot the result was computed for: {"urdf", "tip_frame", "joint_names"}',
            show_value=False,
        )
    obj = doc["robot"]
    return RobotSpec(obj["urdf"], obj["tip_frame"], tuple(obj["joint_names"]))


def read_calibration_result(path: str | Path) -> CalibrationResult:
    """Read and validate a calibration result file; the file is never modified."""
    path = Path(path)
    return calibration_result_from_dict(load_json(path), file=path, base_dir=path.parent)


def calibration_result_to_dict(
    result: CalibrationResult, *, base_dir: str | Path | None = None
) -> dict[str, Any]:
    """The calibration-result document; ``T_planned_actual`` gets position, quaternion and rpy.

    A result with a robot is written as version 2; one without (read from a version 1
    file) as version 1, unchanged. ``base_dir``: the folder the file will be written to,
    for which a relative ``robot.urdf`` is rewritten (None keeps it as written).
    """
    T = result.T_planned_actual
    doc: dict[str, Any] = {
        "format": RESULT_FORMAT,
        "version": 1 if result.robot is None else RESULT_VERSION,
        "set": result.set,
        "estimator": result.estimator,
        "sensors": list(result.sensors),
        "T_planned_actual": pose_to_dict(T, rpy=True),
        "covariance": [list(floats(row)) for row in result.covariance],
        "converged": bool(result.converged),
        "iterations": int(result.iterations),
        "history": [
            {"position": list(floats(h.position)), "rpy_zyx": list(floats(h.rpy_zyx))}
            for h in result.history
        ],
        "residuals": {k: {"n": int(r.n), "rms": float(r.rms)} for k, r in result.residuals.items()},
        "outliers": [int(i) for i in result.outliers],
        "elapsed_s": float(result.elapsed_s),
    }
    if result.error_vs_truth is not None:
        position, rotation = result.error_vs_truth
        doc["error_vs_truth"] = {"position": float(position), "rotation": float(rotation)}
    if result.unknowns:
        doc["unknowns"] = [_unknown_to_dict(u) for u in result.unknowns]
    if result.noise:
        doc["noise"] = {k: dict(v) for k, v in result.noise.items()}
    if result.fit:
        doc["fit"] = {k: dict(v) for k, v in result.fit.items()}
    if result.identifiability is not None:
        doc["identifiability"] = result.identifiability
    if result.adequacy:
        doc["adequacy"] = {k: dict(v) for k, v in result.adequacy.items()}
    if result.verdict is not None:
        doc["verdict"] = dict(result.verdict)
    if result.robot is not None:
        urdf = result.robot.urdf
        if base_dir is not None:
            urdf = relocated_path(urdf, result.urdf_path(), Path(base_dir), models_dir())
        doc["robot"] = {
            "urdf": urdf,
            "tip_frame": result.robot.tip_frame,
            "joint_names": list(result.robot.joint_names),
        }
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
    refuse_overwrite(path, input_sets, "an input calibration set")
    doc = calibration_result_to_dict(result, base_dir=path.parent)
    calibration_result_from_dict(doc, file=path)
    write_json_atomic(doc, path)
