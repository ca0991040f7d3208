"""Tracker exports as CSV: one row per reading, the shape tracker software and robot
controllers write (``--format tracker-joints``).

Columns are found by their header name, in any order:

- ``time`` (optional, s): kept in the description only;
- one column per joint of the robot's chain, named as the URDF's joints: the recorded
  joint values (angles in ``--angle-unit``, a prismatic joint's travel in
  ``--length-unit``);
- ``x, y, z``: the target's position in the tracker's frame (``--length-unit``);
- ``qw, qx, qy, qz`` (optional, all four): its orientation — the rows are then pose-tracker
  readings, else point-tracker ones;
- sigma columns (optional): ``sigma`` (a point tracker's, length unit), or
  ``sigma_position`` (length) and ``sigma_rotation`` (angle) for a pose tracker: the
  reading's covariance, ``sigma^2`` per axis.

Units are always stated by option, never guessed: a file in mm and degrees gives the same
set as one in m and rad. A joint read outside its URDF limits is refused by the import
(:func:`fusion.tools.imports.csv_set`), naming ``--angle-unit deg`` when the values look
like degrees read as radians.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fusion.errors import SetFormatError
from fusion.files import check_size

LENGTH_UNITS = {"m": 1.0, "mm": 1e-3}
ANGLE_UNITS = {"rad": 1.0, "deg": np.pi / 180}
POSITION = ("x", "y", "z")
ORIENTATION = ("qw", "qx", "qy", "qz")


def read_tracker_csv(
    path: Path,
    joint_names: Sequence[str],
    prismatic: Sequence[bool],
    *,
    length_unit: str,
    angle_unit: str,
) -> tuple[str, list[dict]]:
    """``("point" | "pose", rows)``: each row ``{"joints", "position", "orientation_wxyz",
    "covariance", "time"}`` in SI units (module docstring).

    Raises:
        SetFormatError: a missing column, a cell that is not a finite number (naming the
            file, the row and the column), or a non-unit quaternion.
    """
    length, angle = LENGTH_UNITS[length_unit], ANGLE_UNITS[angle_unit]
    if path.exists():  # a missing one is "cannot read", below
        check_size(path, "table")
    try:
        with path.open(newline="", encoding="utf-8-sig") as handle:  # a BOM (Excel) too
            reader = csv.DictReader(handle)
            table = list(reader)
            header = list(reader.fieldnames or [])
    except (OSError, UnicodeDecodeError) as exc:
        raise SetFormatError(f"cannot read the file ({exc})", file=path, show_value=False) from None
    kind = "pose" if any(c in header for c in ORIENTATION) else "point"
    required = [*joint_names, *POSITION, *(ORIENTATION if kind == "pose" else ())]
    missing = [c for c in required if c not in header]
    if missing:
        raise SetFormatError(
            "missing columns",
            file=path,
            path="header",
            value=missing,
            expected=f"columns {required} (joints named as the URDF's), found {header}",
        )
    if not table:
        raise SetFormatError(
            "no rows", file=path, path="line 2", show_value=False, expected="one row per reading"
        )
    joint_scale = np.where(np.asarray(prismatic, dtype=bool), length, angle)
    rows = []
    for number, row in enumerate(table, start=2):  # line 1 is the header
        cell = _cells(path, number, row)
        reading = {
            "joints": np.array([cell(n) for n in joint_names]) * joint_scale,
            "position": np.array([cell(c) for c in POSITION]) * length,
            "orientation_wxyz": None,
            "covariance": None,
            "time": cell("time") if "time" in row else None,
        }
        if kind == "pose":
            q = np.array([cell(c) for c in ORIENTATION])
            if abs(np.linalg.norm(q) - 1.0) > 1e-6:
                raise SetFormatError(
                    "not a unit quaternion",
                    file=path,
                    path=f"line {number}",
                    value=[float(c) for c in q],
                    expected="qw qx qy qz of norm 1",
                )
            reading["orientation_wxyz"] = q
        reading["covariance"] = _covariance(kind, row, cell, length, angle)
        rows.append(reading)
    return kind, rows


def _cells(path: Path, number: int, row: dict):
    def cell(column: str) -> float:
        text = row.get(column)
        try:
            value = float(text)
        except (TypeError, ValueError):
            value = float("nan")
        if not np.isfinite(value):
            raise SetFormatError(
                "not a finite number",
                file=path,
                path=f"line {number}, column {column}",
                value=text,
                expected="a number",
            )
        return value

    return cell


def _covariance(kind: str, row: dict, cell, length: float, angle: float):
    if kind == "point":
        return None if not row.get("sigma") else (cell("sigma") * length) ** 2 * np.eye(3)
    if not row.get("sigma_position") and not row.get("sigma_rotation"):
        return None
    sigma_r, sigma_p = cell("sigma_rotation") * angle, cell("sigma_position") * length
    return np.diag([sigma_r**2] * 3 + [sigma_p**2] * 3)
