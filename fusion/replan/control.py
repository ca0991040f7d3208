"""Kinematic pose control from a misplaced base (paper §5.3, eq. 38-44).

Frames as in :mod:`fusion.replan.cartesian`: planned base ``b``, actual base ``b1``,
desired tip ``d``, end effector ``e``; ``T_be = T_bb1 T_b1e``.

Velocities — two kinds, kept apart:

- the *tip velocity* ``[p_dot, omega]``: the velocity of the tip point and the angular
  velocity, what the robot's Jacobian (``Robot.jacobian_actual``, Pinocchio's
  LOCAL_WORLD_ALIGNED) maps joint rates to, and what eq. (41)-(42) command;
- the *spatial velocity* (Murray et al.) ``V = (T_dot T^-1)^vee = [p_dot - omega x p,
  omega]``, on which the adjoint ``Ad_T = [[R, [p]x R], [0, R]]`` of eq. (38), (40) and
  (43) acts (:func:`fusion.geometry.adjoint_v_omega`).

:func:`spatial_twist` and :func:`tip_velocity` convert at the tip's position. With them:

Known T (eq. 38-42): ``V_be = Ad_Tbb1 V_b1e`` (38); ``theta_dot = J^#(theta) [tip
velocity of Ad_Tbb1^-1 V_be]`` (39-40), with ``v_be`` of eq. (41) and ``omega_be`` of
eq. (42).

Unknown T (eq. 43-44): the calibration motion ``T_c(t)`` of §5.2 replaces ``T_bb1``:
``T_be = T_c T_b1e``, so by the chain rule ``V_be = V_c + Ad_Tc V_b1e`` (43) with ``V_c =
(T_c_dot T_c^-1)^vee``. The velocity-space calibration gives ``[v_c, omega_c]`` with
``p_c_dot = v_c`` and ``R_c_dot = [omega_c]x R_c`` (eq. 31-32): ``omega_c`` is already the
spatial angular velocity, but ``v_c`` is the rate of ``p_c``, so the spatial velocity is
``V_c = [v_c - omega_c x p_c, omega_c]`` (:func:`calibration_spatial_twist`); taking
``[v_c, omega_c]`` itself as ``V_c`` in eq. (43) is wrong as soon as ``T_c`` rotates away
from the origin. Then ``theta_dot = J^# [tip velocity of Ad_Tc^-1 (V_be - V_c)]`` (44).
As ``T_c`` reaches the estimate of ``T_bb1`` at the end of the horizon, the end effector
catches up with the planned trajectory (paper §6.2, Fig. 5 c).

Orientation error, eq. (42): the paper writes ``e_q = q_bb1 * q_b1e * q_bd^-1`` (the
rotation from the desired to the current orientation, ``R_be R_bd^T``); with Hamilton
products, ``omega_be = omega_bd + K_o vec(e_q)`` then turns the tool *away* from the
desired orientation (``e_dot = +K_o e / 2`` to first order). The stable law (Siciliano et
al.; the one whose stability Leite et al. 2009 show) uses the inverse, ``e_q = q_bd *
(q_bb1 * q_b1e)^-1``, whose vector part is the paper's with the sign changed:
:func:`orientation_error`.

:class:`PoseLaw` and :class:`VelocitySpaceLaw` pre-sample these laws into a
:class:`~fusion.replan.cartesian.ControlPlan` for the simulation loop (the same algebra in
the actual frame, checked against :func:`pose_control_rates` and
:func:`velocity_space_rates`, the literal forms, in the tests).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import gtsam
import numpy as np

from fusion.geometry import adjoint_v_omega, skew
from fusion.replan.cartesian import (
    DEFAULT_DAMPING,
    PAPER_K_O,
    PAPER_K_P,
    ControlPlan,
    DampedInverse,
    constant_pose_arrays,
    error_quaternion_vector,
)
from fusion.replan.trajectories import TrajectorySamples
from fusion.robot import Robot


class VelocityCalibration(Protocol):
    """What :class:`VelocitySpaceLaw` needs of a velocity-space calibration (paper §5.2).

    :class:`fusion.estimators.velocity_space.VelocitySpaceCalibration` has it.
    """

    horizon: float
    T_planned_actual: gtsam.Pose3

    def twist_at(self, t: float) -> np.ndarray:
        """``[v_c, omega_c]`` at ``t`` [s] (eq. 31-32), zero from the horizon on."""
        ...

    def transform_at(self, t: float) -> gtsam.Pose3:
        """``T_c(t)``: identity at 0, the estimate of ``T_planned_actual`` from the horizon on."""
        ...


# -- velocities ----------------------------------------------------------------------------


def spatial_twist(v_point: np.ndarray, omega: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Spatial velocity ``[v_point - omega x p, omega]`` of a frame whose origin ``p`` moves
    at ``v_point`` (all in one frame's coordinates) [m/s, rad/s]."""
    omega = np.asarray(omega, float)
    return np.concatenate([np.asarray(v_point, float) - skew(omega) @ p, omega])


def tip_velocity(V: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Inverse of :func:`spatial_twist`: ``[v + omega x p, omega]``, the velocity of the
    point ``p`` of a body moving with spatial velocity ``V = [v, omega]``."""
    V = np.asarray(V, float)
    return np.concatenate([V[:3] + skew(V[3:]) @ p, V[3:]])


def calibration_spatial_twist(twist_c: np.ndarray, p_c: np.ndarray) -> np.ndarray:
    """``V_c`` of eq. (43) from the §5.2 signal ``[v_c, omega_c]`` (eq. 31-32: ``p_c_dot =
    v_c``, ``R_c_dot = [omega_c]x R_c``) at the position ``p_c`` of ``T_c``."""
    twist_c = np.asarray(twist_c, float)
    return spatial_twist(twist_c[:3], twist_c[3:], p_c)


def composed_spatial_velocity(V_c: np.ndarray, T_c: gtsam.Pose3, V_b1e: np.ndarray) -> np.ndarray:
    """``V_be = V_c + Ad_Tc V_b1e`` (paper eq. 43; eq. 38 when ``V_c = 0``): the spatial
    velocity of ``T_c T_b1e``, all ``[v, omega]`` spatial velocities."""
    return np.asarray(V_c, float) + adjoint_v_omega(T_c) @ np.asarray(V_b1e, float)  # eq. (43)


# -- control signals (eq. 41-42) -----------------------------------------------------------


def position_control(
    v_bd: np.ndarray, p_bd: np.ndarray, p_be: np.ndarray, K_p: float = PAPER_K_P
) -> np.ndarray:
    """``v_be = p_bd_dot + K_p (p_bd - p_be)`` [m/s] (eq. 41, ``p_be = R_bb1 p_b1e + p_bb1``)."""
    return np.asarray(v_bd, float) + K_p * (np.asarray(p_bd, float) - p_be)  # paper eq. (41)


def orientation_error(R_desired: np.ndarray, R_current: np.ndarray) -> np.ndarray:
    """Vector part of ``e_q = q_desired * q_current^-1`` (``w >= 0``): ``sin(a/2) n`` for the
    rotation ``R_desired R_current^T`` that takes the current orientation to the desired one.

    Paper eq. (42) with the product in the stable order (module docstring): ``omega =
    K_o e`` turns ``R_current`` toward ``R_desired``.
    """
    return error_quaternion_vector(np.asarray(R_desired) @ np.asarray(R_current).T)


def orientation_control(
    omega_bd: np.ndarray, R_bd: np.ndarray, R_be: np.ndarray, K_o: float = PAPER_K_O
) -> np.ndarray:
    """``omega_be = omega_bd + K_o e_qv`` [rad/s] (eq. 42)."""
    return np.asarray(omega_bd, float) + K_o * orientation_error(R_bd, R_be)  # paper eq. (42)


# -- joint rates, literal forms ------------------------------------------------------------


def pose_control_rates(
    robot: Robot,
    q: np.ndarray,
    T_planned_actual: gtsam.Pose3,
    T_planned_desired: gtsam.Pose3,
    v_bd: np.ndarray,
    omega_bd: np.ndarray,
    K_p: float = PAPER_K_P,
    K_o: float = PAPER_K_O,
    damping: DampedInverse = DEFAULT_DAMPING,
) -> np.ndarray:
    """Joint rates [rad/s] of the known-T pose control (eq. 38-42), step by step."""
    T_b1e = robot.T_actual_tip(q)
    T_be = T_planned_actual.compose(T_b1e)
    v_be = position_control(v_bd, T_planned_desired.translation(), T_be.translation(), K_p)
    omega_be = orientation_control(
        omega_bd, T_planned_desired.rotation().matrix(), T_be.rotation().matrix(), K_o
    )
    V_be = spatial_twist(v_be, omega_be, T_be.translation())
    V_b1e = np.linalg.solve(adjoint_v_omega(T_planned_actual), V_be)  # paper eq. (40)
    x = tip_velocity(V_b1e, T_b1e.translation())
    return damping.solve(robot.jacobian_actual(q), x)[0]  # paper eq. (39)


def velocity_space_rates(
    robot: Robot,
    q: np.ndarray,
    T_c: gtsam.Pose3,
    twist_c: np.ndarray,
    T_planned_desired: gtsam.Pose3,
    v_bd: np.ndarray,
    omega_bd: np.ndarray,
    K_p: float = PAPER_K_P,
    K_o: float = PAPER_K_O,
    damping: DampedInverse = DEFAULT_DAMPING,
) -> np.ndarray:
    """Joint rates [rad/s] of the unknown-T pose control (eq. 43-44), step by step.

    ``T_c`` and ``twist_c = [v_c, omega_c]`` are the calibration motion and its signal at
    the current time (eq. 31-32).
    """
    T_b1e = robot.T_actual_tip(q)
    T_be = T_c.compose(T_b1e)  # T_be = T_c T_b1e
    v_be = position_control(v_bd, T_planned_desired.translation(), T_be.translation(), K_p)
    omega_be = orientation_control(
        omega_bd, T_planned_desired.rotation().matrix(), T_be.rotation().matrix(), K_o
    )
    V_be = spatial_twist(v_be, omega_be, T_be.translation())
    V_c = calibration_spatial_twist(twist_c, T_c.translation())
    V_b1e = np.linalg.solve(adjoint_v_omega(T_c), V_be - V_c)  # paper eq. (44)
    x = tip_velocity(V_b1e, T_b1e.translation())
    return damping.solve(robot.jacobian_actual(q), x)[0]


# -- laws for the simulation ---------------------------------------------------------------


@dataclass(frozen=True)
class PoseLaw:
    """Paper §5.3 with a known (or estimated) base error: eq. (38)-(42).

    Attributes:
        T_planned_actual: the base error the controller uses (``T_bb1`` or an estimate).
        K_p: position gain [1/s] (paper: 20).
        K_o: orientation gain [1/s] (paper: 10).
    """

    T_planned_actual: gtsam.Pose3
    K_p: float = PAPER_K_P
    K_o: float = PAPER_K_O
    name: str = "pose, known T (§5.3)"

    def plan(self, s: TrajectorySamples) -> ControlPlan:
        """The actual-frame command along the sampled trajectory ``s`` (eq. 38-42)."""
        R_c, p_c = constant_pose_arrays(self.T_planned_actual, len(s.t))
        return ControlPlan.build(s, R_c, p_c, None, K_p=self.K_p, K_o=self.K_o)


@dataclass(frozen=True)
class VelocitySpaceLaw:
    """Paper §5.3 with the base error unknown: eq. (43)-(44) driven by a §5.2 calibration.

    Attributes:
        calibration: the calibration motion (``twist_at``, ``transform_at``, ``horizon``,
            ``T_planned_actual``), e.g. a ``VelocitySpaceCalibration``.
        K_p: position gain [1/s] (paper: 20).
        K_o: orientation gain [1/s] (paper: 10).
    """

    calibration: VelocityCalibration
    K_p: float = PAPER_K_P
    K_o: float = PAPER_K_O
    name: str = "pose, velocity-space T_c(t) (§5.3)"

    def plan(self, s: TrajectorySamples) -> ControlPlan:
        """The actual-frame command along ``s`` (eq. 43-44), ``T_c(t)`` sampled at ``s.t``."""
        n = len(s.t)
        R_c, p_c = (np.array(a) for a in constant_pose_arrays(self.calibration.T_planned_actual, n))
        twist_c = np.zeros((n, 6))
        for i in np.flatnonzero(s.t < self.calibration.horizon):
            T_c = self.calibration.transform_at(float(s.t[i]))
            R_c[i], p_c[i] = T_c.rotation().matrix(), T_c.translation()
            twist_c[i] = self.calibration.twist_at(float(s.t[i]))
        return ControlPlan.build(s, R_c, p_c, twist_c, K_p=self.K_p, K_o=self.K_o)


# -- what an estimate's uncertainty does to the tracking -----------------------------------


def tip_error_jacobian(T_estimate: gtsam.Pose3, p_actual: np.ndarray) -> np.ndarray:
    """6 x 6 map from the base error's tangent ``xi = [omega, v]`` to the tip error
    ``[dp (m), dtheta (rad)]`` in the planned frame, for a controller that uses the estimate.

    The controller puts the tip at ``T_est^-1 T_bd`` in the actual frame (``p_actual`` =
    ``p_b1d``); with the truth ``T_true = T_est Exp(xi)`` (right perturbation, the
    estimators' covariance convention) the tip is at ``T_true T_est^-1 T_bd = T_est Exp(xi)
    T_est^-1 T_bd``, so to first order ``dp = p_true - p_bd = R_est (omega x p_actual + v)
    = R_est [-[p_actual]x, I] xi`` and the orientation error (``R_true R_bd^T = Exp(dtheta)``)
    ``dtheta = R_est omega``.
    """
    R = T_estimate.rotation().matrix()
    A = np.zeros((6, 6))
    A[:3, :3] = -R @ skew(p_actual)
    A[:3, 3:] = R
    A[3:, :3] = R
    return A


def predicted_tip_error_covariance(
    T_estimate: gtsam.Pose3, covariance: np.ndarray, p_actual: np.ndarray
) -> np.ndarray:
    """6 x 6 covariance of the steady-state tip error ``[dp (m), dtheta (rad)]`` (planned
    frame) from the estimate's 6 x 6 covariance over ``[omega, v]``: ``A Sigma A^T`` with
    ``A`` of :func:`tip_error_jacobian` (first order in the base error)."""
    A = tip_error_jacobian(T_estimate, p_actual)
    return A @ np.asarray(covariance, float) @ A.T
