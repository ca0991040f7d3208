"""Planned trajectories: where the tool should be, in the planned frame (paper §4, §6).

A trajectory gives the desired tip pose ``T_planned_desired(t)`` (the paper's
``p_bd(t)`` and ``R_bd(t)``) and its velocity: ``v`` [m/s], the velocity of the desired tip
point, and ``omega`` [rad/s], the angular velocity ``R_dot R^T`` (spatial), both in
planned-frame coordinates. SI units; times [s] from 0 to ``duration``.

Every trajectory is sampled in one vectorised call (:meth:`Trajectory.sample`); the
single-time :meth:`Trajectory.pose` / :meth:`Trajectory.twist` wrap it.

Kinds:

- :class:`CircleTrajectory` — paper §6: ``p_bd(t) = c + [r0 sin(w0 t), 0, r0 cos(w0 t)]``
  (r0 = 0.075 m, w0 = pi/5 rad/s, a circle parallel to the xz-plane), with a constant or
  slerped tool orientation.
- :class:`JointTrajectory` — a joint-space plan ``theta_bd(t)`` mapped through the forward
  kinematics at the planned base (paper eq. 18-19).
- :class:`SampledTrajectory` / :func:`read_trajectory_csv` — poses sampled in a CSV file.
"""

from __future__ import annotations

import csv
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from fusion.errors import FusionError
from fusion.files import write_bytes_atomic
from fusion.format.schema import QUATERNION_TOLERANCE
from fusion.geometry import R_TOOL_DOWN, quaternion_wxyz_from_rot
from fusion.robot import Robot

#: Paper §6: radius r0 [m] and angular rate w0 [rad/s] of the reference circle.
PAPER_RADIUS = 0.075
PAPER_ANGULAR_RATE = np.pi / 5

#: Centre [m, planned frame] of the reference circle for the Zebra ZERO, tool pointing down
#: (``R_TOOL_DOWN``). The paper gives only the circle's shape. Here the circle lies in the
#: plane y = 0.38 m, beside the robot, with its centre 0.085 m (the tool length, wrist centre
#: to tip) below the shoulder height 0.24 m: the wrist centre then runs on a circle centred
#: level with the shoulder in a plane perpendicular to the line from the shoulder, so every
#: point of it is the same distance (0.387 m) from the planned shoulder, and 0.44-0.45 m from
#: the shoulder of the paper's actual base (PAPER_T_PLANNED_ACTUAL): the middle of the arm's
#: reach (0.33 m with the elbow at its 100 deg limit, 0.508 m stretched). A circle in the
#: vertical plane through the waist axis (e.g. centre [0.40, 0, 0.20]) spans 0.15 m of radial
#: reach, nearly the whole annulus, and leaves the elbow within 0.03-0.07 rad of its limit
#: from one base or the other. Along the whole circle from both bases: elbow >= 0.33 rad
#: from its limits, wrist pitch >= 0.58 rad from the wrist singularity, smallest singular
#: value of the 6x6 Jacobian >= 0.097 (tests/test_replan_control.py checks 72 points).
CIRCLE_CENTRE = (0.0, 0.38, 0.155)


class TrajectoryFormatError(FusionError):
    """A trajectory file cannot be read: names the file, the row, the column and the value."""


@dataclass(frozen=True)
class TrajectorySamples:
    """A trajectory at times ``t`` (n,), planned frame.

    Attributes:
        t: times [s], shape (n,).
        p: desired tip positions [m], shape (n, 3).
        R: desired tip orientations (rotation matrices), shape (n, 3, 3).
        v: velocity of the desired tip point [m/s], shape (n, 3).
        omega: angular velocity ``R_dot R^T`` [rad/s] (spatial), shape (n, 3).
    """

    t: np.ndarray
    p: np.ndarray
    R: np.ndarray
    v: np.ndarray
    omega: np.ndarray


class Trajectory(ABC):
    """A planned trajectory: ``T_planned_desired(t)`` and its velocity, ``t`` in [0, duration]."""

    duration: float

    @abstractmethod
    def sample(self, t: ArrayLike) -> TrajectorySamples:
        """The trajectory at the times ``t`` [s] (vectorised)."""

    def pose(self, t: float) -> gtsam.Pose3:
        """``T_planned_desired(t)``."""
        s = self.sample([t])
        return gtsam.Pose3(gtsam.Rot3(s.R[0]), s.p[0])

    def twist(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(v [m/s], omega [rad/s])`` at ``t``: tip-point velocity and spatial angular
        velocity, planned frame."""
        s = self.sample([t])
        return s.v[0], s.omega[0]


def _times(t: ArrayLike) -> np.ndarray:
    return np.atleast_1d(np.asarray(t, dtype=float))


@dataclass(frozen=True)
class OrientationProfile:
    """A tool orientation: constant ``start``, or slerped from ``start`` to ``end``.

    The slerp ``R(t) = R0 Exp(s(t) phi)``, ``phi = Log(R0^T R1)``, follows the smoothstep
    ``s = 3u^2 - 2u^3``, ``u = t / duration`` clipped to [0, 1], so the angular velocity
    ``omega = s_dot R0 phi`` [rad/s] (spatial) starts and ends at zero.
    """

    start: gtsam.Rot3
    end: gtsam.Rot3 | None = None
    duration: float = 1.0

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotation matrices (n, 3, 3) and spatial angular velocities (n, 3) at ``t`` [s]."""
        R0 = self.start.matrix()
        if self.end is None:
            return np.broadcast_to(R0, (len(t), 3, 3)).copy(), np.zeros((len(t), 3))
        phi = gtsam.Rot3.Logmap(self.start.between(self.end))
        u = np.clip(t / self.duration, 0.0, 1.0)
        s = u * u * (3.0 - 2.0 * u)
        s_dot = np.where((t > 0) & (t < self.duration), 6.0 * u * (1.0 - u) / self.duration, 0.0)
        R = R0 @ Rotation.from_rotvec(s[:, None] * phi).as_matrix()
        return R, s_dot[:, None] * (R0 @ phi)


class CircleTrajectory(Trajectory):
    """Paper §6: ``p_bd(t) = c + [r0 sin(w0 t), 0, r0 cos(w0 t)]`` (planned frame).

    Args:
        centre: ``c`` [m]; default :data:`CIRCLE_CENTRE` (reachable by the Zebra ZERO from
            the planned and the paper's actual base, see its comment).
        radius: ``r0`` [m] (paper: 0.075).
        angular_rate: ``w0`` [rad/s] (paper: pi/5, one turn in 10 s).
        orientation: tool orientation in the planned frame (default: pointing down).
        orientation_end: when given, the orientation is slerped to it over ``duration``.
        duration: [s]; the circle itself repeats beyond one turn.
    """

    def __init__(
        self,
        centre: Sequence[float] = CIRCLE_CENTRE,
        radius: float = PAPER_RADIUS,
        angular_rate: float = PAPER_ANGULAR_RATE,
        orientation: gtsam.Rot3 = R_TOOL_DOWN,
        orientation_end: gtsam.Rot3 | None = None,
        duration: float = 10.0,
    ) -> None:
        self.centre = np.asarray(centre, dtype=float)
        self.radius = float(radius)
        self.angular_rate = float(angular_rate)
        self.duration = float(duration)
        self.orientation = OrientationProfile(orientation, orientation_end, self.duration)

    def sample(self, t: ArrayLike) -> TrajectorySamples:
        t = _times(t)
        phase = self.angular_rate * t
        s, c = np.sin(phase), np.cos(phase)
        zero = np.zeros_like(t)
        p = self.centre + self.radius * np.column_stack([s, zero, c])  # paper §6
        v = self.radius * self.angular_rate * np.column_stack([c, zero, -s])
        R, omega = self.orientation.sample(t)
        return TrajectorySamples(t, p, R, v, omega)


class JointTrajectory(Trajectory):
    """A joint-space plan ``theta_bd(t)`` mapped through FK at the planned base.

    ``p_bd = k(theta_bd)`` (paper eq. 18) and ``p_bd_dot = J_p(theta_bd) theta_bd_dot``
    (eq. 19); the orientation and ``omega`` from the same FK and Jacobian rows. The robot
    stands at the planned base during planning, so its base frame is the planned frame.

    Args:
        robot: the robot (joint order ``robot.joint_names``).
        theta: ``t (n,) -> theta (n, dof)`` [rad], vectorised.
        theta_dot: ``t (n,) -> theta_dot (n, dof)`` [rad/s], its time derivative.
        duration: [s].
    """

    def __init__(
        self,
        robot: Robot,
        theta: Callable[[np.ndarray], np.ndarray],
        theta_dot: Callable[[np.ndarray], np.ndarray],
        duration: float,
    ) -> None:
        self.robot = robot
        self.theta = theta
        self.theta_dot = theta_dot
        self.duration = float(duration)

    @classmethod
    def from_samples(cls, robot: Robot, t: ArrayLike, theta: ArrayLike) -> JointTrajectory:
        """Joint positions [rad] at times ``t`` [s] (from 0), joined by a cubic spline; held
        (at rest) outside [0, t_end]."""
        t = np.asarray(t, dtype=float)
        if t.ndim != 1 or len(t) < 2 or t[0] != 0.0:
            raise ValueError(f"times must be a 1-D array from 0 with >= 2 entries, got {t!r}")
        spline = CubicSpline(t, np.asarray(theta, dtype=float), axis=0)
        rate, end = spline.derivative(), float(t[-1])

        def held(s: np.ndarray) -> np.ndarray:
            return spline(np.clip(s, 0.0, end))

        def held_rate(s: np.ndarray) -> np.ndarray:
            return rate(np.clip(s, 0.0, end)) * ((s >= 0.0) & (s <= end))[:, None]

        return cls(robot, held, held_rate, end)

    def sample(self, t: ArrayLike) -> TrajectorySamples:
        t = _times(t)
        theta, theta_dot = np.atleast_2d(self.theta(t)), np.atleast_2d(self.theta_dot(t))
        p, v, omega = np.empty((3, len(t), 3))
        R = np.empty((len(t), 3, 3))
        model, data = self.robot.model, self.robot.model.createData()
        frame = model.getFrameId(self.robot.tip_frame)
        order = self.robot.pin_order
        for i in range(len(t)):
            q_pin = np.empty(len(order))
            q_pin[order] = theta[i]
            J = pin.computeFrameJacobian(
                model, data, q_pin, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
            )[:, order]
            p[i], R[i] = data.oMf[frame].translation, data.oMf[frame].rotation  # paper eq. (18)
            twist = J @ theta_dot[i]  # paper eq. (19): p_dot = J_p theta_dot; omega likewise
            v[i], omega[i] = twist[:3], twist[3:]
        return TrajectorySamples(t, p, R, v, omega)


class SampledTrajectory(Trajectory):
    """Poses at sample times: positions by a cubic spline, orientations by slerp.

    The position spline (scipy ``CubicSpline``, not-a-knot ends) has a continuous velocity
    and acceleration. Between two samples the orientation turns at a constant rate
    (``R(t) = R_i Exp(u phi_i)``, ``phi_i = Log(R_i^T R_i+1)``), so ``omega = R_i phi_i / dt``
    is piecewise constant. Consecutive orientations must differ by less than pi.

    Args:
        t: times [s], strictly increasing, from 0.
        p: positions [m], planned frame, shape (n, 3).
        R: rotation matrices (n, 3, 3); None holds ``orientation`` throughout.
        orientation: the constant orientation when ``R`` is None (default: tool down).
    """

    def __init__(
        self,
        t: ArrayLike,
        p: ArrayLike,
        R: ArrayLike | None = None,
        orientation: gtsam.Rot3 = R_TOOL_DOWN,
    ) -> None:
        self.t = np.asarray(t, dtype=float)
        self.duration = float(self.t[-1])
        self._position = CubicSpline(self.t, np.asarray(p, dtype=float), axis=0)
        self._velocity = self._position.derivative()
        n = len(self.t)
        R = np.broadcast_to(orientation.matrix(), (n, 3, 3)) if R is None else np.asarray(R)
        self._rotations = Rotation.from_matrix(R)
        self._steps = (self._rotations[:-1].inv() * self._rotations[1:]).as_rotvec()
        self._omega = np.einsum("nij,nj->ni", R[:-1], self._steps) / np.diff(self.t)[:, None]

    def sample(self, t: ArrayLike) -> TrajectorySamples:
        """Samples at ``t`` [s]; outside [0, duration] the end pose, at rest."""
        t_asked = _times(t)
        t = np.clip(t_asked, 0.0, self.duration)
        i = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.t) - 2)
        u = (t - self.t[i]) / (self.t[i + 1] - self.t[i])
        R = (self._rotations[i] * Rotation.from_rotvec(u[:, None] * self._steps[i])).as_matrix()
        moving = ((t_asked >= 0.0) & (t_asked <= self.duration))[:, None]
        v, omega = self._velocity(t) * moving, self._omega[i] * moving
        return TrajectorySamples(t_asked, self._position(t), R, v, omega)


#: The CSV columns: time and position, optionally followed by the orientation quaternion.
CSV_POSITION_COLUMNS = ("t", "x", "y", "z")
CSV_POSE_COLUMNS = (*CSV_POSITION_COLUMNS, "qw", "qx", "qy", "qz")


def read_trajectory_csv(
    path: str | Path, *, orientation: gtsam.Rot3 = R_TOOL_DOWN
) -> SampledTrajectory:
    """A trajectory from a CSV file (planned frame, SI units).

    Format: a header row ``t,x,y,z`` or ``t,x,y,z,qw,qx,qy,qz``, then one row per sample:
    time [s] (the first 0, then strictly increasing), tip position [m] and, with the long
    header, the tool orientation as a unit quaternion ``[w, x, y, z]`` (``|norm - 1| <=
    1e-6``). Lines starting with ``#`` and blank lines are skipped. At least two samples.
    Without quaternion columns the tool holds ``orientation`` (default: pointing down).
    Interpolation: see :class:`SampledTrajectory`.

    Raises:
        TrajectoryFormatError: the file is missing or malformed (names row and column).
    """
    path = Path(path)
    rows = _csv_rows(path)
    if not rows:
        raise TrajectoryFormatError("no header row", file=path, value="", expected=_HEADERS)
    (header_line, header), data = rows[0], rows[1:]
    columns = tuple(c.strip() for c in header)
    if columns not in (CSV_POSITION_COLUMNS, CSV_POSE_COLUMNS):
        where = f"row {header_line}"
        raise TrajectoryFormatError(
            "unknown header", file=path, path=where, value=",".join(columns), expected=_HEADERS
        )
    values = _csv_values(path, columns, data)
    _check_times(path, data, values[:, 0])
    R = _csv_rotations(path, data, values[:, 4:]) if len(columns) == 8 else None
    return SampledTrajectory(values[:, 0], values[:, 1:4], R, orientation)


_HEADERS = "a header 't,x,y,z' or 't,x,y,z,qw,qx,qy,qz'"


def _csv_rows(path: Path) -> list[tuple[int, list[str]]]:
    """Non-blank, non-comment rows with their 1-based line numbers."""
    try:
        with path.open(newline="", encoding="utf-8-sig") as stream:
            return [
                (number, row)
                for number, row in enumerate(csv.reader(stream), start=1)
                if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")
            ]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise TrajectoryFormatError(
            f"cannot read the trajectory file ({exc})", file=path, show_value=False
        ) from exc


def _csv_values(path: Path, columns: tuple[str, ...], data: list) -> np.ndarray:
    if len(data) < 2:
        raise TrajectoryFormatError(
            "too few samples", file=path, value=len(data), expected="at least 2 rows of data"
        )
    values = np.empty((len(data), len(columns)))
    for r, (line, row) in enumerate(data):
        if len(row) != len(columns):
            raise TrajectoryFormatError(
                "wrong number of columns",
                file=path,
                path=f"row {line}",
                value=",".join(row),
                expected=f"{len(columns)} values ({','.join(columns)})",
            )
        for c, (name, text) in enumerate(zip(columns, row, strict=True)):
            values[r, c] = _csv_float(path, line, name, text)
    return values


def _csv_float(path: Path, line: int, column: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise TrajectoryFormatError(
            "not a finite number",
            file=path,
            path=f"row {line}, column {column}",
            value=text.strip(),
            expected="a finite decimal number",
        )
    return value


def _check_times(path: Path, data: list, t: np.ndarray) -> None:
    if t[0] != 0.0:
        raise TrajectoryFormatError(
            "the first time is not 0",
            file=path,
            path=f"row {data[0][0]}, column t",
            value=float(t[0]),
            expected="t = 0 in the first row",
        )
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        r = int(bad[0])
        raise TrajectoryFormatError(
            "times do not increase",
            file=path,
            path=f"row {data[r + 1][0]}, column t",
            value=float(t[r + 1]),
            expected=f"a time greater than the previous row's {float(t[r]):g} s",
        )


def _csv_rotations(path: Path, data: list, quaternions: np.ndarray) -> np.ndarray:
    norms = np.linalg.norm(quaternions, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > QUATERNION_TOLERANCE)
    if bad.size:
        r = int(bad[0])
        raise TrajectoryFormatError(
            f"quaternion norm {norms[r]:.9g} is not 1",
            file=path,
            path=f"row {data[r][0]}, columns qw,qx,qy,qz",
            value=[float(c) for c in quaternions[r]],
            expected=f"a unit quaternion [w, x, y, z] (|norm - 1| <= {QUATERNION_TOLERANCE:g})",
        )
    xyzw = np.roll(quaternions / norms[:, None], -1, axis=1)
    return Rotation.from_quat(xyzw).as_matrix()


def write_trajectory_csv(trajectory: Trajectory, times: ArrayLike, path: str | Path) -> None:
    """Sample a trajectory at ``times`` [s] into the CSV format of :func:`read_trajectory_csv`
    (atomically)."""
    s = trajectory.sample(times)
    lines = [",".join(CSV_POSE_COLUMNS)]
    for t, p, R in zip(s.t, s.p, s.R, strict=True):
        q = quaternion_wxyz_from_rot(gtsam.Rot3(R))
        lines.append(",".join(repr(float(v)) for v in (t, *p, *q)))
    write_bytes_atomic(("\n".join(lines) + "\n").encode(), path)
