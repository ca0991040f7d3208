"""Kinematic simulation of replanned tracking: the loop, its safety checks, the result.

:func:`simulate_replan` runs a control law (§4 :class:`~fusion.replan.cartesian.CartesianLaw`,
§5.3 :class:`~fusion.replan.control.PoseLaw` or
:class:`~fusion.replan.control.VelocitySpaceLaw`) on the Pinocchio model of the robot at
``rate`` Hz (1 kHz by default) and measures the tip against the planned trajectory with the
*true* ``T_planned_actual``.

The robot is kinematic: each period it moves at the commanded joint rates, held constant
over the period (zero-order hold), ``q_k+1 = q_k + h q_dot_k`` — exact for a joint-rate
servo. What the controller commands each period:

- ``midpoint`` (default): the closed loop's explicit midpoint (RK2) slope, the law evaluated
  at ``t_k + h/2`` and at the configuration ``q_k + h/2 q_dot_pred`` that the Euler rate
  ``q_dot_pred`` reaches. It predicts the motion over the period to second order, so the
  discretisation leaves a tracking error O(h^2) (below 1e-9 m on the paper's circle).
- ``euler``: the law at ``(t_k, q_k)``, as a plain discrete controller; its steady-state lag
  is ~ h a / (2 K) for a task-space acceleration a the straight joint step does not follow
  (about 1e-6 m and 1e-5 rad on the circle at 1 kHz).

Safety, before the robot moves: the start configuration (IK from the actual base at the
believed start pose, or a given ``q0``) and ``reach_samples`` poses along the replanned
trajectory, chained by IK, must be reachable within the joint limits
(:class:`UnreachableTrajectoryError`), and a joint with a full turn of range whose chained
solutions wrap around means the continuous motion would cross its limit
(:class:`~fusion.errors.JointLimitError`, ``before_motion=True``). During the motion every
period's joint vector is checked against the limits (JointLimitError with the time, joint,
value and limit). Near singularities the damped inverse keeps the rates bounded and the
result reports the smallest singular value met.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import gtsam
import numpy as np
import pinocchio as pin

from fusion.errors import JointLimitError
from fusion.files import write_csv_atomic
from fusion.replan.cartesian import DEFAULT_DAMPING, ControlPlan, DampedInverse
from fusion.replan.trajectories import Trajectory, TrajectorySamples
from fusion.robot import Robot, UnreachableError

#: Position error [m] below which the tip counts as converged (ReplanRun.converge_time).
CONVERGED = 1e-3
INTEGRATORS = ("midpoint", "euler")


class ControlLaw(Protocol):
    """A replanning law: a name and the plan it commands along a sampled trajectory."""

    name: str

    def plan(self, s: TrajectorySamples) -> ControlPlan:
        """The actual-frame command at the times ``s.t``."""
        ...


class UnreachableTrajectoryError(UnreachableError):
    """A pose along the replanned trajectory is out of the robot's reach (found before motion).

    Attributes (besides FusionError's): ``time`` [s] and ``target`` (the tip position [m]
    in the actual frame).
    """

    def __init__(self, *, time: float, target: np.ndarray, what: str) -> None:
        self.time = float(time)
        self.target = [round(float(c), 6) for c in target]
        super().__init__(
            f"the replanned trajectory leaves the robot's reach at t = {self.time:.4f} s "
            f"({what}); checked before motion",
            path=f"t = {self.time:.4f} s",
            value=self.target,
            expected="a tip position [m, actual frame] that IK reaches within the joint limits",
        )


# -- the result ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ReplanRun:
    """A simulated run (samples ``k = 0..n`` at ``t_k = k / rate``).

    Attributes:
        law: the control law's name.
        joint_names: column order of ``q`` and ``q_dot``.
        rate: control rate [Hz].
        t: sample times [s], (n + 1,).
        q: commanded (= reached) joint positions [rad], (n + 1, dof).
        q_dot: commanded joint rates [rad/s] held over ``[t_k, t_k+1)``, (n + 1, dof).
        p_planned_tip: the tip position [m] in the planned frame with the true base error.
        R_planned_tip: the tip orientation in the planned frame, (n + 1, 3, 3).
        position_error: ``p_planned_tip - p_bd`` [m], planned frame, (n + 1, 3).
        orientation_error: angle of ``R_bd^T R_planned_tip`` [rad], (n + 1,).
        singular_values: smallest singular value of the Jacobian rows the law commands (6 x n,
            or 3 x n for §4) at each ``q_k``, (n + 1,).
    """

    law: str
    joint_names: tuple[str, ...]
    rate: float
    t: np.ndarray
    q: np.ndarray
    q_dot: np.ndarray
    p_planned_tip: np.ndarray
    R_planned_tip: np.ndarray
    position_error: np.ndarray
    orientation_error: np.ndarray
    singular_values: np.ndarray

    @property
    def position_error_norm(self) -> np.ndarray:
        """``|position_error|`` [m] per sample."""
        return np.linalg.norm(self.position_error, axis=1)

    @property
    def min_singular_value(self) -> float:
        """The smallest singular value met along the run."""
        return float(np.min(self.singular_values))

    @property
    def final_position_error(self) -> float:
        """[m] at the last sample."""
        return float(self.position_error_norm[-1])

    @property
    def final_orientation_error(self) -> float:
        """[rad] at the last sample."""
        return float(self.orientation_error[-1])

    @property
    def max_position_error(self) -> float:
        """[m] over the run."""
        return float(np.max(self.position_error_norm))

    @property
    def max_orientation_error(self) -> float:
        """[rad] over the run."""
        return float(np.max(self.orientation_error))

    def max_position_error_after(self, t: float) -> float:
        """Largest position error [m] from time ``t`` [s] on."""
        return float(np.max(self.position_error_norm[self.t >= t - 1e-12]))

    def max_orientation_error_after(self, t: float) -> float:
        """Largest orientation error [rad] from time ``t`` [s] on."""
        return float(np.max(self.orientation_error[self.t >= t - 1e-12]))

    def time_to_converge(self, tolerance: float = CONVERGED) -> float | None:
        """First time [s] from which the position error stays below ``tolerance`` [m]; None
        if it ends above."""
        above = np.flatnonzero(self.position_error_norm >= tolerance)
        if above.size == 0:
            return 0.0
        return None if above[-1] == len(self.t) - 1 else float(self.t[above[-1] + 1])

    @property
    def converge_time(self) -> float | None:
        """:meth:`time_to_converge` below 1 mm [s]."""
        return self.time_to_converge()

    def summary(self) -> dict[str, float | str | None]:
        """The headline numbers (SI units)."""
        return {
            "law": self.law,
            "duration_s": float(self.t[-1]),
            "rate_hz": self.rate,
            "final_position_error_m": self.final_position_error,
            "final_orientation_error_rad": self.final_orientation_error,
            "max_position_error_m": self.max_position_error,
            "max_orientation_error_rad": self.max_orientation_error,
            "converge_time_s": self.converge_time,
            "min_singular_value": self.min_singular_value,
        }

    def write_csv(self, folder: str | Path) -> tuple[Path, Path]:
        """Write ``trajectory.csv`` and ``tracking.csv`` into ``folder`` (atomically).

        ``trajectory.csv``: ``t`` [s], the commanded joint positions [rad] in columns named by
        joint, then the commanded rates [rad/s] in columns ``<joint>_dot``.
        ``tracking.csv``: ``t`` [s], ``position_error_x/y/z`` and ``position_error`` [m]
        (planned frame, tip minus planned), ``orientation_error`` [rad].
        """
        folder = Path(folder)
        names = list(self.joint_names)
        trajectory = np.column_stack([self.t, self.q, self.q_dot])
        header = ["t", *names, *(f"{n}_dot" for n in names)]
        tracking = np.column_stack(
            [self.t, self.position_error, self.position_error_norm, self.orientation_error]
        )
        columns = ["t", "position_error_x", "position_error_y", "position_error_z"]
        paths = folder / "trajectory.csv", folder / "tracking.csv"
        write_csv_atomic(header, trajectory.tolist(), paths[0])
        write_csv_atomic(
            [*columns, "position_error", "orientation_error"], tracking.tolist(), paths[1]
        )
        return paths


# -- the simulation ------------------------------------------------------------------------


def simulate_replan(
    robot: Robot,
    trajectory: Trajectory,
    law: ControlLaw,
    T_planned_actual: gtsam.Pose3,
    *,
    duration: float | None = None,
    rate: float = 1000.0,
    q0: Sequence[float] | None = None,
    q_guess: Sequence[float] | None = None,
    damping: DampedInverse = DEFAULT_DAMPING,
    integrator: str = "midpoint",
    check_reachability: bool = True,
    reach_samples: int = 73,
) -> ReplanRun:
    """Run ``law`` along ``trajectory`` on the robot standing at the true base error.

    Args:
        robot: the robot (its URDF root is the actual base).
        trajectory: the plan, planned frame.
        law: the replanning law (it holds the base error the controller believes).
        T_planned_actual: the TRUE base error: where the tip really is.
        duration: [s]; the trajectory's when None.
        rate: control rate [Hz].
        q0: the start configuration [rad]; when None, IK from the actual base at the pose
            the controller believes the start is (``T_c(0)^-1 T_bd(0)``), from ``q_guess``
            (IK's seeded random starts when None).
        damping: the damped inverse (see :class:`DampedInverse`).
        integrator: ``midpoint`` or ``euler`` (module docstring).
        check_reachability: check ``reach_samples`` poses along the replanned trajectory
            before motion.

    Raises:
        UnreachableTrajectoryError: before motion, a checked pose is out of reach.
        JointLimitError: before or during motion, a joint would leave its limits.
    """
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    duration = trajectory.duration if duration is None else float(duration)
    n = max(round(duration * rate), 1)
    h = 1.0 / rate
    samples = trajectory.sample(np.arange(2 * n + 1) * (h / 2))
    plan = law.plan(samples)
    if q0 is None:
        q0 = start_configuration(robot, plan, q_guess)
    q0 = np.asarray(q0, dtype=float)
    _check_limits(robot, q0, 0.0, before_motion=True)
    if check_reachability:
        check_reachable(robot, plan, q0, reach_samples)
    loop = _Loop(robot, plan, damping, h, integrator == "midpoint")
    return loop.run(q0, n).result(law.name, robot, rate, samples, T_planned_actual)


def _target(plan: ControlPlan, i: int) -> gtsam.Pose3 | np.ndarray:
    """The pose (or, for a position-only law, the position) the controller aims at."""
    if plan.position_only:
        return plan.p_b1d[i]
    return gtsam.Pose3(gtsam.Rot3(plan.R_b1d[i]), plan.p_b1d[i])


def start_configuration(
    robot: Robot, plan: ControlPlan, q_guess: Sequence[float] | None = None
) -> np.ndarray:
    """IK [rad] from the actual base at the plan's first believed pose (position for §4).

    Raises:
        UnreachableTrajectoryError: the start is out of reach.
    """
    try:
        return robot.ik(_target(plan, 0), q_guess, tol=1e-10)
    except UnreachableError as exc:
        raise UnreachableTrajectoryError(
            time=plan.t[0], target=plan.p_b1d[0], what="the start pose"
        ) from exc


def check_reachable(
    robot: Robot, plan: ControlPlan, q0: np.ndarray, samples: int = 73
) -> np.ndarray:
    """Chain IK from ``q0`` through ``samples`` poses evenly spread along the plan.

    Returns the joint vectors [rad], (samples, dof).

    Raises:
        UnreachableTrajectoryError: a pose has no IK solution within the joint limits.
        JointLimitError: a full-turn joint's chained solutions wrap around (the continuous
            motion crosses its limit), ``before_motion=True``.
    """
    full_turn = (robot.upper - robot.lower) >= 2 * np.pi - 1e-9
    q, path = np.asarray(q0, float), []
    for i in np.unique(np.round(np.linspace(0, len(plan.t) - 1, samples)).astype(int)):
        try:
            q_next = robot.ik(_target(plan, i), q, tol=1e-9)
        except UnreachableError as exc:
            raise UnreachableTrajectoryError(
                time=plan.t[i], target=plan.p_b1d[i], what="no IK solution within the limits"
            ) from exc
        step = q_next - q
        wrapped = full_turn & (np.abs(step) > np.pi)
        if wrapped.any():
            j = int(np.flatnonzero(wrapped)[0])
            value = q[j] + (step[j] + np.pi) % (2 * np.pi) - np.pi
            raise JointLimitError(
                time=plan.t[i],
                joint=robot.joint_names[j],
                value=value,
                lower=robot.lower[j],
                upper=robot.upper[j],
                before_motion=True,
            )
        q = q_next
        path.append(q)
    return np.array(path)


def _check_limits(robot: Robot, q: np.ndarray, t: float, *, before_motion: bool) -> None:
    outside = (q < robot.lower) | (q > robot.upper)
    if outside.any():
        j = int(np.flatnonzero(outside)[0])
        raise JointLimitError(
            time=t,
            joint=robot.joint_names[j],
            value=q[j],
            lower=robot.lower[j],
            upper=robot.upper[j],
            before_motion=before_motion,
        )


class _Loop:
    """The per-period loop, in Pinocchio's joint order, with preallocated arrays."""

    def __init__(
        self, robot: Robot, plan: ControlPlan, damping: DampedInverse, h: float, midpoint: bool
    ) -> None:
        self.robot, self.plan, self.damping, self.h, self.midpoint = (
            robot,
            plan,
            damping,
            h,
            midpoint,
        )
        self.order = robot.pin_order
        self.model = robot.model
        self.data = robot.model.createData()
        self.frame = robot.model.getFrameId(robot.tip_frame)

    def run(self, q0: np.ndarray, n: int) -> _Loop:
        """Integrate ``n`` periods from ``q0`` (API order); raises JointLimitError on a limit."""
        dof = len(self.order)
        self.Q, self.Qd = np.empty((n + 1, dof)), np.empty((n + 1, dof))
        self.P, self.R = np.empty((n + 1, 3)), np.empty((n + 1, 3, 3))
        self.S = np.empty(n + 1)
        lower, upper = np.empty(dof), np.empty(dof)
        lower[self.order], upper[self.order] = self.robot.lower, self.robot.upper
        q = np.empty(dof)
        q[self.order] = q0
        self.Q[0] = q
        k_bad = self._periods(q, n, lower, upper)
        if k_bad is not None:
            q_api = self.Q[k_bad][self.order]
            _check_limits(self.robot, q_api, k_bad * self.h, before_motion=False)
        self._rate(n)
        return self

    def _periods(self, q: np.ndarray, n: int, lower: np.ndarray, upper: np.ndarray) -> int | None:
        model, data, frame, h = self.model, self.data, self.frame, self.h
        jacobian, lwa = pin.computeFrameJacobian, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        command, rows = self.plan.command, self.plan.rows
        solve, solve_near = self.damping.solve, self.damping.solve_near
        M = data.oMf[frame]  # a view of Pinocchio's data: FK below updates it in place
        Q, Qd, P, R, S = self.Q, self.Qd, self.P, self.R, self.S
        for k in range(n):
            J = jacobian(model, data, q, frame, lwa)[:rows]  # also updates data.oMf[frame]
            P[k], R[k] = M.translation, M.rotation
            q_dot, S[k] = solve(J, command(2 * k, P[k], R[k]))
            if self.midpoint:
                J = jacobian(model, data, q + (0.5 * h) * q_dot, frame, lwa)[:rows]
                q_dot = solve_near(J, command(2 * k + 1, M.translation, M.rotation), S[k])
            Qd[k] = q_dot
            q = q + h * q_dot
            Q[k + 1] = q
            if (q < lower).any() or (q > upper).any():
                return k + 1
        return None

    def _rate(self, n: int) -> None:
        """The last sample's pose, singular value and the rate it would command."""
        rows = self.plan.rows
        J = pin.computeFrameJacobian(
            self.model, self.data, self.Q[n], self.frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )[:rows]
        M = self.data.oMf[self.frame]
        self.P[n], self.R[n] = M.translation, M.rotation
        self.Qd[n], self.S[n] = self.damping.solve(
            J, self.plan.command(2 * n, self.P[n], self.R[n])
        )

    def result(
        self,
        law: str,
        robot: Robot,
        rate: float,
        samples: TrajectorySamples,
        T_planned_actual: gtsam.Pose3,
    ) -> ReplanRun:
        """The run measured with the true base error against the planned trajectory."""
        R_true = T_planned_actual.rotation().matrix()
        p_tip = self.P @ R_true.T + T_planned_actual.translation()
        R_tip = R_true @ self.R
        p_bd, R_bd = samples.p[::2], samples.R[::2]
        return ReplanRun(
            law=law,
            joint_names=tuple(robot.joint_names),
            rate=float(rate),
            t=samples.t[::2].copy(),
            q=self.Q[:, self.order],
            q_dot=self.Qd[:, self.order],
            p_planned_tip=p_tip,
            R_planned_tip=R_tip,
            position_error=p_tip - p_bd,
            orientation_error=rotation_angles(np.transpose(R_bd, (0, 2, 1)) @ R_tip),
            singular_values=self.S,
        )


def rotation_angles(R: np.ndarray) -> np.ndarray:
    """Rotation angle [rad] of each of (n, 3, 3) matrices, accurate near 0 and pi."""
    cos = 0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0)
    vee = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]])
    return np.arctan2(0.5 * np.linalg.norm(vee, axis=0), cos)
