"""``fusion validate``: a set checked as every estimator will use it, and summarised.

The file format (:mod:`fusion.format`) and then the robot (:func:`fusion.sensors.load_robot`:
the URDF loads, the tip frame and joint names exist, every reading's joints lie within the
URDF's limits to the tolerance), so a set that validates is one ``fusion calibrate`` can
start on.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from fusion.format import read_calibration_set
from fusion.format.records import CalibrationSet
from fusion.geometry import rpy_zyx_from_rot
from fusion.sensors import load_robot


def validate_set(path: str | Path) -> str:
    """Read the set at ``path``, load its robot, and return :func:`describe_set` of it.

    Raises:
        SetFormatError, CheiralityError: the file does not follow the format.
        ModelError: the robot cannot be loaded as the set describes it.
        JointReadingError: a reading's joint outside its URDF limits.
    """
    cs = read_calibration_set(path)
    load_robot(cs)
    return describe_set(cs)


def describe_set(cs: CalibrationSet) -> str:
    """A one-screen summary: robot, grid, sensors and how many readings each gave."""
    counts = Counter(reading.sensor for reading in cs.measurements)
    with_orientation = sum(1 for p in cs.grid if p.orientation_wxyz is not None)
    surveyed = sum(1 for p in cs.grid if p.sigma > 0)
    lines = [
        f"{cs.source or cs.name}: ok",
        f"  set      {cs.name}" + (f" - {cs.description}" if cs.description else ""),
        f"  robot    {cs.robot.urdf} (tip {cs.robot.tip_frame}, "
        f"{len(cs.robot.joint_names)} joints: {', '.join(cs.robot.joint_names)})",
        f"  grid     {len(cs.grid)} points, {with_orientation} with orientation, "
        f"{surveyed} with survey sigma",
    ]
    for name, spec in cs.sensors.items():
        lines.append(
            f"  sensor   {name} ({spec.type}): {counts.get(name, 0)} readings{_detail(cs, name)}"
        )
    lines.append(f"  readings {len(cs.measurements)} in all")
    if cs.truth is not None:
        T = cs.truth.pose3()
        p_mm = np.asarray(T.translation()) * 1e3
        rpy = rpy_zyx_from_rot(T.rotation())
        lines.append(
            f"  truth    p = [{p_mm[0]:.1f}, {p_mm[1]:.1f}, {p_mm[2]:.1f}] mm, "
            f"rpy_zyx = [{rpy[0]:.4f}, {rpy[1]:.4f}, {rpy[2]:.4f}] rad"
        )
    return "\n".join(lines)


def _detail(cs: CalibrationSet, sensor: str) -> str:
    spec = cs.sensors[sensor]
    if spec.type != "camera":
        return ""
    images = sum(1 for r in cs.measurements if r.sensor == sensor and getattr(r, "image", None))
    return f" ({images} as images)" if images else ""
