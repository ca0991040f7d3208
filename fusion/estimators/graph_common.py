"""What the factor graphs share: the base variable, two rules, the robust losses, the
factor of one reading on the base and how LM stops.

The base-only graph (:mod:`fusion.estimators.graph`), its reference
(:mod:`fusion.estimators.reference_graph`) and the graph with more unknowns
(:mod:`fusion.estimators.joint`) must agree on these, so that a set solved by any gives
the same estimate, the same outliers and the same covariance: they are defined once here,
and no graph imports another's internals (``graph`` calls ``joint`` for unknowns beyond
the base; ``joint`` and ``reference_graph`` import nothing of ``graph``).
"""

from __future__ import annotations

import gtsam
import numpy as np

from fusion.sensors.base import MeasurementModel

#: The base error ``T_planned_actual``'s variable (a Pose3) in both graphs.
BASE_KEY = gtsam.symbol("x", 0)
#: Readings down-weighted below this fraction are outliers (the result format's rule).
OUTLIER_WEIGHT = 0.1
#: Re-solve when the estimate's rotation moved this far [rad] from where the noise was
#: evaluated (encoder covariances turn with the base; a smaller move changes them by less
#: than 0.1 %, far below what changes the estimate).
NOISE_REEVALUATION_ANGLE = 1e-3
#: Huber and Cauchy thresholds on the whitened error (95 % efficiency under Gaussian noise).
HUBER_K = 1.345
CAUCHY_K = 2.3849


def robust_noise(noise: gtsam.noiseModel.Base, robust: str) -> gtsam.noiseModel.Base:
    """``noise`` under the robust loss ``robust`` (GTSAM's Robust noise model with its
    M-estimator); ``noise`` itself for ``none`` and for ``gnc``, which weighs Gaussian
    factors itself between its steps."""
    if robust == "huber":
        return gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K), noise
        )
    if robust == "cauchy":
        return gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Cauchy.Create(CAUCHY_K), noise
        )
    return noise


def robust_loss(u: np.ndarray, robust: str) -> np.ndarray:
    """GTSAM's ``mEstimator`` loss rho(u) of whitened error norms u, vectorised (Huber or
    Cauchy, as :func:`robust_noise` builds them)."""
    if robust == "huber":
        return np.where(u <= HUBER_K, 0.5 * u**2, HUBER_K * u - 0.5 * HUBER_K**2)
    return 0.5 * CAUCHY_K**2 * np.log1p((u / CAUCHY_K) ** 2)


def robust_weight(u: np.ndarray, robust: str) -> np.ndarray:
    """GTSAM's ``mEstimator`` weight w(u) = rho'(u) / u, vectorised (Huber or Cauchy)."""
    if robust == "huber":
        return np.where(u <= HUBER_K, 1.0, HUBER_K / np.maximum(u, HUBER_K))
    return 1.0 / (1.0 + (u / CAUCHY_K) ** 2)


def levenberg_marquardt_params(
    max_iterations: int, relative_tolerance: float
) -> gtsam.LevenbergMarquardtParams:
    """GTSAM's LM stopping after ``max_iterations`` or when the error decreases by less than
    ``relative_tolerance`` of itself; never on an absolute error (a cost's scale is the
    readings' count and noise, not a fixed number)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_tolerance)
    params.setAbsoluteErrorTol(0.0)
    return params


def gaussian_noise(covariance: np.ndarray, robust: str) -> gtsam.noiseModel.Base:
    """A reading's noise: Gaussian with ``covariance`` (its residual's), under ``robust``
    (:func:`robust_noise`)."""
    return robust_noise(gtsam.noiseModel.Gaussian.Covariance(covariance), robust)


def base_factor(model: MeasurementModel, noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """One reading's factor on the base :data:`BASE_KEY`: its model's residual, and its
    Jacobian over the base's tangent ``[omega, v]`` (right perturbation)."""

    def error(_, values: gtsam.Values, jacobians) -> np.ndarray:
        pose = values.atPose3(BASE_KEY)
        if jacobians is not None:
            jacobians[0] = model.jacobian(pose)
        return model.residual(pose)

    return gtsam.CustomFactor(noise, [BASE_KEY], error)
