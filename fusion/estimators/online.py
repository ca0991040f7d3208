"""The online calibrator: EKF updates one measurement at a time, with a durable state.

Built from a calibration set's robot, grid and sensor description (its measurements
are not used), it takes readings as they arrive on site and returns the improving
estimate after each. It runs exactly the batch EKF of :mod:`fusion.estimators.ekf`:
readings are buffered until a prefix of them initialises the filter by the closed
form (the same prefix the batch filter would take), then each is one predict + gated
update. Streaming a set's readings therefore ends at the batch EKF's estimate.

The complete filter state (nominal pose as a matrix, covariance, the readings still
buffered for initialisation, the update log) is saved as JSON with exact float
round trips, so a process killed at any point resumes where its last save left it
(the state file: :mod:`fusion.estimators.stream_state`).

The line protocol of ``fusion stream`` is the calibrator's own input
(:meth:`OnlineCalibrator.take_line`; :mod:`fusion.estimators.stream_protocol`): one
measurement object of the calibration-set format per line, optionally with ``"t"`` (time
stamp [s], never decreasing). The calibrator counts the lines and keeps the last time
stamp, so a saved state says where a stream resumes; resuming is idempotent (a replay of
the lines applied is checked and skipped).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import gtsam
import numpy as np

from fusion.errors import FusionError, SetFormatError
from fusion.estimators.base import Estimate
from fusion.estimators.ekf import (
    InitialState,
    PoseErrorStateEKF,
    ekf_estimate,
    initial_state,
)
from fusion.estimators.stream_protocol import LineResult, OnlineUpdate, StreamLines
from fusion.estimators.stream_state import (
    MALFORMED,
    FilterState,
    UpdateLog,
    malformed_state,
    read_state,
    write_state,
)
from fusion.format import reading_from_dict
from fusion.format.records import CalibrationSet, Reading
from fusion.sensors import prepare
from fusion.sensors.base import MeasurementModel

#: The residual statistics of a stream are over its latest this many accepted updates
#: (with the readings of the start): a long stream's memory stays flat. A shorter stream's
#: are over all of them, the batch EKF's.
STATISTICS_WINDOW = 2_000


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
        self._records = UpdateLog()  # every update, rejected ones too (compact)
        self._init: InitialState | None = None
        self._readings_seen = 0
        self._lines = StreamLines()  # the lines consumed, kept for resuming the stream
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
        return self._lines.lines_done

    @property
    def last_t(self) -> float | None:
        """The last time stamp [s] a line gave, or None."""
        return self._lines.last_t

    def take_line(self, text: str) -> LineResult:
        """One line of the stream protocol: counted, parsed, validated, fused.

        A blank line is counted and does nothing. A bad line (malformed JSON, NaN, an
        unknown sensor or grid point, a wrong joint count, time going backwards, ...) is
        counted and returned with its error; the filter is as it was. After a resume, the
        lines of a replay already applied are skipped (module docstring).

        Raises:
            ReplayMismatch: a replayed line differs from the one the state applied.
        """
        skipped = self._lines.count(text)
        if skipped is not None:
            return skipped
        number = self._lines.lines_done
        if not text.strip():
            return LineResult(number, None, None)
        try:
            measurement, t = self._lines.measurement(text)
            reading = reading_from_dict(measurement, self.cs, index=self._readings_seen)
            update = self.update(reading)
        except FusionError as exc:
            return LineResult(number, None, None, exc)
        self._lines.stamped(t)
        return LineResult(number, t, update)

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
        """The complete filter state as a JSON-ready document (exact float round trip;
        :mod:`fusion.estimators.stream_state`)."""
        return self._snapshot().document()

    def save(self, path: str | Path) -> None:
        """Write the state atomically (temp file + rename): a kill leaves the old or new."""
        write_state(self._snapshot(), path)

    @classmethod
    def load(cls, path: str | Path, cs: CalibrationSet) -> OnlineCalibrator:
        """The calibrator saved in ``path``, for the set ``cs`` it was made for.

        Raises:
            SetFormatError: not a state of this version for ``cs``, corrupted, or malformed.
        """
        path = Path(path)
        doc = read_state(path, cs)
        try:
            saved = FilterState.from_document(doc, cs, path)
            calibrator = cls(
                cs, gate_probability=saved.gate_probability, process_sigma=saved.process_sigma
            )
            calibrator._restore(saved)
        except MALFORMED as exc:
            # The checksum held, yet the content does not: written by another tool.
            raise malformed_state(exc, path) from None
        return calibrator

    def _snapshot(self) -> FilterState:
        started = self._filter is not None
        return FilterState(
            self.cs.name,
            self.gate_probability,
            self.process_sigma,
            self._readings_seen,
            self._lines,
            self._filter.pose if started else None,
            self._filter.P if started else None,
            [(r, m.index) for r, m in self._buffer],
            [(r, m.index) for r, m in self._init_readings],
            self._fused,
            self._records,
            tuple(self._init.indices) if self._init else (),
            tuple(self._init.rejected) if self._init else (),
        )

    def _restore(self, saved: FilterState) -> None:
        self._readings_seen = saved.readings_seen
        self._lines = saved.lines
        self._records = saved.updates
        self._buffer = [(r, self._model(r, i)) for r, i in saved.buffer]
        self._init_readings = [(r, self._model(r, i)) for r, i in saved.init]
        self._fused = deque(saved.fused, maxlen=STATISTICS_WINDOW)
        if saved.T_planned_actual is not None:
            T, P = saved.T_planned_actual, saved.covariance
            self._init = InitialState(
                T, P, indices=saved.init_indices, rejected=saved.init_rejected
            )
            self._filter = PoseErrorStateEKF(
                T, P, process_sigma=self.process_sigma, gate_probability=self.gate_probability
            )
