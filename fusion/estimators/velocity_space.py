"""Calibration in the velocity space (paper §5.2, eq. 31-37).

The base error is estimated implicitly, as the rigid-body motion ``T_c(t)`` driven by a
piecewise-constant velocity ``v_bar_c = (v_c, omega_c)`` over a horizon ``[0, T]``
(paper eq. 31-32):

    p_c_dot = v_c,                 p_c(0) = 0,    p_c(T) = p_bb1
    R_c_dot = [omega_c]x R_c,      R_c(0) = I,    R_c(T) = R_bb1

(``v_c`` [m/s] and ``omega_c`` [rad/s] in planned-frame axes). So ``T_c(T)`` *is* the
estimate of ``T_planned_actual`` (the paper's T_bb1).

Frames — the relation implemented. The moving frame ``T_c(t)`` carries the grid poses
measured in the actual frame: each calibration point rides with it,

    p_i(t) = T_c(t) * p_actual_i,      R_i(t) = R_c(t) R_actual_tip_i,

so ``x(0) = x_actual,grid`` (tip poses from encoders + FK) and the target at ``T`` is
``x_planned,grid`` (the grid as surveyed in the planned frame). Since
``p_planned_i = T_planned_actual * p_actual_i`` (paper eq. 3, the encoder model's
residual), reaching the target makes ``T_c(T) = T_planned_actual`` — the boundary values of
eq. (31)-(32). (The paper names the planned grid ``x_0`` and the actual one ``x_d`` in
eq. (36); a motion in that direction would end at ``T_bb1^-1``, contradicting eq. (31)-(32),
so the direction here is the one (31)-(32) and §5.3's ``T_be = T_c T_b1e`` need.)

The stacked state (eq. 35) is ``x = [p_c, q_c, p_1 .. p_N, q_i (points with an
orientation)]`` — the paper's stack with its reference pose ``x_lambda1`` taken as the
moving frame's own pose (eq. 33-34), so eq. (31) holds literally, and positions and
quaternions grouped (a permutation of the paper's interleaving). Its dynamics, the rows of
``J_bar``:

    p_c_dot = v_c,   q_c_dot = 1/2 J_q^T(q_c) omega_c,
    p_i_dot = v_c + (p_c - p_i) x omega_c,   q_i_dot = 1/2 J_q^T(q_i) omega_c      (eq. 34-35)

with ``J_q^T(q) = [-eps^T; eta I - [eps]x]`` for ``q = [eta, eps]`` (``[w, x, y, z]``), the
spatial quaternion rate ``q_dot = 1/2 [0, omega] * q``. For a constant twist the flow is
exact (``R_c <- Exp(omega h) R_c``, ``p_c <- p_c + v h``, points rigidly attached), and so
are its derivatives ``Psi``, ``Gamma`` (eq. 28), in closed form: every point moves with the
same rotation, so ``Psi`` is block-diagonal in one 3x3 and one 4x4 block plus the ``p_c``
coupling ``I - Exp(omega h)``. The generic solver (:mod:`fusion.replan.control_space`) does
the Newton iteration (eq. 37). ``D_M`` has rank 6 (one rigid motion), so the
pseudo-inverse's step is the Gauss-Newton step of the unweighted least-squares problem
``sum ||p_i(T) - p_planned_i||^2 + ||q_i(T) - q_planned_i||^2``: exact on consistent
(noise-free) data; with noise it is that least-squares fit, not the ML estimate.

Quaternion signs: ``q`` and ``-q`` are one rotation, but the stacked target must be one
vector. Each planned quaternion's sign is chosen so that the rotation it implies,
``q_planned_i * q_actual_i^-1``, has the same sign for all points (the one with ``w >= 0``
for the first point: the motion takes the short way, angle <= pi). A quaternion given with
the other sign gives the same answer.

After the horizon the twist is zero and ``T_c`` stays at the estimate (§5.3, eq. 43-44).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from fusion.control_newton import ControlSpaceProblem, ControlSpaceSolution, solve
from fusion.errors import DegenerateGrid, UsageError
from fusion.estimators.base import (
    Estimate,
    covariance_from_information,
    fisher_information,
    residual_statistics,
    sensors_of,
)
from fusion.geometry import quaternion_wxyz_from_rot, rot_from_quaternion_wxyz, skew, skew_rows
from fusion.sensors.base import MeasurementModel
from fusion.sensors.encoders import EncoderMeasurement

#: Default horizon [s] and intervals: Fig. 5 shows the first 5 s.
HORIZON = 5.0
INTERVALS = 50
#: Singular-value ratio below which the grid leaves a rigid-motion direction open.
RANK_LIMIT = 1e-9

# -- quaternion kinematics (paper eq. 34), q = [w, x, y, z] ------------------------------------


def _jq_t(q: np.ndarray) -> np.ndarray:
    """``J_q^T(q) = [-eps^T; eta I - [eps]x]``, shape (..., 4, 3): ``[0, w] * q = J_q^T w``."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    J = np.empty((*q.shape[:-1], 4, 3))
    J[..., 0, 0], J[..., 0, 1], J[..., 0, 2] = -x, -y, -z
    J[..., 1, 0], J[..., 1, 1], J[..., 1, 2] = w, z, -y
    J[..., 2, 0], J[..., 2, 1], J[..., 2, 2] = -z, w, x
    J[..., 3, 0], J[..., 3, 1], J[..., 3, 2] = y, -x, w
    return J


def _left(q: np.ndarray) -> np.ndarray:
    """The 4x4 matrix ``L(q)`` with ``L(q) r = q * r`` (Hamilton product)."""
    w, x, y, z = (float(c) for c in q)
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def _exp_quaternion(phi: np.ndarray) -> np.ndarray:
    """The quaternion of ``Exp(phi)`` continuous from identity: ``w = cos(|phi| / 2)``.

    (scipy's ``Rotation.from_rotvec(phi).as_quat(scalar_first=True)`` is the same maths at
    ten times the cost per call, and this runs once per interval of every rollout.)
    """
    q = quaternion_wxyz_from_rot(gtsam.Rot3.Expmap(phi))  # w >= 0
    return -q if np.linalg.norm(phi) > np.pi else q


# -- the grid in both frames ----------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class GridPoses:
    """The calibration points in both frames (paper §5.2, ``x_grid``).

    Attributes:
        p_actual: tip positions [m] in the actual frame (encoders + FK), shape (N, 3).
        p_planned: the grid points [m] in the planned frame, shape (N, 3).
        oriented: indices of the points whose orientation is known, shape (K,).
        q_actual: tip orientations (actual frame) of those points, ``[w, x, y, z]`` (K, 4).
        q_planned: their planned-frame orientations, shape (K, 4). Either sign of any
            quaternion will do: :func:`velocity_space_problem` makes the target's signs
            consistent (:func:`consistent_signs`).
    """

    p_actual: np.ndarray
    p_planned: np.ndarray
    oriented: np.ndarray
    q_actual: np.ndarray
    q_planned: np.ndarray

    def __post_init__(self) -> None:
        N = len(np.asarray(self.p_actual))
        K = len(np.asarray(self.oriented))
        shapes = {
            "p_actual": (N, 3),
            "p_planned": (N, 3),
            "oriented": (K,),
            "q_actual": (K, 4),
            "q_planned": (K, 4),
        }
        for name, shape in shapes.items():
            value = np.array(getattr(self, name), dtype=int if name == "oriented" else float)
            if value.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {value.shape}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def size(self) -> int:
        """N, the number of points."""
        return len(self.p_actual)


#: What the calibration takes grid poses from.
PoseSource = (
    Sequence[MeasurementModel] | tuple[Sequence[gtsam.Pose3], Sequence[gtsam.Pose3]] | GridPoses
)


def grid_poses(source: PoseSource) -> GridPoses:
    """The grid from encoder models, or ``(planned poses, actual poses)`` (Pose3 lists).

    A :class:`GridPoses` is returned as it is.

    Encoder models give ``p_actual_tip``/``R_actual_tip`` (FK) and ``p_planned_grid``/
    ``R_planned_grid`` (a point without orientation contributes its position only).
    Other models are not grid poses: pass the encoder readings (:func:`encoder_models`).
    """
    if isinstance(source, GridPoses):
        return source
    if (
        isinstance(source, tuple)
        and len(source) == 2
        and not isinstance(source[0], MeasurementModel)
    ):
        planned, actual = source
        if len(planned) != len(actual):
            raise ValueError(f"{len(planned)} planned poses but {len(actual)} actual poses")
        pairs = [
            (T_p.translation(), T_p.rotation(), T_a.translation(), T_a.rotation())
            for T_p, T_a in zip(planned, actual, strict=True)
        ]
    else:
        models = list(source)
        if not all(isinstance(m, EncoderMeasurement) for m in models):
            raise UsageError(
                "the velocity-space calibration takes grid poses from encoder readings",
                value=sorted({type(m).__name__ for m in models}),
                expected="EncoderMeasurement models only (see encoder_models)",
            )
        pairs = [
            (m.p_planned_grid, m.R_planned_grid, m.p_actual_tip, m.R_actual_tip) for m in models
        ]
    return _grid_from_pairs(pairs)


def _grid_from_pairs(pairs) -> GridPoses:
    oriented = np.array([i for i, pair in enumerate(pairs) if pair[1] is not None], dtype=int)
    q_actual = np.array([quaternion_wxyz_from_rot(pairs[i][3]) for i in oriented]).reshape(-1, 4)
    q_planned = np.array([quaternion_wxyz_from_rot(pairs[i][1]) for i in oriented]).reshape(-1, 4)
    return GridPoses(
        p_actual=np.array([pair[2] for pair in pairs], dtype=float).reshape(-1, 3),
        p_planned=np.array([pair[0] for pair in pairs], dtype=float).reshape(-1, 3),
        oriented=oriented,
        q_actual=q_actual,
        q_planned=q_planned,
    )


def consistent_signs(q_actual: np.ndarray, q_planned: np.ndarray) -> np.ndarray:
    """``q_planned`` with each sign chosen so ``q_planned_i * q_actual_i^-1`` agree.

    The implied rotations are compared with the first point's, taken with ``w >= 0``;
    shapes (K, 4), ``[w, x, y, z]``. Returns a new array.
    """
    q_planned = np.array(q_planned, dtype=float).reshape(-1, 4)
    if len(q_planned) == 0:
        return q_planned
    conjugate = np.asarray(q_actual, dtype=float) * np.array([1.0, -1.0, -1.0, -1.0])
    implied = np.array([_left(qp) @ qc for qp, qc in zip(q_planned, conjugate, strict=True)])
    reference = implied[0] if implied[0, 0] >= 0 else -implied[0]
    signs = np.where(implied @ reference < 0, -1.0, 1.0)
    return q_planned * signs[:, None]


# -- the stacked system (paper eq. 35) -----------------------------------------------------


@dataclass(frozen=True)
class _Layout:
    """Where each part sits in ``x = [p_c, q_c, p_1..p_N, q_(oriented)]``."""

    N: int
    K: int

    @property
    def n(self) -> int:
        return 7 + 3 * self.N + 4 * self.K

    @property
    def P(self) -> slice:
        return slice(7, 7 + 3 * self.N)

    @property
    def Q(self) -> slice:
        return slice(7 + 3 * self.N, self.n)

    def split(self, x: np.ndarray):
        """``p_c (3,), q_c (4,), P (N, 3), Q (K, 4)``, views into x."""
        return x[:3], x[3:7], x[self.P].reshape(self.N, 3), x[self.Q].reshape(self.K, 4)


def _omega_matrix(omega: np.ndarray) -> np.ndarray:
    """``Omega(w)`` with ``Omega(w) q = [0, w] * q`` (so ``q_dot = 1/2 Omega q``)."""
    return _left(np.concatenate([[0.0], omega]))


def _dynamics(layout: _Layout):
    """``f``, ``A = df/dx`` and ``B = df/du = J_bar`` of eq. (35)."""

    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:  # x_dot = J_bar v_c, paper eq. (35)
        v, omega = u[:3], u[3:]
        p_c, q_c, P, Q = layout.split(x)
        Omega = _omega_matrix(omega)
        return np.concatenate(
            [
                v,
                0.5 * Omega @ q_c,
                (v + np.cross(omega, P - p_c)).ravel(),
                0.5 * (Q @ Omega.T).ravel(),
            ]
        )

    def dfdx(x: np.ndarray, u: np.ndarray) -> np.ndarray:  # A_bar of §5.2
        omega = u[3:]
        A = np.zeros((layout.n, layout.n))
        W, half_Omega = skew(omega), 0.5 * _omega_matrix(omega)
        A[3:7, 3:7] = half_Omega
        A[layout.P, layout.P] = np.kron(np.eye(layout.N), W)
        A[layout.P, :3] = np.tile(-W, (layout.N, 1))
        A[layout.Q, layout.Q] = np.kron(np.eye(layout.K), half_Omega)
        return A

    def dfdu(x: np.ndarray, u: np.ndarray) -> np.ndarray:  # J_bar, paper eq. (35)
        p_c, q_c, P, Q = layout.split(x)
        B = np.zeros((layout.n, 6))
        B[:3, :3] = np.eye(3)
        B[3:7, 3:] = 0.5 * _jq_t(q_c)
        B[layout.P, :3] = np.tile(np.eye(3), (layout.N, 1))
        B[layout.P, 3:] = skew_rows(p_c - P).reshape(-1, 3)
        B[layout.Q, 3:] = 0.5 * _jq_t(Q).reshape(-1, 3)
        return B

    return f, dfdx, dfdu


def _exact_flow(layout: _Layout):
    """The exact flow of eq. (35) under a constant twist over ``h``, and with Psi, Gamma."""

    def advance(x: np.ndarray, u: np.ndarray, h: float):
        v, omega = u[:3], u[3:]
        p_c, q_c, P, Q = layout.split(x)
        phi = omega * h
        E = gtsam.Rot3.Expmap(phi).matrix()
        L = _left(_exp_quaternion(phi))
        p_c1 = p_c + h * v  # paper eq. (31); q_c and q_i by eq. (34), exactly
        P1 = p_c1 + (P - p_c) @ E.T
        x1 = np.concatenate([p_c1, L @ q_c, P1.ravel(), (Q @ L.T).ravel()])
        return x1, E, L

    def flow(x: np.ndarray, u: np.ndarray, h: float) -> np.ndarray:
        return advance(x, u, h)[0]

    def discretize(x: np.ndarray, u: np.ndarray, h: float):
        x1, E, L = advance(x, u, h)
        J_l = h * gtsam.Rot3.ExpmapDerivative(u[3:] * h).T  # Exp(phi + h dw) ~ Exp(J_l dw) Exp(phi)
        return x1, _RigidPsi(layout, E, L), _gamma(layout, h, J_l, x1)

    return flow, discretize


class _RigidPsi:
    """``Psi(k) = d x(k+1) / d x(k)`` of the rigid flow, kept in its blocks.

    ``[[I, 0, 0, 0], [0, L, 0, 0], [(I - E) per point, 0, diag(E), 0], [0, 0, 0, diag(L)]]``
    with ``E = Exp(omega h)`` and ``L`` the left product by its quaternion: every point
    turns with the same rotation and shifts with the frame origin. ``S @ psi`` costs
    O(rows n) instead of a dense O(rows n^2) product (numpy defers ``@`` to it).
    """

    __array_ufunc__ = None

    def __init__(self, layout: _Layout, E: np.ndarray, L: np.ndarray) -> None:
        self.layout, self.E, self.L = layout, E, L
        self.shape = (layout.n, layout.n)

    def __rmatmul__(self, S: np.ndarray) -> np.ndarray:
        layout, r = self.layout, S.shape[0]
        S_P = S[:, layout.P].reshape(r, layout.N, 3)
        out = np.empty_like(S)
        out[:, :3] = S[:, :3] + S_P.sum(axis=1) @ (np.eye(3) - self.E)
        out[:, 3:7] = S[:, 3:7] @ self.L
        out[:, layout.P] = (S_P @ self.E).reshape(r, -1)
        out[:, layout.Q] = (S[:, layout.Q].reshape(r, layout.K, 4) @ self.L).reshape(r, -1)
        return out

    def toarray(self) -> np.ndarray:
        """The dense (n, n) matrix."""
        return np.eye(self.layout.n) @ self


def _gamma(layout: _Layout, h: float, J_l: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """``d x(k+1) / d [v, omega]``: ``J_bar`` at the interval's end, omega through ``J_l``."""
    p_c1, q_c1, P1, Q1 = layout.split(x1)
    Gamma = np.zeros((layout.n, 6))
    Gamma[:3, :3] = h * np.eye(3)
    Gamma[3:7, 3:] = 0.5 * _jq_t(q_c1) @ J_l
    Gamma[layout.P, :3] = np.tile(h * np.eye(3), (layout.N, 1))
    Gamma[layout.P, 3:] = (skew_rows(p_c1 - P1) @ J_l).reshape(-1, 3)
    Gamma[layout.Q, 3:] = (0.5 * _jq_t(Q1) @ J_l).reshape(-1, 3)
    return Gamma


def velocity_space_problem(
    grid: GridPoses, *, horizon: float = HORIZON, M: int = INTERVALS
) -> ControlSpaceProblem:
    """The §5.2 steering problem: move the actual-frame grid onto the planned grid by ``T``.

    ``x(0) = [0, (1, 0, 0, 0), p_actual, q_actual]``; ``eps = x(T)[grid] - [p_planned,
    q_planned]`` (paper eq. 36; positions [m], quaternions unitless; the planned quaternions'
    signs made consistent with the actual ones, :func:`consistent_signs`); controls
    ``[v_c (m/s), omega_c (rad/s)]`` per interval; exact interval flow.
    """
    layout = _Layout(grid.size, len(grid.oriented))
    f, dfdx, dfdu = _dynamics(layout)
    flow, discretize = _exact_flow(layout)
    x0 = np.concatenate([np.zeros(3), [1.0, 0, 0, 0], grid.p_actual.ravel(), grid.q_actual.ravel()])
    q_planned = consistent_signs(grid.q_actual, grid.q_planned)
    x_desired = np.concatenate([grid.p_planned.ravel(), q_planned.ravel()])
    selection = np.hstack([np.zeros((layout.n - 7, 7)), np.eye(layout.n - 7)])
    return ControlSpaceProblem(
        f=f,
        dfdx=dfdx,
        dfdu=dfdu,
        x0=x0,
        control_dim=6,
        horizon=horizon,
        M=M,
        x_desired=x_desired,
        task=lambda x: x[7:],
        task_jacobian=lambda x: selection,
        flow=flow,
        discretize=discretize,
    )


def check_grid(grid: GridPoses) -> None:
    """Raise DegenerateGrid when no rigid motion is fixed by the grid (too few / collinear)."""
    rows = [np.hstack([np.eye(3), -skew(p)]) for p in grid.p_actual]
    rows += [np.hstack([np.zeros((4, 3)), 0.5 * _jq_t(q)]) for q in grid.q_actual]
    s = np.linalg.svd(np.vstack(rows), compute_uv=False) if rows else np.zeros(1)
    if len(s) < 6 or s[-1] <= RANK_LIMIT * s[0]:
        raise DegenerateGrid(
            "the grid poses cannot determine the base error",
            value=f"{grid.size} points, {len(grid.oriented)} with orientation",
            expected=">= 3 non-collinear points, or one point with its orientation",
        )


# -- the result ------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class VelocitySpaceCalibration:
    """The calibration motion ``T_c(t)`` and the base error it ends at (paper eq. 31-37).

    Attributes:
        horizon: ``T`` [s]; the twist is zero from ``T`` on.
        M: the number of intervals (length ``horizon / M`` each).
        twists: ``[v_c (m/s), omega_c (rad/s)]`` per interval, shape (M, 6), planned-frame
            axes (paper Fig. 5 a, b); read-only.
        knots: ``T_c(t_k)`` at the interval boundaries, ``M + 1`` poses, identity first.
        T_planned_actual: the estimate, ``T_c(T)``.
        eps_history: ``||eps||`` per Newton iteration (eq. 36-37), initial first.
        converged: whether the solver's stopping test was met.
        iterations: Newton iterations performed.
        history: ``T_c(T)`` after each iteration, identity (``u = 0``) first.
        solution: the generic solver's full output (controls, states, steps).
    """

    horizon: float
    M: int
    twists: np.ndarray
    knots: tuple[gtsam.Pose3, ...]
    T_planned_actual: gtsam.Pose3
    eps_history: np.ndarray
    converged: bool
    iterations: int
    history: tuple[gtsam.Pose3, ...] = ()
    solution: ControlSpaceSolution | None = field(default=None, repr=False)

    @classmethod
    def from_twists(
        cls, horizon: float, twists: np.ndarray, **fields: object
    ) -> VelocitySpaceCalibration:
        """Integrate (M, 6) twists into ``T_c`` (eq. 31-32); the rest of the fields as given.

        Defaults for a bare motion: no iterations, converged, ``eps_history`` empty.
        """
        twists = np.array(twists, dtype=float)
        if twists.ndim != 2 or twists.shape[1] != 6 or len(twists) == 0:
            raise ValueError(f"twists must have shape (M, 6), got {twists.shape}")
        twists.setflags(write=False)
        h = horizon / len(twists)
        knots = [gtsam.Pose3()]
        for twist in twists:
            knots.append(_advance(knots[-1], twist, h))
        fields = {"eps_history": np.zeros(0), "converged": True, "iterations": 0} | fields
        return cls(
            horizon=float(horizon),
            M=len(twists),
            twists=twists,
            knots=tuple(knots),
            T_planned_actual=knots[-1],
            **fields,
        )

    @property
    def times(self) -> np.ndarray:
        """The interval boundaries ``t_k`` [s], shape (M + 1,)."""
        return np.linspace(0.0, self.horizon, self.M + 1)

    def _interval(self, t: float) -> int | None:
        """The interval holding ``t`` (``[t_k, t_k+1)``), or None outside ``[0, T)``."""
        if not 0.0 <= t < self.horizon:
            return None
        return min(int(t / (self.horizon / self.M)), self.M - 1)

    def twist_at(self, t: float) -> np.ndarray:
        """``[v_c, omega_c]`` at time ``t`` [s], shape (6,): piecewise constant, zero outside
        ``[0, T)`` (eq. 31-32: ``p_c_dot = v_c``, ``R_c_dot = [omega_c]x R_c``)."""
        k = self._interval(float(t))
        return np.zeros(6) if k is None else self.twists[k].copy()

    def spatial_twist_at(self, t: float) -> np.ndarray:
        """The spatial velocity of ``T_c`` (Murray et al.), ``[v_c - omega_c x p_c, omega_c]``.

        ``(dT_c/dt) T_c^-1`` as a ``[v, omega]`` twist: the ``v_c`` for which eq. (43),
        ``V_be = V_c + Ad_Tc V_b1e``, holds exactly with spatial velocities.
        """
        twist = self.twist_at(t)
        p_c = np.asarray(self.transform_at(t).translation())
        twist[:3] -= np.cross(twist[3:], p_c)
        return twist

    def transform_at(self, t: float) -> gtsam.Pose3:
        """``T_c(t)``: identity for ``t <= 0``, the estimate for ``t >= T`` (eq. 31-32)."""
        t = float(t)
        if t >= self.horizon:
            return self.knots[-1]
        k = self._interval(t)
        if k is None:
            return self.knots[0]
        return _advance(self.knots[k], self.twists[k], t - k * self.horizon / self.M)

    def control_signals(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Paper Fig. 5 (a, b): ``(t_k (M + 1,) [s], v_c (M, 3) [m/s], omega_c (M, 3) [rad/s])``.

        Piecewise constant: plot with ``plt.stairs(v_c[:, j], t_k)``.
        """
        return self.times, self.twists[:, :3].copy(), self.twists[:, 3:].copy()


def _advance(T: gtsam.Pose3, twist: np.ndarray, s: float) -> gtsam.Pose3:
    """``T_c`` after ``s`` [s] of a constant twist: ``R <- Exp(omega s) R``, ``p <- p + v s``."""
    R = gtsam.Rot3.Expmap(twist[3:] * s).compose(T.rotation())
    return gtsam.Pose3(R, np.asarray(T.translation()) + twist[:3] * s)


def _pose_of_state(x: np.ndarray) -> gtsam.Pose3:
    q = x[3:7] / np.linalg.norm(x[3:7])
    return gtsam.Pose3(rot_from_quaternion_wxyz(q), x[:3])


# -- entry points ----------------------------------------------------------------------------


def calibrate_velocity_space(
    source: PoseSource,
    horizon: float = HORIZON,
    M: int = INTERVALS,
    *,
    u0: np.ndarray | None = None,
    tol: float = 1e-12,
    max_iterations: int = 30,
    step: float = 1.0,
) -> VelocitySpaceCalibration:
    """Estimate ``T_planned_actual`` as the endpoint of a calibration motion (paper §5.2).

    Args:
        source: encoder models (grid poses from FK; see :func:`encoder_models`), or
            ``(planned poses, actual poses)``, two equal-length lists of gtsam.Pose3.
        horizon: ``T`` [s] (Fig. 5: 5 s).
        M: the number of piecewise-constant twists.
        u0: initial twists (M, 6); zero when None (the paper's ``u(0) = 0``).
        tol: stop when ``||eps||`` (eq. 36; m and unitless quaternion parts) is below.
        max_iterations: Newton iterations at most (eq. 37).
        step: the first line-search step (1 = Newton; the paper uses beta = 0.75).

    Raises:
        DegenerateGrid: the points cannot fix a rigid motion.
    """
    grid = grid_poses(source)
    check_grid(grid)
    problem = velocity_space_problem(grid, horizon=horizon, M=M)
    solution = solve(problem, u0, tol=tol, max_iterations=max_iterations, step=step)
    return VelocitySpaceCalibration.from_twists(
        horizon,
        solution.u,
        eps_history=solution.eps_history,
        converged=solution.converged,
        iterations=solution.iterations,
        history=tuple(_pose_of_state(x) for x in solution.final_states),
        solution=solution,
    )


def encoder_models(models: Sequence[MeasurementModel]) -> list[EncoderMeasurement]:
    """The encoder readings among ``models``: the ones that give grid poses."""
    return [m for m in models if isinstance(m, EncoderMeasurement)]


def velocity_space(
    models: Sequence[MeasurementModel],
    *,
    horizon: float = HORIZON,
    M: int = INTERVALS,
    **options: Any,
) -> Estimate:
    """The velocity-space calibration as an estimator (``estimator="velocity-space"``).

    Uses the encoder readings of ``models`` (other sensors give no grid poses; they are
    left out of the estimate, its residuals and its ``sensors``). ``options`` go to
    :func:`calibrate_velocity_space`. See :func:`to_estimate` for the covariance.

    Raises:
        UsageError: no encoder readings.
        DegenerateGrid: the readings cannot fix the base error.
    """
    start = time.perf_counter()
    encoders = encoder_models(models)
    if not encoders:
        raise UsageError(
            "the velocity-space calibration needs encoder readings (grid poses from FK)",
            value=sorted(sensors_of(models)),
            expected="a set with encoder readings",
        )
    calibration = calibrate_velocity_space(encoders, horizon, M, **options)
    return to_estimate(calibration, encoders, elapsed_s=time.perf_counter() - start)


def to_estimate(
    calibration: VelocitySpaceCalibration,
    models: Sequence[MeasurementModel],
    *,
    elapsed_s: float = 0.0,
) -> Estimate:
    """An :class:`Estimate` of a velocity-space calibration from ``models``' readings.

    The covariance (``[omega, v]``, right perturbation) is the inverse of the readings'
    Fisher information ``sum J^T Sigma^-1 J`` at the estimate — the graph estimator's
    (Gauss-Newton) covariance, i.e. the Cramer-Rao bound of the maximum-likelihood
    estimate. The velocity-space estimate is the ML one on consistent (noise-free) data;
    with noise it is the unweighted pose fit, whose true covariance is at least this.
    ``diagnostics`` holds ``eps_history``, ``horizon``, ``M`` and the ``calibration``.
    """
    T = calibration.T_planned_actual
    information = fisher_information(models, T)
    return Estimate(
        estimator="velocity-space",
        T_planned_actual=T,
        covariance=covariance_from_information(information, models, what="the encoder readings"),
        converged=calibration.converged,
        iterations=calibration.iterations,
        history=calibration.history or (T,),
        residuals=residual_statistics(models, T),
        elapsed_s=elapsed_s,
        sensors=sensors_of(models),
        diagnostics={
            "eps_history": [float(e) for e in calibration.eps_history],
            "horizon": calibration.horizon,
            "M": calibration.M,
            "calibration": calibration,
        },
    )
