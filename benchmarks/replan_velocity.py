"""Benchmarks of paper §5.1-5.2: velocity-space calibration and control-space planning.

``velocity_rows()`` yields ``(name, seconds, baseline-or-None)`` rows like
``benchmarks/run.py``'s (a baseline is ``(label, seconds)``); run alone with
``python benchmarks/replan_velocity.py``. Target: the velocity-space calibration of the
N = 18 paper-simulation grid with M = 50 intervals in <= 0.5 s (median).
"""

from __future__ import annotations

import numpy as np
from timing import median_seconds  # benchmarks/ is on the path: run as scripts

from fusion.control_newton import d_matrix
from fusion.estimators.graph import graph
from fusion.estimators.velocity_space import (
    calibrate_velocity_space,
    encoder_models,
    grid_poses,
    velocity_space,
    velocity_space_problem,
)
from fusion.evaluation.synthesis import ZEBRA_ZERO_HOME, preset, simulate
from fusion.replan.control_space import plan_joint_path
from fusion.sensors import build_models, load_robot


def velocity_rows():
    """Rows for the benchmark table (median wall time of one call, seconds)."""
    cs = simulate(preset("paper-simulation")).calibration_set
    models = build_models(cs)
    encoders = encoder_models(models)
    yield (
        "velocity space, N=18, M=50 (paper §5.2)",
        median_seconds(lambda: calibrate_velocity_space(encoders), repeat=5),
        ("graph on the same 18 readings", median_seconds(lambda: graph(encoders), repeat=5)),
    )
    yield (
        "velocity space Estimate (+ covariance)",
        median_seconds(lambda: velocity_space(models), repeat=5),
        None,
    )
    problem = velocity_space_problem(grid_poses(encoders))
    u = calibrate_velocity_space(encoders).twists
    _, Psi, Gamma = problem.linearize(u)
    S = problem.error_jacobian(np.zeros(problem.x0.shape))
    dense = [P.toarray() for P in Psi]
    yield (
        "D_M (eq. 29), 126 x 300, block Psi",
        median_seconds(lambda: d_matrix(Psi, Gamma, S)),
        ("dense 133 x 133 Psi", median_seconds(lambda: d_matrix(dense, Gamma, S))),
    )
    robot = load_robot(cs)
    home = np.asarray(ZEBRA_ZERO_HOME)
    target = robot.T_actual_tip(home + np.array([0.4, -0.3, 0.25, 0.3, -0.35, 0.5]))
    yield (
        "joint-space planning, M=10 (paper §5.1)",
        median_seconds(lambda: plan_joint_path(robot, home, target)),
        ("Robot.ik (damped LS)", median_seconds(lambda: robot.ik(target, home))),
    )


def main() -> None:
    for name, ours, baseline in velocity_rows():
        line = f"{name:42s} {ours * 1e3:10.2f} ms"
        if baseline:
            label, theirs = baseline
            line += f"   {label:30s} {theirs * 1e3:10.2f} ms {theirs / ours:6.1f}x"
        print(line, flush=True)


if __name__ == "__main__":
    main()
