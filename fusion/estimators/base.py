"""What every estimator returns, and the statistics they share.

All estimators consume :class:`~fusion.sensors.base.MeasurementModel` objects and
return an :class:`Estimate`: the pose ``T_planned_actual``, its 6x6 covariance
over the tangent ``xi = [omega, v]`` (``T_true = T_est * Exp(xi)``, body frame,
GTSAM's convention), the iterates, per-sensor residual statistics, outliers and
a convergence flag.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import gtsam
import numpy as np

from fusion.errors import DegenerateGrid
from fusion.format.records import (
    CalibrationResult,
    CalibrationSet,
    HistoryEntry,
    PoseRecord,
    SensorResiduals,
    UnknownRecord,
)
from fusion.geometry import rotation_angle, rpy_zyx_from_rot
from fusion.sensors.base import MeasurementModel, derived

#: Information eigenvalue ratio below which a direction counts as undetermined.
CONDITION_LIMIT = 1e-12


@dataclass(frozen=True)
class EstimatedUnknown:
    """An unknown beyond the base as estimated: ``value`` (a gtsam.Pose3 or a 3-vector [m])
    and its marginal covariance over its tangent (``[omega, v]`` for a pose)."""

    name: str
    kind: str
    value: object
    covariance: np.ndarray
    axes: tuple[str, ...] = ()
    frame: str = ""

    def sigma(self) -> np.ndarray:
        """1-sigma per tangent axis."""
        return np.sqrt(np.diag(self.covariance))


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
        unknowns: the unknowns beyond the base the estimator estimated, by name.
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
    unknowns: dict[str, EstimatedUnknown] = field(default_factory=dict)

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

    def state_error(self, T_true: gtsam.Pose3, truth: Mapping[str, Any]) -> np.ndarray:
        """The error of the whole state ``[base, unknowns...]`` (the order of
        :attr:`unknowns`): truth minus estimate, a pose's over its tangent
        (``T_true = T_est Exp(e)``); ``truth`` holds the unknowns' true values by name."""
        parts = [self.error_to(T_true)]
        for name, unknown in self.unknowns.items():
            if unknown.kind == "pose":
                parts.append(gtsam.Pose3.Logmap(unknown.value.between(truth[name])))
            else:
                parts.append(np.asarray(truth[name], float) - np.asarray(unknown.value, float))
        return np.concatenate(parts)

    def state_covariance(self) -> np.ndarray:
        """The joint covariance of the whole state (:meth:`state_error`'s order): the
        identifiability's where unknowns beyond the base were estimated, else the base's."""
        if not self.unknowns:
            return self.covariance
        return np.asarray(self.diagnostics["identifiability"]["covariance"], dtype=float)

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
            unknowns=tuple(_unknown_record(u) for u in self.unknowns.values()),
            noise=self.diagnostics.get("noise", {}),
            fit={"in_sample": self.diagnostics["fit"]} if self.diagnostics.get("fit") else {},
            identifiability=_finite(self.diagnostics.get("identifiability")),
            adequacy=self.diagnostics.get("adequacy", {}),
            verdict=self.diagnostics.get("verdict"),
            base_dir=cs.base_dir,
        )


def _finite(identifiability: dict | None) -> dict | None:
    """JSON has no infinity: an infinite condition number is written as null."""
    if identifiability is None or np.isfinite(identifiability["condition_number"]):
        return identifiability
    return {**identifiability, "condition_number": None}


def _unknown_record(unknown: EstimatedUnknown) -> UnknownRecord:
    value = (
        PoseRecord.from_pose3(unknown.value)
        if unknown.kind == "pose"
        else tuple(float(c) for c in unknown.value)
    )
    sigma = tuple(float(s) for s in unknown.sigma())
    return UnknownRecord(unknown.name, unknown.kind, value, sigma, unknown.axes, unknown.frame)


def _history_entry(T: gtsam.Pose3) -> HistoryEntry:
    return HistoryEntry(
        tuple(float(c) for c in T.translation()),
        tuple(float(c) for c in rpy_zyx_from_rot(T.rotation())),
    )


class ModelBatch(Protocol):
    """Readings an estimator already evaluates together (a camera's :class:`CameraBatch`)."""

    models: Sequence[MeasurementModel]

    def squared_unit_residuals(self, T_planned_actual: gtsam.Pose3) -> np.ndarray: ...


def residual_statistics(
    models: Sequence[MeasurementModel],
    T: gtsam.Pose3,
    exclude: Sequence[int] = (),
    batches: Sequence[ModelBatch] = (),
) -> dict[str, SensorResiduals]:
    """Per sensor instance: readings used and RMS of their residuals in the sensor's unit.

    Each sensor's readings are one model class, which squares their unit residuals in one
    call (:meth:`MeasurementModel.squared_unit_residuals`). ``batches`` are batches the
    caller already holds (reused, not rebuilt); each covers all readings of its sensor,
    none of them excluded.
    """
    skip = set(exclude)
    groups: dict[str, list[MeasurementModel]] = defaultdict(list)
    if skip or sum(len(batch.models) for batch in batches) != len(models):
        in_batches = {id(m) for batch in batches for m in batch.models}
        for model in models:
            if model.index not in skip and id(model) not in in_batches:
                groups[model.sensor].append(model)
    statistics = {
        batch.models[0].sensor: _statistics(len(batch.models), batch.squared_unit_residuals(T))
        for batch in batches
    }
    statistics |= {
        sensor: _statistics(len(group), type(group[0]).squared_unit_residuals(group, T))
        for sensor, group in groups.items()
    }
    order = {sensor: i for i, sensor in enumerate(sensors_of(models))}
    return dict(sorted(statistics.items(), key=lambda item: order[item[0]]))


def _statistics(n: int, squares: np.ndarray) -> SensorResiduals:
    return SensorResiduals(n, math.sqrt(float(squares.sum()) / squares.size))


def sensor_adequacy(
    models: Sequence[MeasurementModel],
    T: gtsam.Pose3,
    exclude: Sequence[int] = (),
    *,
    weighted: bool = True,
) -> dict[str, dict]:
    """Per sensor, the two-sided chi-square test of its whitened residuals at ``T`` over
    its degrees of freedom: its rows less its leverage ``trace(N^-1 F_s)`` (``F_s`` its
    Fisher information over the base, ``N`` the sum; one sensor alone has leverage 6)
    (:func:`fusion.estimators.identifiability.adequacy`). Every noise is stated here.
    ``models``: the readings the estimator consumed. An estimate that is not ``weighted``
    least squares leaves residuals that are not chi-square: nothing is tested then."""
    from fusion.estimators.identifiability import adequacy, leverages

    skip = set(exclude)
    groups: dict[str, list[MeasurementModel]] = defaultdict(list)
    for model in models:
        if model.index not in skip:
            groups[model.sensor].append(model)
    # Each sensor's readings are one model class, which sums their chi-square in one call.
    chi2_of = {sensor: type(group[0]).chi_square(group, T) for sensor, group in groups.items()}
    rows_of = {sensor: sum(m.dim for m in group) for sensor, group in groups.items()}
    if not weighted:
        return {
            sensor: adequacy(chi2_of[sensor], rows_of[sensor], 6.0, noise_estimated=False)
            | {"tested": False, "consistent": True, "finding": "not tested"}
            for sensor in chi2_of
        }
    if len(groups) == 1:
        leverage_of = dict.fromkeys(groups, 6.0)
    else:
        information_of = {
            sensor: type(group[0]).information(group, T) for sensor, group in groups.items()
        }
        leverage_of = leverages(sum(information_of.values()), information_of)
    return {
        sensor: adequacy(
            chi2_of[sensor], rows_of[sensor], leverage_of[sensor], noise_estimated=False
        )
        for sensor in chi2_of
    }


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
    eigenvalues, vectors = np.linalg.eigh(0.5 * (information + information.T))
    _check_eigenvalues(eigenvalues, models, what)
    covariance = (vectors / eigenvalues) @ vectors.T
    return 0.5 * (covariance + covariance.T)


def check_observable(
    information: np.ndarray, models: Sequence[MeasurementModel], *, what: str = "the readings"
) -> None:
    """Raise DegenerateGrid when the information leaves a pose direction undetermined."""
    # Scale rotations and translations alike (1 rad ~ 1 m) before comparing eigenvalues.
    _check_eigenvalues(np.linalg.eigvalsh(0.5 * (information + information.T)), models, what)


def _check_eigenvalues(
    eigenvalues: np.ndarray, models: Sequence[MeasurementModel], what: str
) -> None:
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
    return derived(models, "sensors", lambda: tuple(dict.fromkeys(m.sensor for m in models)))
