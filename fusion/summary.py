"""Short human summaries of calibration sets (what ``fusion validate`` prints)."""

from __future__ import annotations

from collections import Counter

import numpy as np

from fusion.calibration import CalibrationSet
from fusion.geometry import rpy_zyx_from_rot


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
