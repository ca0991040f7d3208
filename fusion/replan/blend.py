"""Hand-off to the replanner: a sequence of estimates blended into the §4 / §5.3 laws.

The online calibrator (:mod:`fusion.estimators.online`) refines ``T_planned_actual`` while the arm
already tracks its plan. Each accepted update at time ``t_k`` [s] is one entry of an
:class:`EstimateSchedule`; :class:`OnlineLaw` hands the schedule to the position (§4,
eq. 20-23) or pose (§5.3, eq. 38-44) replanner without a jump in the commanded joint rates.

**Before the first estimate** the controller believes ``prior`` (default: the identity,
the base where it was planned), so the run starts at once from the IK of the planned start
pose seen from the actual base; the first estimate is then blended in like any other. (To
wait for the first estimate instead, pass ``prior=schedule.entries[0].T_planned_actual``
and time-stamp the stream from the moment motion starts.)

**The blend** (frames of :mod:`fusion.replan.cartesian`: planned ``b``, actual ``b1``).
With ``T_0 = prior`` and the estimates ``T_1 .. T_m``, each step ``T_k-1 -> T_k`` is
blended in over ``[t_k, t_k + tau]`` by the C1 smoothstep ``s_k(t) = 3u^2 - 2u^3``, ``u =
(t - t_k) / tau`` clipped to [0, 1] (``s_dot = 6u(1 - u)/tau`` <= 1.5/tau, ``|s_ddot|``
<= 6/tau^2), rotation and translation apart (scipy's vectorised rotation vectors; the
translation then moves straight, it does not swing on a screw)::

    R_c(t) = R_0 Exp(s_1 phi_1) ... Exp(s_m phi_m),   phi_k = Log(R_k-1^T R_k)
    p_c(t) = p_0 + sum_k s_k (p_k - p_k-1)

Blends that overlap (estimates closer than ``tau``) compose; the windows end in order,
so from ``t_k + tau`` on, the finished steps are replaced by ``T_k`` itself and once the
last window is over ``T_c = T_m`` exactly. ``tau = 0`` switches each estimate in at
once (no blending: a step of the reference, for comparison). The believed base moves with

    v_c = p_c_dot = sum_k s_k_dot (p_k - p_k-1)
    omega_c = sum_k s_k_dot R_0 Exp(s_1 phi_1) ... Exp(s_k-1 phi_k-1) phi_k   (spatial)

and that motion is the calibration twist ``[v_c, omega_c]`` of eq. (31)-(32), (43)-(44)
handed to :meth:`ControlPlan.build`: the reference ``p_b1d = R_c^T (p_bd - p_c)`` (eq. 20)
has ``p_b1d_dot = R_c^T (p_bd_dot - v_c) - (R_c^T omega_c) x p_b1d`` and the §5.3 pose
``R_b1d = R_c^T R_bd`` has ``omega_b1d = R_c^T (omega_bd - omega_c)``, so the
feed-forward follows the moving reference and the tracking error against it stays at the
integrator's level through every blend (below 1e-6 m on the paper's circle; the smoothstep
is C1, not C2); eq. (23) / (41)-(42) close the loop (the position error ``e`` decays as
``e_dot = -(K_p + [R_c^T omega_c]x) e``). Once the estimates stop changing, the tip
converges to the planned trajectory up to the last estimate's own error.

**The bound on the joint-rate step** (:func:`rate_step_bound`). With ``J q_dot = x``
(the undamped inverse, smallest singular value >= the damping threshold), the rows
``J^# (x_dot - J_dot q_dot)`` and, for the 3 x n §4 Jacobian, the null-space term
``(I - J^# J) J_dot^T y`` (``q_dot = J^T y``, ``|y| <= |q_dot| / sigma``) give
``|q_ddot| <= (|x_dot| + c |J_dot| |q_dot|) / sigma`` with ``c = 2`` (``c = 1`` for the
square 6 x 6 §5.3 Jacobian: no null space). The command is ``x = x_ref +
K' e`` with ``x_ref`` the reference's velocity above, so ``|x_dot| <= A + ((K + W)^2 +
alpha) e_max``. Over one control period ``h``::

    max_k |q_dot_k+1 - q_dot_k| <= B = h (A + ((K + W)^2 + alpha) e_max + c L V^2) / sigma

- ``A`` [m/s^2, rad/s^2]: a bound of the rate of change of the reference velocity
  ``x_ref`` (actual frame; 3 or 6 rows) from the trajectory, the schedule and tau alone
  (:func:`reference_acceleration_bound`, :class:`BlendEnvelope`): ``A ~ |p_bd_ddot| +
  (6 / tau^2) sum_active (|p_k - p_k-1| + (1 + |p_b1d|) |phi_k|)`` plus velocity products
  of order ``(1.5 / tau)^2 |phi|^2``, so the blend's part falls as 1/tau^2.
- ``K = max(K_p, K_o)`` [1/s], ``W`` and ``alpha``: the envelope's largest ``|omega_c|``
  [rad/s] and ``|omega_c_dot|`` [rad/s^2], ``e_max``: the largest tracking error of the
  tip against the believed reference ([m, rad], actual frame, from the run).
- ``L`` [m/rad, 1/rad]: a Lipschitz bound of the tip Jacobian, ``|J_dot| <= L |q_dot|``,
  from the chain's geometry (:func:`jacobian_lipschitz`); ``V``: the largest ``|q_dot|``
  [rad/s] of the run; ``sigma``: the smallest singular value met.

The bound is first order in ``h`` and needs the law to be C1 along the run. A step in the
reference (``tau = 0``) is outside it: the rates jump in one period by about ``K |delta
reference|`` through ``J^#``. Measured on the paper-experiment stream (112 readings over
the first 4 s of the 20 s circle at 1 kHz, identity prior, first estimate at 0.71 s,
tests/test_replan_online.py): §5.3 with tau = 0.5 s, largest step 0.017 rad/s against B =
0.33 rad/s (tau = 1 s: 0.0043, a quarter, as 1/tau^2); tau = 0: 11.9 rad/s.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from fusion.estimators.online import OnlineCalibrator
from fusion.files import write_csv_atomic
from fusion.format.records import CalibrationSet
from fusion.geometry import rpy_zyx_from_rot
from fusion.replan.cartesian import (
    DEFAULT_DAMPING,
    PAPER_K_O,
    PAPER_K_P,
    ControlPlan,
    DampedInverse,
)
from fusion.replan.simulation import ReplanRun, rotation_angles
from fusion.replan.trajectories import Trajectory, TrajectorySamples
from fusion.robot import Robot

#: Default blend time constant tau [s].
DEFAULT_BLEND_TIME = 0.5
#: The replanning methods an online schedule drives: §4 and §5.3.
ONLINE_METHODS = ("position", "pose")


# -- the schedule --------------------------------------------------------------------------


@dataclass(frozen=True)
class ScheduleEntry:
    """One estimate handed to the replanner.

    Attributes:
        t: when it arrives [s], run clock.
        T_planned_actual: the estimate of ``T_bb1``.
        covariance: its 6 x 6 covariance over ``[omega, v]`` (not used by the controller).
    """

    t: float
    T_planned_actual: gtsam.Pose3
    covariance: np.ndarray | None = None


@dataclass(frozen=True)
class EstimateSchedule:
    """Estimates in arrival order (times never decreasing).

    Attributes:
        entries: the estimates.
        bad_lines: line numbers of a replayed stream that were reported and skipped.
    """

    entries: tuple[ScheduleEntry, ...]
    bad_lines: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        times = np.array([e.t for e in self.entries], dtype=float)
        if not np.all(np.isfinite(times)) or np.any(np.diff(times) < 0):
            raise ValueError(f"schedule times must be finite and never decrease, got {times}")

    @classmethod
    def from_pairs(cls, pairs: Iterable[tuple[float, gtsam.Pose3]]) -> EstimateSchedule:
        """The schedule of ``(t [s], T_planned_actual)`` pairs."""
        return cls(tuple(ScheduleEntry(float(t), T) for t, T in pairs))

    @property
    def final(self) -> gtsam.Pose3 | None:
        """The last estimate (None for an empty schedule)."""
        return self.entries[-1].T_planned_actual if self.entries else None

    def write_csv(self, path: str | Path) -> Path:
        """Write ``t`` [s], ``x, y, z`` [m] and ``phi, theta, psi`` (rpy_zyx) [rad] per entry
        to ``path`` (atomically)."""
        rows = [
            [
                e.t,
                *e.T_planned_actual.translation(),
                *rpy_zyx_from_rot(e.T_planned_actual.rotation()),
            ]
            for e in self.entries
        ]
        return write_csv_atomic(["t", "x", "y", "z", "phi", "theta", "psi"], rows, path)


def schedule_from_stream(
    cs: CalibrationSet,
    lines: Iterable[str],
    err: IO[str],
    *,
    gate_probability: float | None = 0.999,
    process_sigma: Sequence[float] | None = None,
    prefix: str = "fusion: stream",
) -> EstimateSchedule:
    """Replay a recorded measurement stream through the online EKF into a schedule.

    ``lines``: the JSON lines of ``fusion stream`` (:mod:`fusion.tools.stream`), measurements
    of ``cs``'s format with ``"t"`` [s]. Each update whose status is ``initialised`` or
    ``fused`` gives an entry at its line's time (a line without ``"t"``: the last time
    seen, 0 before any). A bad line gets one ``{prefix}: line N: ...`` line on ``err``
    and is skipped. If the stream ends before the filter started, its forced start
    (:meth:`OnlineCalibrator.finish`) is the one entry, at the last time seen.
    """
    calibrator = OnlineCalibrator(
        cs, gate_probability=gate_probability, process_sigma=process_sigma
    )
    entries, bad = [], []
    for result in calibrator.take_lines(lines):
        if result.error is not None:
            err.write(f"{prefix}: line {result.number}: {result.error}\n")
            err.flush()
            bad.append(result.number)
            continue
        update = result.update
        if update.status in ("initialised", "fused"):
            time = result.t if result.t is not None else (calibrator.last_t or 0.0)
            entries.append(ScheduleEntry(time, update.T_planned_actual, update.covariance))
    if calibrator.estimate is None and calibrator.readings_seen:
        estimate = calibrator.finish()
        time = calibrator.last_t or 0.0
        entries.append(ScheduleEntry(time, estimate.T_planned_actual, estimate.covariance))
    return EstimateSchedule(tuple(entries), tuple(bad))


# -- the blend -----------------------------------------------------------------------------


def smoothstep(t: np.ndarray, start: float, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """``s = 3u^2 - 2u^3`` and ``s_dot`` [1/s] at the times ``t`` [s], ``u = (t - start) /
    tau`` clipped to [0, 1]; a unit step at ``start`` (``s_dot = 0``) when ``tau = 0``."""
    if tau <= 0.0:
        return (t >= start).astype(float), np.zeros_like(t)
    u = np.clip((t - start) / tau, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u), 6.0 * u * (1.0 - u) / tau


@dataclass(frozen=True)
class BaseMotion:
    """The believed base error ``T_c(t)`` at times ``t`` and its motion.

    Attributes:
        R: ``R_c`` (n, 3, 3).
        p: ``p_c`` [m] (n, 3), planned frame.
        twist: ``[v_c, omega_c]`` (n, 6): ``p_c_dot`` [m/s] and the spatial angular
            velocity ``R_c_dot R_c^T`` [rad/s] (eq. 31-32's convention).
    """

    R: np.ndarray
    p: np.ndarray
    twist: np.ndarray


def believed_base(
    schedule: EstimateSchedule, t: np.ndarray, tau: float, prior: gtsam.Pose3
) -> BaseMotion:
    """``T_c(t)`` blending ``prior`` into the schedule's estimates (module docstring)."""
    t = np.asarray(t, dtype=float)
    order = np.argsort(t, kind="stable")
    ts = t[order]  # sorted: each blend window is one slice
    poses = [prior, *(e.T_planned_actual for e in schedule.entries)]
    starts = np.array([e.t for e in schedule.entries])
    done = np.searchsorted(starts + max(tau, 0.0), ts, side="right")  # steps over at each t
    R = np.array([T.rotation().matrix() for T in poses])[done]
    p = np.array([T.translation() for T in poses])[done]
    twist = np.zeros((len(t), 6))
    if tau > 0.0:
        begin = np.searchsorted(ts, starts, side="left")
        end = np.searchsorted(ts, starts + tau, side="left")
        for k, start in enumerate(starts):
            window = slice(begin[k], end[k])  # start <= t < start + tau
            _blend_step(
                poses[k], poses[k + 1], start, tau, ts[window], R[window], p[window], twist[window]
            )
    unsort = np.empty_like(order)
    unsort[order] = np.arange(len(t))
    return BaseMotion(R[unsort], p[unsort], twist[unsort])


def _blend_step(
    T_prev: gtsam.Pose3,
    T_next: gtsam.Pose3,
    start: float,
    tau: float,
    t: np.ndarray,
    R: np.ndarray,
    p: np.ndarray,
    twist: np.ndarray,
) -> None:
    """Apply the step ``T_prev -> T_next`` to the samples ``t`` of its window (views of
    ``R``, ``p``, ``twist``, updated in place)."""
    phi = gtsam.Rot3.Logmap(T_prev.between(T_next).rotation())
    dp = np.asarray(T_next.translation()) - np.asarray(T_prev.translation())
    s, s_dot = smoothstep(t, start, tau)
    twist[:, :3] += s_dot[:, None] * dp
    twist[:, 3:] += s_dot[:, None] * (R @ phi)  # prefix product times phi_k
    p += s[:, None] * dp
    R[...] = R @ Rotation.from_rotvec(s[:, None] * phi).as_matrix()


# -- the law -------------------------------------------------------------------------------


@dataclass(frozen=True)
class OnlineLaw:
    """§4 or §5.3 replanning driven by a schedule of estimates, each blended in over tau.

    Attributes:
        schedule: the estimates and their arrival times.
        method: ``position`` (§4, eq. 20-23) or ``pose`` (§5.3, eq. 38-44).
        tau: blend time constant [s] (0: switch at once).
        prior: the base error believed before the first estimate (identity: as planned).
        K_p: position gain [1/s] (paper: 20).
        K_o: orientation gain [1/s] (paper: 10; unused by ``position``).
    """

    schedule: EstimateSchedule
    method: str = "pose"
    tau: float = DEFAULT_BLEND_TIME
    prior: gtsam.Pose3 = field(default_factory=gtsam.Pose3)
    K_p: float = PAPER_K_P
    K_o: float = PAPER_K_O

    def __post_init__(self) -> None:
        if self.method not in ONLINE_METHODS:
            raise ValueError(f"method must be one of {ONLINE_METHODS}, got {self.method!r}")
        if not (np.isfinite(self.tau) and self.tau >= 0.0):
            raise ValueError(f"tau must be a finite number >= 0 [s], got {self.tau!r}")

    @property
    def name(self) -> str:
        """The law's name for reports."""
        section = "§4" if self.method == "position" else "§5.3"
        return f"{self.method}, online estimates blended over {self.tau:g} s ({section})"

    def base(self, t: np.ndarray) -> BaseMotion:
        """The believed ``T_c(t)`` and its motion at the times ``t`` [s]."""
        return believed_base(self.schedule, t, self.tau, self.prior)

    def plan(self, s: TrajectorySamples) -> ControlPlan:
        """The actual-frame command along ``s`` with ``T_c(t)`` and its twist (eq. 20-23,
        41-44)."""
        base = self.base(s.t)
        position = self.method == "position"
        return ControlPlan.build(
            s,
            base.R,
            base.p,
            base.twist,
            K_p=self.K_p,
            K_o=0.0 if position else self.K_o,
            position_only=position,
        )


# -- the joint-rate step and its bound -----------------------------------------------------


@dataclass(frozen=True)
class RateStepBound:
    """The largest joint-rate step of a run per control period and its bound B [rad/s].

    ``B = h (A + ((K + W)^2 + alpha) e_max + c L V^2) / sigma`` (module docstring); the
    fields are its terms: ``period`` h [s], ``reference_acceleration`` A, ``gain`` K [1/s],
    ``blend_angular_rate`` W [rad/s], ``blend_angular_acceleration`` alpha [rad/s^2],
    ``tracking_error`` e_max [m, rad], ``jacobian_lipschitz`` L, ``max_joint_rate`` V
    [rad/s], ``min_singular_value`` sigma.
    """

    measured: float
    bound: float
    period: float
    reference_acceleration: float
    gain: float
    blend_angular_rate: float
    blend_angular_acceleration: float
    tracking_error: float
    jacobian_lipschitz: float
    max_joint_rate: float
    min_singular_value: float

    @property
    def holds(self) -> bool:
        """True when the measured step is within the bound."""
        return self.measured <= self.bound

    def summary(self) -> dict[str, object]:
        """The numbers, SI units, for summary.json (an infinite bound as null)."""
        return {
            "max_joint_rate_step_rad_s": self.measured,
            "joint_rate_step_bound_rad_s": self.bound if np.isfinite(self.bound) else None,
            "bound_holds": self.holds,
            "bound_terms": {
                "period_s": self.period,
                "reference_acceleration": self.reference_acceleration,
                "gain_1_s": self.gain,
                "blend_angular_rate_rad_s": self.blend_angular_rate,
                "blend_angular_acceleration_rad_s2": self.blend_angular_acceleration,
                "tracking_error": self.tracking_error,
                "jacobian_lipschitz": self.jacobian_lipschitz,
                "max_joint_rate_rad_s": self.max_joint_rate,
                "min_singular_value": self.min_singular_value,
            },
        }


def joint_rate_steps(run: ReplanRun) -> np.ndarray:
    """``|q_dot_k+1 - q_dot_k|`` [rad/s] over the run's periods, (n,)."""
    return np.linalg.norm(np.diff(run.q_dot, axis=0), axis=1)


def jacobian_lipschitz(robot: Robot) -> float:
    """``L`` with ``|J_dot| <= L |q_dot|`` (spectral norm) for the 6 x n tip Jacobian.

    For revolute joints, ``d J_j / d q_i`` is ``z_i x J_j`` (i <= j: the column turns
    rigidly) or ``z_j x (z_i x (p - o_i))`` (i > j), so with ``l_j`` a bound of the tip's
    distance from joint j's axis (the lengths of the chain beyond it) ``|dJ/dq_i|_F^2 <=
    sum_j>=i (l_j^2 + 1) + (i - 1) l_i^2``; ``L = sqrt(sum_i |dJ/dq_i|_F^2)``. A prismatic
    joint counts with ``l = 1`` and its travel added to the levers before it.
    """
    levers = _levers(robot)
    total = 0.0
    for i in range(len(levers)):
        total += np.sum(levers[i:] ** 2 + 1.0) + i * levers[i] ** 2
    return float(np.sqrt(total))


def _levers(robot: Robot) -> np.ndarray:
    """Per joint (Pinocchio order) the bound ``l_j`` of :func:`jacobian_lipschitz` [m]."""
    model = robot.model
    frame = model.frames[model.getFrameId(robot.tip_frame)]
    reach = np.linalg.norm(frame.placement.translation)
    levers = np.empty(model.njoints - 1)
    for j in range(model.njoints - 1, 0, -1):
        prismatic = model.joints[j].shortname().startswith("JointModelP")
        levers[j - 1] = 1.0 if prismatic else reach
        reach += np.linalg.norm(model.jointPlacements[j].translation)
        if prismatic:
            reach += max(abs(model.lowerPositionLimit[j - 1]), abs(model.upperPositionLimit[j - 1]))
    return levers


@dataclass(frozen=True)
class BlendEnvelope:
    """Bounds, per time, of the believed base's motion, from the schedule and tau alone.

    With ``u_k = R_0 Exp(s_1 phi_1) ... phi_k`` (``|u_k| = |phi_k|``, turning at most at
    ``|omega_c|``) and ``|s_ddot| <= 6 / tau^2`` over a window:

    Attributes:
        speed: ``sum_active s_k_dot |p_k - p_k-1|`` >= ``|v_c|`` [m/s], (n,).
        angular_rate: ``W(t) = sum_active s_k_dot |phi_k|`` >= ``|omega_c|`` [rad/s].
        acceleration: ``(6 / tau^2) sum_active |p_k - p_k-1|`` >= ``|v_c_dot|`` [m/s^2].
        angular_acceleration: ``(6 / tau^2) sum_active |phi_k| + W^2`` >= ``|omega_c_dot|``
            [rad/s^2].
    """

    speed: np.ndarray
    angular_rate: np.ndarray
    acceleration: np.ndarray
    angular_acceleration: np.ndarray


def blend_envelope(
    schedule: EstimateSchedule, t: np.ndarray, tau: float, prior: gtsam.Pose3
) -> BlendEnvelope:
    """The :class:`BlendEnvelope` at the times ``t`` [s] (all zero for ``tau = 0``)."""
    t = np.asarray(t, dtype=float)
    speed, rate, acceleration, angular = (np.zeros(len(t)) for _ in range(4))
    poses = [prior, *(e.T_planned_actual for e in schedule.entries)]
    for k, entry in enumerate(schedule.entries if tau > 0.0 else ()):
        step = poses[k].between(poses[k + 1])
        dp = np.linalg.norm(poses[k + 1].translation() - poses[k].translation())
        phi = np.linalg.norm(gtsam.Rot3.Logmap(step.rotation()))
        active = (t >= entry.t) & (t <= entry.t + tau)
        s_dot = smoothstep(t[active], entry.t, tau)[1]
        speed[active] += s_dot * dp
        rate[active] += s_dot * phi
        acceleration[active] += 6.0 / tau**2 * dp
        angular[active] += 6.0 / tau**2 * phi
    return BlendEnvelope(speed, rate, acceleration, angular + rate**2)


def reference_acceleration_bound(law: OnlineLaw, s: TrajectorySamples, plan: ControlPlan) -> float:
    """``A`` >= the rate of change of the reference velocity in the actual frame [m/s^2,
    rad/s^2 as one 6-vector; 3 rows for §4], from the trajectory and the blend envelope.

    ``x_ref = [R_c^T (p_bd_dot - v_c - omega_c x r), R_c^T (omega_bd - omega_c)]`` with
    ``r = p_bd - p_c`` (``|r| = |p_b1d|``) differentiates to ``R_c^T (y_dot - omega_c x
    y)``, so ``|d/dt x_ref_v| <= |p_bd_ddot| + |v_c_dot| + |omega_c_dot| |r| + 2 W
    (|p_bd_dot| + |v_c|) + W^2 |r|`` and ``|d/dt x_ref_w| <= |omega_bd_dot| +
    |omega_c_dot| + W |omega_bd|``; the trajectory's own accelerations by differences.
    """
    env = blend_envelope(law.schedule, s.t, law.tau, law.prior)
    norm = np.linalg.norm
    a_d = norm(np.gradient(s.v, s.t, axis=0), axis=1)
    rho = norm(plan.p_b1d, axis=1)
    W = env.angular_rate
    a_v = a_d + env.acceleration + env.angular_acceleration * rho
    a_v += 2.0 * W * (norm(s.v, axis=1) + env.speed) + W * W * rho
    if plan.position_only:
        return float(np.max(a_v))
    alpha_d = norm(np.gradient(s.omega, s.t, axis=0), axis=1)
    a_w = alpha_d + env.angular_acceleration + W * norm(s.omega, axis=1)
    return float(np.max(np.hypot(a_v, a_w)))


def rate_step_bound(
    robot: Robot,
    trajectory: Trajectory,
    law: OnlineLaw,
    run: ReplanRun,
    T_planned_actual: gtsam.Pose3,
    damping: DampedInverse = DEFAULT_DAMPING,
) -> RateStepBound:
    """The measured largest joint-rate step of ``run`` and its bound B (module docstring).

    ``T_planned_actual``: the true base error the run was simulated at (to put the tip
    back in the actual frame). The plan is rebuilt on the simulation's half-period grid.
    The factor ``c`` of the ``L V^2`` term is 2, or 1 for a square Jacobian. B is
    infinite when the run met a singular value below ``damping.threshold`` (the damped
    inverse no longer gives ``J q_dot = x``); a Jacobian with more rows than joints is
    outside the bound's premise.
    """
    h = 1.0 / run.rate
    samples = trajectory.sample(np.arange(2 * len(run.t) - 1) * (h / 2))
    plan = law.plan(samples)
    A = reference_acceleration_bound(law, samples, plan)
    env = blend_envelope(law.schedule, samples.t, law.tau, law.prior)
    W, alpha = float(np.max(env.angular_rate)), float(np.max(env.angular_acceleration))
    K = law.K_p if plan.position_only else max(law.K_p, law.K_o)
    e_max = _tracking_error(plan, run, T_planned_actual)
    L = jacobian_lipschitz(robot)
    V = float(np.max(np.linalg.norm(run.q_dot, axis=1)))
    sigma = run.min_singular_value
    null_space = 1.0 if plan.rows == robot.dof else 2.0  # no null space for a square J
    B = h * (A + ((K + W) ** 2 + alpha) * e_max + null_space * L * V * V) / sigma
    if sigma < damping.threshold:
        B = float("inf")  # the damped inverse: J q_dot = x no longer holds
    measured = float(np.max(joint_rate_steps(run)))
    return RateStepBound(measured, B, h, A, K, W, alpha, e_max, L, V, sigma)


def _tracking_error(plan: ControlPlan, run: ReplanRun, T: gtsam.Pose3) -> float:
    """Largest ``|[p_b1d - p_b1e, angle(R_b1d^T R_b1e) / 2]|`` over the run ([m, rad])."""
    R_true = T.rotation().matrix()
    p_actual = (run.p_planned_tip - T.translation()) @ R_true
    error = np.linalg.norm(plan.p_b1d[::2] - p_actual, axis=1)
    if not plan.position_only:
        R_actual = R_true.T @ run.R_planned_tip
        angle = rotation_angles(np.transpose(plan.R_b1d[::2], (0, 2, 1)) @ R_actual)
        error = np.hypot(error, angle / 2.0)
    return float(np.max(error))
