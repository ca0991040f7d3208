"""Serial-chain robot kinematics through Pinocchio.

A :class:`Robot` wraps a URDF with a named tip frame. Joint vectors at this API
are in the order of ``joint_names`` (the calibration set's ``robot.joint_names``)
and are mapped by name onto Pinocchio's order, so a set may list the joints in
any order. All quantities are in the *actual* base frame (the URDF's root), SI
units: metres and radians.

Jacobians map joint rates to the tip's twist ordered ``[v, omega]`` (the
paper's eq. (19), (24), (39) and Pinocchio's order), not the ``[omega, v]`` of a
pose tangent.

The FK with corrected joint origins that a kinematic calibration needs, one configuration
or many at once, is :class:`fusion.chain.CorrectedChain` (:attr:`Robot.corrected_chain`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping, Sequence
from pathlib import Path

import gtsam
import numpy as np
import pinocchio as pin

from fusion.chain import CorrectedChain, pin_vector
from fusion.errors import FusionError, JointReadingError, ModelError
from fusion.files import check_size
from fusion.geometry import pose_from_pin, pose_to_pin
from fusion.native import captured_stderr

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
        return pin_vector(q, self._to_pin)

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

    @functools.cached_property
    def corrected_chain(self) -> CorrectedChain:
        """This robot's chain with corrected joint origins (:mod:`fusion.chain`), in
        ``joint_names`` order: the FK and Jacobians of a kinematic calibration."""
        return CorrectedChain(self.model, self.tip_frame, self._to_pin)

    def tip_with_corrections(
        self, q: Sequence[float], origin_corrections: np.ndarray | None = None
    ) -> tuple[gtsam.Pose3, np.ndarray, np.ndarray]:
        """FK with each joint's URDF origin corrected, and the tip's Jacobians.

        ``origin_corrections`` (n, 6) in ``joint_names`` order: joint ``j``'s origin (its
        placement in its parent, fixed joints before it folded in by Pinocchio) becomes
        ``origin_j Exp(delta_j)``, ``delta_j = [omega, v]`` (GTSAM's tangent). Returns the tip
        pose in the actual frame, the tip-frame Jacobian in ``q`` (6, n) and in the
        corrections (6, 6n), both over the tip's tangent ``[omega, v]`` (right
        perturbation): ``T_tip(q + dq, delta + d) = T_tip Exp(J_q dq + J_o d)``
        (:meth:`~fusion.chain.CorrectedChain.tip`).
        """
        return self.corrected_chain.tip(q, origin_corrections)

    def tips_with_corrections(
        self,
        Q: np.ndarray,
        origin_corrections: np.ndarray | None = None,
        *,
        jacobians: bool = True,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        """:meth:`tip_with_corrections` for many configurations ``Q`` (N, dof) at once, in
        numpy: the tip rotations (N, 3, 3) and positions (N, 3) [m] in the actual frame,
        and the tip-frame Jacobians in ``q`` (N, 6, dof) and in the corrections (N, 6,
        6 dof) over ``[omega, v]`` (None, None without ``jacobians``); read-only, remembered
        for the last call (:meth:`~fusion.chain.CorrectedChain.tips`)."""
        return self.corrected_chain.tips(Q, origin_corrections, jacobians=jacobians)

    def tip_jacobians(
        self,
        Q: np.ndarray,
        origin_corrections: np.ndarray | None = None,
        *,
        joints: bool = True,
        origins: bool = True,
    ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """:meth:`tips_with_corrections`' Jacobians in ``q`` (when ``joints``) and in the
        corrections (when ``origins``), None for the one not asked; read-only
        (:meth:`~fusion.chain.CorrectedChain.jacobians`)."""
        return self.corrected_chain.jacobians(Q, origin_corrections, joints=joints, origins=origins)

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
