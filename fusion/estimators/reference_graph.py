"""The reference implementation of the paper's estimator: one factor per reading.

The maximum-likelihood base error ``T_planned_actual`` (``T_bb1``, the paper's eq. 1-2)
from every reading at once, written the plain way, one reading after the other:

- each reading is one ``gtsam.CustomFactor`` on the base's Pose3, whose error is its
  measurement model's residual and whose Jacobian is the model's (encoders + FK: the
  point error of eq. 4 with the FK of eq. 18; camera: the projection and area-derived
  depth of eq. 7-17; laser and trackers: their own), with the model's covariance at the
  linearisation pose as its Gaussian noise (under GTSAM's Huber or Cauchy M-estimator
  when asked) — the multi-sensor fusion the end of §3.2 proposes;
- the graph is solved by GTSAM's Levenberg-Marquardt (the damped least squares §3.1
  recommends over eq. 6's plain Newton step) from the closed-form estimate, and solved
  again from there while the estimate's rotation moves the noise's pose by more than
  :data:`~fusion.estimators.graph_common.NOISE_REEVALUATION_ANGLE`;
- the covariance is the inverse of the graph's information at the estimate.

Slow (a Python call per reading per evaluation) but obviously right: it is what
:func:`fusion.estimators.graph.graph` computes fast — the readings evaluated in vectorised
blocks, the point readings' rows compressed — and the tests hold the fast graph to it.
GNC, unknowns beyond the base and noise estimated from the data are the fast graph's
alone (the joint graph, :mod:`fusion.estimators.joint`, is already one factor per reading).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from fusion.errors import UsageError
from fusion.estimators.closed_form import closed_form_pose
from fusion.estimators.graph_common import (
    BASE_KEY,
    NOISE_REEVALUATION_ANGLE,
    base_factor,
    gaussian_noise,
    levenberg_marquardt_params,
)
from fusion.geometry import rotation_angle
from fusion.sensors.base import MeasurementModel

#: The robust losses the reference weighs its factors with (GTSAM's own M-estimators).
REFERENCE_LOSSES = ("none", "huber", "cauchy")
#: How many times the graph is solved at most, each with the noise at the last estimate
#: (as the fast graph: the estimate rarely moves far enough to need a second).
NOISE_EVALUATIONS = 3


@dataclass(frozen=True)
class ReferenceSolution:
    """The reference graph solved: ``graph`` (one factor per reading, in the readings'
    order, noise at the last noise pose), ``values`` (the base at the estimate,
    :data:`~fusion.estimators.graph_common.BASE_KEY`) and ``indices`` (each factor's
    reading, :attr:`MeasurementModel.index`)."""

    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    indices: tuple[int, ...]

    @property
    def T_planned_actual(self) -> gtsam.Pose3:
        """The estimated base error: the actual base in the planned frame."""
        return self.values.atPose3(BASE_KEY)

    @property
    def information(self) -> np.ndarray:
        """The graph's information (6, 6) at the estimate, over the tangent ``[omega, v]``
        (rad, m): ``J^T W J`` of the linearised factors (robust ones reweighted, as GTSAM
        linearises them)."""
        return self.graph.linearize(self.values).hessian()[0]

    @property
    def covariance(self) -> np.ndarray:
        """The estimate's covariance (6, 6) over ``[omega, v]`` [rad^2, m^2]: the inverse
        of :attr:`information` (one variable: GTSAM's marginal)."""
        return np.linalg.inv(self.information)

    @property
    def weights(self) -> dict[int, float]:
        """Each reading's M-estimator weight ``w(u)`` at the estimate, ``u`` the norm of
        its whitened error (1 for every reading without a robust loss), by reading index."""
        weights = {}
        for k, index in enumerate(self.indices):
            factor = self.graph.at(k)
            noise = factor.noiseModel()
            if isinstance(noise, gtsam.noiseModel.Robust):
                whitened = noise.noise().whiten(factor.unwhitenedError(self.values))
                weights[index] = float(noise.robust().weight(np.linalg.norm(whitened)))
            else:
                weights[index] = 1.0
        return weights


def reference_graph(
    models: Sequence[MeasurementModel],
    *,
    robust: str = "none",
    initial: gtsam.Pose3 | None = None,
    max_iterations: int = 100,
    relative_tolerance: float = 1e-14,
) -> ReferenceSolution:
    """The base error from all readings, one GTSAM factor per reading (module docstring).

    Args:
        models: the readings' measurement models, each with its noise stated.
        robust: ``none``, ``huber`` or ``cauchy`` (:data:`REFERENCE_LOSSES`).
        initial: the starting pose; the closed-form estimate when None.
        max_iterations: Levenberg-Marquardt iterations per solve.
        relative_tolerance: LM's relative error decrease at which it stops (tight: a
            reference converges further than the estimators it checks).

    Raises:
        UsageError: a loss not in :data:`REFERENCE_LOSSES`, or a reading whose noise the
            set leaves to be estimated (the joint graph's task).
    """
    _check(models, robust)
    T = initial if initial is not None else closed_form_pose(models)
    for _ in range(NOISE_EVALUATIONS):
        T_noise = T
        factor_graph = per_reading_factors(models, T_noise, robust)
        values = _levenberg_marquardt(factor_graph, T, max_iterations, relative_tolerance)
        T = values.atPose3(BASE_KEY)
        # The noise is that at the estimate: an encoder's point covariance turns with it.
        if rotation_angle(T_noise.rotation(), T.rotation()) <= NOISE_REEVALUATION_ANGLE:
            break
    return ReferenceSolution(factor_graph, values, tuple(m.index for m in models))


def per_reading_factors(
    models: Sequence[MeasurementModel], T_noise: gtsam.Pose3, robust: str = "none"
) -> gtsam.NonlinearFactorGraph:
    """One ``CustomFactor`` per reading on the base (the models' order): the model's
    residual and its Jacobian over the base's tangent ``[omega, v]`` (right
    perturbation), noise the model's covariance at ``T_noise`` under ``robust``."""
    factor_graph = gtsam.NonlinearFactorGraph()
    for model in models:
        factor_graph.add(base_factor(model, gaussian_noise(model.covariance(T_noise), robust)))
    return factor_graph


def _levenberg_marquardt(factor_graph, T, max_iterations, relative_tolerance) -> gtsam.Values:
    start = gtsam.Values()
    start.insert(BASE_KEY, T)
    params = levenberg_marquardt_params(max_iterations, relative_tolerance)
    return gtsam.LevenbergMarquardtOptimizer(factor_graph, start, params).optimize()


def _check(models: Sequence[MeasurementModel], robust: str) -> None:
    if robust not in REFERENCE_LOSSES:
        raise UsageError(
            "the reference graph weighs its factors with GTSAM's own losses only",
            path="robust",
            value=robust,
            expected=f"one of {REFERENCE_LOSSES}",
        )
    unstated = next((m.sensor for m in models if not m.noise_stated), None)
    if unstated is not None:
        raise UsageError(
            "the reference graph takes each reading's noise as the set states it",
            path=f"sensors.{unstated}",
            show_value=False,
            expected="a sigma for every sensor (estimating it is the joint graph's task)",
        )
