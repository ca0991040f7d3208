"""Benchmarks: one command, one table (``python benchmarks/run.py``).

Each row times an operation (median of repeated runs) and, where one exists, a
baseline measured in the same run, with the ratio baseline / ours. This machine
is noisy: read the medians and ratios, never assert on them in tests. BLAS runs on one
thread, as the ``fusion`` command runs it (:mod:`fusion.blas`).
"""

from __future__ import annotations

import fusion.blas  # noqa: F401  (first: it sets the BLAS threads before NumPy loads)

# isort: split

import json
import statistics
import time
from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np

from fusion.data import datasets_dir, models_dir
from fusion.errors import FusionError
from fusion.evaluation.synthesis import preset, simulate
from fusion.robot import Robot
from fusion.sensors import build_models

# isort: split

# The other benchmark files: this runs as a script, so benchmarks/ is on the path. None of
# them imports this one (what they share is timing.py).
from replan import replan_rows
from replan_online import online_rows
from replan_velocity import velocity_rows
from timing import median_seconds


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
        from fusion.format import read_calibration_set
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


def scipy_least_squares(models, T0):
    """Baseline: scipy's least_squares on the same whitened residuals and analytic Jacobians.

    Parameterised as T = T0 Exp(x); the Jacobian is the models' (vectorised where the graph
    vectorises: one CameraBatch per camera) times Exp's right Jacobian.
    """
    from scipy.optimize import least_squares

    from fusion.sensors.camera import CameraBatch, CameraMeasurement

    cameras = [m for m in models if isinstance(m, CameraMeasurement)]
    others = [m for m in models if not isinstance(m, CameraMeasurement)]
    batch = CameraBatch(cameras) if cameras else None
    W_batch = np.linalg.inv(np.linalg.cholesky(batch.covariances(T0))) if batch else None
    W_others = [m.whitening(T0) for m in others]

    def pose(x):
        return T0.compose(gtsam.Pose3.Expmap(x))

    def fun(x):
        T = pose(x)
        parts = [W @ m.residual(T) for W, m in zip(W_others, others, strict=True)]
        if batch:
            parts.append((W_batch @ batch.residuals(T)[:, :, None]).ravel())
        return np.concatenate(parts)

    def jac(x):
        T = pose(x)
        parts = [W @ m.jacobian(T) for W, m in zip(W_others, others, strict=True)]
        if batch:
            parts.append((W_batch @ batch.residuals_and_jacobians(T)[1]).reshape(-1, 6))
        return np.vstack(parts) @ gtsam.Pose3.ExpmapDerivative(x)

    result = least_squares(fun, np.zeros(6), jac=jac, method="lm", xtol=1e-12, ftol=1e-12)
    return pose(result.x)


def estimator_rows():
    from fusion.estimators.closed_form import closed_form, horn, point_pairs, stack_pairs
    from fusion.estimators.ekf import ekf
    from fusion.estimators.graph import graph
    from fusion.estimators.newton import iterate, newton
    from fusion.evaluation.synthesis import GridLayout

    cs = simulate(preset("paper-experiment")).calibration_set
    models = build_models(cs)
    T0 = closed_form(models).T_planned_actual
    yield (
        "graph, N=50 fused (112 readings)",
        median_seconds(lambda: graph(models)),
        (
            "scipy least_squares (lm)",
            median_seconds(lambda: scipy_least_squares(models, T0)),
        ),
        ("graph_n50_fused", "scipy_n50_fused"),
    )
    _, pairs = point_pairs(models)
    a, b, c = stack_pairs(pairs)
    w = 3.0 / np.trace(c, axis1=1, axis2=2)
    yield "closed form pose, N=50 (Horn/Umeyama)", median_seconds(lambda: horn(a, b, w)), None
    yield (
        "closed form Estimate (+ covariance, stats)",
        median_seconds(lambda: closed_form(models)),
        None,
    )
    yield "newton, N=50 (paper, beta=0.75)", median_seconds(lambda: newton(models)), None
    yield (
        "newton core iterations (eq. 6 on stacked pairs)",
        median_seconds(lambda: iterate(a, b, np.zeros(6))),
        None,
    )
    from fusion.estimators.ekf import PoseErrorStateEKF

    for sensor in ("encoders", "camera", "laser"):
        model = next(m for m in models if m.sensor == sensor)
        filt = PoseErrorStateEKF(T0, 1e-4 * np.eye(6), process_sigma=np.full(6, 1e-6))

        def step(filt=filt, model=model):
            filt.predict()
            filt.update(model)

        yield (
            f"ekf predict + update ({sensor})",
            median_seconds(step),
            None,
            (f"ekf_update_{sensor}",),
        )
    yield "ekf, whole N=50 run (incl. initialisation)", median_seconds(lambda: ekf(models)), None
    for n_side in (45, 100):
        config = replace(
            preset("paper-experiment"),
            grid=GridLayout(rows=n_side, cols=n_side, spacing=(0.1 / n_side, 0.2 / n_side)),
            camera=None,
        )
        big = build_models(simulate(config).calibration_set)
        T0 = closed_form(big).T_planned_actual
        n_points = n_side * n_side
        yield (
            f"graph, N={n_points} (encoders + laser)",
            median_seconds(lambda big=big: graph(big), repeat=3),
            (
                "scipy least_squares (lm)",
                median_seconds(lambda big=big, T0=T0: scipy_least_squares(big, T0), repeat=3),
            ),
            (f"graph_n{n_points}", f"scipy_n{n_points}"),
        )
    yield "fusion calibrate, cold process, N=50", _cold_calibrate(), None
    yield from stream_rows()


def stream_rows():
    """fusion stream: seconds per line, in-process and through the command (cold start)."""
    import io
    import json
    import subprocess
    import sys
    from pathlib import Path

    from fusion.estimators.online import OnlineCalibrator
    from fusion.format import read_calibration_set, reading_to_dict
    from fusion.tools.stream import run_stream

    path = datasets_dir() / "paper-experiment.json"
    cs = read_calibration_set(path)
    lines = [json.dumps(reading_to_dict(r)) for r in cs.measurements] * 45  # ~5000 lines
    text = "\n".join(lines) + "\n"

    def in_process():
        run_stream(OnlineCalibrator(cs), io.StringIO(text), io.StringIO(), io.StringIO())

    yield (
        f"fusion stream in-process, per line ({len(lines)} lines)",
        median_seconds(in_process, repeat=3) / len(lines),
        None,
    )
    script = Path(sys.executable).with_name("fusion")
    start = time.perf_counter()
    subprocess.run(
        [str(script), "stream", "--set", str(path)],
        input=text,
        capture_output=True,
        text=True,
        check=True,
    )
    yield (
        "fusion stream command, per line (incl. start)",
        (time.perf_counter() - start) / len(lines),
        None,
    )


def _cold_calibrate() -> float:
    import subprocess
    import sys
    from pathlib import Path

    path = datasets_dir() / "paper-experiment.json"
    script = Path(sys.executable).with_name("fusion")
    samples = []
    for _ in range(3):
        start = time.perf_counter()
        subprocess.run([str(script), "calibrate", str(path)], check=True, capture_output=True)
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def positioner_rows():
    """The real positioner recording (when ../shared/data has it): base + target, one solve."""
    data = Path(__file__).resolve().parents[2] / "shared" / "data" / "two-axis-positioner"
    if not (data / "measurements.yaml").is_file():
        return []
    from fusion.estimators.graph import graph
    from fusion.sensors import build_models
    from fusion.tools.imports import industrial_calibration_set

    cs = industrial_calibration_set(data / "measurements.yaml", data / "pose_initial_guesses.yaml")
    models = build_models(cs)
    rows = []
    for label, unknowns, key in (
        ("positioner 205, graph base + target", ("base", "target"), "positioner_205_target"),
        (
            "positioner 205, + joint origins",
            ("base", "target", "joint-origins"),
            "kinematic_positioner_205",
        ),
    ):
        seconds = _median(lambda u=unknowns: graph(models, unknowns=u), 5)
        rows.append((label, seconds, None, (key,)))
    return rows


def _median(f, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        f()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def main(argv: list[str] | None = None) -> None:
    """Print the table; with ``--json PATH`` also write it as JSON (:func:`json_rows`)."""
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="also write the rows as JSON to this file")
    options = parser.parse_args(argv)
    print(f"{'operation':42s} {'median':>12s}   {'baseline':28s} {'median':>12s} {'ratio':>7s}")
    print("-" * 107)
    from itertools import chain

    sections = [
        rows(),
        estimator_rows(),
        positioner_rows(),
        recording_rows(),
        fleet_rows(),
        replan_rows(),
        velocity_rows(),
        online_rows(),
    ]
    table = []
    for name, ours, baseline, *keys in chain(*sections):
        line = f"{name:42s} {_fmt(ours):>12s}"
        if baseline:
            label, theirs = baseline
            line += f"   {label:28s} {_fmt(theirs):>12s} {theirs / ours:6.1f}x"
        print(line, flush=True)
        table.append((name, ours, baseline, keys[0] if keys else ()))
    if options.json is not None:
        options.json.write_text(json.dumps(json_rows(table), indent=2) + "\n")


def json_rows(table) -> list[dict]:
    """One object per measurement: ``key`` (stable, e.g. ``graph_n50_fused``; others a
    slug of the operation), ``operation``, ``median_s``; a row with a baseline also gives
    the baseline its own object and ``ratio`` (baseline / ours) and ``baseline_key``."""
    rows = []
    for name, ours, baseline, keys in table:
        key = keys[0] if keys else _slug(name)
        row = {"key": key, "operation": name, "median_s": ours}
        if baseline:
            label, theirs = baseline
            base_key = keys[1] if len(keys) > 1 else f"{key}_baseline"
            row |= {"baseline_key": base_key, "ratio": theirs / ours}
            rows.append(row)
            rows.append({"key": base_key, "operation": label, "median_s": theirs})
        else:
            rows.append(row)
    return rows


def _slug(name: str) -> str:
    return "_".join("".join(c if c.isalnum() else " " for c in name.lower()).split())


def _fmt(seconds: float) -> str:
    if seconds < 1e-3:
        return f"{seconds * 1e6:.1f} us"
    if seconds < 1:
        return f"{seconds * 1e3:.2f} ms"
    return f"{seconds:.2f} s"


def recording_rows():
    """Importing a ROS recording of 10^5 joint states (a UR5 run, sqlite3 and MCAP)."""
    import tempfile

    try:
        from fusion.data import robot_urdf

        urdf, tip = robot_urdf("ur5")
    except FusionError:  # no example-robot-data here
        return []
    from fusion.recordings.synthetic import ur5_plan, write_recording
    from fusion.tools.imports import rosbag_set

    robot = Robot(urdf, tip)
    plan = ur5_plan(robot, dwell=3.5, joint_rate=500.0, tracker_rate=20.0)
    n_joint_states = int(plan.schedule()[1][-1][1] * plan.joint_rate)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for storage in ("sqlite3", "mcap"):
            bag = write_recording(plan, robot, Path(folder) / storage, storage)

            def run(bag=bag):
                return rosbag_set(
                    [bag],
                    Path(folder) / "set.json",
                    tip_frame=tip,
                    joint_topic="/joint_states",
                    point_tracker="/tracker/point",
                    robot="ur5",
                )

            label = f"import rosbag {storage}, {n_joint_states // 1000}k joint states"
            rows.append((label, _median(run, 3), None))
    return rows


def fleet_rows():
    """200 sets calibrated on a running local Dask cluster of 2 processes (started before
    the clock, as ``--scheduler`` finds it), against one after the other in this process."""
    import tempfile

    from dask.distributed import LocalCluster

    from fusion.evaluation.synthesis import write_simulated_set
    from fusion.tools.calibrate import calibrate_files

    with tempfile.TemporaryDirectory() as folder:
        paths = []
        for seed in range(200):
            config = replace(preset("paper-experiment"), seed=seed, name=f"site{seed}")
            simulated = simulate(config, base_dir=Path(folder))
            paths.append(write_simulated_set(simulated, Path(folder) / f"site{seed}.json"))
        options = {"estimator": "graph", "sensors": None, "robust": "none",
                   "unknowns": ["base"], "unobservable": "prior"}  # fmt: skip
        serial = _median(lambda: list(calibrate_files(paths, options, workers=1)), 1)
        with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster:
            address = cluster.scheduler_address
            list(calibrate_files(paths[:4], options, scheduler=address))  # warm the workers
            fleet = _median(lambda: list(calibrate_files(paths, options, scheduler=address)), 1)
    return [
        (
            "calibrate 200 sets, Dask 2 workers",
            fleet,
            ("one after the other", serial),
            ("fleet_200_dask", "fleet_200_serial"),
        )
    ]


if __name__ == "__main__":
    main()
