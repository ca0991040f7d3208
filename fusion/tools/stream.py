"""The line protocol of ``fusion stream``: JSON lines in, one JSON line out per input.

Input: one measurement object of the calibration-set format per line, optionally with
``"t"`` (time stamp [s], never decreasing). Output, flushed per line::

    {"line": 12, "index": 11, "status": "fused", "accepted": true, "reason": "...",
     "nis": 2.1, "t": 3.5, "position": [x, y, z], "rpy_zyx": [phi, theta, psi],
     "covariance_diagonal": [6 values over omega, v]}

``position``/``rpy_zyx``/``covariance_diagonal`` are null before the filter starts.
A bad line (malformed JSON, NaN, unknown sensor or grid point, wrong joint count, time
going backwards, ...) gives one ``fusion: stream: line N: ...`` line on stderr and
leaves the filter as it was; the stream goes on.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from fusion.errors import OutputError, UsageError
from fusion.estimators.base import Estimate
from fusion.estimators.online import OnlineCalibrator
from fusion.estimators.stream_protocol import LineResult
from fusion.files import make_folder
from fusion.format import read_calibration_set, write_calibration_result
from fusion.format.calibration_set import reading_to_dict
from fusion.format.records import CalibrationSet
from fusion.geometry import rpy_zyx_from_rot
from fusion.recordings.pairing import PairingRules
from fusion.recordings.rosbag import read_recording, sensor_name
from fusion.sensors import load_robot
from fusion.tools.options import PairingOptions, StreamOptions


def stream_set(
    set_path: Path,
    lines: IO[str] | None,
    out: IO[str],
    err: IO[str],
    *,
    state: Path | None = None,
    gate: float = 0.999,
    output: Path | None = None,
    bag: BagSource | None = None,
) -> Estimate:
    """``fusion stream``: the set's calibrator (resumed from ``state`` when that exists)
    fed every line (of ``lines``, or the readings of a recording, :func:`bag_lines`); the
    result written to ``output`` at end of input."""
    cs = read_calibration_set(set_path)
    if bag is not None:
        lines = bag_lines(cs, bag)
    with contextlib.ExitStack() as held:
        if state is not None:
            held.enter_context(state_lock(state))
        if state is not None and state.exists():
            calibrator = OnlineCalibrator.load(state, cs)
        else:
            calibrator = OnlineCalibrator(cs, gate_probability=gate)
        estimate = run_stream(calibrator, lines, out, err, state=state)
    if output is not None:
        write_calibration_result(estimate.to_result(cs), output, input_sets=[set_path])
    return estimate


def stream_command(
    options: StreamOptions, pairing: PairingOptions, stdin: IO[str], out: IO[str], err: IO[str]
) -> Estimate:
    """``fusion stream``: :func:`stream_set` on ``stdin``'s lines, or on the recording
    ``--bag`` names (read with the ``pairing`` rules)."""
    bag = None
    if options.bag:
        bag = BagSource(
            tuple(options.bag),
            options.joint_topic,
            options.point_tracker,
            options.pose_tracker,
            pairing.rules(),
        )
    return stream_set(
        options.set_path,
        None if bag else stdin,
        out,
        err,
        state=options.state,
        gate=options.gate,
        output=options.output,
        bag=bag,
    )


@contextlib.contextmanager
def state_lock(state: Path) -> Iterator[Path]:
    """Hold ``<state>.lock`` exclusively while the block runs (one stream per state file;
    the lock goes with the process, so a killed holder leaves nothing to clean up).

    Raises:
        UsageError: another process holds it (naming its PID).
    """
    import fcntl

    lock = state.with_name(state.name + ".lock")
    make_folder(lock.parent)
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise OutputError(
            f"cannot create the state's lock file ({exc.strerror})", file=lock, show_value=False
        ) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
            raise UsageError(
                f"the state file is in use by another fusion stream (process {holder})",
                file=state,
                path="--state",
                show_value=False,
                expected="one stream per state file: wait for it, or stop it",
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield lock
    finally:
        os.close(fd)  # releases the lock


@dataclass(frozen=True)
class BagSource:
    """A recording to replay: the bag(s), the topics and the pairing rules of
    ``fusion import rosbag`` (:mod:`fusion.recordings`)."""

    paths: tuple[Path, ...]
    joint_topic: str = "/joint_states"
    point_tracker: str | None = None
    pose_tracker: str | None = None
    rules: PairingRules = field(default_factory=PairingRules)


def bag_lines(cs: CalibrationSet, bag: BagSource) -> Iterator[str]:
    """The recording's paired tracker readings as stream lines, in stamp order, each for
    the set's tracker of its kind (the one of that type, or the one named as ``fusion
    import rosbag`` names the topic), stamped ``t`` with its header stamp [s].

    Raises:
        UsageError: no tracker topic, or no sensor of the set to give a topic's readings to.
        BagError: the recording cannot be read or lacks what is asked.
    """
    trackers = {t: k for t, k in ((bag.point_tracker, "point"), (bag.pose_tracker, "pose")) if t}
    if not trackers:
        raise UsageError(
            "no tracker topic given",
            path="--point-tracker",
            show_value=False,
            expected="--point-tracker TOPIC and/or --pose-tracker TOPIC with --bag",
        )
    sensors = {topic: _sensor_for(cs, kind, topic) for topic, kind in trackers.items()}
    recording = read_recording(
        list(bag.paths),
        load_robot(cs).joint_names,
        joint_topic=bag.joint_topic,
        trackers=trackers,
        rules=bag.rules,
    )
    stamped = [
        (reading.stamp, topic, reading)
        for topic, readings in recording.readings.items()
        for reading in readings
    ]
    for stamp, topic, reading in sorted(stamped, key=lambda item: item[0]):
        record = reading.to_record(sensors[topic], trackers[topic])
        yield json.dumps(reading_to_dict(record) | {"t": stamp}) + "\n"


def _sensor_for(cs: CalibrationSet, kind: str, topic: str) -> str:
    sensor_type = f"{kind}-tracker"
    names = cs.sensors_of_type(sensor_type)
    if len(names) == 1:
        return names[0]
    named = sensor_name(topic, "tracker")
    if named in names:
        return named
    raise UsageError(
        f"no {sensor_type} of the set takes the readings of {topic}",
        file=cs.source,
        path="sensors",
        value=names,
        expected=f"one {sensor_type}, or one named {named!r}",
    )


def run_stream(
    calibrator: OnlineCalibrator,
    lines: IO[str],
    out: IO[str],
    err: IO[str],
    *,
    state: Path | None = None,
) -> Estimate:
    """Feed every input line to the calibrator; returns the estimate at end of input.

    Each good line gets its output line on ``out``, each bad one its
    ``fusion: stream: line N: ...`` line on ``err``; with ``state`` the calibrator is
    saved after every line.
    """
    for text in lines:
        result = calibrator.take_line(text)
        if result.skipped:  # a replayed line the state had applied
            continue
        if result.error is not None:
            err.write(f"fusion: stream: line {result.number}: {result.error}\n")
            err.flush()
        elif result.update is not None:
            out.write(json.dumps(_line(result)) + "\n")
            out.flush()
        if state is not None:
            calibrator.save(state)
    return calibrator.finish()


def _line(result: LineResult) -> dict:
    update = result.update
    started = update.T_planned_actual is not None
    T = update.T_planned_actual
    return {
        "line": result.number,
        "index": update.index,
        "status": update.status,
        "accepted": update.accepted,
        "reason": update.reason,
        "nis": update.nis,
        "t": result.t,
        "position": [float(c) for c in T.translation()] if started else None,
        "rpy_zyx": [float(c) for c in rpy_zyx_from_rot(T.rotation())] if started else None,
        "covariance_diagonal": [float(c) for c in np.diag(update.covariance)] if started else None,
    }
