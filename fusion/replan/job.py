"""``fusion replan``: a replanned run from a set or a result, with its files and figures.

The tool layer between the replanning modules and the command. The base error comes
from a calibration result file (any estimator) or from a calibration set (then the
factor graph estimates it, or, for ``velocity-space``, the §5.2 calibration drives the
§5.3 controller). The robot is simulated standing at the set's ``truth`` when there is
one; otherwise at the estimate itself (the run then shows the control, not the
calibration error).

Output folder: ``trajectory.csv`` (t, commanded q and q_dot by joint name),
``tracking.csv`` (t, position and orientation error in the planned frame),
``summary.json`` (final and max errors, time to converge below 1 mm, smallest singular
value met, and what was run), ``fig5.png`` and ``fig6.png`` in the style of the
paper's Fig. 5 (control signals and tracking error) and Fig. 6 (the tracked circle).

Online (``online=STREAM``, position or pose): the set describes the site; the stream file
holds the recorded measurements (JSON lines with ``"t"`` [s], ``fusion stream``'s input),
replayed through the online EKF into an :class:`~fusion.replan.online.EstimateSchedule`
that :class:`~fusion.replan.online.OnlineLaw` blends in over ``blend_time`` during the
run. Also written: ``estimates.csv`` (t, position, rpy_zyx per estimate); summary.json
gets ``online`` (the stream, the estimates, skipped lines, the largest joint-rate step
per control period and its bound B).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import gtsam

from fusion.errors import UsageError
from fusion.robot import Robot

METHODS = ("position", "pose", "velocity-space")


@dataclass(frozen=True)
class ReplanJob:
    """A finished run and where its files went."""

    run: object
    summary: dict
    files: dict[str, Path] = field(default_factory=dict)


@dataclass(frozen=True)
class _Source:
    robot: Robot
    T_estimate: gtsam.Pose3
    T_true: gtsam.Pose3
    truth_known: bool
    estimator: str
    calibration: object | None  # a VelocitySpaceCalibration for that method
    schedule: object | None = None  # an EstimateSchedule for an online run


def replan_job(
    source: Path,
    *,
    method: str = "pose",
    trajectory: str = "circle",
    duration: float | None = None,
    rate: float = 1000.0,
    out: Path | None = None,
    online: Path | None = None,
    blend_time: float = 0.5,
    err: IO[str] | None = None,
) -> ReplanJob:
    """Replan ``trajectory`` for the base error of ``source`` and simulate it.

    Args:
        source: a calibration set (JSON) or a calibration result (JSON); a set with
            ``online``.
        method: ``position`` (§4), ``pose`` (§5.3, known T) or ``velocity-space``
            (§5.2 + §5.3, needs a set); ``position`` or ``pose`` with ``online``.
        trajectory: ``circle`` (the paper's §6 circle) or a CSV file (planned frame).
        duration: [s]; the trajectory's own when None.
        rate: control rate [Hz].
        out: the folder for the files; none written when None.
        online: a recorded measurement stream (JSON lines with ``"t"`` [s]) replayed at
            its time stamps during the run.
        blend_time: the blend time constant tau [s] of an online run.
        err: where a bad stream line is reported (stderr when None).
    """
    if method not in METHODS:
        raise UsageError(
            "unknown method", path="--method", value=method, expected=f"one of {METHODS}"
        )
    from fusion.replan.simulation import simulate_replan

    if online is not None:
        if not blend_time >= 0.0:  # also NaN
            raise UsageError(
                "bad blend time", path="--blend-time", value=blend_time, expected="a time >= 0 [s]"
            )
        src = _online_source(Path(source), Path(online), method, err or sys.stderr)
    else:
        src = _load_source(Path(source), method)
    plan = _trajectory(trajectory, src.robot, duration)
    law = _law(method, src, blend_time)
    run = simulate_replan(
        src.robot, plan, law, src.T_true, duration=duration, rate=rate, q_guess=_home(src.robot)
    )
    summary = _summary(run, src, method, trajectory, source)
    if online is not None:
        summary["online"] = _online_summary(src, plan, law, run, Path(online), blend_time)
    files = _write(run, summary, src, plan, Path(out)) if out is not None else {}
    return ReplanJob(run, summary, files)


def _load_source(path: Path, method: str) -> _Source:
    from fusion.io import parse_json

    try:
        kind = parse_json(path.read_text(), file=path).get("format")
    except OSError as exc:
        raise UsageError(
            f"cannot read the file ({exc.strerror})", path="SET_OR_RESULT", value=str(path)
        ) from None
    except AttributeError:
        kind = None
    if kind == "calibration-result":
        return _from_result(path, method)
    return _from_set(path, method)


def _from_result(path: Path, method: str) -> _Source:
    from fusion.data import models_dir
    from fusion.io import read_calibration_result

    if method == "velocity-space":
        raise UsageError(
            "velocity-space replanning calibrates from the grid: give the calibration set",
            path="--method",
            value=method,
            expected="a calibration set, or --method position|pose",
        )
    result = read_calibration_result(path)
    robot = Robot(models_dir() / "zebra_zero.urdf", "tool_tip")
    T = result.T_planned_actual.pose3()
    return _Source(robot, T, T, False, result.estimator, None)


def _from_set(path: Path, method: str) -> _Source:
    from fusion.io import read_calibration_set
    from fusion.sensors import build_models, load_robot

    cs = read_calibration_set(path)
    robot = load_robot(cs)
    models = build_models(cs, robot=robot)
    calibration = None
    if method == "velocity-space":
        from fusion.replan.velocity_space import calibrate_velocity_space, encoder_models

        calibration = calibrate_velocity_space(encoder_models(models))
        T_estimate, estimator = calibration.T_planned_actual, "velocity-space"
    else:
        from fusion.estimators.graph import graph

        T_estimate, estimator = graph(models).T_planned_actual, "graph"
    truth = cs.truth.pose3() if cs.truth is not None else None
    return _Source(
        robot, T_estimate, truth or T_estimate, truth is not None, estimator, calibration
    )


def _online_source(path: Path, stream: Path, method: str, err: IO[str]) -> _Source:
    """The site from the set, the schedule from the stream (truth: the set's, else the
    last estimate)."""
    from fusion.replan.online import ONLINE_METHODS, schedule_from_stream
    from fusion.sensors import load_robot

    if method not in ONLINE_METHODS:
        raise UsageError(
            "online replanning drives the position or pose method",
            path="--method",
            value=method,
            expected=f"one of {ONLINE_METHODS} with --online",
        )
    cs = _read_online_set(path)
    try:
        with stream.open() as lines:
            schedule = schedule_from_stream(cs, lines, err, prefix=f"fusion: replan: {stream}")
    except OSError as exc:
        raise UsageError(
            f"cannot read the stream ({exc.strerror})", path="--online", value=str(stream)
        ) from None
    except UnicodeDecodeError:
        raise UsageError(
            "the stream is not UTF-8 text", path="--online", value=str(stream)
        ) from None
    T_estimate = gtsam.Pose3() if schedule.final is None else schedule.final
    truth = cs.truth.pose3() if cs.truth is not None else None
    return _Source(
        load_robot(cs),
        T_estimate,
        truth or T_estimate,
        truth is not None,
        "ekf (online)",
        None,
        schedule,
    )


def _read_online_set(path: Path):
    """The calibration set at ``path``; a result file is refused."""
    from fusion.io import parse_json, read_calibration_set

    try:
        kind = parse_json(path.read_text(), file=path).get("format")
    except (OSError, AttributeError):
        kind = None
    if kind == "calibration-result":
        raise UsageError(
            "--online needs the calibration set describing the site, not a result",
            path="SET_OR_RESULT",
            value=str(path),
            expected="a calibration set (its robot, grid and sensors)",
        )
    return read_calibration_set(path)


def _home(robot: Robot):
    """The Zebra ZERO's tool-down home as the IK start (its wrist far from the limits)."""
    from fusion.simulate import ZEBRA_ZERO_HOME

    zebra = ("waist", "shoulder", "elbow", "wrist_roll", "wrist_pitch", "tool_roll")
    return ZEBRA_ZERO_HOME if robot.joint_names == zebra else None


def _trajectory(spec: str, robot: Robot, duration: float | None):
    from fusion.replan.trajectories import CircleTrajectory, read_trajectory_csv

    if spec == "circle":
        return CircleTrajectory(duration=duration or 20.0)
    return read_trajectory_csv(Path(spec))


def _law(method: str, src: _Source, blend_time: float = 0.5):
    if src.schedule is not None:
        from fusion.replan.online import OnlineLaw

        return OnlineLaw(src.schedule, method=method, tau=blend_time)
    if method == "position":
        from fusion.replan.cartesian import CartesianLaw

        return CartesianLaw(src.T_estimate)
    if method == "pose":
        from fusion.replan.control import PoseLaw

        return PoseLaw(src.T_estimate)
    from fusion.replan.control import VelocitySpaceLaw

    return VelocitySpaceLaw(src.calibration)


def _online_summary(src: _Source, trajectory, law, run, stream: Path, blend_time: float) -> dict:
    from fusion.replan.online import rate_step_bound

    bound = rate_step_bound(src.robot, trajectory, law, run, src.T_true)
    return {
        "stream": str(stream),
        "blend_time_s": float(blend_time),
        "estimates": len(src.schedule.entries),
        "first_estimate_t_s": src.schedule.entries[0].t if src.schedule.entries else None,
        "last_estimate_t_s": src.schedule.entries[-1].t if src.schedule.entries else None,
        "skipped_lines": list(src.schedule.bad_lines),
        "prior": "identity (the planned base) until the first estimate",
        **bound.summary(),
    }


def _summary(run, src: _Source, method: str, trajectory: str, source: Path) -> dict:
    def pose_dict(T: gtsam.Pose3) -> dict:
        from fusion.geometry import quaternion_wxyz_from_rot, rpy_zyx_from_rot

        return {
            "position": [float(c) for c in T.translation()],
            "orientation_wxyz": [float(c) for c in quaternion_wxyz_from_rot(T.rotation())],
            "rpy_zyx": [float(c) for c in rpy_zyx_from_rot(T.rotation())],
        }

    return {
        "source": str(source),
        "method": method,
        "trajectory": trajectory,
        "estimator": src.estimator,
        "T_planned_actual_used": pose_dict(src.T_estimate),
        "T_planned_actual_simulated": pose_dict(src.T_true),
        "truth_known": src.truth_known,
        **run.summary(),
    }


def _write(run, summary: dict, src: _Source, plan, out: Path) -> dict[str, Path]:
    from fusion.io import write_bytes_atomic
    from fusion.replan.figures import figure5, figure6

    out.mkdir(parents=True, exist_ok=True)
    trajectory_csv, tracking_csv = run.write_csv(out)
    files = {"trajectory": trajectory_csv, "tracking": tracking_csv}
    files["summary"] = out / "summary.json"
    write_bytes_atomic((json.dumps(summary, indent=2) + "\n").encode(), files["summary"])
    files["fig5"] = out / "fig5.png"
    write_bytes_atomic(figure5(run, src.calibration), files["fig5"])
    files["fig6"] = out / "fig6.png"
    write_bytes_atomic(figure6(run, plan), files["fig6"])
    if src.schedule is not None:
        files["estimates"] = src.schedule.write_csv(out / "estimates.csv")
    return files


def summary_text(job: ReplanJob) -> str:
    """A few lines for the terminal."""
    s = job.summary
    converge = s["converge_time_s"]
    lines = [
        f"{s['method']} replanning of {s['trajectory']} ({s['law']}), base error from "
        f"{s['estimator']}{'' if s['truth_known'] else ' (no truth: simulated at the estimate)'}",
        f"  final error  {s['final_position_error_m'] * 1e3:.6f} mm, "
        f"{s['final_orientation_error_rad'] * 1e3:.6f} mrad",
        f"  max error    {s['max_position_error_m'] * 1e3:.3f} mm, "
        f"{s['max_orientation_error_rad'] * 1e3:.3f} mrad",
        f"  below 1 mm   {'never' if converge is None else f'from {converge:.3f} s'}",
        f"  smallest singular value {s['min_singular_value']:.4f}",
    ]
    if "online" in s:
        o = s["online"]
        lines += [
            f"  online       {o['estimates']} estimates from {o['stream']} blended over "
            f"{o['blend_time_s']:g} s, {len(o['skipped_lines'])} bad lines skipped",
            f"  joint-rate step per period {o['max_joint_rate_step_rad_s']:.4g} rad/s "
            f"(bound {_bound_text(o['joint_rate_step_bound_rad_s'])})",
        ]
    lines += [f"  wrote        {path}" for path in job.files.values()]
    return "\n".join(lines)


def _bound_text(bound: float | None) -> str:
    if bound is None:
        return "none: the run met the damped inverse"
    return f"{bound:.4g} rad/s"
