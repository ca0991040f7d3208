"""The resumable state file of ``fusion stream --state``: the online calibrator's complete
filter state as JSON, with exact float round trips and a checksum.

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
what a replay is checked against, :mod:`fusion.estimators.stream_protocol`) and
``checksum`` (the SHA-256, hex, of the document's canonical JSON without this key:
``json.dumps(doc, sort_keys=True, separators=(",", ":"))``).
Older versions (without digests or checksum) are refused with a message: re-run the
stream from its start. A truncated, edited or corrupted state is refused, naming it;
nothing restarts from scratch silently.

The file is written atomically (temp file + rename): a process killed at any point leaves
the old state or the new one, and resumes where its last save left it.
"""

from __future__ import annotations

import hashlib
import json
from array import array
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gtsam
import numpy as np

from fusion.errors import SetFormatError
from fusion.estimators.ekf import UpdateRecord
from fusion.estimators.stream_protocol import LINE_DIGEST_CHARS, StreamLines
from fusion.files import load_json, write_json_atomic
from fusion.format import reading_from_dict, reading_to_dict
from fusion.format.records import CalibrationSet, Reading

STATE_FORMAT = "fusion-online-state"
STATE_VERSION = 3
#: What a state whose checksum holds may still raise while it is read: content no
#: version of fusion wrote (another tool's).
MALFORMED = (KeyError, TypeError, ValueError, IndexError, AttributeError)


class UpdateLog:
    """Every update's record, in typed arrays (17 bytes an update, not a Python object)."""

    def __init__(self, records: Iterable[UpdateRecord] = ()) -> None:
        self._index, self._nis = array("q"), array("d")
        self._accepted, self._dim = array("b"), array("b")
        for record in records:
            self.append(record)

    def append(self, record: UpdateRecord) -> None:
        """Log one update."""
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


#: A reading of the state with its index in the stream's sequence.
Entry = tuple[Reading, int]


@dataclass(frozen=True, eq=False)
class FilterState:
    """The online calibrator's complete state, as the state file holds it (module
    docstring; ``T_planned_actual`` None: the filter has not started)."""

    set_name: str
    gate_probability: float | None
    process_sigma: list[float] | None
    readings_seen: int
    lines: StreamLines
    T_planned_actual: gtsam.Pose3 | None
    covariance: np.ndarray | None  # 6x6 over [omega, v]
    buffer: Sequence[Entry]
    init: Sequence[Entry]
    fused: Iterable[Entry]
    updates: UpdateLog
    init_indices: tuple[int, ...] = ()
    init_rejected: tuple[int, ...] = ()

    def document(self) -> dict[str, Any]:
        """The state as a JSON-ready document (exact float round trip), without its
        checksum (:func:`write_state` adds it)."""
        started = self.T_planned_actual is not None
        return {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "set": self.set_name,
            "gate_probability": self.gate_probability,
            "process_sigma": self.process_sigma,
            "readings_seen": self.readings_seen,
            "lines_done": self.lines.lines_done,
            "last_t": self.lines.last_t,
            "initialised": started,
            "T_planned_actual": self.T_planned_actual.matrix().tolist() if started else None,
            "covariance": self.covariance.tolist() if started else None,
            "buffer": _entries(self.buffer),
            "init": _entries(self.init),
            "fused": _entries(self.fused),
            "updates": [[r.index, r.nis, r.accepted, r.dim] for r in self.updates],
            "init_indices": list(self.init_indices),
            "init_rejected": list(self.init_rejected),
            "line_digests": self.lines.digests.hex(),
        }

    @classmethod
    def from_document(cls, doc: dict, cs: CalibrationSet, path: Path) -> FilterState:
        """The state a checked document (:func:`read_state`) holds, its readings for ``cs``.

        Raises:
            SetFormatError: a reading of the state is not one of the set.
            KeyError, TypeError, ValueError, IndexError, AttributeError: content fusion
                did not write (:data:`MALFORMED`).
        """

        def entries(key: str) -> list[Entry]:
            return [
                (reading_from_dict(e["measurement"], cs, file=path, index=e["index"]), e["index"])
                for e in doc[key]
            ]

        # In the order the calibrator used to read them: the same error for the same file.
        gate_probability, process_sigma = doc["gate_probability"], doc["process_sigma"]
        process_sigma = None if process_sigma is None else [float(s) for s in process_sigma]
        readings_seen, lines_done = int(doc["readings_seen"]), int(doc["lines_done"])
        digests = doc["line_digests"]
        if not isinstance(digests, str) or len(digests) != LINE_DIGEST_CHARS * lines_done:
            raise ValueError("line_digests does not hold one digest per line done")
        lines = StreamLines(lines_done, bytes.fromhex(digests), doc["last_t"])
        updates = UpdateLog(
            UpdateRecord(int(i), float(n), bool(ok), int(dim)) for i, n, ok, dim in doc["updates"]
        )
        buffer, init, fused = entries("buffer"), entries("init"), entries("fused")
        started = doc["initialised"]
        return cls(
            cs.name,
            gate_probability,
            process_sigma,
            readings_seen,
            lines,
            gtsam.Pose3(np.array(doc["T_planned_actual"], dtype=float)) if started else None,
            np.array(doc["covariance"], dtype=float) if started else None,
            buffer,
            init,
            fused,
            updates,
            tuple(doc["init_indices"]) if started else (),
            tuple(doc["init_rejected"]) if started else (),
        )


def _entries(entries: Iterable[Entry]) -> list[dict[str, Any]]:
    return [{"index": index, "measurement": reading_to_dict(r)} for r, index in entries]


def state_checksum(doc: dict) -> str:
    """SHA-256 (hex) of a state's canonical JSON, its ``checksum`` key left out."""
    body = {k: v for k, v in doc.items() if k != "checksum"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def write_state(state: FilterState, path: str | Path) -> None:
    """Write the state with its checksum atomically (temp file + rename): a kill leaves
    the old file or the new one.

    Raises:
        OutputError: the file cannot be written.
    """
    doc = state.document()
    doc["checksum"] = state_checksum(doc)
    write_json_atomic(doc, path)


def read_state(path: Path, cs: CalibrationSet) -> dict[str, Any]:
    """The state document in ``path``, checked: a state file of this version, its
    checksum holding, written for the set ``cs`` (:meth:`FilterState.from_document`
    reads what it holds).

    Raises:
        SetFormatError: not a state file, corrupted, of another version or another set.
    """
    doc = load_json(path)
    check_state(doc, path, cs)
    return doc


def malformed_state(exc: Exception, path: Path) -> SetFormatError:
    """The error for a state whose checksum holds, yet whose content does not
    (:data:`MALFORMED`: written by another tool)."""
    return SetFormatError(
        f"malformed filter state ({type(exc).__name__}: {exc})",
        file=path,
        show_value=False,
        expected="a state written by fusion stream --state",
    )


def check_state(doc: Any, path: Path, cs: CalibrationSet) -> None:
    """Refuse a document that is not a state file of this version, whose checksum does not
    hold, or that belongs to another set than ``cs``.

    Raises:
        SetFormatError: naming the key at fault.
    """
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
