"""Pose conventions, and the conversions between pose representations.

The library's pose type is :class:`gtsam.Pose3`. ``T_A_B`` maps coordinates in
frame B into frame A (``p_A = T_A_B * p_B``). The tangent of a pose is
``xi = [omega (rad), v (m)]`` with a right (body-frame) perturbation
``T * Exp(xi)``, GTSAM's convention.

Orientations at the edges (files, the paper) are ZYX Euler angles
``rpy_zyx = [phi, theta, psi]`` with ``R = Rz(phi) Ry(theta) Rx(psi)`` (the paper's
eq. (2), Phi_bb1) or unit quaternions in ``[w, x, y, z]`` order.

The conversions between these (Euler angles, quaternions, matrices, Pinocchio's ``SE3``)
are defined here, but this is not the only module that converts poses. The file formats
convert their own: ``pose_record`` and ``pose_to_dict`` in :mod:`fusion.format.schema`
between a file's pose object and a :class:`~fusion.format.records.PoseRecord`, whose
``pose3`` and ``from_pose3`` go to and from ``gtsam.Pose3``, and the results' ``rpy_zyx``,
converting with the functions here. A few modules call GTSAM's constructors themselves
(``Rot3.Quaternion``, ``Rot3.Ypr``, ``Rot3.toQuaternion``) for a source's own fields or
order (an imported table's ``qw qx qy qz``, a URDF's roll-pitch-yaw), under the same
conventions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import gtsam
import numpy as np
import pinocchio as pin

Pose3 = gtsam.Pose3
Rot3 = gtsam.Rot3


#: Tool pointing down (approach axis -z), its x axis toward the base, as in the Zebra
#: ZERO's home pose: the orientation grid points are touched with and trajectories keep.
R_TOOL_DOWN = gtsam.Rot3.Ry(np.pi)


def rot_from_rpy_zyx(rpy_zyx: Sequence[float]) -> gtsam.Rot3:
    """Rotation ``Rz(phi) Ry(theta) Rx(psi)`` from ``[phi, theta, psi]`` [rad] (paper eq. 2)."""
    phi, theta, psi = (float(a) for a in rpy_zyx)
    return gtsam.Rot3.Ypr(phi, theta, psi)


def rpy_zyx_from_rot(R: gtsam.Rot3) -> np.ndarray:
    """ZYX Euler angles ``[phi, theta, psi]`` [rad] of a rotation (inverse of rot_from_rpy_zyx)."""
    return np.asarray(R.ypr(), dtype=float)


#: Gimbal lock of the ZYX angles: below this ``|cos theta|`` (pitch within about 1e-6 rad
#: of +-90 deg) :func:`rpy_zyx_jacobian` raises and :func:`rpy_zyx_covariance` gives NaN.
#: The Jacobian's entries are ``1 / cos theta`` there: a 1 urad body rotation would move
#: phi and psi by a radian, and at the lock itself only ``phi -+ psi`` is determined.
GIMBAL_LOCK_COS = 1e-6


class GimbalLock(ValueError):
    """The ZYX angles have no derivative: the pitch theta is at +-90 deg (gimbal lock)."""


def rpy_zyx_jacobian(R: gtsam.Rot3) -> np.ndarray:
    """``d[phi, theta, psi] / d omega`` (3x3) of the ZYX angles of ``R * Exp(omega)`` at
    ``omega = 0``: omega [rad] is the right (body-frame) rotation perturbation, the angles
    [rad] are :func:`rpy_zyx_from_rot`'s.

    The body rates of ``R = Rz(phi) Ry(theta) Rx(psi)`` are
    ``omega = E [phi', theta', psi']`` with E's columns ``Rx(psi)^T Ry(theta)^T e_z``,
    ``Rx(psi)^T e_y`` and ``e_x`` (``R^T R' = [omega]x``); this is ``E^-1``::

        [[0, sin psi / cos theta, cos psi / cos theta],
         [0, cos psi,             -sin psi           ],
         [1, sin psi tan theta,   cos psi tan theta  ]]

    (``det E = -cos theta``). At ``theta = psi = 0`` it swaps omega_x and omega_z: phi is
    the rotation about the body z axis, psi the one about x.

    Raises:
        GimbalLock: ``|cos theta| <`` :data:`GIMBAL_LOCK_COS`, where E is singular.
    """
    _, theta, psi = rpy_zyx_from_rot(R)
    cos_theta = math.cos(theta)
    if abs(cos_theta) < GIMBAL_LOCK_COS:
        raise GimbalLock(
            f"the ZYX angles have no derivative at pitch theta = {math.degrees(theta):.6f} deg "
            "(gimbal lock: only phi -+ psi is determined)"
        )
    s, c, t = math.sin(psi), math.cos(psi), math.tan(theta)
    return np.array(
        [
            [0.0, s / cos_theta, c / cos_theta],
            [0.0, c, -s],
            [1.0, s * t, c * t],
        ]
    )


def rpy_zyx_covariance(R: gtsam.Rot3, covariance: np.ndarray) -> np.ndarray:
    """Covariance [rad^2] of the ZYX angles ``[phi, theta, psi]`` of ``R * Exp(omega)``,
    first order: ``J Sigma_omega J^T`` with ``J =`` :func:`rpy_zyx_jacobian` ``(R)``.

    Args:
        R: the rotation (e.g. of ``T_planned_actual``).
        covariance: over the body-frame rotation tangent omega [rad^2] (3x3), or a pose's
            6x6 over ``[omega (rad), v (m)]`` (its omega block is used; the translation
            does not enter the angles).

    Returns:
        The 3x3 covariance; all NaN at gimbal lock (``|cos theta| <``
        :data:`GIMBAL_LOCK_COS`), where the angles have no covariance (phi and psi are not
        separately determined): their sigmas are then NaN (``null`` in results.json).

    Raises:
        ValueError: the covariance is neither 3x3 nor 6x6.
    """
    S = np.asarray(covariance, dtype=float)
    if S.shape not in ((3, 3), (6, 6)):
        raise ValueError(f"a 3x3 or 6x6 tangent covariance was expected, not {S.shape}")
    try:
        J = rpy_zyx_jacobian(R)
    except GimbalLock:
        return np.full((3, 3), np.nan)
    return J @ S[:3, :3] @ J.T


def rot_from_quaternion_wxyz(q_wxyz: Sequence[float]) -> gtsam.Rot3:
    """Rotation from a quaternion ``[w, x, y, z]``; the caller has checked it is unit."""
    w, x, y, z = (float(c) for c in q_wxyz)
    return gtsam.Rot3.Quaternion(w, x, y, z)


def quaternion_wxyz_from_rot(R: gtsam.Rot3) -> np.ndarray:
    """Unit quaternion ``[w, x, y, z]`` of a rotation, with ``w >= 0`` (one sign, always)."""
    q = R.toQuaternion()
    wxyz = np.array([q.w(), q.x(), q.y(), q.z()], dtype=float)
    return -wxyz if wxyz[0] < 0 else wxyz


def pose(position: Sequence[float], R: gtsam.Rot3 | None = None) -> gtsam.Pose3:
    """Pose from a position [m] and a rotation (identity when omitted)."""
    return gtsam.Pose3(R if R is not None else gtsam.Rot3(), np.asarray(position, dtype=float))


def pose_from_rpy_zyx(position: Sequence[float], rpy_zyx: Sequence[float]) -> gtsam.Pose3:
    """Pose from a position [m] and ZYX Euler angles [rad]."""
    return pose(position, rot_from_rpy_zyx(rpy_zyx))


def pose_to_pin(T: gtsam.Pose3) -> pin.SE3:
    """The same transform as a Pinocchio SE3."""
    return pin.SE3(T.rotation().matrix(), T.translation())


def pose_from_pin(M: pin.SE3) -> gtsam.Pose3:
    """The same transform as a gtsam Pose3."""
    return gtsam.Pose3(gtsam.Rot3(M.rotation), np.asarray(M.translation, dtype=float))


def pose_from_matrix(H: np.ndarray) -> gtsam.Pose3:
    """Pose from a 4x4 homogeneous matrix (paper eq. 1)."""
    return gtsam.Pose3(np.asarray(H, dtype=float))


def skew(a: Sequence[float]) -> np.ndarray:
    """The cross-product matrix ``[a]x`` with ``[a]x b = a x b``."""
    return gtsam.Rot3.Hat(np.asarray(a, dtype=float))


#: ``[p]x`` as a gather of p's components (row-major), and their signs.
_SKEW_COMPONENTS = np.array([0, 2, 1, 2, 0, 0, 1, 0, 0])
_SKEW_SIGNS = np.array([0.0, -1.0, 1.0, 1.0, 0.0, -1.0, -1.0, 1.0, 0.0])


def skew_rows(p: np.ndarray) -> np.ndarray:
    """``[p_i]x`` for each row of an (n, 3) array, shape (n, 3, 3)."""
    p = np.asarray(p, dtype=float)
    return (p[:, _SKEW_COMPONENTS] * _SKEW_SIGNS).reshape(-1, 3, 3)


def stack_times(A: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``A[i] @ M`` for a stack A (N, n, k) and one matrix M (k, m), as one matrix product
    (NumPy's broadcast ``A @ M`` loops over the stack: several times slower for 3x3)."""
    return (A.reshape(-1, A.shape[-1]) @ M).reshape(len(A), A.shape[1], M.shape[-1])


def retract(T: gtsam.Pose3, xi: np.ndarray) -> gtsam.Pose3:
    """``T * Exp(xi)``, xi = [omega, v] (right perturbation)."""
    return T.compose(gtsam.Pose3.Expmap(np.asarray(xi, dtype=float)))


def local(T_a: gtsam.Pose3, T_b: gtsam.Pose3) -> np.ndarray:
    """``Log(T_a^-1 T_b)``: the tangent xi with ``T_b = T_a * Exp(xi)``."""
    return gtsam.Pose3.Logmap(T_a.between(T_b))


def rotation_angle(R_a: gtsam.Rot3, R_b: gtsam.Rot3) -> float:
    """Angle [rad] of ``R_a^T R_b``."""
    return math.hypot(*gtsam.Rot3.Logmap(R_a.between(R_b)))


def adjoint_v_omega(T: gtsam.Pose3) -> np.ndarray:
    """Adjoint of T acting on twists ordered ``[v, omega]`` (paper eq. 38, 43; Murray et al.).

    ``[[R, [p]x R], [0, R]]``: Pinocchio's ``SE3.action``. GTSAM's ``AdjointMap`` uses
    ``[omega, v]``; the paper and Pinocchio's Jacobians use ``[v, omega]``.
    """
    return np.asarray(pose_to_pin(T).action)


# -- many poses at once (the factor graph's blocks) -------------------------------------------

#: Below these rotation angles [rad] the series forms (to the 4th order, error below 1e-14
#: there) are used: the closed forms cancel (the Jacobian's sooner).
_SERIES_ANGLE = 0.01
_SERIES_ANGLE_JACOBIAN = 0.05
#: Beyond this angle [rad] a rotation's log is left to GTSAM (its axis needs care near pi).
_NEAR_PI = 3.0


def pose_logs(H: np.ndarray) -> np.ndarray:
    """``Pose3.Logmap`` of many 4x4 poses (N, 4, 4): ``[omega, v]`` (N, 6), where
    ``omega = Log(R)`` and ``v = V(omega)^-1 t`` (the exact SE(3) log, GTSAM's).

    ``V^-1 = I - K/2 + c K^2`` (``K = [omega]x``) is applied as vectors, with
    ``K t = omega x t`` and ``K^2 t = omega (omega . t) - |omega|^2 t``: no stack of 3x3
    matrices (half of what this cost)."""
    H = np.asarray(H, dtype=float)
    R, t = H[:, :3, :3], H[:, :3, 3]
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    vee = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    scale, c = _where_small(theta, _SERIES_ANGLE, _log_series, _log_closed_forms)
    omega = scale[:, None] * vee
    dot = np.einsum("ij,ij->i", omega, t)
    norm2 = np.einsum("ij,ij->i", omega, omega)
    v = t - 0.5 * cross_rows(omega, t) + c[:, None] * (omega * dot[:, None] - norm2[:, None] * t)
    logs = np.concatenate([omega, v], axis=1)
    for i in np.flatnonzero(theta > _NEAR_PI):
        logs[i] = gtsam.Pose3.Logmap(gtsam.Pose3(H[i]))
    return logs


def _log_series(t2: np.ndarray) -> tuple[np.ndarray, ...]:
    """:func:`pose_logs`' ``theta / (2 sin theta)`` and ``c``, series in theta^2."""
    return 0.5 + t2 / 12.0 + 7.0 * t2**2 / 720.0, 1.0 / 12.0 + t2 / 720.0 + t2**2 / 30240.0


def _log_closed_forms(theta: np.ndarray) -> tuple[np.ndarray, ...]:
    """The same in closed form, ``c = (1 - theta sin / (2 (1 - cos))) / theta^2``."""
    s = np.sin(theta)
    return theta / (2.0 * s), (1.0 - theta * s / (2.0 * (1.0 - np.cos(theta)))) / theta**2


def cross_columns(a: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``[a]x B``: ``a`` crossed with each column of ``B``, for one (3,), (3, k) or a stack
    (N, 3), (N, 3, k) (broadcast), without a batched matrix product."""
    a0, a1, a2 = (a[..., j, None] for j in range(3))
    b0, b1, b2 = B[..., 0, :], B[..., 1, :], B[..., 2, :]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-2)


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a[i] x b[i]`` (N, 3), without ``np.cross``'s axis handling."""
    return np.stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ],
        axis=1,
    )


def _jacobian_series(f2: np.ndarray) -> tuple[np.ndarray, ...]:
    """:func:`pose_log_derivatives`' coefficients q1, q2, q3 and c, series in phi^2."""
    return (
        1.0 / 6.0 - f2 / 120.0 + f2**2 / 5040.0,
        -1.0 / 24.0 + f2 / 720.0 - f2**2 / 40320.0,
        1.0 / 120.0 - f2 / 2520.0 + f2**2 / 120960.0,
        1.0 / 12.0 + f2 / 720.0 + f2**2 / 30240.0 + f2**3 / 1209600.0,
    )


def _jacobian_closed_forms(p: np.ndarray) -> tuple[np.ndarray, ...]:
    """The same coefficients in closed form, at the angles ``p`` (not small)."""
    s, cos = np.sin(p), np.cos(p)
    quartic = (1.0 - p**2 / 2.0 - cos) / p**4
    return (
        (p - s) / p**3,
        quartic,
        -0.5 * (quartic - 3.0 * (p - s - p**3 / 6.0) / p**5),
        (1.0 - p * s / (2.0 * (1.0 - cos))) / p**2,
    )


def _where_small(phi: np.ndarray, threshold: float, series, closed) -> tuple[np.ndarray, ...]:
    """``series(phi^2)`` below ``threshold``, ``closed(phi)`` above, each evaluated only
    when some angle needs it (residual rotations are mostly small)."""
    small = phi < threshold
    if small.all():
        return series(phi**2)
    if not small.any():
        return closed(phi)
    p = np.where(small, 1.0, phi)
    return tuple(np.where(small, a, b) for a, b in zip(series(phi**2), closed(p), strict=True))


def pose_log_derivatives(xi: np.ndarray) -> np.ndarray:
    """``Pose3.LogmapDerivative`` of many tangents (N, 6): the inverse of the right
    Jacobian ``[[J_w, 0], [Q, J_w]]`` (GTSAM's ``ExpmapDerivative``, its Q), that is
    ``[[J_w^-1, 0], [-J_w^-1 Q J_w^-1, J_w^-1]]``.

    ``J_w^-1 = I + W/2 + c W^2`` in closed form (Barfoot, *State Estimation for Robotics*,
    eq. 7.86; ``c`` as in :func:`pose_logs`), and GTSAM's Q with its products of skew
    matrices reduced by ``[a]x [b]x = b a^T - (a.b) I`` to outer products: NumPy's
    batched ``inv`` and 3x3 ``matmul`` calls were most of the 260 us this took on 205
    readings."""
    xi = np.asarray(xi, dtype=float)
    w, v = xi[:, :3], xi[:, 3:]
    W, V = skew_rows(w), skew_rows(v)
    f2 = np.einsum("ij,ij->i", w, w)
    q1, q2, q3, c = _where_small(
        np.sqrt(f2), _SERIES_ANGLE_JACOBIAN, _jacobian_series, _jacobian_closed_forms
    )
    d = np.einsum("ij,ij->i", w, v)
    WW = w[:, :, None] * w[:, None, :] - f2[:, None, None] * np.eye(3)
    # With d = w.v: WV + VW = v w^T + w v^T - 2d I, WVW = -d W, W^2 V + V W^2 = -d W - |w|^2 V
    # and WVW W = W W V W = -d W^2, so GTSAM's
    # Q = -V/2 + q1 (WV + VW - WVW) + q2 (W^2 V + V W^2 - 3 WVW) + q3 (WVW W + W W V W) is
    Q = (
        (-0.5 - q2 * f2)[:, None, None] * V
        + (d * (q1 + 2.0 * q2))[:, None, None] * W
        + q1[:, None, None] * (v[:, :, None] * w[:, None, :] + w[:, :, None] * v[:, None, :])
        - (2.0 * q1 * d)[:, None, None] * np.eye(3)
        - (2.0 * q3 * d)[:, None, None] * WW
    )
    J_w_inv = np.eye(3) + 0.5 * W + c[:, None, None] * WW
    J = np.zeros((len(xi), 6, 6))
    J[:, :3, :3] = J[:, 3:, 3:] = J_w_inv
    J[:, 3:, :3] = -J_w_inv @ Q @ J_w_inv
    return J


def inverse_adjoints(H: np.ndarray) -> np.ndarray:
    """``Ad(T^-1)`` (N, 6, 6) over ``[omega, v]`` of many 4x4 poses ``T`` (N, 4, 4)."""
    R_T = np.transpose(H[:, :3, :3], (0, 2, 1))
    p = -(R_T @ H[:, :3, 3:])[:, :, 0]
    Ad = np.zeros((len(H), 6, 6))
    Ad[:, :3, :3] = Ad[:, 3:, 3:] = R_T
    Ad[:, 3:, :3] = skew_rows(p) @ R_T
    return Ad


def inverse_cholesky(covariances: np.ndarray) -> np.ndarray:
    """Whitening matrices ``W = chol(Sigma)^-1`` (lower triangular, ``W Sigma W^T = I``) of
    a stack of covariances (n, d, d).

    3x3 stacks, what every point and camera block holds, use the closed-form factor: NumPy's
    batched ``cholesky`` and ``inv`` cost about 30 us on 50 readings, most of a camera
    block's setup, where these few products take about half that. Other sizes go to NumPy.

    Raises:
        numpy.linalg.LinAlgError: a covariance is not positive definite (as NumPy does).
    """
    S = np.asarray(covariances, dtype=float)
    if S.ndim != 3 or S.shape[1:] != (3, 3) or len(S) == 0:
        return np.linalg.inv(np.linalg.cholesky(S))
    s00, _, _, s10, s11, _, s20, s21, s22 = S.reshape(-1, 9).T
    # Each pivot is checked before it is used: a covariance that is not positive definite
    # goes to NumPy, which raises (or factors it where rounding favours it).
    if not s00.min() > 0:
        return np.linalg.inv(np.linalg.cholesky(S))
    w00 = 1.0 / np.sqrt(s00)
    c10, c20 = s10 * w00, s20 * w00
    d11 = s11 - c10 * c10
    if not d11.min() > 0:
        return np.linalg.inv(np.linalg.cholesky(S))
    w11 = 1.0 / np.sqrt(d11)
    c21 = (s21 - c20 * c10) * w11
    d22 = s22 - c20 * c20 - c21 * c21
    if not d22.min() > 0:
        return np.linalg.inv(np.linalg.cholesky(S))
    w22 = 1.0 / np.sqrt(d22)
    W = np.zeros((len(S), 9))
    W[:, 0], W[:, 4], W[:, 8] = w00, w11, w22
    W[:, 3] = -c10 * w00 * w11
    W[:, 7] = -c21 * w11 * w22
    W[:, 6] = (c10 * c21 * w11 - c20) * w00 * w22
    return W.reshape(-1, 3, 3)
