"""The online calibrator: EKF updates one measurement at a time, with a durable state.

Built from a calibration set's robot, grid and sensor description (its measurements
are not used), it takes readings as they arrive on site and returns the improving
estimate after each. It runs exactly the batch EKF of :mod:`fusion.estimators.ekf`:
readings are buffered until a prefix of them initialises the filter by the closed
form (the same prefix the batch filter would take), then each is one predict + gated
update. Streaming a set's readings therefore ends at the batch EKF's estimate.

The complete filter state (nominal pose as a matrix, covariance, the readings still
buffered for initialisation, the update log) is saved as JSON with exact float
round trips, so a process killed at any point resumes where its last save left it.

The line protocol of ``fusion stream`` is the calibrator's own input
(:meth:`OnlineCalibrator.take_line`): one measurement object of the calibration-set
format per line, optionally with ``"t"`` (time stamp [s], never decreasing). The
calibrator counts the lines and keeps the last time stamp, so a saved state says where
a stream resumes.

State file (``format: "fusion-online-state"``, version 3): ``set`` (the set's name),
``gate_probability``, ``process_sigma``, ``readings_seen`` (readings taken into the
filter's sequence, buffered or fused; the next reading's index), ``lines_done`` (input
lines a stream has consumed: resume it from the next one), ``initialised``,
``T_planned_actual`` (4x4 matrix), ``covariance`` (6x6 over ``[omega, v]``),
``buffer``, ``init`` and ``fused`` (measurement objects of the set format with their
index: waiting for the start, used by it, accepted as updates), ``updates``
(``[index, nis, accepted, dim]`` per update), ``init_indices``, ``init_rejected``,
``last_t`` (the last time stamp seen, s, or null), ``line_digests`` (8 hex digits per
input line consumed, the first 32 bits of the SHA-256 of the line without its line end:
what a replay is checked against) and ``checksum`` (the SHA-256, hex, of the document's
canonical JSON without this key: ``json.dumps(doc, sort_keys=True, separators=(",", ":"))``).
Older versions (without digests or checksum) are refused with a message: re-run the
stream from its start. A truncated, edited or corrupted state is refused, naming it;
nothing restarts from scratch silently.

**Resuming is idempotent.** A stream fed to a resumed calibrator whose first line is the
first line the state applied is a *replay*: each line up to ``lines_done`` must equal the
one applied (by digest) and is skipped, not applied again; the first that differs is
refused (:class:`ReplayMismatch`, naming its number). A stream starting with any other
line is the *remainder* and is applied from ``lines_done + 1`` on.
"""

from __future__ import annotations

import hashlib
import json
import math
from array import array
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gtsam
import numpy as np

from fusion.errors import FusionError, SetFormatError
from fusion.estimators.base import Estimate
from fusion.estimators.ekf import (
    InitialState,
    PoseErrorStateEKF,
    UpdateRecord,
    ekf_estimate,
    initial_state,
)
from fusion.files import load_json, parse_json, write_json_atomic
from fusion.format import reading_from_dict, reading_to_dict
from fusion.format.records import CalibrationSet, Reading
from fusion.sensors import prepare
from fusion.sensors.base import MeasurementModel

STATE_FORMAT = "fusion-online-state"
STATE_VERSION = 3
#: Hex digits kept of each line's SHA-256 (32 bits: a differing line is found, the state
#: grows by 8 bytes a line).
LINE_DIGEST_CHARS = 8


#: The residual statistics of a stream are over its latest this many accepted updates
#: (with the readings of the start): a long stream's memory stays flat. A shorter stream's
#: are over all of them, the batch EKF's.
STATISTICS_WINDOW = 2_000


class _Digests(bytearray):
    """The line digests, 4 bytes each (:func:`line_digest`), indexable as hex."""

    def append(self, digest: str) -> None:  # type: ignore[override]
        self.extend(bytes.fromhex(digest))

    def __len__(self) -> int:
        return bytearray.__len__(self) // (LINE_DIGEST_CHARS // 2)

    def __getitem__(self, i: int) -> str:  # type: ignore[override]
        size = LINE_DIGEST_CHARS // 2
        return bytes(bytearray.__getitem__(self, slice(size * i, size * i + size))).hex()


class _UpdateLog:
    """Every update's record, in typed arrays (17 bytes an update, not a Python object)."""

    def __init__(self, records: Iterable[UpdateRecord] = ()) -> None:
        self._index, self._nis = array("q"), array("d")
        self._accepted, self._dim = array("b"), array("b")
        for record in records:
            self.append(record)

    def append(self, record: UpdateRecord) -> None:
        self._index.append(record.index)
        self._nis.append(record.nis)
        self._accepted.append(record.accepted)
        self._dim.append(record.dim)

    def __len__(self) -> int:
        return len(self._index)

    def __iter__(self) -> Iterator[UpdateRecord]:
        for i, n, ok, dim in zip(self._index, self._nis, self._accepted, self._dim, strict=True):
            yield UpdateRecord(i, n, bool(ok), dim)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Indices, NIS, accepted (bool) and dimensions, as numpy copies of the log (a view
        would stop the log from growing)."""
        return (
            np.frombuffer(self._index, dtype=np.int64).copy(),
            np.frombuffer(self._nis, dtype=np.float64).copy(),
            np.frombuffer(self._accepted, dtype=np.int8).astype(bool),
            np.frombuffer(self._dim, dtype=np.int8).copy(),
        )


class ReplayMismatch(SetFormatError):
    """A replayed stream differs from the lines the resumed state applied."""


def line_digest(text: str) -> str:
    """The digest a state keeps of an input line (its line end ignored)."""
    digest = hashlib.sha256(text.rstrip("\r\n").encode("utf-8", "surrogatepass"))
    return digest.hexdigest()[:LINE_DIGEST_CHARS]


def state_checksum(doc: dict) -> str:
    """SHA-256 (hex) of a state's canonical JSON, its ``checksum`` key left out."""
    body = {k: v for k, v in doc.items() if k != "checksum"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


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


class OnlineCalibrator:
    """Streaming EKF calibration of ``T_planned_actual`` for one calibration set.

    Args:
        cs: the set whose robot, grid and sensors describe the site.
        gate_probability: chi-square gate per update (None: accept all).
        process_sigma: random walk per reading ``[rad, rad, rad, m, m, m]``, or None.
        prior: ``(T_planned_actual, covariance)`` to start from instead of the closed form.
    """

    def __init__(
        self,
        cs: CalibrationSet,
        *,
        gate_probability: float | None = 0.999,
        process_sigma: Sequence[float] | None = None,
        prior: tuple[gtsam.Pose3, np.ndarray] | None = None,
    ) -> None:
        self.cs = cs
        self._prepared = prepare(cs)  # the robot, cameras and priors, once for every line
        self.gate_probability = gate_probability
        self.process_sigma = None if process_sigma is None else [float(s) for s in process_sigma]
        self._filter: PoseErrorStateEKF | None = None
        self._buffer: list[tuple[Reading, MeasurementModel]] = []  # waiting for the start
        self._init_readings: list[tuple[Reading, MeasurementModel]] = []  # made the start
        # The accepted updates the residual statistics are over: the latest ones, as
        # (reading, index); their models are rebuilt when an estimate is asked for.
        self._fused: deque[tuple[Reading, int]] = deque(maxlen=STATISTICS_WINDOW)
        self._records = _UpdateLog()  # every update, rejected ones too (compact)
        self._init: InitialState | None = None
        self._readings_seen = 0
        self._lines_done = 0  # input lines consumed by a stream, kept for resuming it
        self._digests = _Digests()  # one per line consumed (line_digest), 4 bytes each
        self._replay: int | None = None  # lines of a replay checked; None: undecided
        self._replay_end = 0  # the lines a replay repeats (0: the stream is not one)
        self._held_blanks = 0  # blank lines before the first that decides
        self._last_t: float | None = None
        if prior is not None:
            self.reset(prior)

    # -- the stream ---------------------------------------------------------------------

    @property
    def readings_seen(self) -> int:
        """Readings taken into the filter's sequence (buffered or fused)."""
        return self._readings_seen

    @property
    def lines_done(self) -> int:
        """Input lines :meth:`take_line` has consumed: a stream resumes at the next one."""
        return self._lines_done

    @property
    def last_t(self) -> float | None:
        """The last time stamp [s] a line gave, or None."""
        return self._last_t

    def take_line(self, text: str) -> LineResult:
        """One line of the stream protocol: counted, parsed, validated, fused.

        A blank line is counted and does nothing. A bad line (malformed JSON, NaN, an
        unknown sensor or grid point, a wrong joint count, time going backwards, ...) is
        counted and returned with its error; the filter is as it was. After a resume, the
        lines of a replay already applied are skipped (module docstring).

        Raises:
            ReplayMismatch: a replayed line differs from the one the state applied.
        """
        digest = line_digest(text)
        if self._replay is None and self._digests and not text.strip():
            # Blank lines do not tell a replay from the remainder: held until a line does.
            self._held_blanks += 1
            return LineResult(self._lines_done + self._held_blanks, None, None, skipped=True)
        if self._skips(digest):
            return LineResult(self._replay, None, None, skipped=True)
        self._lines_done += 1
        self._digests.append(digest)
        number = self._lines_done
        if not text.strip():
            return LineResult(number, None, None)
        try:
            obj = parse_json(text)
            t = _time_stamp(obj, self._last_t)
            measurement = (
                {k: v for k, v in obj.items() if k != "t"} if isinstance(obj, dict) else obj
            )
            reading = reading_from_dict(measurement, self.cs, index=self._readings_seen)
            update = self.update(reading)
        except FusionError as exc:
            return LineResult(number, None, None, exc)
        if t is not None:
            self._last_t = t
        return LineResult(number, t, update)

    def _skips(self, digest: str) -> bool:
        """Whether this line belongs to a replay of lines already applied (and is skipped)."""
        if self._replay is None:
            # The first line after a resume that is not blank decides: the state's first
            # such line (after the same blank lines) starts a replay of the lines applied.
            held, self._held_blanks = self._held_blanks, 0
            blank = line_digest("")
            first = next((k for k in range(len(self._digests)) if self._digests[k] != blank), None)
            replay = first is not None and first == held and digest == self._digests[first]
            self._replay, self._replay_end = (held, len(self._digests)) if replay else (0, 0)
            if not replay:
                for _ in range(held):  # the remainder's own blank lines, counted now
                    self._lines_done += 1
                    self._digests.append(blank)
        if self._replay >= self._replay_end:
            return False
        if digest != self._digests[self._replay]:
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

    def take_lines(self, lines: Iterable[str]) -> Iterator[LineResult]:
        """:meth:`take_line` of each line, as they come (blank lines are not yielded)."""
        for text in lines:
            result = self.take_line(text)
            if (result.update is not None or result.error is not None) and not result.skipped:
                yield result

    def update(self, reading: Reading) -> OnlineUpdate:
        """Take one reading: buffer it for the start, or fuse it (gated)."""
        index = self._readings_seen
        model = self._model(reading, index)
        self._readings_seen += 1
        if self._filter is not None:
            return self._fuse(reading, model)
        self._buffer.append((reading, model))
        start = initial_state(
            [m for _, m in self._buffer],
            gate_probability=self.gate_probability,
            complete=False,
        )
        if start is None:
            return OnlineUpdate(
                index, "buffered", "kept for the initial closed form", None, None, None
            )
        self._start(start)
        return OnlineUpdate(
            index,
            "initialised",
            f"closed form on {len(start.indices)} readings started the filter",
            None,
            self._filter.pose,
            self._filter.covariance,
        )

    def finish(self) -> Estimate:
        """The estimate at the end of the stream (the start forced if still buffering)."""
        if self._filter is None:
            start = initial_state(
                [m for _, m in self._buffer], gate_probability=self.gate_probability
            )
            self._start(start)
        return self.estimate

    @property
    def estimate(self) -> Estimate | None:
        """The current estimate (None before the filter has started): the batch EKF's
        :func:`~fusion.estimators.ekf.ekf_estimate` of this state, with the current pose
        as its one history entry."""
        if self._filter is None:
            return None
        init = self._init or InitialState(self._filter.pose, self._filter.covariance)
        return ekf_estimate(
            "ekf",
            [
                *(m for _, m in self._init_readings),
                *(self._model(r, i) for r, i in self._fused),
            ],
            init,
            self._records,
            (self._filter.pose,),
            self._filter.covariance,
            update_indices=(),  # the log's own (ekf_estimate reads its arrays)
            process_sigma=self.process_sigma,
        )

    def reset(self, prior: tuple[gtsam.Pose3, np.ndarray]) -> None:
        """Start again from a prior; readings seen so far are kept in the count only."""
        self._buffer.clear()
        self._start(initial_state([], prior=prior, gate_probability=self.gate_probability))

    # -- internals ----------------------------------------------------------------------

    def _model(self, reading: Reading, index: int) -> MeasurementModel:
        model = self._prepared.model(index, reading)
        if not model.noise_stated:
            # The filter weighs each reading by its covariance: a provisional one would make
            # its estimate and its covariance mean nothing.
            raise SetFormatError(
                "the reading's noise is not stated: the online EKF needs it",
                file=self.cs.source,
                path=f"sensors.{reading.sensor}",
                value=reading.sensor,
                expected="the sensor's sigmas in the set, or the reading's covariance "
                "(or fusion calibrate --estimator graph, which estimates them)",
            )
        return model

    def _start(self, start: InitialState) -> None:
        self._init = start
        self._filter = PoseErrorStateEKF(
            start.T_planned_actual,
            start.covariance,
            process_sigma=self.process_sigma,
            gate_probability=self.gate_probability,
        )
        buffered, self._buffer = self._buffer, []
        self._init_readings = [
            e for position, e in enumerate(buffered) if position in start.positions
        ]
        for position, (reading, model) in enumerate(buffered):
            if position not in start.positions:
                self._fuse(reading, model)

    def _fuse(self, reading: Reading, model: MeasurementModel) -> OnlineUpdate:
        self._filter.predict()
        record = self._filter.update(model)
        self._records.append(record)
        if record.accepted:
            self._fused.append((reading, model.index))
        status = "fused" if record.accepted else "rejected"
        gate = self._filter.gate(record.dim)
        reason = (
            f"NIS {record.nis:.3g} within the gate {gate:.3g}"
            if record.accepted
            else f"NIS {record.nis:.3g} beyond the chi-square gate {gate:.3g}"
        )
        return OnlineUpdate(
            record.index, status, reason, record.nis, self._filter.pose, self._filter.covariance
        )

    # -- state ----------------------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        """The complete filter state as a JSON-ready document (exact float round trip)."""
        started = self._filter is not None
        return {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "set": self.cs.name,
            "gate_probability": self.gate_probability,
            "process_sigma": self.process_sigma,
            "readings_seen": self._readings_seen,
            "lines_done": self._lines_done,
            "last_t": self._last_t,
            "initialised": started,
            "T_planned_actual": self._filter.pose.matrix().tolist() if started else None,
            "covariance": self._filter.P.tolist() if started else None,
            "buffer": _entries(self._buffer, reading_to_dict),
            "init": _entries(self._init_readings, reading_to_dict),
            "fused": [{"index": i, "measurement": reading_to_dict(r)} for r, i in self._fused],
            "updates": [[r.index, r.nis, r.accepted, r.dim] for r in self._records],
            "init_indices": list(self._init.indices) if self._init else [],
            "init_rejected": list(self._init.rejected) if self._init else [],
            "line_digests": self._digests.hex(),
        }

    def save(self, path: str | Path) -> None:
        """Write the state atomically (temp file + rename): a kill leaves the old or new."""
        doc = self.state()
        doc["checksum"] = state_checksum(doc)
        write_json_atomic(doc, path)

    @classmethod
    def load(cls, path: str | Path, cs: CalibrationSet) -> OnlineCalibrator:
        """The calibrator saved in ``path``, for the set ``cs`` it was made for."""
        path = Path(path)
        doc = load_json(path)
        _check_state(doc, path, cs)
        try:
            calibrator = cls(
                cs, gate_probability=doc["gate_probability"], process_sigma=doc["process_sigma"]
            )
            calibrator._restore(doc, path)
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
            # The checksum held, yet the content does not: written by another tool.
            raise SetFormatError(
                f"malformed filter state ({type(exc).__name__}: {exc})",
                file=path,
                show_value=False,
                expected="a state written by fusion stream --state",
            ) from None
        return calibrator

    def _restore(self, doc: dict, path: Path) -> None:
        def entries(key):
            return [
                (
                    reading_from_dict(e["measurement"], self.cs, file=path, index=e["index"]),
                    e["index"],
                )
                for e in doc[key]
            ]

        self._readings_seen = int(doc["readings_seen"])
        self._lines_done = int(doc["lines_done"])
        digests = doc["line_digests"]
        if not isinstance(digests, str) or len(digests) != LINE_DIGEST_CHARS * self._lines_done:
            raise ValueError("line_digests does not hold one digest per line done")
        self._digests = _Digests(bytes.fromhex(digests))
        self._last_t = doc["last_t"]
        self._records = _UpdateLog(
            UpdateRecord(int(i), float(n), bool(ok), int(dim)) for i, n, ok, dim in doc["updates"]
        )
        self._buffer = [(r, self._model(r, i)) for r, i in entries("buffer")]
        self._init_readings = [(r, self._model(r, i)) for r, i in entries("init")]
        self._fused = deque(entries("fused"), maxlen=STATISTICS_WINDOW)
        if doc["initialised"]:
            T = gtsam.Pose3(np.array(doc["T_planned_actual"], dtype=float))
            P = np.array(doc["covariance"], dtype=float)
            self._init = InitialState(
                T, P, indices=tuple(doc["init_indices"]), rejected=tuple(doc["init_rejected"])
            )
            self._filter = PoseErrorStateEKF(
                T, P, process_sigma=self.process_sigma, gate_probability=self.gate_probability
            )


def _entries(pairs, to_dict) -> list[dict[str, Any]]:
    return [{"index": m.index, "measurement": to_dict(r)} for r, m in pairs]


def _check_state(doc: Any, path: Path, cs: CalibrationSet) -> None:
    if not isinstance(doc, dict) or doc.get("format") != STATE_FORMAT:
        raise SetFormatError(
            "not a filter state file",
            file=path,
            path="format",
            value=doc.get("format") if isinstance(doc, dict) else doc,
            expected=repr(STATE_FORMAT),
        )
    if doc.get("version") == STATE_VERSION and not _checksum_holds(doc):
        raise SetFormatError(
            "the state file is corrupted (its checksum does not match its content)",
            file=path,
            path="checksum",
            show_value=False,
            expected="the state as fusion stream wrote it (re-run the stream from its start "
            "without it)",
        )
    if doc.get("version") != STATE_VERSION:
        raise SetFormatError(
            "unsupported state version",
            file=path,
            path="version",
            value=doc.get("version"),
            expected=f"{STATE_VERSION} (an older state cannot resume: run the stream from its "
            "start without it)",
        )
    if doc.get("set") != cs.name:
        raise SetFormatError(
            "the state belongs to another set",
            file=path,
            path="set",
            value=doc.get("set"),
            expected=repr(cs.name),
        )


def _checksum_holds(doc: dict) -> bool:
    try:
        return doc.get("checksum") == state_checksum(doc)
    except (TypeError, ValueError):  # NaN, or what JSON cannot hold: not what we wrote
        return False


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
