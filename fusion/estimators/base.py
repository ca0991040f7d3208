"""What every estimator returns, and the statistics they share.

All estimators consume :class:`~fusion.sensors.base.MeasurementModel` objects and
return an :class:`Estimate`: the pose ``T_planned_actual``, its 6x6 covariance
over the tangent ``xi = [omega, v]`` (``T_true = T_est * Exp(xi)``, body frame,
GTSAM's convention), the iterates, per-sensor residual statistics, outliers and
a convergence flag.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fusion.errors import DegenerateGrid
from fusion.format.records import (
    CalibrationResult,
    CalibrationSet,
    HistoryEntry,
    PoseRecord,
    SensorResiduals,
)
from fusion.geometry import rotation_angle, rpy_zyx_from_rot
from fusion.sensors.base import MeasurementModel
from fusion.sensors.camera import CameraBatch, CameraMeasurement
from fusion.sensors.encoders import EncoderMeasurement
from fusion.sensors.laser import LaserMeasurement

#: Information eigenvalue ratio below which a direction counts as undetermined.
CONDITION_LIMIT = 1e-12


@dataclass(frozen=True)
class Estimate:
    """An estimate of the base error and how it was reached.

    Attributes:
        estimator: ``newton``, ``closed-form``, ``graph``, ``ekf`` or ``velocity-space``.
        T_planned_actual: the estimated base error.
        covariance: 6x6 over ``[omega (rad), v (m)]``, right perturbation.
        converged: whether the estimator's stopping test was met.
        iterations: iterations (or updates) performed.
        history: the estimate after each iteration, the initial guess first (paper Fig. 4).
        residuals: per sensor instance, residual count and RMS in the sensor's unit.
        outliers: indices (into the set's measurements) judged outliers.
        elapsed_s: wall time of the estimation [s].
        sensors: the sensor instances used.
        diagnostics: estimator-specific extras (weights, NIS, rejected updates, ...).
    """

    estimator: str
    T_planned_actual: gtsam.Pose3
    covariance: np.ndarray
    converged: bool
    iterations: int
    history: tuple[gtsam.Pose3, ...]
    residuals: dict[str, SensorResiduals]
    outliers: tuple[int, ...] = ()
    elapsed_s: float = 0.0
    sensors: tuple[str, ...] = ()
    diagnostics: dict = field(default_factory=dict)

    def sigma(self) -> np.ndarray:
        """1-sigma per tangent axis ``[omega (rad), v (m)]``."""
        return np.sqrt(np.diag(self.covariance))

    def error_to(self, T_true: gtsam.Pose3) -> np.ndarray:
        """The tangent error xi with ``T_true = T_est * Exp(xi)``."""
        return gtsam.Pose3.Logmap(self.T_planned_actual.between(T_true))

    def nees(self, T_true: gtsam.Pose3) -> float:
        """Normalised estimation error squared against a known truth (chi-square, 6 dof)."""
        xi = self.error_to(T_true)
        return float(xi @ np.linalg.solve(self.covariance, xi))

    def to_result(self, cs: CalibrationSet) -> CalibrationResult:
        """The calibration result record of this estimate for a set."""
        error = None
        if cs.truth is not None:
            T_true = cs.truth.pose3()
            error = (
                float(np.linalg.norm(T_true.translation() - self.T_planned_actual.translation())),
                rotation_angle(T_true.rotation(), self.T_planned_actual.rotation()),
            )
        return CalibrationResult(
            set=cs.name,
            estimator=self.estimator,
            sensors=tuple(self.sensors),
            T_planned_actual=PoseRecord.from_pose3(self.T_planned_actual),
            covariance=tuple(tuple(float(c) for c in row) for row in self.covariance),
            converged=bool(self.converged),
            iterations=int(self.iterations),
            history=tuple(_history_entry(T) for T in self.history),
            residuals=dict(self.residuals),
            outliers=tuple(int(i) for i in self.outliers),
            elapsed_s=float(self.elapsed_s),
            error_vs_truth=error,
            robot=cs.robot,
            base_dir=cs.base_dir,
        )


def _history_entry(T: gtsam.Pose3) -> HistoryEntry:
    return HistoryEntry(
        tuple(float(c) for c in T.translation()),
        tuple(float(c) for c in rpy_zyx_from_rot(T.rotation())),
    )


def residual_statistics(
    models: Sequence[MeasurementModel],
    T: gtsam.Pose3,
    exclude: Sequence[int] = (),
    batches: Sequence[CameraBatch] = (),
) -> dict[str, SensorResiduals]:
    """Per sensor instance: readings used and RMS of their residuals in the sensor's unit.

    ``batches`` are camera batches the caller already holds (reused, not rebuilt); each
    covers all readings of its camera, none of them excluded.
    """
    skip = set(exclude)
    in_batches = {id(m) for batch in batches for m in batch.models}
    groups: dict[str, list[MeasurementModel]] = defaultdict(list)
    for model in models:
        if model.index not in skip and id(model) not in in_batches:
            groups[model.sensor].append(model)
    statistics = {}
    for batch in batches:
        squares = np.square(batch.residuals(T)[:, :2])
        statistics[batch.models[0].sensor] = SensorResiduals(
            len(batch), float(np.sqrt(np.mean(squares)))
        )
    statistics |= {
        sensor: SensorResiduals(
            len(group), float(np.sqrt(np.mean(_squared_unit_residuals(group, T))))
        )
        for sensor, group in groups.items()
    }
    order = {sensor: i for i, sensor in enumerate(dict.fromkeys(m.sensor for m in models))}
    return dict(sorted(statistics.items(), key=lambda item: order[item[0]]))


def _squared_unit_residuals(group: list[MeasurementModel], T: gtsam.Pose3) -> np.ndarray:
    """Squared residual components of one sensor's readings, vectorised where possible."""
    if all(isinstance(m, CameraMeasurement) for m in group):
        by_camera: dict[int, list[CameraMeasurement]] = defaultdict(list)
        for m in group:
            by_camera[id(m.camera)].append(m)
        return np.concatenate(
            [np.square(CameraBatch(ms).residuals(T)[:, :2]).ravel() for ms in by_camera.values()]
        )
    if all(isinstance(m, LaserMeasurement | EncoderMeasurement) for m in group):
        # Their unit residual is the point-pair residual T p_actual - p_planned, or that
        # rotated into the laser frame: the same components' squares sum per reading.
        pairs = [m.point_pair() for m in group]
        p_planned = np.array([p.p_planned for p in pairs])
        p_actual = np.array([p.p_actual for p in pairs])
        residuals = p_actual @ T.rotation().matrix().T + T.translation() - p_planned
        if all(isinstance(m, EncoderMeasurement) for m in group):
            return np.square(residuals)
        return np.repeat(np.sum(np.square(residuals), axis=1) / 3, 3)
    return np.concatenate([np.square(m.unit_residual(T)) for m in group])


def fisher_information(models: Sequence[MeasurementModel], T: gtsam.Pose3) -> np.ndarray:
    """Sum of ``J^T Sigma^-1 J`` over the readings (6x6, ``[omega, v]``)."""
    information = np.zeros((6, 6))
    for model in models:
        information += model.fisher_information(T)
    return information


def covariance_from_information(
    information: np.ndarray, models: Sequence[MeasurementModel], *, what: str = "the readings"
) -> np.ndarray:
    """Invert an information matrix, or say which directions the readings leave open.

    Raises:
        DegenerateGrid: the information is (numerically) singular.
    """
    check_observable(information, models, what=what)
    covariance = np.linalg.inv(information)
    return 0.5 * (covariance + covariance.T)


def check_observable(
    information: np.ndarray, models: Sequence[MeasurementModel], *, what: str = "the readings"
) -> None:
    """Raise DegenerateGrid when the information leaves a pose direction undetermined."""
    # Scale rotations and translations alike (1 rad ~ 1 m) before comparing eigenvalues.
    eigenvalues = np.linalg.eigvalsh(0.5 * (information + information.T))
    if eigenvalues[-1] <= 0 or eigenvalues[0] <= CONDITION_LIMIT * eigenvalues[-1]:
        sensors = sorted({m.sensor for m in models})
        raise DegenerateGrid(
            f"{what} cannot determine the base error (sensors {sensors}, "
            f"{len(models)} readings): information eigenvalues "
            f"{np.array2string(eigenvalues, precision=3)}",
            value=[m.label() for m in models[:6]] + (["..."] if len(models) > 6 else []),
            expected="readings that fix all six pose directions (>= 3 non-collinear points)",
        )


def sensors_of(models: Sequence[MeasurementModel]) -> tuple[str, ...]:
    """The sensor instances present, in first-seen order."""
    return tuple(dict.fromkeys(m.sensor for m in models))
