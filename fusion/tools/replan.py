"""``fusion replan``: a replanned run from a set or a result, with its files and figures.

The tool layer between the replanning modules and the command. The base error comes
from a calibration result (any estimator; the robot it names is the robot replanned) or
from a calibration set (then the factor graph estimates it, or, for ``velocity-space``,
the §5.2 calibration drives the §5.3 controller; a caller that already holds the set's
estimate passes it and nothing is solved again). The robot is simulated standing at the
set's ``truth`` when there is one; otherwise at the estimate itself (the run then shows
the control, not the calibration error).

Output folder: ``trajectory.csv`` (t, commanded q and q_dot by joint name),
``tracking.csv`` (t, position and orientation error in the planned frame),
``summary.json`` (final and max errors, time to converge below 1 mm, smallest singular
value met, and what was run: method, estimator, and the robot simulated, its URDF and
tip frame), ``fig5.png`` and ``fig6.png`` in the style of the
paper's Fig. 5 (control signals and tracking error) and Fig. 6 (the tracked circle).

Online (``online=STREAM``, position or pose): the set describes the site; the stream file
holds the recorded measurements (JSON lines with ``"t"`` [s], ``fusion stream``'s input),
replayed through the online EKF into an :class:`~fusion.replan.blend.EstimateSchedule`
that :class:`~fusion.replan.blend.OnlineLaw` blends in over ``blend_time`` during the
run. Also written: ``estimates.csv`` (t, position, rpy_zyx per estimate); summary.json
gets ``online`` (the stream, the estimates, skipped lines, the largest joint-rate step
per control period and its bound B).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import gtsam

from fusion.errors import SetFormatError, UsageError
from fusion.estimators.base import Estimate
from fusion.estimators.graph import graph
from fusion.estimators.velocity_space import (
    VelocitySpaceCalibration,
    calibrate_velocity_space,
    encoder_models,
)
from fusion.evaluation.synthesis import ZEBRA_ZERO_HOME
from fusion.files import parse_json, write_bytes_atomic, write_json_atomic
from fusion.format import read_calibration_result, read_calibration_set
from fusion.format.records import CalibrationResult, CalibrationSet
from fusion.format.schema import pose_to_dict
from fusion.replan import Method
from fusion.replan.blend import ONLINE_METHODS, OnlineLaw, rate_step_bound, schedule_from_stream
from fusion.replan.cartesian import CartesianLaw
from fusion.replan.control import PoseLaw, VelocitySpaceLaw
from fusion.replan.figures import figure5, figure6
from fusion.replan.simulation import simulate_replan
from fusion.replan.trajectories import CircleTrajectory, read_trajectory_csv
from fusion.robot import Robot
from fusion.sensors import build_models, load_robot

METHODS = tuple(m.value for m in Method)

Source = str | Path | CalibrationSet | CalibrationResult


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
    origin: str  # the file, or the set's name for one made in memory
    calibration: VelocitySpaceCalibration | None = None  # for the velocity-space method
    schedule: object | None = None  # an EstimateSchedule for an online run


def replan_job(
    source: Source,
    *,
    estimate: Estimate | None = None,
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
        source: a calibration set or result, as a file (JSON) or in memory; a set with
            ``online``.
        estimate: the set's estimate, when the caller holds it (a set only): nothing is
            estimated again. For ``velocity-space`` it must be that estimator's (it
            carries the calibration signal).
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

    Raises:
        UsageError: a bad option, or an option that does not fit the source.
        SetFormatError: a result that does not name its robot (format version 1).
    """
    method = _method(method)
    if online is not None:
        if not blend_time >= 0.0:  # also NaN
            raise UsageError(
                "bad blend time", path="--blend-time", value=blend_time, expected="a time >= 0 [s]"
            )
        src = _online_source(source, Path(online), method, err or sys.stderr)
    else:
        src = _source(source, method, estimate)
    plan = _trajectory(trajectory, duration)
    law = _law(method, src, blend_time)
    run = simulate_replan(
        src.robot, plan, law, src.T_true, duration=duration, rate=rate, q_guess=_home(src.robot)
    )
    summary = _summary(run, src, method, trajectory)
    if online is not None:
        summary["online"] = _online_summary(src, plan, law, run, Path(online), blend_time)
    files = _write(run, summary, src, plan, Path(out)) if out is not None else {}
    return ReplanJob(run, summary, files)


def _method(method: str) -> str:
    value = method.value if isinstance(method, Method) else method
    if value not in METHODS:
        raise UsageError(
            "unknown method", path="--method", value=method, expected=f"one of {METHODS}"
        )
    return value


def _source(source: Source, method: str, estimate: Estimate | None) -> _Source:
    loaded = _read(source) if isinstance(source, str | Path) else source
    if isinstance(loaded, CalibrationResult):
        if estimate is not None:
            raise UsageError(
                "an estimate goes with a calibration set, not a result",
                path="estimate",
                value=estimate.estimator,
                expected="the set the estimate was computed from",
            )
        return _from_result(loaded, method, _origin(source, loaded))
    return _from_set(loaded, method, estimate, _origin(source, loaded))


def _origin(source: Source, loaded: CalibrationSet | CalibrationResult) -> str:
    if isinstance(source, str | Path):
        return str(source)
    if isinstance(loaded, CalibrationSet) and loaded.source is not None:
        return str(loaded.source)
    return loaded.name if isinstance(loaded, CalibrationSet) else loaded.set


def _kind(path: Path) -> str | None:
    """The ``format`` a JSON file declares (None when it is not an object)."""
    try:
        doc = parse_json(path.read_text(encoding="utf-8"), file=path)
    except OSError as exc:
        raise UsageError(
            f"cannot read the file ({exc.strerror})", path="SET_OR_RESULT", value=str(path)
        ) from None
    return doc.get("format") if isinstance(doc, dict) else None


def _read(path: str | Path) -> CalibrationSet | CalibrationResult:
    path = Path(path)
    if _kind(path) == "calibration-result":
        return read_calibration_result(path)
    return read_calibration_set(path)


def _from_result(result: CalibrationResult, method: str, origin: str) -> _Source:
    if method == Method.velocity_space.value:
        raise UsageError(
            "velocity-space replanning calibrates from the grid: give the calibration set",
            path="--method",
            value=method,
            expected="a calibration set, or --method position|pose",
        )
    if result.robot is None:
        raise SetFormatError(
            "the result does not name its robot (format version 1): cannot replan",
            file=origin,
            path="robot",
            show_value=False,
            expected='a version 2 result with "robot" (re-run fusion calibrate), or the set',
        )
    robot = Robot(
        result.urdf_path(), result.robot.tip_frame, result.robot.joint_names, source=origin
    )
    T = result.T_planned_actual.pose3()
    return _Source(robot, T, T, False, result.estimator, origin)


def _from_set(cs: CalibrationSet, method: str, estimate: Estimate | None, origin: str) -> _Source:
    robot = load_robot(cs)
    calibration = None
    if method == Method.velocity_space.value:
        calibration = _velocity_space_calibration(cs, robot, estimate)
        T_estimate, estimator = calibration.T_planned_actual, "velocity-space"
    elif estimate is not None:
        T_estimate, estimator = estimate.T_planned_actual, estimate.estimator
    else:
        T_estimate, estimator = graph(build_models(cs, robot=robot)).T_planned_actual, "graph"
    truth = cs.truth.pose3() if cs.truth is not None else None
    return _Source(
        robot, T_estimate, truth or T_estimate, truth is not None, estimator, origin, calibration
    )


def _velocity_space_calibration(
    cs: CalibrationSet, robot: Robot, estimate: Estimate | None
) -> VelocitySpaceCalibration:
    if estimate is None:
        return calibrate_velocity_space(encoder_models(build_models(cs, robot=robot)))
    calibration = estimate.diagnostics.get("calibration")
    if not isinstance(calibration, VelocitySpaceCalibration):
        raise UsageError(
            "velocity-space replanning needs the velocity-space calibration's estimate",
            path="estimate",
            value=estimate.estimator,
            expected="an estimate of the velocity-space estimator, or none",
        )
    return calibration


def _online_source(source: Source, stream: Path, method: str, err: IO[str]) -> _Source:
    """The site from the set, the schedule from the stream (truth: the set's, else the
    last estimate)."""
    if method not in ONLINE_METHODS:
        raise UsageError(
            "online replanning drives the position or pose method",
            path="--method",
            value=method,
            expected=f"one of {ONLINE_METHODS} with --online",
        )
    cs = _read(source) if isinstance(source, str | Path) else source
    if not isinstance(cs, CalibrationSet):
        raise UsageError(
            "--online needs the calibration set describing the site, not a result",
            path="SET_OR_RESULT",
            value=_origin(source, cs),
            expected="a calibration set (its robot, grid and sensors)",
        )
    try:
        with stream.open(encoding="utf-8") as lines:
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
        _origin(source, cs),
        schedule=schedule,
    )


def _home(robot: Robot):
    """The Zebra ZERO's tool-down home as the IK start (its wrist far from the limits)."""
    zebra = ("waist", "shoulder", "elbow", "wrist_roll", "wrist_pitch", "tool_roll")
    return ZEBRA_ZERO_HOME if robot.joint_names == zebra else None


def _trajectory(spec: str, duration: float | None):
    if spec == "circle":
        return CircleTrajectory(duration=duration or 20.0)
    return read_trajectory_csv(Path(spec))


def _law(method: str, src: _Source, blend_time: float = 0.5):
    if src.schedule is not None:
        return OnlineLaw(src.schedule, method=method, tau=blend_time)
    if method == Method.position.value:
        return CartesianLaw(src.T_estimate)
    if method == Method.pose.value:
        return PoseLaw(src.T_estimate)
    return VelocitySpaceLaw(src.calibration)


def _online_summary(src: _Source, trajectory, law, run, stream: Path, blend_time: float) -> dict:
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


def _summary(run, src: _Source, method: str, trajectory: str) -> dict:
    return {
        "source": src.origin,
        "method": method,
        "trajectory": trajectory,
        "estimator": src.estimator,
        "robot": {
            "urdf": str(src.robot.urdf_path.resolve()),
            "tip_frame": src.robot.tip_frame,
            "joint_names": list(src.robot.joint_names),
        },
        "T_planned_actual_used": pose_to_dict(src.T_estimate, rpy=True),
        "T_planned_actual_simulated": pose_to_dict(src.T_true, rpy=True),
        "truth_known": src.truth_known,
        **run.summary(),
    }


def _write(run, summary: dict, src: _Source, plan, out: Path) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    trajectory_csv, tracking_csv = run.write_csv(out)
    files = {"trajectory": trajectory_csv, "tracking": tracking_csv}
    files["summary"] = out / "summary.json"
    write_json_atomic(summary, files["summary"])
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
        f"  robot        {s['robot']['urdf']} (tip {s['robot']['tip_frame']})",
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
