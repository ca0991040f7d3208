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
import math
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

import numpy as np

from fusion.errors import FusionError, SetFormatError
from fusion.estimators.base import Estimate
from fusion.estimators.online import OnlineCalibrator, OnlineUpdate
from fusion.geometry import rpy_zyx_from_rot


def run_stream(
    calibrator: OnlineCalibrator,
    lines: IO[str],
    out: IO[str],
    err: IO[str],
    *,
    state: Path | None = None,
) -> Estimate:
    """Feed every input line to the calibrator; returns the estimate at end of input."""
    for number, t, update in replay(calibrator, lines, err):
        if update is not None:
            out.write(json.dumps(_line(number, t, update)) + "\n")
            out.flush()
        if state is not None:
            calibrator.save(state)
    return calibrator.finish()


def replay(
    calibrator: OnlineCalibrator,
    lines: Iterable[str],
    err: IO[str],
    *,
    prefix: str = "fusion: stream",
) -> Iterator[tuple[int, float | None, OnlineUpdate | None]]:
    """Parse and feed each line; yields ``(line number, t [s] or None, update)`` per
    non-blank line.

    ``update`` is None for a bad line, which also gets one ``{prefix}: line N: ...`` line
    on ``err`` and leaves the filter as it was.
    """
    from fusion.files import parse_json
    from fusion.format import reading_from_dict

    for text in lines:
        calibrator.lines_done += 1
        number = calibrator.lines_done
        if not text.strip():
            continue
        try:
            obj = parse_json(text)
            t = _time_stamp(obj, calibrator.last_t)
            measurement = (
                {k: v for k, v in obj.items() if k != "t"} if isinstance(obj, dict) else obj
            )
            reading = reading_from_dict(measurement, calibrator.cs, index=calibrator.readings_seen)
            update = calibrator.update(reading)
        except FusionError as exc:
            err.write(f"{prefix}: line {number}: {exc}\n")
            err.flush()
            yield number, None, None
        else:
            calibrator.last_t = t if t is not None else calibrator.last_t
            yield number, t, update


def _time_stamp(obj, last_t: float | None) -> float | None:
    if not isinstance(obj, dict) or "t" not in obj:
        return None
    t = obj["t"]
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
        raise SetFormatError("bad time stamp", path="t", value=t, expected="a finite number [s]")
    if last_t is not None and t < last_t:
        raise SetFormatError(
            "time going backwards", path="t", value=t, expected=f"t >= {last_t} (the last one)"
        )
    return float(t)


def _line(number: int, t: float | None, update: OnlineUpdate) -> dict:
    started = update.T_planned_actual is not None
    T = update.T_planned_actual
    return {
        "line": number,
        "index": update.index,
        "status": update.status,
        "accepted": update.accepted,
        "reason": update.reason,
        "nis": update.nis,
        "t": t,
        "position": [float(c) for c in T.translation()] if started else None,
        "rpy_zyx": [float(c) for c in rpy_zyx_from_rot(T.rotation())] if started else None,
        "covariance_diagonal": [float(c) for c in np.diag(update.covariance)] if started else None,
    }
