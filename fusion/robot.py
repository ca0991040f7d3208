"""Serial-chain robot kinematics through Pinocchio.

A :class:`Robot` wraps a URDF with a named tip frame. Joint vectors at this API
are in the order of ``joint_names`` (the calibration set's ``robot.joint_names``)
and are mapped by name onto Pinocchio's order, so a set may list the joints in
any order. All quantities are in the *actual* base frame (the URDF's root), SI
units: metres and radians.

Jacobians map joint rates to the tip's twist ordered ``[v, omega]`` (the
paper's eq. (19), (24), (39) and Pinocchio's order), not the ``[omega, v]`` of a
pose tangent.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping, Sequence
from pathlib import Path

import gtsam
import numpy as np
import pinocchio as pin

from fusion.errors import FusionError, JointReadingError, ModelError
from fusion.files import check_size
from fusion.geometry import (
    cross_columns,
    cross_rows,
    inverse_adjoints,
    pose_from_pin,
    pose_to_pin,
    skew_rows,
    stack_times,
)
from fusion.native import captured_stderr

#: How many configurations :meth:`Robot.tip_with_corrections` remembers (oldest dropped).
CORRECTIONS_CACHE_SIZE = 4096
#: How far a recorded joint value may pass its URDF limit: encoder noise and a controller's
#: overshoot at a stop, never a reading in another unit [rad] (0.57 deg)...
LIMIT_TOLERANCE_REVOLUTE = 0.01
#: ... and [m] for a prismatic joint.
LIMIT_TOLERANCE_PRISMATIC = 1e-3
#: A revolute joint the URDF leaves without usable limits (none stated, so lower = upper, or
#: limits beyond this many turns, a continuous joint's placeholder) is held to this many
#: turns either way: its pose repeats every turn, so a reading beyond is another unit or a
#: multi-turn count to wrap, not a pose.
UNLIMITED_TURNS = 4


class UnreachableError(FusionError):
    """No joint configuration within the limits reaches the asked tip pose."""


class Robot:
    """A serial chain loaded from a URDF, with a tip frame and a joint order.

    The chain is the URDF's joints from the root to the tip frame; every other moving joint
    (a gripper's fingers, a second arm) is locked — at 0, or at the value ``locked`` gives —
    through Pinocchio's reduced model, and listed in :attr:`locked_joints`. Meshes are
    never loaded (``package://`` references need nothing on disk).

    Args:
        urdf_path: the URDF file.
        tip_frame: name of the frame whose pose is the tool tip (e.g. ``tool_tip``).
        joint_names: the joint order used at this API; Pinocchio's order when omitted.
            Must name exactly the chain's joints.
        source: where the request came from (a set file), for error messages.
        locked: values [rad or m] for joints off the chain (default 0).
    """

    def __init__(
        self,
        urdf_path: str | Path,
        tip_frame: str,
        joint_names: Sequence[str] | None = None,
        *,
        source: str | Path | None = None,
        locked: Mapping[str, float] | None = None,
    ) -> None:
        self.urdf_path = Path(urdf_path)
        full = _load_model(self.urdf_path, source)
        self.all_joint_names: tuple[str, ...] = tuple(full.names[1:])
        self.model, self.locked_joints = _chain_to(full, tip_frame, locked or {}, source)
        _check_serial_chain(self.model, self.urdf_path, source)
        self.data = self.model.createData()
        self.tip_frame = tip_frame
        self._tip_id = _tip_frame_id(self.model, tip_frame, source)
        pin_names = [self.model.names[j] for j in range(1, self.model.njoints)]
        self.joint_names: tuple[str, ...] = tuple(joint_names) if joint_names else tuple(pin_names)
        self._to_pin = _joint_permutation(self.joint_names, pin_names, source)
        self.lower = self._from_pin(self.model.lowerPositionLimit)
        self.upper = self._from_pin(self.model.upperPositionLimit)
        self.velocity_limit = self._from_pin(self.model.velocityLimit)
        # Joints with a full turn of range: IK wraps them instead of clipping at +-pi.
        self._full_turn = (self.upper - self.lower) >= 2 * np.pi - 1e-9

    @property
    def prismatic(self) -> np.ndarray:
        """Per joint (``joint_names`` order), whether it slides (its value in m, not rad)."""
        kinds = [self.model.joints[j].shortname() for j in range(1, self.model.njoints)]
        return self._from_pin(
            np.array(["Prismatic" in k or k.startswith("JointModelP") for k in kinds])
        )

    @property
    def dof(self) -> int:
        """Number of joints."""
        return len(self.joint_names)

    # -- joint order ---------------------------------------------------------------

    @property
    def pin_order(self) -> np.ndarray:
        """For each joint of ``joint_names``, its index in Pinocchio's order: a vector ``q``
        in ``joint_names`` order is ``q_pin[pin_order] = q`` (a copy: callers may keep it)."""
        return self._to_pin.copy()

    def _pin_q(self, q: Sequence[float]) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.dof,):
            raise ValueError(f"joint vector must have shape ({self.dof},), got {q.shape}")
        q_pin = np.empty(self.dof)
        q_pin[self._to_pin] = q
        return q_pin

    def _from_pin(self, values_pin: np.ndarray) -> np.ndarray:
        return np.asarray(values_pin, dtype=float)[self._to_pin].copy()

    # -- kinematics ----------------------------------------------------------------

    def T_actual_tip(self, q: Sequence[float]) -> gtsam.Pose3:
        """Forward kinematics: the tip pose in the actual base frame (paper eq. 18)."""
        return pose_from_pin(self._fk(q))

    def p_actual_tip(self, q: Sequence[float]) -> np.ndarray:
        """Tip position [m] in the actual base frame."""
        return np.array(self._fk(q).translation)

    def jacobian_actual(self, q: Sequence[float]) -> np.ndarray:
        """6 x n Jacobian of the tip twist ``[v, omega]`` expressed in the actual frame.

        ``v`` is the velocity of the tip point, ``omega`` the angular velocity, both in
        actual-frame coordinates (Pinocchio's LOCAL_WORLD_ALIGNED). Rows 0-2 are the
        paper's position Jacobian J_p (eq. 19). Columns in ``joint_names`` order.
        """
        return self._jacobian(q, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)

    def jacobian_tip(self, q: Sequence[float]) -> np.ndarray:
        """6 x n Jacobian of the tip twist ``[v, omega]`` in the tip's own (body) frame."""
        return self._jacobian(q, pin.ReferenceFrame.LOCAL)

    def position_jacobian(self, q: Sequence[float]) -> np.ndarray:
        """3 x n position Jacobian J_p of the tip in the actual frame (paper eq. 19)."""
        return self.jacobian_actual(q)[:3]

    def tip_with_corrections(
        self, q: Sequence[float], origin_corrections: np.ndarray | None = None
    ) -> tuple[gtsam.Pose3, np.ndarray, np.ndarray]:
        """FK with each joint's URDF origin corrected, and the tip's Jacobians.

        ``origin_corrections`` (n, 6) in ``joint_names`` order: joint ``j``'s origin (its
        placement in its parent, fixed joints before it folded in by Pinocchio) becomes
        ``origin_j Exp(delta_j)``, ``delta_j = [omega, v]`` (GTSAM's tangent). Returns the tip
        pose in the actual frame, the tip-frame Jacobian in ``q`` (6, n) and in the
        corrections (6, 6n), both over the tip's tangent ``[omega, v]`` (right
        perturbation): ``T_tip(q + dq, delta + d) = T_tip Exp(J_q dq + J_o d)``.
        """
        q = np.asarray(q, dtype=float)
        corrections = (
            np.zeros((self.dof, 6))
            if origin_corrections is None
            else np.asarray(origin_corrections, dtype=float)
        )
        # A calibration asks again and again for the same configurations (an error then its
        # linearisation at the same values; several trackers at one stand): remember them.
        key = (q.tobytes(), corrections.tobytes())
        found = self._corrections_cache.get(key)
        if found is None:
            found = self._tip_with_corrections(q, corrections)
            if len(self._corrections_cache) >= CORRECTIONS_CACHE_SIZE:
                self._corrections_cache.pop(next(iter(self._corrections_cache)))
            self._corrections_cache[key] = found
        T_tip, J_q, J_o = found
        return T_tip, J_q.copy(), J_o.copy()

    def tips_with_corrections(
        self,
        Q: np.ndarray,
        origin_corrections: np.ndarray | None = None,
        *,
        jacobians: bool = True,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        """:meth:`tip_with_corrections` for many configurations at once, in numpy.

        ``Q`` (N, dof) in ``joint_names`` order. Returns the tip rotations (N, 3, 3) and
        positions (N, 3) in the actual frame, and the tip-frame Jacobians in ``q``
        (N, 6, dof) and in the corrections (N, 6, 6 dof), over ``[omega, v]`` (None, None
        when ``jacobians`` is False: an error evaluation needs only the tips). The arrays
        are read-only: the chain is remembered for the last ``(Q, corrections)``, since an
        optimiser asks for the tips at a point and then linearises there.

        The chain is walked joint by joint, vectorised over the configurations:
        ``T = prod_j placement_j Exp(delta_j) motion_j(q_j)``, then the tip frame.
        """
        chain = self._chain(Q, origin_corrections)
        if not jacobians:
            return chain.R_tip, chain.p_tip, None, None
        J_q, J_o = self.tip_jacobians(Q, origin_corrections)
        return chain.R_tip, chain.p_tip, J_q, J_o

    def tip_jacobians(
        self,
        Q: np.ndarray,
        origin_corrections: np.ndarray | None = None,
        *,
        joints: bool = True,
        origins: bool = True,
    ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """:meth:`tips_with_corrections`' Jacobians in ``q`` (when ``joints``) and in the
        corrections (when ``origins``), None for the one not asked: a calibration that
        estimates the origins alone needs no Jacobian in ``q``. Read-only, remembered with
        the chain.

        Each joint moves the tip by its own twist in the actual frame (a left perturbation,
        :meth:`_joint_twists`, :meth:`_origin_twists`: no product with the tip's frame per
        joint, and the first joint's is the same for every configuration); the tip frame's
        Jacobians are those twists seen from the tip, ``Ad(T_tip^-1) J``, one product."""
        chain = self._chain(Q, origin_corrections)
        last = self._last_chain[0]  # one read: replaced whole, never changed
        known = last[2] if last is not None and last[1] is chain else {}
        found = dict(known)
        missing = {"joints": joints, "origins": origins}
        if any(asked and kind not in found for kind, asked in missing.items()):
            Ad = _tip_adjoint(chain)
            if joints and "joints" not in found:
                found["joints"] = _read_only(Ad @ self._joint_twists(chain))
            if origins and "origins" not in found:
                found["origins"] = _read_only(Ad @ self._origin_twists(chain))
        if len(found) > len(known) and last is not None and last[1] is chain:
            self._last_chain[0] = (last[0], chain, found)
        return (found["joints"] if joints else None, found["origins"] if origins else None)

    def _chain(self, Q: np.ndarray, origin_corrections: np.ndarray | None) -> _Chain:
        """The chain's frames at ``Q`` (N, dof) with the corrections (dof, 6), remembered
        for the last pair asked (an error evaluation, then the linearisation there)."""
        Q = np.asarray(Q, dtype=float).reshape(-1, self.dof)
        corrections = (
            np.zeros((self.dof, 6))
            if origin_corrections is None
            else np.asarray(origin_corrections, float)
        )
        key = (Q.tobytes(), corrections.tobytes())
        last = self._last_chain[0]  # one read: replaced whole, never changed
        if last is not None and last[0] == key:
            return last[1]
        # Before the first motion the frame is the same for every configuration: (3, 3), (3,).
        R, p = np.eye(3), np.zeros(3)
        origins, motions = [], []
        for k, (placement, axis, revolute) in enumerate(self._chain_geometry):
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
        chain = _Chain(corrections.copy(), origins, motions, R_tip, p_tip)
        self._last_chain[0] = (key, chain, {})
        return chain

    def _joint_twists(self, chain: _Chain) -> np.ndarray:
        """The actual-frame Jacobian in ``q`` (N, 6, dof): joint k turns the tip by its twist
        ``[a; p x a]`` (``a`` its axis, ``p`` its origin, in the actual frame: the twist of
        a rotation about a line through p), a prismatic joint moves it by ``[0; a]``."""
        n = len(chain.R_tip)
        J_q = np.empty((n, 6, self.dof))
        for k, (_, axis, revolute) in enumerate(self._chain_geometry):
            api = self._from_pin_index[k]
            R_k, p_k = chain.motions[k]  # either may still be one frame's (before any turn)
            a = np.broadcast_to(_rotated(R_k, axis), (n, 3))
            J_q[:, :3, api] = a if revolute else 0.0
            J_q[:, 3:, api] = cross_rows(np.broadcast_to(p_k, (n, 3)), a) if revolute else a
        return J_q

    def _origin_twists(self, chain: _Chain) -> np.ndarray:
        """The actual-frame Jacobian in the corrections (N, 6, 6 dof): a right perturbation
        of joint k's origin, ``origin Exp(delta + d) = origin Exp(delta) Exp(Jr(delta) d)``
        (as :meth:`_tip_with_corrections`), moves the tip by ``Ad(T_origin) Jr(delta) d``,
        whose rows are ``R_o Jr_top`` and ``p_o x (R_o Jr_top) + R_o Jr_bottom``. The first
        origin is the same for every configuration: its columns are too."""
        J_o = np.empty((len(chain.R_tip), 6, 6 * self.dof))
        for k in range(len(self._chain_geometry)):
            api = self._from_pin_index[k]
            R_o, p_o = chain.origins[k]
            Jr = gtsam.Pose3.ExpmapDerivative(chain.corrections[api])
            top = _times(R_o, Jr[:3])
            J_o[:, :3, 6 * api : 6 * api + 6] = top
            J_o[:, 3:, 6 * api : 6 * api + 6] = cross_columns(p_o, top) + _times(R_o, Jr[3:])
        return J_o

    @functools.cached_property
    def _chain_geometry(self) -> list[tuple[np.ndarray, np.ndarray, bool]]:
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
        """For each joint in Pinocchio's order, its index in ``joint_names``."""
        inverse = np.empty(self.dof, dtype=int)
        inverse[self._to_pin] = np.arange(self.dof)
        return [int(i) for i in inverse]

    @functools.cached_property
    def _corrections_cache(self) -> dict:
        return {}

    @functools.cached_property
    def _last_chain(self) -> list:
        """``[(key, _Chain, its Jacobians by kind) or None]``: the last chain walked."""
        return [None]

    def _tip_with_corrections(
        self, q: np.ndarray, corrections: np.ndarray
    ) -> tuple[gtsam.Pose3, np.ndarray, np.ndarray]:
        model, data = self._corrected
        for i, j in enumerate(self._joint_ids):
            delta = corrections[i]
            model.jointPlacements[j] = self.model.jointPlacements[j] * pin.exp6(
                np.concatenate([delta[3:], delta[:3]])  # Pinocchio's motions are [v, omega]
            )
        q_pin = self._pin_q(q)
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
        model = self.model.copy()
        return model, model.createData()

    @functools.cached_property
    def _joint_ids(self) -> list[int]:
        """Pinocchio's joint id of each joint, in ``joint_names`` order."""
        return [self.model.getJointId(name) for name in self.joint_names]

    def within_limits(self, q: Sequence[float], tol: float = 0.0) -> bool:
        """True when every joint is within its URDF limits (+- tol) [rad]."""
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    @functools.cached_property
    def reading_limits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per joint (``joint_names`` order): the range a recorded value is held to —
        ``lower``, ``upper`` [rad or m], the ``tolerance`` allowed beyond it
        (:data:`LIMIT_TOLERANCE_REVOLUTE`, :data:`LIMIT_TOLERANCE_PRISMATIC`) and whether the
        URDF ``limited`` it. A revolute joint without usable limits (lower >= upper, or
        beyond :data:`UNLIMITED_TURNS` turns) gets +- that many turns; a prismatic one
        without limits, none (+- inf)."""
        prismatic = self.prismatic.astype(bool)
        tolerance = np.where(prismatic, LIMIT_TOLERANCE_PRISMATIC, LIMIT_TOLERANCE_REVOLUTE)
        bound = UNLIMITED_TURNS * 2 * np.pi
        stated = self.lower < self.upper
        lower = np.where(stated, self.lower, -np.inf)
        upper = np.where(stated, self.upper, np.inf)
        limited = stated & (prismatic | ((lower >= -bound) & (upper <= bound)))
        lower = np.where(prismatic, lower, np.maximum(lower, -bound))
        upper = np.where(prismatic, upper, np.minimum(upper, bound))
        return lower, upper, tolerance, limited

    def limit_violation(self, Q: np.ndarray) -> LimitViolation | None:
        """The first joint value of the readings ``Q`` (N, dof), reading by reading then
        joint by joint, outside :attr:`reading_limits` (beyond the tolerance); None when
        every value is within. Its ``degrees`` says whether the readings look like degrees:
        some revolute value outside its limits is beyond a full turn (2 pi), and every
        revolute value, taken as degrees, is within its joint's limits."""
        Q = np.asarray(Q, dtype=float).reshape(-1, self.dof)
        lower, upper, tolerance, limited = self.reading_limits
        outside = np.less(Q, lower - tolerance) | np.greater(Q, upper + tolerance)
        if not outside.any():
            return None
        i, j = (int(k) for k in np.argwhere(outside)[0])
        prismatic = self.prismatic.astype(bool)
        revolute = ~prismatic
        as_degrees = np.deg2rad(Q[:, revolute])
        degrees = bool(
            np.any(outside[:, revolute] & (np.abs(Q[:, revolute]) > 2 * np.pi))
            and np.all(as_degrees >= (lower - tolerance)[revolute])
            and np.all(as_degrees <= (upper + tolerance)[revolute])
        )
        return LimitViolation(
            reading=i,
            joint=j,
            name=self.joint_names[j],
            value=float(Q[i, j]),
            lower=float(lower[j]),
            upper=float(upper[j]),
            tolerance=float(tolerance[j]),
            prismatic=bool(prismatic[j]),
            limited=bool(limited[j]),
            degrees=degrees,
        )

    def link_frames(self, q: Sequence[float]) -> np.ndarray:
        """Each joint's frame and the tip's, in the actual frame (Pinocchio's FK): (n + 1,
        4, 4) in chain order, for drawing the arm."""
        pin.framesForwardKinematics(self.model, self.data, self._pin_q(q))
        frames = [self.data.oMi[j].homogeneous for j in range(1, self.model.njoints)]
        return np.array([*frames, self.data.oMf[self._tip_id].homogeneous])

    def _fk(self, q: Sequence[float]) -> pin.SE3:
        pin.framesForwardKinematics(self.model, self.data, self._pin_q(q))
        return self.data.oMf[self._tip_id]

    def _jacobian(self, q: Sequence[float], reference: pin.ReferenceFrame) -> np.ndarray:
        J_pin = pin.computeFrameJacobian(
            self.model, self.data, self._pin_q(q), self._tip_id, reference
        )
        return np.asarray(J_pin)[:, self._to_pin]

    # -- inverse kinematics --------------------------------------------------------

    def ik(
        self,
        T_actual_target: gtsam.Pose3 | np.ndarray,
        q_start: Sequence[float] | None = None,
        *,
        tol: float = 1e-12,
        max_iterations: int = 200,
        restarts: int = 20,
        seed: int = 0,
    ) -> np.ndarray:
        """Joint vector whose tip reaches a pose (Pose3) or a position (3-vector) [m].

        Damped least squares on the tip error (``log6`` in the tip frame for a pose,
        the position error for a point), kept inside the joint limits; restarts from
        seeded random configurations when a start does not converge.

        Raises:
            UnreachableError: no start converged to ``tol``.
        """
        rng = np.random.default_rng(seed)
        starts = [np.asarray(q_start, float)] if q_start is not None else []
        starts += [self._random_q(rng) for _ in range(restarts)]
        best_err = np.inf
        for q0 in starts:
            q, err = self._ik_from(T_actual_target, q0, tol, max_iterations)
            best_err = min(best_err, err)
            if err <= tol:
                return q
        raise UnreachableError(
            "no joint configuration within the limits reaches the target",
            value=_describe_target(T_actual_target),
            expected=f"a tip target within reach (best residual {best_err:.3g})",
        )

    def _random_q(self, rng: np.random.Generator) -> np.ndarray:
        lower = np.maximum(self.lower, -np.pi)
        upper = np.minimum(self.upper, np.pi)
        return rng.uniform(lower, upper)

    def _into_limits(self, q: np.ndarray) -> np.ndarray:
        wrapped = self.lower + np.mod(q - self.lower, 2 * np.pi)
        return np.clip(np.where(self._full_turn, wrapped, q), self.lower, self.upper)

    def _ik_from(self, target, q0, tol, max_iterations):
        q = self._into_limits(np.asarray(q0, float))
        position_only = not isinstance(target, gtsam.Pose3)
        M_target = None if position_only else pose_to_pin(target)
        err_norm = np.inf
        for _ in range(max_iterations):
            M = self._fk(q)
            if position_only:
                err = np.asarray(target, float) - M.translation
                J = self.position_jacobian(q)
            else:
                err = pin.log6(M.actInv(M_target)).vector
                J = self.jacobian_tip(q)
            err_norm = float(np.linalg.norm(err))
            if err_norm <= tol:
                break
            damping = 1e-6 + 1e-3 * min(err_norm, 1.0)
            dq = _damped_step(J, err, damping)
            # A joint held at its limit while the step pushes it out would be clipped back
            # every iteration, and the others would creep: step with the free joints only.
            blocked = ~self._full_turn & (
                ((q <= self.lower) & (dq < 0)) | ((q >= self.upper) & (dq > 0))
            )
            if blocked.any():
                dq = _damped_step(np.where(blocked, 0.0, J), err, damping)
            q = self._into_limits(q + dq)
        return q, err_norm


@dataclasses.dataclass(frozen=True)
class LimitViolation:
    """A recorded joint value outside its joint's range (:meth:`Robot.limit_violation`):
    ``reading`` (its row), ``joint`` (its column, ``joint_names`` order) and ``name``, the
    ``value`` [rad or m], the range ``lower`` .. ``upper`` and ``tolerance`` it was held to,
    whether the URDF ``limited`` the joint, and whether the readings look like ``degrees``."""

    reading: int
    joint: int
    name: str
    value: float
    lower: float
    upper: float
    tolerance: float
    prismatic: bool
    limited: bool
    degrees: bool

    def error(
        self,
        *,
        file: str | Path | None,
        path: str,
        degrees_note: str,
        scale: float = 1.0,
        unit: str | None = None,
    ) -> JointReadingError:
        """The error to raise, naming ``file`` and ``path``; ``degrees_note`` is added when
        the readings look like degrees ("these look like degrees: ..."). ``scale``: SI
        units per unit shown (``unit``, by default rad or m), for readings given in another
        unit (a CSV in degrees): value, range and tolerance are shown in that unit."""
        shown = unit or ("m" if self.prismatic else "rad")
        return JointReadingError(
            joint=self.name,
            value=self.value / scale,
            lower=self.lower / scale,
            upper=self.upper / scale,
            tolerance=self.tolerance / scale,
            unit=shown,
            limited=self.limited,
            degrees=self.degrees,
            note=f"these look like degrees: {degrees_note}" if self.degrees else None,
            file=file,
            path=path,
            turns=UNLIMITED_TURNS,
        )


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _tip_adjoint(chain: _Chain) -> np.ndarray:
    """``Ad(T_tip^-1)`` (N, 6, 6) of a chain's tips."""
    H = np.zeros((len(chain.R_tip), 4, 4))
    H[:, :3, :3], H[:, :3, 3], H[:, 3, 3] = chain.R_tip, chain.p_tip, 1.0
    return inverse_adjoints(H)


def _times(R: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``R @ M`` for one frame's rotation (3, 3) or a stack of them (N, 3, 3)."""
    return R @ M if R.ndim == 2 else stack_times(R, M)


def _rotated(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R @ v`` for one rotation (3, 3) or a stack (N, 3, 3), as (3,) or (N, 3)."""
    return R @ v if R.ndim == 2 else (R.reshape(-1, 3) @ v).reshape(len(R), 3)


@dataclasses.dataclass(frozen=True)
class _Chain:
    """The frames of a chain walked at many configurations (:meth:`Robot._chain`): each
    joint's corrected origin and the frame after its motion, (R (N, 3, 3), p (N, 3)) in
    the actual frame (one (3, 3), (3,) while no joint has moved yet), and the tip (N, ...,
    read-only)."""

    corrections: np.ndarray
    origins: list[tuple[np.ndarray, np.ndarray]]
    motions: list[tuple[np.ndarray, np.ndarray]]
    R_tip: np.ndarray
    p_tip: np.ndarray

    def __post_init__(self) -> None:
        self.R_tip.setflags(write=False)
        self.p_tip.setflags(write=False)


def _damped_step(J: np.ndarray, err: np.ndarray, damping: float) -> np.ndarray:
    """The damped least-squares step ``J^T (J J^T + d^2 I)^-1 err``."""
    return J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(J.shape[0]), err)


def _describe_target(target) -> list[float]:
    if isinstance(target, gtsam.Pose3):
        return [round(float(c), 6) for c in target.translation()]
    return [round(float(c), 6) for c in np.asarray(target, float)]


def _load_model(urdf_path: Path, source) -> pin.Model:
    if not urdf_path.is_file():
        raise ModelError(
            "URDF file not found",
            file=source,
            path="robot.urdf",
            value=str(urdf_path),
            expected="a URDF file next to the set or in the package's models/ folder",
        )
    check_size(urdf_path, "urdf", file=source, field="robot.urdf")
    try:
        with captured_stderr() as noise:  # urdfdom prints its own lines on descriptor 2
            model = pin.buildModelFromUrdf(str(urdf_path))
    except (RuntimeError, ValueError) as exc:
        raise ModelError(
            f"URDF cannot be parsed ({' '.join(str(exc).split())}){noise.said()}",
            file=source,
            path="robot.urdf",
            value=str(urdf_path),
            expected="a valid URDF",
        ) from exc
    return model


def _chain_to(
    model: pin.Model, tip_frame: str, locked: Mapping[str, float], source
) -> tuple[pin.Model, dict[str, float]]:
    """The model reduced to the joints that move ``tip_frame``, and the locked joints with
    the values they are locked at."""
    tip_id = _tip_frame_id(model, tip_frame, source)
    chain = set(model.supports[model.frames[tip_id].parentJoint])
    off_chain = [j for j in range(1, model.njoints) if j not in chain]
    unknown = sorted(set(locked) - {model.names[j] for j in off_chain})
    if unknown:
        raise ModelError(
            "a locked joint is not off the chain to the tip",
            file=source,
            path="robot.locked_joints",
            value=unknown,
            expected=f"joints of {[model.names[j] for j in off_chain]}",
        )
    if not off_chain:
        return model, {}
    q_reference = pin.neutral(model)
    values = {}
    for j in off_chain:
        name = model.names[j]
        values[name] = float(locked.get(name, 0.0))
        i = model.joints[j].idx_q
        if model.joints[j].nq == 1:
            q_reference[i] = values[name]
        elif model.joints[j].nq == 2:  # a continuous joint: (cos, sin) of its angle
            q_reference[i : i + 2] = np.cos(values[name]), np.sin(values[name])
    return pin.buildReducedModel(model, off_chain, q_reference), values


def _check_serial_chain(model: pin.Model, urdf_path: Path, source) -> None:
    for j in range(1, model.njoints):
        if model.parents[j] != j - 1 or model.joints[j].nq != 1 or model.joints[j].nv != 1:
            raise ModelError(
                "the URDF is not a serial chain of one-axis joints",
                file=source,
                path="robot.urdf",
                value=f"{urdf_path}: joint {model.names[j]!r}",
                expected="each moving joint revolute or prismatic, each the child of the previous",
            )


def _tip_frame_id(model: pin.Model, tip_frame: str, source) -> int:
    names = [f.name for f in model.frames]
    if tip_frame not in names or tip_frame == "universe":
        raise ModelError(
            "tip frame not in the URDF",
            file=source,
            path="robot.tip_frame",
            value=tip_frame,
            expected=f"one of {names[1:]}",
        )
    return model.getFrameId(tip_frame)


def _joint_permutation(names: Sequence[str], pin_names: list[str], source) -> np.ndarray:
    """Index into Pinocchio's order for each name of ``names``."""
    if sorted(names) != sorted(pin_names) or len(set(names)) != len(names):
        raise ModelError(
            "joint names differ from the URDF's moving joints",
            file=source,
            path="robot.joint_names",
            value=list(names),
            expected=f"a permutation of the URDF's joints {pin_names}",
        )
    return np.array([pin_names.index(n) for n in names], dtype=int)
