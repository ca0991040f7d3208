"""Joint-space path planning by Newton's method in the control space (paper §5.1).

The arm's joints are driven by piecewise-constant joint rates over a horizon so that the
tip reaches a target pose (paper eq. 24-30); the solver is
:func:`fusion.control_newton.solve`.
"""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np

from fusion.control_newton import ControlSpaceProblem, ControlSpaceSolution, Vector, solve
from fusion.robot import Robot

# -- paper §5.1: joint-space path planning ---------------------------------------------------


def joint_space_problem(
    robot: Robot,
    q0: Vector,
    T_actual_target: gtsam.Pose3,
    *,
    horizon: float = 1.0,
    M: int = 10,
) -> ControlSpaceProblem:
    """Kinematic path planning (paper §5.1): ``theta_dot = u`` to a tip pose at ``T``.

    The state is the joint vector ``theta`` [rad] (``robot.joint_names`` order), the control
    the joint rates ``u = theta_dot`` [rad/s]; the task space is the tip pose through the
    forward kinematics ``k(theta)`` (paper eq. 18, 24). The error at ``T`` is

        eps = [p_tip(theta(T)) - p_target  (m),  Log(R_target^T R_tip(theta(T)))  (rad)]

    in the actual (robot base) frame, and its Jacobian follows by the chain rule from the
    robot's Jacobians: ``[J_p; Jr^-1(eps_o) J_omega,tip]``, so that ``d eps / d u_bar`` is
    that times ``D_M = [h I, ..., h I]`` (here ``Psi = I``, ``Gamma = h I``).

    Args:
        robot: a :class:`fusion.robot.Robot`.
        q0: the start configuration [rad].
        T_actual_target: the tip pose to reach, actual frame (gtsam.Pose3).
        horizon: ``T`` [s].
        M: control intervals.
    """
    p_target = np.asarray(T_actual_target.translation(), dtype=float)
    R_target = T_actual_target.rotation()
    n = robot.dof

    def task(q: Vector) -> Vector:
        T_tip = robot.T_actual_tip(q)
        e_o = gtsam.Rot3.Logmap(R_target.between(T_tip.rotation()))
        return np.concatenate([np.asarray(T_tip.translation()) - p_target, e_o])

    def task_jacobian(q: Vector) -> np.ndarray:
        e_o = task(q)[3:]
        return np.vstack(
            [
                robot.position_jacobian(q),
                gtsam.Rot3.LogmapDerivative(e_o) @ robot.jacobian_tip(q)[3:],
            ]
        )

    return ControlSpaceProblem(
        f=lambda x, u: np.asarray(u, dtype=float).copy(),
        dfdx=lambda x, u: np.zeros((n, n)),
        dfdu=lambda x, u: np.eye(n),
        x0=np.asarray(q0, dtype=float),
        control_dim=n,
        horizon=horizon,
        M=M,
        task=task,
        task_jacobian=task_jacobian,
        discretize=lambda x, u, h: (x + h * u, np.eye(n), h * np.eye(n)),  # exact: A = 0
    )


def plan_joint_path(
    robot: Robot,
    q0: Vector,
    T_actual_target: gtsam.Pose3,
    *,
    horizon: float = 1.0,
    M: int = 10,
    **solve_options: Any,
) -> ControlSpaceSolution:
    """Joint rates (M, n) [rad/s] that take the tip from ``q0`` to ``T_actual_target`` at T.

    Paper §5.1 with ``u = theta_dot``; ``solve_options`` go to :func:`solve`.
    ``solution.x`` holds the joint vectors at the interval boundaries. Joint limits are not
    enforced (the paper's inequality constraints are left out).
    """
    problem = joint_space_problem(robot, q0, T_actual_target, horizon=horizon, M=M)
    return solve(problem, **solve_options)
