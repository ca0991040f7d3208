"""The line protocol of ``fusion stream``: lines counted, digested, parsed and replayed.

One measurement object of the calibration-set format per line, optionally with ``"t"``
(time stamp [s], never decreasing). Every line is counted (blank ones too, 1-based) and
kept as its digest (:func:`line_digest`), so a saved state says where a stream resumes
(:class:`StreamLines`, the position the online calibrator keeps,
:class:`~fusion.estimators.online.OnlineCalibrator`). What one reading did is an
:class:`OnlineUpdate`, what one line did a :class:`LineResult`.

**Resuming is idempotent.** A stream fed to a resumed calibrator whose first line is the
first line the state applied is a *replay*: each line up to ``lines_done`` must equal the
one applied (by digest) and is skipped, not applied again; the first that differs is
refused (:class:`ReplayMismatch`, naming its number). A stream starting with any other
line is the *remainder* and is applied from ``lines_done + 1`` on.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np

from fusion.errors import FusionError, SetFormatError
from fusion.files import parse_json

#: Hex digits kept of each line's SHA-256 (32 bits: a differing line is found, the state
#: grows by 8 bytes a line).
LINE_DIGEST_CHARS = 8


class ReplayMismatch(SetFormatError):
    """A replayed stream differs from the lines the resumed state applied."""


def line_digest(text: str) -> str:
    """The digest a state keeps of an input line (its line end ignored): the first
    :data:`LINE_DIGEST_CHARS` hex digits of the SHA-256 of its UTF-8."""
    digest = hashlib.sha256(text.rstrip("\r\n").encode("utf-8", "surrogatepass"))
    return digest.hexdigest()[:LINE_DIGEST_CHARS]


class LineDigests(bytearray):
    """The line digests, 4 bytes each (:func:`line_digest`), indexable as hex."""

    def append(self, digest: str) -> None:  # type: ignore[override]
        self.extend(bytes.fromhex(digest))

    def __len__(self) -> int:
        return bytearray.__len__(self) // (LINE_DIGEST_CHARS // 2)

    def __getitem__(self, i: int) -> str:  # type: ignore[override]
        size = LINE_DIGEST_CHARS // 2
        return bytes(bytearray.__getitem__(self, slice(size * i, size * i + size))).hex()


@dataclass(frozen=True)
class OnlineUpdate:
    """What one reading did.

    Attributes:
        index: the reading's index in the stream's sequence.
        status: ``"fused"``, ``"rejected"`` (the chi-square gate), ``"buffered"`` (kept for
            the initial closed form), ``"initialised"`` (this reading completed the start).
        reason: why, in words.
        nis: the update's normalised innovation squared (None when not an update).
        T_planned_actual: the estimate after it (None before initialisation).
        covariance: 6x6 over ``[omega, v]`` after it (None before initialisation).
    """

    index: int
    status: str
    reason: str
    nis: float | None
    T_planned_actual: gtsam.Pose3 | None
    covariance: np.ndarray | None

    @property
    def accepted(self) -> bool:
        """False only for a reading the gate rejected."""
        return self.status != "rejected"


@dataclass(frozen=True)
class LineResult:
    """What one input line of the stream protocol did.

    Attributes:
        number: the line's number in the stream (1-based, blank lines counted).
        t: its time stamp [s], or None.
        update: what the reading did (None for a blank or a bad line).
        error: why a bad line was refused (None otherwise); the filter is unchanged.
        skipped: a line of a replay that the resumed state had applied (not applied again).
    """

    number: int
    t: float | None
    update: OnlineUpdate | None
    error: FusionError | None = None
    skipped: bool = False  # a replayed line the state had applied


class StreamLines:
    """Where a stream stands: the lines it has consumed (counted, with their digests) and
    the last time stamp [s]; after a resume, whether the stream replays the lines the
    state applied (module docstring).

    Args:
        lines_done: lines consumed so far (a saved state's).
        digests: their digests, 4 bytes each (:class:`LineDigests`).
        last_t: the last time stamp [s] a line gave, or None.
    """

    def __init__(
        self, lines_done: int = 0, digests: bytes = b"", last_t: float | None = None
    ) -> None:
        self.lines_done = lines_done
        self.digests = LineDigests(digests)
        self.last_t = last_t
        self._replay: int | None = None  # lines of a replay checked; None: undecided
        self._replay_end = 0  # the lines a replay repeats (0: the stream is not one)
        self._held_blanks = 0  # blank lines before the first that decides

    def count(self, text: str) -> LineResult | None:
        """Count one input line. A line of a replay (or a blank line held until a line
        tells a replay from the remainder) is not consumed: its skipped result is
        returned. Otherwise the line is consumed as line :attr:`lines_done` and None
        returned.

        Raises:
            ReplayMismatch: a replayed line differs from the one the state applied.
        """
        digest = line_digest(text)
        if self._replay is None and self.digests and not text.strip():
            # Blank lines do not tell a replay from the remainder: held until a line does.
            self._held_blanks += 1
            return LineResult(self.lines_done + self._held_blanks, None, None, skipped=True)
        if self._skips(digest):
            return LineResult(self._replay, None, None, skipped=True)
        self.lines_done += 1
        self.digests.append(digest)
        return None

    def _skips(self, digest: str) -> bool:
        """Whether this line belongs to a replay of lines already applied (and is skipped)."""
        if self._replay is None:
            # The first line after a resume that is not blank decides: the state's first
            # such line (after the same blank lines) starts a replay of the lines applied.
            held, self._held_blanks = self._held_blanks, 0
            blank = line_digest("")
            first = next((k for k in range(len(self.digests)) if self.digests[k] != blank), None)
            replay = first is not None and first == held and digest == self.digests[first]
            self._replay, self._replay_end = (held, len(self.digests)) if replay else (0, 0)
            if not replay:
                for _ in range(held):  # the remainder's own blank lines, counted now
                    self.lines_done += 1
                    self.digests.append(blank)
        if self._replay >= self._replay_end:
            return False
        if digest != self.digests[self._replay]:
            raise ReplayMismatch(
                f"line {self._replay + 1} differs from the line {self._replay + 1} the state "
                f"applied (of {self._replay_end})",
                path=f"line {self._replay + 1}",
                show_value=False,
                expected="the same stream from its start (a replay), or only the lines "
                f"after line {self._replay_end}",
            )
        self._replay += 1
        return True

    def measurement(self, text: str) -> tuple[Any, float | None]:
        """A consumed line's measurement object (its ``"t"`` taken out) and its time stamp
        [s] (None without one); :attr:`last_t` is left as it was (:meth:`stamped`).

        Raises:
            SetFormatError: not JSON, or a bad time stamp (not finite, or going backwards).
        """
        obj = parse_json(text)
        t = _time_stamp(obj, self.last_t)
        measurement = {k: v for k, v in obj.items() if k != "t"} if isinstance(obj, dict) else obj
        return measurement, t

    def stamped(self, t: float | None) -> None:
        """The line stamped ``t`` [s] was applied: it is the last time stamp (None: none)."""
        if t is not None:
            self.last_t = t


def _time_stamp(obj: Any, last_t: float | None) -> float | None:
    """The line's ``"t"`` [s] (finite, never decreasing), or None without one."""
    if not isinstance(obj, dict) or "t" not in obj:
        return None
    t = obj["t"]
    if isinstance(t, int) and not isinstance(t, bool) and abs(t) > 1e300:
        t = math.inf  # an integer beyond any float: not a time stamp either
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
        raise SetFormatError("bad time stamp", path="t", value=t, expected="a finite number [s]")
    if last_t is not None and t < last_t:
        raise SetFormatError(
            "time going backwards", path="t", value=t, expected=f"t >= {last_t} (the last one)"
        )
    return float(t)
