"""``fusion export``: a calibration result written back into the robot's own description.

- ``urdf``: the input URDF with the calibration folded in, so that a robot stack
  (robot_state_publisher, MoveIt, Pinocchio) uses it without knowing of us:
  the base error as a new root link ``<planned>`` with a fixed joint to the old root at
  ``T_planned_actual``; each joint's origin correction and encoder offset folded into
  that joint's ``<origin>`` (``origin Exp(delta) Exp(axis offset)``; ``<calibration>``
  tags are ignored by robot_state_publisher, so they are not used); each tracker's
  estimated target as a fixed frame ``<sensor>_target`` on the tip frame; each estimated
  sensor registration (``--unknowns sensors``) as a fixed frame ``<sensor>`` on the
  planned link (lasers, trackers) or on the robot's root link (a camera on the base).
- ``tf-yaml``: the static transforms (parent, child, translation, quaternion ``x y z w``
  as tf2 writes them) of the base, the targets and the sensors, for a stack that keeps
  its URDF. Static transforms cannot hold joint corrections (they act between moving
  links), so a result with ``joint-offsets`` or ``joint-origins`` is refused
  (:class:`~fusion.errors.UsageError`, pointing at ``urdf``) before anything is written,
  rather than exported without them.

Round trip: FK of the exported URDF at the recorded joints equals the calibrated model's
prediction (tested to 1e-9).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import gtsam
import numpy as np
import yaml

from fusion.data import robot_urdf
from fusion.errors import ModelError, UsageError
from fusion.files import refuse_existing, write_text_atomic
from fusion.format import read_calibration_result
from fusion.format.records import CalibrationResult, PoseRecord, UnknownRecord
from fusion.format.schema import json_path
from fusion.geometry import quaternion_wxyz_from_rot, rpy_zyx_from_rot
from fusion.tools.options import ExportOptions

#: The name of the new root link: the planned frame.
PLANNED_LINK = "planned"


def export_urdf(result: CalibrationResult, urdf: Path, *, planned_link: str = PLANNED_LINK) -> str:
    """The URDF text of ``urdf`` with ``result`` folded in (module docstring).

    Raises:
        ModelError: the URDF cannot be parsed, or lacks a joint or the tip frame the result
            names.
        UsageError: the result names no robot (format version 1).
    """
    tree = _parse(urdf)
    robot = tree.getroot()
    if result.robot is None:
        raise UsageError(
            "the result does not name its robot (format version 1)",
            path="robot",
            show_value=False,
            expected="a version 2 result",
        )
    joints = {j.get("name"): j for j in robot.findall("joint")}
    unknowns = {u.name: u for u in result.unknowns}
    _fold_joint_corrections(joints, unknowns, result.robot.joint_names, urdf)
    old_root = root_link(urdf)
    _add_root(robot, planned_link, result.T_planned_actual.pose3(), urdf)
    taken = {link.get("name") for link in robot.findall("link")}
    for parent, child, T in _fixed_frames(result, old_root, planned_link):
        if child in taken:
            raise ModelError(
                "the URDF already has a link named as an estimated frame",
                file=urdf,
                value=child,
                expected="a sensor name that is not a link of the robot",
            )
        _add_fixed_frame(robot, parent, child, T)
    ET.indent(tree)
    return ET.tostring(robot, encoding="unicode", xml_declaration=True) + "\n"


def export_tf_yaml(
    result: CalibrationResult,
    root_link: str,
    *,
    planned_link: str = PLANNED_LINK,
    file: str | Path | None = None,
) -> str:
    """The static transforms of the base, the targets and the sensors as YAML (tf2's
    fields).

    Raises:
        UsageError: the result holds joint corrections, which tf has no place for
            (``file`` is the result's path, for the message).
    """
    _refuse_joint_corrections(result, file)
    transforms = [_transform(planned_link, root_link, result.T_planned_actual.pose3())]
    transforms += [
        _transform(parent, child, T)
        for parent, child, T in _fixed_frames(result, root_link, planned_link)
    ]
    return yaml.safe_dump({"transforms": transforms}, sort_keys=False)


#: Unknowns that correct the kinematic chain itself: only a URDF can carry them.
JOINT_CORRECTIONS = ("joint-offsets", "joint-origins")


def _refuse_joint_corrections(result: CalibrationResult, file: str | Path | None) -> None:
    # Writing the other transforms alone would silently give a robot stack a base
    # estimated together with corrections it then never applies.
    for i, unknown in enumerate(result.unknowns):
        if unknown.name in JOINT_CORRECTIONS:
            raise UsageError(
                "--format tf-yaml cannot write joint corrections (static transforms only)",
                file=file,
                path=json_path(("unknowns", i, "name")),
                value=unknown.name,
                expected="--format urdf, which writes joint offsets and origin corrections "
                "into the robot description",
            )


def _fixed_frames(
    result: CalibrationResult, root: str, planned_link: str
) -> list[tuple[str, str, gtsam.Pose3]]:
    """``(parent, child, T_parent_child)`` of each estimated target and registration."""
    tip = result.robot.tip_frame if result.robot is not None else "tip"
    parents = {"tip": tip, "planned": planned_link, "actual": root}
    frames = []
    for unknown in result.unknowns:
        kind, _, sensor = unknown.name.partition(":")
        if kind == "target":
            frames.append((parents[unknown.frame or "tip"], f"{sensor}_target", _pose(unknown)))
        elif kind == "registration":
            frames.append((parents[unknown.frame or "planned"], sensor, _pose(unknown)))
    return frames


def write_export(text: str, output: Path) -> None:
    write_text_atomic(text, output)


def export_command(
    result: Path, output: Path, options: ExportOptions, *, force: bool = False
) -> str:
    """``fusion export``: the calibration ``result`` written into the robot's description
    at ``output`` (:func:`export_urdf` or :func:`export_tf_yaml`); returns the line to
    print.

    Raises:
        OutputError: ``output`` exists and ``force`` is not given.
        UsageError: no robot to rewrite (neither given nor named by the result), or
            joint corrections for tf-yaml.
        ModelError: as :func:`export_urdf`.
    """
    refuse_existing(output, force)
    calibration = read_calibration_result(result)
    urdf = _urdf_to_rewrite(calibration, options)
    if options.format.value == "urdf":
        text = export_urdf(calibration, urdf)
    else:
        text = export_tf_yaml(calibration, root_link(urdf), file=result)
    write_export(text, output)
    return f"wrote {output}"


def _urdf_to_rewrite(calibration: CalibrationResult, options: ExportOptions) -> Path:
    """``--robot``'s URDF, else ``--urdf``, else the one the result names."""
    if options.robot is not None:
        return robot_urdf(options.robot)[0]
    if options.urdf is not None:
        return options.urdf
    if calibration.robot is None:
        raise UsageError(
            "the result names no robot (format version 1)",
            path="--urdf",
            show_value=False,
            expected="--urdf IN.urdf or --robot NAME",
        )
    return calibration.urdf_path()


def root_link(urdf: Path) -> str:
    """The URDF's root link: the one no joint has as child."""
    robot = _parse(urdf).getroot()
    children = {j.find("child").get("link") for j in robot.findall("joint")}
    roots = [link.get("name") for link in robot.findall("link") if link.get("name") not in children]
    if len(roots) != 1:
        raise ModelError("the URDF has no single root link", value=roots, expected="one root")
    return roots[0]


def _parse(urdf: Path) -> ET.ElementTree:
    try:
        return ET.parse(urdf)
    except (OSError, ET.ParseError) as exc:
        raise ModelError(
            f"cannot read the URDF ({exc})", file=urdf, show_value=False, expected="a URDF file"
        ) from None


def _origin_pose(joint: ET.Element) -> gtsam.Pose3:
    origin = joint.find("origin")
    xyz = [
        float(v) for v in (origin.get("xyz", "0 0 0") if origin is not None else "0 0 0").split()
    ]
    rpy = [
        float(v) for v in (origin.get("rpy", "0 0 0") if origin is not None else "0 0 0").split()
    ]
    R = gtsam.Rot3.Ypr(rpy[2], rpy[1], rpy[0])  # URDF: R = Rz(yaw) Ry(pitch) Rx(roll)
    return gtsam.Pose3(R, np.array(xyz))


def _set_origin(joint: ET.Element, T: gtsam.Pose3) -> None:
    origin = joint.find("origin")
    if origin is None:
        origin = ET.SubElement(joint, "origin")
    yaw, pitch, roll = rpy_zyx_from_rot(T.rotation())
    origin.set("xyz", " ".join(repr(float(c)) for c in T.translation()))
    origin.set("rpy", " ".join(repr(float(c)) for c in (roll, pitch, yaw)))


def _axis(joint: ET.Element) -> np.ndarray:
    axis = joint.find("axis")
    values = [float(v) for v in (axis.get("xyz") if axis is not None else "1 0 0").split()]
    return np.array(values) / np.linalg.norm(values)


def _fold_joint_corrections(joints, unknowns, joint_names, urdf: Path) -> None:
    offsets = unknowns.get("joint-offsets")
    origins = unknowns.get("joint-origins")
    for i, name in enumerate(joint_names):
        if name not in joints:
            raise ModelError(
                "the URDF lacks a joint the result names",
                file=urdf,
                value=name,
                expected=f"one of {sorted(joints)}",
            )
        joint = joints[name]
        T = _origin_pose(joint)
        if origins is not None:
            T = T.compose(gtsam.Pose3.Expmap(np.asarray(origins.value[6 * i : 6 * i + 6])))
        if offsets is not None:
            offset = float(offsets.value[i])
            axis = _axis(joint)
            if joint.get("type") == "prismatic":
                T = T.compose(gtsam.Pose3(gtsam.Rot3(), offset * axis))
            else:
                T = T.compose(gtsam.Pose3(gtsam.Rot3.AxisAngle(axis, offset), np.zeros(3)))
        _set_origin(joint, T)


def _add_root(
    robot: ET.Element, planned_link: str, T_planned_actual: gtsam.Pose3, urdf: Path
) -> None:
    names = {link.get("name") for link in robot.findall("link")}
    if planned_link in names:
        raise ModelError(
            "the URDF has a link named as the planned frame",
            file=urdf,
            value=planned_link,
            expected="another name for the planned link",
        )
    old_root = root_link(urdf)
    robot.insert(0, ET.Element("link", name=planned_link))
    joint = ET.SubElement(robot, "joint", name=f"{planned_link}_to_{old_root}", type="fixed")
    ET.SubElement(joint, "parent", link=planned_link)
    ET.SubElement(joint, "child", link=old_root)
    _set_origin(joint, T_planned_actual)


def _pose(unknown: UnknownRecord) -> gtsam.Pose3:
    if isinstance(unknown.value, PoseRecord):
        return unknown.value.pose3()
    return gtsam.Pose3(gtsam.Rot3(), np.asarray(unknown.value, dtype=float))


def _add_fixed_frame(robot: ET.Element, parent: str, link: str, T: gtsam.Pose3) -> None:
    ET.SubElement(robot, "link", name=link)
    joint = ET.SubElement(robot, "joint", name=f"{link}_joint", type="fixed")
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=link)
    _set_origin(joint, T)


def _transform(parent: str, child: str, T: gtsam.Pose3) -> dict:
    w, x, y, z = quaternion_wxyz_from_rot(T.rotation())
    return {
        "parent": parent,
        "child": child,
        "translation": {k: float(v) for k, v in zip("xyz", T.translation(), strict=True)},
        "rotation": {"x": float(x), "y": float(y), "z": float(z), "w": float(w)},
    }
