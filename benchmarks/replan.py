"""Benchmark rows for replanning and kinematic control (``python benchmarks/replan.py``).

:func:`replan_rows` yields ``(name, seconds, baseline)`` rows like ``benchmarks/run.py``'s
``rows()``: ``baseline`` is ``(label, seconds)`` or None. Target: 20 s of closed-loop
control at 1 kHz (20 000 periods) in <= 2 s wall.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import gtsam
import numpy as np

try:  # run as a script from benchmarks/, or imported by benchmarks/run.py
    from timing import Row, median_seconds
except ImportError:  # imported as benchmarks.replan from the repository root
    from benchmarks.timing import Row, median_seconds

from fusion.data import models_dir
from fusion.evaluation.synthesis import PAPER_T_PLANNED_ACTUAL, ZEBRA_ZERO_HOME
from fusion.replan.cartesian import CartesianLaw
from fusion.replan.control import PoseLaw, VelocitySpaceLaw, pose_control_rates
from fusion.replan.simulation import check_reachable, simulate_replan, start_configuration
from fusion.replan.trajectories import CircleTrajectory
from fusion.robot import Robot


def _literal_loop(robot: Robot, trajectory, T: gtsam.Pose3, steps: int, h: float = 1e-3):
    """Baseline: eq. (38)-(42) evaluated literally each period (gtsam poses, adjoint solve,
    Jacobian through the Robot API), explicit Euler."""
    q = start_configuration(robot, PoseLaw(T).plan(trajectory.sample([0.0])), ZEBRA_ZERO_HOME)
    for k in range(steps):
        t = k * h
        v, omega = trajectory.twist(t)
        q = q + h * pose_control_rates(robot, q, T, trajectory.pose(t), v, omega)
    return q


def _velocity_space_calibration(T: gtsam.Pose3, horizon: float = 5.0):
    """A §5.2 calibration motion with one constant twist over the horizon, or None."""
    try:
        from fusion.estimators.velocity_space import VelocitySpaceCalibration
    except ImportError:
        return None
    twist = np.r_[np.asarray(T.translation()), gtsam.Rot3.Logmap(T.rotation())] / horizon
    return VelocitySpaceCalibration.from_twists(horizon, twist[None, :])


def replan_rows() -> Iterator[Row]:
    """The replanning rows: 20 s at 1 kHz for each law, the literal-form baseline, the
    reachability check."""
    robot = Robot(models_dir() / "zebra_zero.urdf", "tool_tip")
    T = PAPER_T_PLANNED_ACTUAL.pose3()
    circle = CircleTrajectory(duration=20.0)

    def run(law):
        return simulate_replan(robot, circle, law, T, q_guess=ZEBRA_ZERO_HOME)

    start = time.perf_counter()
    _literal_loop(robot, circle, T, 2000)
    literal = 10 * (time.perf_counter() - start)
    yield (
        "§5.3 known T, 20 s at 1 kHz (20 000 steps)",
        median_seconds(lambda: run(PoseLaw(T)), repeat=3),
        ("literal eq. 40 per step (x10 of 2 s)", literal),
    )
    yield (
        "§4 cartesian, 20 s at 1 kHz",
        median_seconds(lambda: run(CartesianLaw(T)), repeat=3),
        None,
    )
    calibration = _velocity_space_calibration(T)
    if calibration is not None:
        yield (
            "§5.3 velocity space T_c(t), 20 s at 1 kHz",
            median_seconds(lambda: run(VelocitySpaceLaw(calibration)), repeat=3),
            None,
        )
    plan = PoseLaw(T).plan(circle.sample(np.linspace(0, 20, 2001)))
    q0 = start_configuration(robot, plan, ZEBRA_ZERO_HOME)
    yield (
        "reachability check, 73 IK along the circle",
        median_seconds(lambda: check_reachable(robot, plan, q0), repeat=5),
        None,
    )


def main() -> None:
    for name, ours, baseline in replan_rows():
        line = f"{name:44s} {ours * 1e3:10.2f} ms"
        if baseline:
            label, theirs = baseline
            line += f"   {label:38s} {theirs * 1e3:10.2f} ms {theirs / ours:6.1f}x"
        print(line, flush=True)


if __name__ == "__main__":
    main()
