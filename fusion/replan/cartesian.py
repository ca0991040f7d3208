"""Position replanning for a misplaced base (paper §4, eq. 20-23), and the shared pieces.

Frames: the planned base ``b``, the actual base ``b1`` (``T_planned_actual`` = the paper's
``T_bb1``), the desired tip ``d`` and the end effector ``e`` (the robot's tip frame). The
planned trajectory ``p_bd(t)`` is replanned into the actual frame,

    p_b1d = R_bb1^T (p_bd - p_bb1)                                   paper eq. (20)
    p_b1d_dot = R_bb1^T p_bd_dot  (= R_bb1^T J_p(theta_bd) theta_bd_dot)   eq. (21)

and tracked by joint rates, open loop or closed loop with gain ``K_p`` [1/s]:

    theta_dot = J_p^#(theta) p_b1d_dot                                eq. (22)
    theta_dot = J_p^#(theta) [p_b1d_dot + K_p (p_b1d - p_b1e)]        eq. (23)

``J_p`` (3 x 6 for the Zebra ZERO) has no inverse: ``J^#`` is the damped least-squares
inverse of :class:`DampedInverse` — the Moore-Penrose pseudo-inverse (minimum-norm joint
rates, ``J J^# = I``, so eq. (23) gives exactly ``e_dot = -K_p e``) while the smallest
singular value stays above a threshold, with a damping that grows as it falls below.

:class:`ControlPlan` is the commanded tip velocity in the actual frame, sampled along a
trajectory once (vectorised) so the simulation loop evaluates only a few small products per
step; :class:`CartesianLaw` (here), :class:`~fusion.replan.control.PoseLaw` and
:class:`~fusion.replan.control.VelocitySpaceLaw` build one.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.linalg.lapack import dgesdd as _dgesdd
from scipy.linalg.lapack import dgesv as _dgesv

from fusion.geometry import skew_rows
from fusion.replan.trajectories import TrajectorySamples
from fusion.robot import Robot

#: Paper §6: position gain K_p [1/s] (the paper prints "20 I mm s^-1"; a gain is 1/s).
PAPER_K_P = 20.0
#: Paper §6: orientation gain K_o [1/s].
PAPER_K_O = 10.0


@dataclass(frozen=True)
class DampedInverse:
    """Joint rates ``q_dot = J^# x`` by damped least squares (Nakamura; Chiaverini 1997).

    ``J^# = V diag(s_i / (s_i^2 + lambda^2)) U^T`` from the SVD ``J = U S V^T``: with
    ``lambda = 0`` while the smallest singular value ``s_min >= threshold`` (the exact
    pseudo-inverse; the inverse for a square J), and
    ``lambda^2 = max_damping^2 (1 - (s_min / threshold)^2)`` below it, so the rates stay
    bounded (at most ``|x| / (2 max_damping)`` along the singular direction) through a
    singularity. Singular values carry the Jacobian's mixed units (rows in m/rad and
    rad/rad); for the Zebra ZERO the 6 x 6 Jacobian's smallest is 0.12 at the home pose,
    >= 0.097 on the reference circle, and 0 at the wrist singularity (wrist pitch 0).
    """

    threshold: float = 0.02
    max_damping: float = 0.02

    def damping2(self, s_min: float) -> float:
        """``lambda^2`` for the smallest singular value ``s_min``."""
        if s_min >= self.threshold:
            return 0.0
        return self.max_damping**2 * (1.0 - (s_min / self.threshold) ** 2)

    def solve(self, J: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, float]:
        """``(q_dot, s_min)``: the damped rates for the task velocity ``x`` and the smallest
        singular value of ``J`` (m x n, m <= n)."""
        U, s, Vt, info = _dgesdd(J, compute_uv=1, full_matrices=0)  # LAPACK, no numpy wrapper
        if info != 0:
            U, s, Vt = np.linalg.svd(J, full_matrices=False)
        s_min = float(s[-1])
        damping2 = self.damping2(s_min)
        gains = 1.0 / s if damping2 == 0.0 else s / (s * s + damping2)
        return Vt.T @ (gains * (U.T @ x)), s_min

    def solve_near(self, J: np.ndarray, x: np.ndarray, s_min: float) -> np.ndarray:
        """The damped rates with the damping of a nearby configuration whose smallest
        singular value is ``s_min`` (no SVD: one LU solve). The simulation's midpoint stage
        uses it, half a period from where :meth:`solve` measured ``s_min``."""
        damping2 = self.damping2(s_min)
        if damping2 == 0.0 and J.shape[0] == J.shape[1]:
            _, _, q_dot, info = _dgesv(J, x)
            if info == 0:
                return q_dot
        A = J @ J.T
        A.flat[:: len(A) + 1] += damping2
        _, _, y, info = _dgesv(A, x)
        return J.T @ y if info == 0 else self.solve(J, x)[0]


#: The damped inverse used when none is given.
DEFAULT_DAMPING = DampedInverse()


@dataclass(frozen=True)
class ControlPlan:
    """The commanded tip velocity in the actual frame along a trajectory, pre-sampled.

    At sample ``i`` and measured tip pose ``(p, R)`` (actual frame, from FK), the command is
    ``x = [v, omega]`` — the tip-point velocity [m/s] and angular velocity [rad/s] in actual
    coordinates, what ``Robot.jacobian_actual`` rows map joint rates to:

        v     = g_v[i] - K_p p - W_c[i] p
        omega = f_w[i] + K_o e(R_b1d[i] R^T)

    with ``e`` the vector part of the error quaternion (``w >= 0``) and ``W_c = [R_c^T
    omega_c]x`` (None for a constant T). The arrays, over the sample times ``t``, come from
    :meth:`build`; do not modify them.
    """

    t: np.ndarray
    p_b1d: np.ndarray
    R_b1d: np.ndarray
    g_v: np.ndarray
    f_w: np.ndarray
    W_c: np.ndarray | None
    K_p: float
    K_o: float
    position_only: bool

    @classmethod
    def build(
        cls,
        s: TrajectorySamples,
        R_c: np.ndarray,
        p_c: np.ndarray,
        twist_c: np.ndarray | None,
        *,
        K_p: float,
        K_o: float = 0.0,
        position_only: bool = False,
    ) -> ControlPlan:
        """The plan for a planned trajectory ``s`` and a believed base error ``T_c(t)``.

        ``R_c`` (n, 3, 3), ``p_c`` (n, 3): the believed ``T_planned_actual`` at ``s.t`` (a
        constant for a known or estimated T, §4 and §5.3; the velocity-space motion
        ``T_c(t)`` of eq. 43-44). ``twist_c`` (n, 6): ``[v_c, omega_c]`` of eq. (31)-(32)
        (``p_c_dot = v_c``, ``R_c_dot = [omega_c]x R_c``), None when ``T_c`` is constant.
        Everything is brought into the actual frame once:

            p_b1d = R_c^T (p_bd - p_c),  R_b1d = R_c^T R_bd          eq. (20)
            g_v = R_c^T (p_bd_dot - v_c) + K_p p_b1d                  eq. (21), (23), (41), (44)
            f_w = R_c^T (omega_bd - omega_c),  w_c = R_c^T omega_c    eq. (42), (44)

        For a constant T, ``v = R^T [p_bd_dot + K_p (p_bd - R p_b1e - p)]`` is eq. (41)
        mapped by eq. (40); :func:`fusion.replan.control.pose_control_rates` spells out the
        literal adjoint form and the tests check the two agree.
        """
        R_cT = np.transpose(R_c, (0, 2, 1))
        p_b1d = np.einsum("nij,nj->ni", R_cT, s.p - p_c)  # paper eq. (20)
        R_b1d = R_cT @ s.R
        v_c = np.zeros_like(s.v) if twist_c is None else twist_c[:, :3]
        omega_c = np.zeros_like(s.v) if twist_c is None else twist_c[:, 3:]
        f_v = np.einsum("nij,nj->ni", R_cT, s.v - v_c)  # paper eq. (21); eq. (44) with v_c
        f_w = np.einsum("nij,nj->ni", R_cT, s.omega - omega_c)
        W_c = None if twist_c is None else skew_rows(np.einsum("nij,nj->ni", R_cT, omega_c))
        return cls(
            s.t, p_b1d, R_b1d, f_v + K_p * p_b1d, f_w, W_c, float(K_p), float(K_o), position_only
        )

    @property
    def rows(self) -> int:
        """Task rows commanded: 3 (position only, eq. 23) or 6 (pose, eq. 40 / 44)."""
        return 3 if self.position_only else 6

    def command(self, i: int, p: np.ndarray, R: np.ndarray) -> np.ndarray:
        """The commanded ``[v, omega]`` (or ``v``) at sample ``i`` for the tip pose ``(p, R)``
        in the actual frame (the hot path of the simulation loop)."""
        v = self.g_v[i] - self.K_p * p  # paper eq. (23) / (41)
        if self.W_c is not None:
            v -= self.W_c[i] @ p  # paper eq. (44): -(R_c^T omega_c) x p_b1e
        if self.position_only:
            return v
        out = np.empty(6)
        out[:3] = v
        out[3:] = self.f_w[i] + self.K_o * error_quaternion_vector(self.R_b1d[i] @ R.T)
        return out


def error_quaternion_vector(R_error: np.ndarray) -> np.ndarray:
    """Vector part of the unit quaternion (``w >= 0``) of a rotation matrix: ``sin(a/2) n``.

    For ``R_error = R_desired R_current^T`` it points the way ``omega`` must turn the
    current orientation (paper eq. 42, see :func:`fusion.replan.control.orientation_error`).
    """
    e = R_error.ravel()
    w2 = 1.0 + e[0] + e[4] + e[8]  # 4 w^2 = 1 + trace
    if w2 > 0.04:  # angle below ~169 deg: the closed form is accurate
        return (e[[7, 2, 3]] - e[[5, 6, 1]]) / (2.0 * np.sqrt(w2))
    q = gtsam.Rot3(R_error).toQuaternion()
    sign = -1.0 if q.w() < 0 else 1.0
    return sign * np.array([q.x(), q.y(), q.z()])


# -- paper §4 ------------------------------------------------------------------------------


def replanned_position(T_planned_actual: gtsam.Pose3, p_planned_desired: np.ndarray) -> np.ndarray:
    """``p_b1d = R_bb1^T (p_bd - p_bb1)`` [m]: the planned point in the actual frame (eq. 20).

    ``p_planned_desired`` of shape (3,) or (n, 3).
    """
    R = T_planned_actual.rotation().matrix()
    return (np.asarray(p_planned_desired, float) - T_planned_actual.translation()) @ R  # eq. (20)


def replanned_velocity(T_planned_actual: gtsam.Pose3, v_planned_desired: np.ndarray) -> np.ndarray:
    """``p_b1d_dot = R_bb1^T p_bd_dot`` [m/s] (eq. 21); ``p_bd_dot = J_p(theta_bd)
    theta_bd_dot`` for a joint-space plan (eq. 19, :class:`JointTrajectory`)."""
    return np.asarray(v_planned_desired, float) @ T_planned_actual.rotation().matrix()  # eq. (21)


def open_loop_rates(
    robot: Robot,
    q: np.ndarray,
    T_planned_actual: gtsam.Pose3,
    v_planned_desired: np.ndarray,
    damping: DampedInverse = DEFAULT_DAMPING,
) -> np.ndarray:
    """Joint rates [rad/s] of the open-loop replanning (eq. 22):
    ``theta_dot = J_p^#(theta) R_bb1^T p_bd_dot``."""
    v = replanned_velocity(T_planned_actual, v_planned_desired)
    return damping.solve(robot.position_jacobian(q), v)[0]  # paper eq. (22)


def closed_loop_rates(
    robot: Robot,
    q: np.ndarray,
    T_planned_actual: gtsam.Pose3,
    p_planned_desired: np.ndarray,
    v_planned_desired: np.ndarray,
    K_p: float = PAPER_K_P,
    damping: DampedInverse = DEFAULT_DAMPING,
) -> np.ndarray:
    """Joint rates [rad/s] of the closed-loop replanning (eq. 23):
    ``theta_dot = J_p^#(theta) [p_b1d_dot + K_p (p_b1d - p_b1e)]``, ``p_b1e`` from FK."""
    p_b1d = replanned_position(T_planned_actual, p_planned_desired)
    v = replanned_velocity(T_planned_actual, v_planned_desired)
    x = v + K_p * (p_b1d - robot.p_actual_tip(q))  # paper eq. (23)
    return damping.solve(robot.position_jacobian(q), x)[0]


@dataclass(frozen=True)
class CartesianLaw:
    """Paper §4: track the planned tip position from the actual base (eq. 20-23).

    The orientation is left free: the minimum-norm rates of the 3 x 6 ``J_p^#`` do not
    hold it, so it drifts. ``K_p = 0`` gives the open-loop scheme of eq. (22).

    Attributes:
        T_planned_actual: the known or estimated base error ``T_bb1``.
        K_p: position gain [1/s] (paper: 20).
    """

    T_planned_actual: gtsam.Pose3
    K_p: float = PAPER_K_P
    name: str = "cartesian (§4)"

    def plan(self, s: TrajectorySamples) -> ControlPlan:
        """The actual-frame command along the sampled trajectory ``s`` (eq. 20, 21, 23)."""
        R_c, p_c = constant_pose_arrays(self.T_planned_actual, len(s.t))
        return ControlPlan.build(s, R_c, p_c, None, K_p=self.K_p, position_only=True)


def constant_pose_arrays(T: gtsam.Pose3, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``T``'s rotation and translation repeated ``n`` times: (n, 3, 3), (n, 3)."""
    R = np.broadcast_to(T.rotation().matrix(), (n, 3, 3))
    return R, np.broadcast_to(np.asarray(T.translation(), float), (n, 3))
