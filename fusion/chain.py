"""The serial chain with corrected joint origins: forward kinematics and its Jacobians.

A kinematic calibration estimates a correction of each joint's URDF origin (the unknown
``joint-origins``, :mod:`fusion.estimators.joint`): joint ``j``'s placement in its parent
(fixed joints before it folded in by Pinocchio) becomes ``origin_j Exp(delta_j)``,
``delta_j = [omega, v]`` (GTSAM's tangent), so the tip is (the paper's eq. 18, corrected)

    T_tip(q, delta) = prod_j origin_j Exp(delta_j) motion_j(q_j) * T_last_tip.

A :class:`CorrectedChain` gives that tip pose in the actual base frame and its tip-frame
Jacobians in ``q`` and in the corrections (right perturbations over the tip's tangent
``[omega, v]``), two ways that agree to rounding:

- :meth:`CorrectedChain.tip`: one configuration, through Pinocchio (a model whose
  placements are corrected), remembered per configuration;
- :meth:`CorrectedChain.tips` and :meth:`CorrectedChain.jacobians`: many configurations
  at once, the chain walked joint by joint in numpy, vectorised over the configurations
  (the trackers' readings, :mod:`fusion.sensors.trackers`), remembered for the last call.

SI units (metres, radians); joint vectors in a robot's API order (``pin_order`` maps them
onto Pinocchio's). :class:`~fusion.robot.Robot` builds one for its model
(:attr:`~fusion.robot.Robot.corrected_chain`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import gtsam
import numpy as np
import pinocchio as pin

from fusion.errors import ModelError
from fusion.geometry import (
    cross_columns,
    cross_rows,
    inverse_adjoints,
    pose_from_pin,
    skew_rows,
    stack_times,
)

#: How many configurations :meth:`CorrectedChain.tip` remembers (oldest dropped).
CORRECTIONS_CACHE_SIZE = 4096


def pin_vector(q: Sequence[float], pin_order: np.ndarray) -> np.ndarray:
    """The joint vector ``q`` (API order) in Pinocchio's order: ``q_pin[pin_order] = q``.

    Raises:
        ValueError: ``q`` is not one value per joint.
    """
    q = np.asarray(q, dtype=float)
    if q.shape != (len(pin_order),):
        raise ValueError(f"joint vector must have shape ({len(pin_order)},), got {q.shape}")
    q_pin = np.empty(len(pin_order))
    q_pin[pin_order] = q
    return q_pin


class CorrectedChain:
    """A serial chain of one-axis joints with each joint's origin corrected.

    Args:
        model: Pinocchio's model of the chain alone (joint ``k`` the child of joint
            ``k - 1``, each revolute or prismatic; :class:`~fusion.robot.Robot` reduces a
            URDF to that), not changed here.
        tip_frame: the name of the tip's frame in ``model``.
        pin_order: for each joint in API order, its index in Pinocchio's order.
    """

    def __init__(self, model: pin.Model, tip_frame: str, pin_order: np.ndarray) -> None:
        self.model = model
        self.tip_frame = tip_frame
        self._tip_id = model.getFrameId(tip_frame)
        self._to_pin = np.array(pin_order, dtype=int)
        # A calibration asks again and again for the same configurations (an error then its
        # linearisation at the same values; several trackers at one stand): remember them.
        self._tips_cache: dict = {}
        #: ``[(key, _Frames, its Jacobians by kind) or None]``: the last chain walked.
        self._last: list = [None]

    @property
    def dof(self) -> int:
        """Number of joints."""
        return len(self._to_pin)

    def tip(
        self, q: Sequence[float], origin_corrections: np.ndarray | None = None
    ) -> tuple[gtsam.Pose3, np.ndarray, np.ndarray]:
        """FK with each joint's origin corrected, and the tip's Jacobians, through Pinocchio.

        ``q`` (dof,) [rad or m] and ``origin_corrections`` (dof, 6) ``[omega, v]`` [rad, m]
        in API order (zero when None). Returns the tip pose in the actual frame, the
        tip-frame Jacobian in ``q`` (6, dof) and in the corrections (6, 6 dof), both over the
        tip's tangent ``[omega, v]`` (right perturbation):
        ``T_tip(q + dq, delta + d) = T_tip Exp(J_q dq + J_o d)``. The Jacobians are copies.
        """
        q = np.asarray(q, dtype=float)
        corrections = self._corrections(origin_corrections)
        key = (q.tobytes(), corrections.tobytes())
        found = self._tips_cache.get(key)
        if found is None:
            found = self._pinocchio_tip(q, corrections)
            if len(self._tips_cache) >= CORRECTIONS_CACHE_SIZE:
                self._tips_cache.pop(next(iter(self._tips_cache)))
            self._tips_cache[key] = found
        T_tip, J_q, J_o = found
        return T_tip, J_q.copy(), J_o.copy()

    def tips(
        self,
        Q: np.ndarray,
        origin_corrections: np.ndarray | None = None,
        *,
        jacobians: bool = True,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        """:meth:`tip` for many configurations at once, in numpy.

        ``Q`` (N, dof) in API order. Returns the tip rotations (N, 3, 3) and positions
        (N, 3) [m] in the actual frame, and the tip-frame Jacobians in ``q`` (N, 6, dof) and
        in the corrections (N, 6, 6 dof), over ``[omega, v]`` (None, None when ``jacobians``
        is False: an error evaluation needs only the tips). The arrays are read-only: the
        chain is remembered for the last ``(Q, corrections)``, since an optimiser asks for
        the tips at a point and then linearises there.

        The chain is walked joint by joint, vectorised over the configurations:
        ``T = prod_j placement_j Exp(delta_j) motion_j(q_j)``, then the tip frame.
        """
        frames = self._walk(Q, origin_corrections)
        if not jacobians:
            return frames.R_tip, frames.p_tip, None, None
        J_q, J_o = self.jacobians(Q, origin_corrections)
        return frames.R_tip, frames.p_tip, J_q, J_o

    def jacobians(
        self,
        Q: np.ndarray,
        origin_corrections: np.ndarray | None = None,
        *,
        joints: bool = True,
        origins: bool = True,
    ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """:meth:`tips`' Jacobians in ``q`` (N, 6, dof; when ``joints``) and in the
        corrections (N, 6, 6 dof; when ``origins``), None for the one not asked: a
        calibration that estimates the origins alone needs no Jacobian in ``q``. Read-only,
        remembered with the chain.

        Each joint moves the tip by its own twist in the actual frame (a left perturbation,
        :meth:`_joint_twists`, :meth:`_origin_twists`: no product with the tip's frame per
        joint, and the first joint's is the same for every configuration); the tip frame's
        Jacobians are those twists seen from the tip, ``Ad(T_tip^-1) J``, one product."""
        frames = self._walk(Q, origin_corrections)
        last = self._last[0]  # one read: replaced whole, never changed
        known = last[2] if last is not None and last[1] is frames else {}
        found = dict(known)
        missing = {"joints": joints, "origins": origins}
        if any(asked and kind not in found for kind, asked in missing.items()):
            Ad = _tip_adjoint(frames)
            if joints and "joints" not in found:
                found["joints"] = _read_only(Ad @ self._joint_twists(frames))
            if origins and "origins" not in found:
                found["origins"] = _read_only(Ad @ self._origin_twists(frames))
        if len(found) > len(known) and last is not None and last[1] is frames:
            self._last[0] = (last[0], frames, found)
        return (found["joints"] if joints else None, found["origins"] if origins else None)

    def _corrections(self, origin_corrections: np.ndarray | None) -> np.ndarray:
        if origin_corrections is None:
            return np.zeros((self.dof, 6))
        return np.asarray(origin_corrections, dtype=float)

    # -- the numpy walk -------------------------------------------------------------------

    def _walk(self, Q: np.ndarray, origin_corrections: np.ndarray | None) -> _Frames:
        """The chain's frames at ``Q`` (N, dof) with the corrections (dof, 6), remembered
        for the last pair asked (an error evaluation, then the linearisation there)."""
        Q = np.asarray(Q, dtype=float).reshape(-1, self.dof)
        corrections = self._corrections(origin_corrections)
        key = (Q.tobytes(), corrections.tobytes())
        last = self._last[0]  # one read: replaced whole, never changed
        if last is not None and last[0] == key:
            return last[1]
        # Before the first motion the frame is the same for every configuration: (3, 3), (3,).
        R, p = np.eye(3), np.zeros(3)
        origins, motions = [], []
        for k, (placement, axis, revolute) in enumerate(self._geometry):
            api = self._from_pin_index[k]
            D = placement @ gtsam.Pose3.Expmap(corrections[api]).matrix()
            R, p = _times(R, D[:3, :3]), p + _rotated(R, D[:3, 3])
            origins.append((R, p))
            q = Q[:, api]
            if revolute:  # R Rot(axis, q) = R + sin q (R K) + (1 - cos q) (R K^2), Rodrigues
                K = skew_rows(axis[None])[0]
                R = (
                    R
                    + np.sin(q)[:, None, None] * _times(R, K)
                    + (1.0 - np.cos(q))[:, None, None] * _times(R, K @ K)
                )
            else:
                p = p + _rotated(R, axis) * q[:, None]
            motions.append((R, p))
        F = self._tip_placement
        R_tip = np.broadcast_to(_times(R, F[:3, :3]), (len(Q), 3, 3)).copy()
        p_tip = np.broadcast_to(p + _rotated(R, F[:3, 3]), (len(Q), 3)).copy()
        frames = _Frames(corrections.copy(), origins, motions, R_tip, p_tip)
        self._last[0] = (key, frames, {})
        return frames

    def _joint_twists(self, frames: _Frames) -> np.ndarray:
        """The actual-frame Jacobian in ``q`` (N, 6, dof): joint k turns the tip by its twist
        ``[a; p x a]`` (``a`` its axis, ``p`` its origin, in the actual frame: the twist of
        a rotation about a line through p), a prismatic joint moves it by ``[0; a]``."""
        n = len(frames.R_tip)
        J_q = np.empty((n, 6, self.dof))
        for k, (_, axis, revolute) in enumerate(self._geometry):
            api = self._from_pin_index[k]
            R_k, p_k = frames.motions[k]  # either may still be one frame's (before any turn)
            a = np.broadcast_to(_rotated(R_k, axis), (n, 3))
            J_q[:, :3, api] = a if revolute else 0.0
            J_q[:, 3:, api] = cross_rows(np.broadcast_to(p_k, (n, 3)), a) if revolute else a
        return J_q

    def _origin_twists(self, frames: _Frames) -> np.ndarray:
        """The actual-frame Jacobian in the corrections (N, 6, 6 dof): a right perturbation
        of joint k's origin, ``origin Exp(delta + d) = origin Exp(delta) Exp(Jr(delta) d)``
        (as :meth:`_pinocchio_tip`), moves the tip by ``Ad(T_origin) Jr(delta) d``, whose
        rows are ``R_o Jr_top`` and ``p_o x (R_o Jr_top) + R_o Jr_bottom``. The first
        origin is the same for every configuration: its columns are too."""
        J_o = np.empty((len(frames.R_tip), 6, 6 * self.dof))
        for k in range(len(self._geometry)):
            api = self._from_pin_index[k]
            R_o, p_o = frames.origins[k]
            Jr = gtsam.Pose3.ExpmapDerivative(frames.corrections[api])
            top = _times(R_o, Jr[:3])
            J_o[:, :3, 6 * api : 6 * api + 6] = top
            J_o[:, 3:, 6 * api : 6 * api + 6] = cross_columns(p_o, top) + _times(R_o, Jr[3:])
        return J_o

    @functools.cached_property
    def _geometry(self) -> list[tuple[np.ndarray, np.ndarray, bool]]:
        """Per joint in the chain (Pinocchio's order): its URDF origin (4x4, in its parent
        joint's frame), its axis and whether it turns (else it slides), read off
        Pinocchio's motion subspace at the neutral configuration."""
        data = self.model.createData()
        pin.forwardKinematics(self.model, data, pin.neutral(self.model))
        geometry = []
        for j in range(1, self.model.njoints):
            S = np.asarray(data.joints[j].S).reshape(6)  # Pinocchio's [v, omega]
            revolute = np.linalg.norm(S[3:]) > 0.5
            axis = S[3:] if revolute else S[:3]
            geometry.append((self.model.jointPlacements[j].homogeneous, axis, revolute))
        return geometry

    @functools.cached_property
    def _tip_placement(self) -> np.ndarray:
        frame = self.model.frames[self._tip_id]
        if frame.parentJoint != self.model.njoints - 1:
            raise ModelError("the tip frame is not on the chain's last joint", value=self.tip_frame)
        return frame.placement.homogeneous

    @functools.cached_property
    def _from_pin_index(self) -> list[int]:
        """For each joint in Pinocchio's order, its index in API order."""
        inverse = np.empty(self.dof, dtype=int)
        inverse[self._to_pin] = np.arange(self.dof)
        return [int(i) for i in inverse]

    # -- through Pinocchio ----------------------------------------------------------------

    def _pinocchio_tip(
        self, q: np.ndarray, corrections: np.ndarray
    ) -> tuple[gtsam.Pose3, np.ndarray, np.ndarray]:
        model, data = self._corrected
        for i, j in enumerate(self._joint_ids):
            delta = corrections[i]
            model.jointPlacements[j] = self.model.jointPlacements[j] * pin.exp6(
                np.concatenate([delta[3:], delta[:3]])  # Pinocchio's motions are [v, omega]
            )
        q_pin = pin_vector(q, self._to_pin)
        pin.framesForwardKinematics(model, data, q_pin)
        M_tip = data.oMf[self._tip_id]
        J = pin.computeFrameJacobian(model, data, q_pin, self._tip_id, pin.ReferenceFrame.LOCAL)
        J_q = np.vstack([J[3:], J[:3]])[:, self._to_pin]
        J_o = np.zeros((6, 6 * self.dof))
        T_tip = pose_from_pin(M_tip)
        for i, j in enumerate(self._joint_ids):
            M_origin = data.oMi[model.parents[j]] * model.jointPlacements[j]
            # origin Exp(d + dd) = origin Exp(d) Exp(Jr(d) dd), and a right perturbation of
            # the origin moves the tip by tip Exp(Ad(T_origin_tip^-1) .)
            T_origin_tip = pose_from_pin(M_origin.actInv(M_tip))
            Jr = gtsam.Pose3.ExpmapDerivative(corrections[i])
            J_o[:, 6 * i : 6 * i + 6] = T_origin_tip.inverse().AdjointMap() @ Jr
        return T_tip, J_q, J_o

    @functools.cached_property
    def _corrected(self) -> tuple[pin.Model, pin.Data]:
        """A copy of the model whose joint placements :meth:`_pinocchio_tip` corrects."""
        model = self.model.copy()
        return model, model.createData()

    @functools.cached_property
    def _joint_ids(self) -> list[int]:
        """Pinocchio's joint id of each joint, in API order (joint 0 is the universe)."""
        return [int(k) + 1 for k in self._to_pin]


@dataclasses.dataclass(frozen=True)
class _Frames:
    """The frames of a chain walked at many configurations (:meth:`CorrectedChain._walk`):
    each joint's corrected origin and the frame after its motion, (R (N, 3, 3), p (N, 3))
    in the actual frame (one (3, 3), (3,) while no joint has moved yet), and the tip (N,
    ..., read-only)."""

    corrections: np.ndarray
    origins: list[tuple[np.ndarray, np.ndarray]]
    motions: list[tuple[np.ndarray, np.ndarray]]
    R_tip: np.ndarray
    p_tip: np.ndarray

    def __post_init__(self) -> None:
        self.R_tip.setflags(write=False)
        self.p_tip.setflags(write=False)


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _tip_adjoint(frames: _Frames) -> np.ndarray:
    """``Ad(T_tip^-1)`` (N, 6, 6) of a chain's tips."""
    H = np.zeros((len(frames.R_tip), 4, 4))
    H[:, :3, :3], H[:, :3, 3], H[:, 3, 3] = frames.R_tip, frames.p_tip, 1.0
    return inverse_adjoints(H)


def _times(R: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``R @ M`` for one frame's rotation (3, 3) or a stack of them (N, 3, 3)."""
    return R @ M if R.ndim == 2 else stack_times(R, M)


def _rotated(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R @ v`` for one rotation (3, 3) or a stack (N, 3, 3), as (3,) or (N, 3)."""
    return R @ v if R.ndim == 2 else (R.reshape(-1, 3) @ v).reshape(len(R), 3)
