"""Robot kinematics: FK against an independent chain, Jacobians, joint-name mapping, IK."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import gtsam
import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fusion.errors import ModelError
from fusion.robot import Robot, UnreachableError
from tests.conftest import ZEBRA_URDF
from tests.jacobians import assert_jacobian_close, numerical_jacobian

JOINTS = ["waist", "shoulder", "elbow", "wrist_roll", "wrist_pitch", "tool_roll"]


def _rot_axis(axis, angle):
    """Rodrigues' formula, written out (no library)."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _rpy(r, p, y):
    """URDF fixed-axis roll-pitch-yaw: R = Rz(y) Ry(p) Rx(r)."""
    return _rot_axis([0, 0, 1], y) @ _rot_axis([0, 1, 0], p) @ _rot_axis([1, 0, 0], r)


def independent_fk(urdf_path, tip_link, q_by_name):
    """Walk the URDF's joints from the tip link to the root with plain numpy."""
    root = ET.parse(urdf_path).getroot()
    joint_of_child = {j.find("child").get("link"): j for j in root.findall("joint")}
    chain, link = [], tip_link
    while link in joint_of_child:
        joint = joint_of_child[link]
        chain.append(joint)
        link = joint.find("parent").get("link")
    H = np.eye(4)
    for joint in reversed(chain):
        origin = joint.find("origin")
        xyz = [float(v) for v in origin.get("xyz").split()]
        rpy = [float(v) for v in origin.get("rpy").split()]
        step = np.eye(4)
        step[:3, :3] = _rpy(*rpy)
        step[:3, 3] = xyz
        if joint.get("type") == "revolute":
            motion = np.eye(4)
            axis = [float(v) for v in joint.find("axis").get("xyz").split()]
            motion[:3, :3] = _rot_axis(axis, q_by_name[joint.get("name")])
            step = step @ motion
        H = H @ step
    return H


@given(q=st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6))
def test_fk_agrees_with_an_independent_chain_from_the_urdf_numbers(zebra, q):
    expected = independent_fk(ZEBRA_URDF, "tool_tip", dict(zip(JOINTS, q, strict=True)))
    np.testing.assert_allclose(zebra.T_actual_tip(q).matrix(), expected, atol=1e-12)


def test_zero_configuration_matches_the_documented_geometry(zebra):
    T = zebra.T_actual_tip(np.zeros(6))
    # shoulder 0.24 m up; l1 + l2 + flange + probe along x (models/README.md)
    np.testing.assert_allclose(
        T.translation(), [0.2794 + 0.2286 + 0.045 + 0.04, 0, 0.24], atol=1e-15
    )
    np.testing.assert_allclose(T.rotation().matrix()[:, 2], [1, 0, 0], atol=1e-15)  # approach axis


def test_limits_are_the_documented_ones(zebra):
    deg = np.rad2deg
    np.testing.assert_allclose(deg(zebra.lower), [-180, -30, -30, -180, -180, -180])
    np.testing.assert_allclose(deg(zebra.upper), [180, 200, 100, 180, 180, 180])


@given(q=st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6).map(np.array))
def test_jacobians_match_finite_differences_of_fk(zebra, q):
    J = zebra.jacobian_actual(q)
    assert_jacobian_close(J[:3], numerical_jacobian(zebra.p_actual_tip, q))
    R0 = zebra.T_actual_tip(q).rotation()

    def omega_world(x):  # rotation change expressed in the actual frame
        return gtsam.Rot3.Logmap(zebra.T_actual_tip(x).rotation().compose(R0.inverse()))

    assert_jacobian_close(J[3:], numerical_jacobian(omega_world, q))

    def omega_tip(x):  # rotation change in the tip frame
        return gtsam.Rot3.Logmap(R0.between(zebra.T_actual_tip(x).rotation()))

    assert_jacobian_close(zebra.jacobian_tip(q)[3:], numerical_jacobian(omega_tip, q))


def test_joint_names_are_mapped_by_name_not_position(zebra):
    order = ["tool_roll", "elbow", "waist", "wrist_pitch", "shoulder", "wrist_roll"]
    shuffled = Robot(ZEBRA_URDF, "tool_tip", order)
    q = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    by_name = dict(zip(JOINTS, q, strict=True))
    q_shuffled = np.array([by_name[n] for n in order])
    assert shuffled.T_actual_tip(q_shuffled).equals(zebra.T_actual_tip(q), 1e-15)
    J = zebra.jacobian_actual(q)
    np.testing.assert_allclose(
        shuffled.jacobian_actual(q_shuffled), J[:, [JOINTS.index(n) for n in order]]
    )
    assert shuffled.lower[order.index("shoulder")] == pytest.approx(np.deg2rad(-30))


def test_joint_names_that_differ_from_the_urdf_list_both():
    with pytest.raises(ModelError) as info:
        Robot(
            ZEBRA_URDF,
            "tool_tip",
            ["waist", "shoulder", "elbow", "wrist_roll", "wrist_pitch", "roll"],
        )
    message = str(info.value)
    assert "robot.joint_names" in message and "'roll'" in message and "'tool_roll'" in message


def test_unknown_tip_frame_lists_the_frames():
    with pytest.raises(ModelError, match=r"robot.tip_frame.*'gripper'.*'tool_tip'"):
        Robot(ZEBRA_URDF, "gripper")


def test_missing_urdf_names_the_file(tmp_path):
    with pytest.raises(ModelError, match=r"robot\.urdf.*nope\.urdf"):
        Robot(tmp_path / "nope.urdf", "tool_tip")


def test_a_branch_off_the_chain_is_locked_and_fk_is_the_full_models(tmp_path):
    """The forearm hung on the waist: the shoulder no longer moves the tip, so the chain is
    waist, elbow, wrist... and the shoulder is locked (at 0, or at the value given); FK
    equals the full URDF's with the shoulder there."""
    text = ZEBRA_URDF.read_text().replace(
        '<parent link="upper_arm"/>\n    <child link="forearm"/>',
        '<parent link="waist_link"/>\n    <child link="forearm"/>',
    )
    path = tmp_path / "branched.urdf"
    path.write_text(text)
    full = pin.buildModelFromUrdf(str(path))
    for shoulder in (0.0, 0.4):
        robot = Robot(path, "tool_tip", locked={"shoulder": shoulder})
        assert robot.locked_joints == {"shoulder": shoulder}
        assert "shoulder" not in robot.joint_names and robot.dof == 5
        q = np.array([0.3, -0.2, 0.5, 0.1, -0.4])
        value = dict(zip(robot.joint_names, q, strict=True)) | {"shoulder": shoulder}
        q_full = np.array([value[name] for name in full.names[1:]])
        data = full.createData()
        pin.framesForwardKinematics(full, data, q_full)
        expected = data.oMf[full.getFrameId("tool_tip")]
        np.testing.assert_allclose(robot.T_actual_tip(q).matrix(), expected.homogeneous, atol=1e-12)


def test_a_chain_with_a_multi_axis_joint_is_rejected(tmp_path):
    text = ZEBRA_URDF.read_text().replace(
        'name="waist" type="revolute"', 'name="waist" type="floating"'
    )
    path = tmp_path / "floating.urdf"
    path.write_text(text)
    with pytest.raises(ModelError, match="serial chain"):
        Robot(path, "tool_tip")


def test_a_locked_joint_must_be_off_the_chain(zebra):
    with pytest.raises(ModelError, match="locked"):
        Robot(ZEBRA_URDF, "tool_tip", locked={"waist": 0.1})


@given(q=st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6).map(np.array))
def test_ik_recovers_a_reachable_pose_and_position(zebra, q):
    q_true = np.clip(q + np.array([0, 0.6, 0.9, 0, 0.5, 0]), zebra.lower, zebra.upper)
    T = zebra.T_actual_tip(q_true)
    q_pose = zebra.ik(T, q_true + 0.05)
    assert zebra.T_actual_tip(q_pose).equals(T, 1e-10)
    assert zebra.within_limits(q_pose)
    q_position = zebra.ik(T.translation(), q_true + 0.05)
    np.testing.assert_allclose(zebra.p_actual_tip(q_position), T.translation(), atol=1e-11)


def test_ik_out_of_reach_is_a_clear_error(zebra):
    with pytest.raises(UnreachableError, match="reach"):
        zebra.ik(np.array([1.5, 0.0, 0.2]), restarts=3)


@pytest.mark.parametrize("scale", [1e-7, 0.3])
def test_origin_corrections_and_joints_move_the_tip_as_their_jacobians_say(zebra, scale):
    """FK with corrected joint origins: its Jacobians in q and in the corrections match
    finite differences, near zero corrections and at large ones; none is the URDF's FK."""
    rng = np.random.default_rng(3)
    q = rng.uniform(-1.0, 1.0, zebra.dof)
    corrections = scale * rng.normal(size=(zebra.dof, 6))
    T, J_q, J_o = zebra.tip_with_corrections(q, corrections)
    assert zebra.tip_with_corrections(q)[0].equals(zebra.T_actual_tip(q), 1e-12)

    def moved_by_corrections(x):
        return gtsam.Pose3.Logmap(T.between(zebra.tip_with_corrections(q, x.reshape(-1, 6))[0]))

    def moved_by_joints(x):
        return gtsam.Pose3.Logmap(T.between(zebra.tip_with_corrections(x, corrections)[0]))

    assert_jacobian_close(J_o, numerical_jacobian(moved_by_corrections, corrections.ravel()))
    assert_jacobian_close(J_q, numerical_jacobian(moved_by_joints, q))


# -- real robots from example-robot-data -------------------------------------------------


@pytest.mark.parametrize("name", ["ur5", "panda"])
def test_packaged_robots_load_by_name_with_the_branches_locked(name):
    """``robot:ur5`` and ``robot:panda`` resolve to example-robot-data's URDFs; the Panda's
    two finger joints (one a mimic) are off the chain to its TCP and are locked; no mesh
    is needed. FK agrees with Pinocchio on the full model with the fingers at zero."""
    pytest.importorskip("cmeel", reason="example-robot-data comes as a cmeel package")
    from fusion.data import robot_urdf

    path, tip = robot_urdf(name)
    robot = Robot(path, tip)
    full = pin.buildModelFromUrdf(str(path))
    assert robot.dof == (7 if name == "panda" else 6)
    expected_locked = {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}
    assert robot.locked_joints == (expected_locked if name == "panda" else {})
    q = np.linspace(-0.5, 0.5, robot.dof)
    q_full = np.zeros(full.nq)
    q_full[: robot.dof] = q
    data = full.createData()
    pin.framesForwardKinematics(full, data, q_full)
    np.testing.assert_allclose(
        robot.T_actual_tip(q).matrix(), data.oMf[full.getFrameId(tip)].homogeneous, atol=1e-12
    )


def test_an_unknown_robot_name_is_one_line(tmp_path, capsys):
    from fusion.cli import main

    assert main(["simulate", "--robot", "r2d2", "-o", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "r2d2" in err and "ur5" in err


@pytest.mark.parametrize(
    ("urdf", "tip"),
    [
        (ZEBRA_URDF, "tool_tip"),
        (ZEBRA_URDF.parent / "two_axis_positioner.urdf", "tool0"),
        (Path(__file__).parent / "data" / "scara6.urdf", "probe_tip"),  # a prismatic joint
    ],
)
@pytest.mark.parametrize("scale", [1e-7, 0.3])
def test_batched_kinematics_equal_pinocchios_one_by_one(urdf, tip, scale):
    """The numpy pass over many configurations gives Pinocchio's pose and Jacobians of
    each, near zero corrections and at large ones."""
    robot = Robot(urdf, tip)
    rng = np.random.default_rng(3)
    Q = np.clip(rng.uniform(-1.5, 1.5, (7, robot.dof)), robot.lower, robot.upper)
    corrections = scale * rng.normal(size=(robot.dof, 6))
    _assert_batch_is_each(robot, Q, corrections, robot.tips_with_corrections(Q, corrections))


def _assert_batch_is_each(robot, Q, corrections, batch) -> None:
    """``tips_with_corrections``' rotations, positions and Jacobians are each
    configuration's ``tip_with_corrections``."""
    R, p, J_q, J_o = batch
    for i, q in enumerate(Q):
        T, jq, jo = robot.tip_with_corrections(q, corrections)
        np.testing.assert_allclose(R[i], T.rotation().matrix(), atol=1e-12)
        np.testing.assert_allclose(p[i], T.translation(), atol=1e-12)
        np.testing.assert_allclose(J_q[i], jq, atol=1e-12)
        np.testing.assert_allclose(J_o[i], jo, atol=1e-12)


SLIDE_FIRST_URDF = """<?xml version="1.0"?>
<robot name="slide_first">
  <link name="base"/>
  <joint name="rail" type="prismatic">
    <parent link="base"/><child link="l1"/>
    <origin xyz="0.1 0 0.2" rpy="0.1 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="10" velocity="1"/>
  </joint>
  <link name="l1"/>
  <joint name="turn" type="revolute">
    <parent link="l1"/><child link="l2"/>
    <origin xyz="0 0.3 0" rpy="0 0.2 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="1"/>
  </joint>
  <link name="l2"/>
  <joint name="flange" type="fixed">
    <parent link="l2"/><child link="tip"/>
    <origin xyz="0.2 0 0.05" rpy="0 0 0.3"/>
  </joint>
  <link name="tip"/>
</robot>
"""


@pytest.mark.parametrize(
    ("urdf", "tip"),
    [
        (ZEBRA_URDF.parent / "two_axis_positioner.urdf", "tool0"),
        (Path(__file__).parent / "data" / "scara6.urdf", "probe_tip"),  # a prismatic joint
        (None, "tip"),  # a prismatic joint first: the frame turns only after it
    ],
)
def test_batched_tip_jacobians_match_finite_differences(urdf, tip, tmp_path):
    """The batched tip-frame Jacobians (each joint's twist in the actual frame, seen from
    the tip) against central differences of the batched tips themselves:
    ``T_tip(q + dq, delta + d) = T_tip Exp(J_q dq + J_o d)``, and Pinocchio's."""
    if urdf is None:
        urdf = tmp_path / "slide_first.urdf"
        urdf.write_text(SLIDE_FIRST_URDF)
    robot = Robot(urdf, tip)
    rng = np.random.default_rng(8)
    Q = np.clip(rng.uniform(-1.0, 1.0, (3, robot.dof)), robot.lower, robot.upper)
    corrections = 0.05 * rng.normal(size=(robot.dof, 6))
    _, _, J_q, J_o = robot.tips_with_corrections(Q, corrections)

    def tangents(Q_at, corrections_at):
        R, p, _, _ = robot.tips_with_corrections(Q_at, corrections_at, jacobians=False)
        R0, p0, _, _ = robot.tips_with_corrections(Q, corrections, jacobians=False)
        return np.array(
            [
                gtsam.Pose3.Logmap(
                    gtsam.Pose3(gtsam.Rot3(a), b).between(gtsam.Pose3(gtsam.Rot3(c), d))
                )
                for a, b, c, d in zip(R0, p0, R, p, strict=True)
            ]
        ).ravel()

    numeric_q = numerical_jacobian(lambda dq: tangents(Q + dq, corrections), np.zeros(robot.dof))
    numeric_o = numerical_jacobian(
        lambda d: tangents(Q, corrections + d.reshape(-1, 6)), np.zeros(6 * robot.dof)
    )
    for i in range(len(Q)):
        assert_jacobian_close(J_q[i], numeric_q.reshape(len(Q), 6, -1)[i])
        assert_jacobian_close(J_o[i], numeric_o.reshape(len(Q), 6, -1)[i])
        _, jq, jo = robot.tip_with_corrections(Q[i], corrections)
        np.testing.assert_allclose(J_q[i], jq, atol=1e-12)
        np.testing.assert_allclose(J_o[i], jo, atol=1e-12)


def test_the_remembered_chain_answers_only_its_own_point():
    """The tips alone, then the Jacobian in the corrections alone, then both at one point
    are those of a fresh walk, and another point's correction or configuration is walked
    anew (never served stale)."""
    robot = Robot(ZEBRA_URDF.parent / "two_axis_positioner.urdf", "tool0")
    rng = np.random.default_rng(5)
    Q = rng.uniform(-1.0, 1.0, (4, robot.dof))
    corrections = 0.01 * rng.normal(size=(robot.dof, 6))
    R, p, none_q, none_o = robot.tips_with_corrections(Q, corrections, jacobians=False)
    assert none_q is None and none_o is None
    none_q, J_o_alone = robot.tip_jacobians(Q, corrections, joints=False)
    assert none_q is None
    _, _, J_q, J_o = robot.tips_with_corrections(Q, corrections)
    assert J_o is J_o_alone  # remembered, and the Jacobian in q added to it
    for q_other, other in ((Q + 0.1, corrections), (Q, 2 * corrections)):
        _assert_batch_is_each(robot, q_other, other, robot.tips_with_corrections(q_other, other))
    _assert_batch_is_each(robot, Q, corrections, (R, p, J_q, J_o))
    assert not R.flags.writeable and not J_o.flags.writeable
