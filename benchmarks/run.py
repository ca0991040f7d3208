"""Benchmarks: one command, one table (``python benchmarks/run.py``).

Each row times an operation (median of repeated runs) and, where one exists, a
baseline measured in the same run, with the ratio baseline / ours. This machine
is noisy: read the medians and ratios, never assert on them in tests.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import gtsam
import numpy as np

from fusion.data import datasets_dir, models_dir
from fusion.robot import Robot
from fusion.sensors import build_models
from fusion.simulate import preset, simulate


def median_seconds(fn: Callable[[], object], repeat: int = 7, min_time: float = 0.05) -> float:
    """Median over ``repeat`` batches of the time of one call."""
    fn()
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < min_time / 5:
        fn()
        calls += 1
    per_batch = max(calls, 1)
    samples = []
    for _ in range(repeat):
        start = time.perf_counter()
        for _ in range(per_batch):
            fn()
        samples.append((time.perf_counter() - start) / per_batch)
    return statistics.median(samples)


def numeric_pose_jacobian(model, T, step=1e-6):
    cols = []
    for i in range(6):
        xi = np.zeros(6)
        xi[i] = step
        cols.append(
            (
                model.residual(T.compose(gtsam.Pose3.Expmap(xi)))
                - model.residual(T.compose(gtsam.Pose3.Expmap(-xi)))
            )
            / (2 * step)
        )
    return np.column_stack(cols)


def numpy_chain_fk(q, chain):
    """Baseline: the Zebra ZERO chain as plain 4x4 numpy products."""
    H = np.eye(4)
    for (origin, axis), angle in zip(chain, q, strict=True):
        k = np.asarray(axis, float)
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        step = np.eye(4)
        step[:3, 3] = origin
        step[:3, :3] = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
        H = H @ step
    return H


def rows():
    robot = Robot(models_dir() / "zebra_zero.urdf", "tool_tip")
    q = np.array([0.1, 0.5, 1.0, 0.1, 0.6, 0.2])
    chain = [
        ((0, 0, 0), (0, 0, 1)),
        ((0, 0, 0.24), (0, -1, 0)),
        ((0.2794, 0, 0), (0, 1, 0)),
        ((0.2286, 0, 0), (1, 0, 0)),
        ((0, 0, 0), (0, 1, 0)),
        ((0, 0, 0), (1, 0, 0)),
    ]
    yield (
        "FK Zebra ZERO (Pinocchio)",
        median_seconds(lambda: robot.T_actual_tip(q)),
        (
            "numpy 4x4 chain",
            median_seconds(lambda: numpy_chain_fk(q, chain)),
        ),
    )
    cs = simulate(preset("paper-experiment")).calibration_set
    T = cs.truth.pose3()
    models = build_models(cs, robot=robot)
    by_sensor = {m.sensor: m for m in models}
    for sensor, model in by_sensor.items():
        yield (
            f"{sensor}: residual + analytic Jacobian",
            median_seconds(lambda m=model: (m.residual(T), m.jacobian(T))),
            ("central differences", median_seconds(lambda m=model: numeric_pose_jacobian(m, T))),
        )
    yield (
        "build 112 models (paper-experiment)",
        median_seconds(lambda: build_models(cs, robot=robot), repeat=5),
        None,
    )
    yield (
        "simulate paper-experiment (50 IK)",
        median_seconds(lambda: simulate(preset("paper-experiment")), repeat=3),
        None,
    )
    try:
        from fusion.io import read_calibration_set
    except ImportError:
        return
    path = datasets_dir() / "paper-experiment.json"
    if path.is_file():
        yield (
            "read + validate paper-experiment.json",
            median_seconds(lambda: read_calibration_set(path), repeat=5),
            None,
        )
    images = datasets_dir() / "paper-experiment-images.json"
    if images.is_file():
        image_set = read_calibration_set(images)
        yield (
            "detect 50 targets (images set)",
            median_seconds(
                lambda: build_models(image_set, robot=robot, sensors=["camera"]), repeat=3
            ),
            None,
        )


def main() -> None:
    print(f"{'operation':42s} {'median':>12s}   {'baseline':28s} {'median':>12s} {'ratio':>7s}")
    print("-" * 107)
    for name, ours, baseline in rows():
        line = f"{name:42s} {_fmt(ours):>12s}"
        if baseline:
            label, theirs = baseline
            line += f"   {label:28s} {_fmt(theirs):>12s} {theirs / ours:6.1f}x"
        print(line, flush=True)


def _fmt(seconds: float) -> str:
    if seconds < 1e-3:
        return f"{seconds * 1e6:.1f} us"
    if seconds < 1:
        return f"{seconds * 1e3:.2f} ms"
    return f"{seconds:.2f} s"


if __name__ == "__main__":
    main()
