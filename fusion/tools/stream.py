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

import json
from pathlib import Path
from typing import IO

import numpy as np

from fusion.estimators.base import Estimate
from fusion.estimators.online import LineResult, OnlineCalibrator
from fusion.format import read_calibration_set, write_calibration_result
from fusion.geometry import rpy_zyx_from_rot


def stream_set(
    set_path: Path,
    lines: IO[str],
    out: IO[str],
    err: IO[str],
    *,
    state: Path | None = None,
    gate: float = 0.999,
    output: Path | None = None,
) -> Estimate:
    """``fusion stream``: the set's calibrator (resumed from ``state`` when that exists)
    fed every line; the result written to ``output`` at end of input."""
    cs = read_calibration_set(set_path)
    if state is not None and state.exists():
        calibrator = OnlineCalibrator.load(state, cs)
    else:
        calibrator = OnlineCalibrator(cs, gate_probability=gate)
    estimate = run_stream(calibrator, lines, out, err, state=state)
    if output is not None:
        write_calibration_result(estimate.to_result(cs), output, input_sets=[set_path])
    return estimate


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
