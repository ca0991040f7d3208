"""The factor-graph estimator (GTSAM): one Pose3 variable, one factor per reading.

The base error ``T_planned_actual`` is the graph's only variable. Factors, all built
from the shared sensor models:

- encoders + FK (paper eq. 4): ``GPSFactorArm`` — its error ``T * p_actual_tip - p_planned``
  is exactly the encoder model's residual, computed in C++. Readings whose grid point has
  an orientation use a ``CustomFactor`` over the model's 6-D residual.
- laser: the reading in the planned frame, ``T_planned_laser * position``, against the
  reflector: again ``GPSFactorArm``; the model's residual is that error rotated into the
  laser frame, and its isotropic noise makes the two identical in likelihood.
- camera (paper eq. 7-17): pixel projection plus area-derived depth, ``CustomFactor``s over
  the camera model — one per reading under a robust loss (each needs its own weight),
  or one per camera evaluated vectorised (:class:`~fusion.sensors.camera.CameraBatch`)
  otherwise, for speed.

Noise comes from the models' covariances, evaluated at the linearisation pose; the
graph is solved with Levenberg-Marquardt from the closed-form estimate (so it needs no
initial guess), and re-solved once if the covariances moved with the estimate. Robust
options: Huber, Cauchy, and GNC with a truncated-least-squares loss for gross outliers.
Readings whose final weight is below 10 % are reported as outliers. The covariance is
GTSAM's ``Marginals``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fusion.errors import UsageError
from fusion.estimators.base import (
    Estimate,
    check_observable,
    residual_statistics,
    sensors_of,
)
from fusion.estimators.closed_form import closed_form_pose
from fusion.estimators.registry import ROBUST_LOSSES
from fusion.geometry import rotation_angle, skew_rows
from fusion.sensors.base import MeasurementModel
from fusion.sensors.camera import CameraBatch, CameraMeasurement
from fusion.sensors.encoders import EncoderMeasurement
from fusion.sensors.laser import LaserMeasurement

KEY = gtsam.symbol("x", 0)
#: Readings down-weighted below this fraction are outliers (the result format's rule).
OUTLIER_WEIGHT = 0.1
#: Huber and Cauchy thresholds on the whitened error (95 % efficiency under Gaussian noise).
HUBER_K = 1.345
CAUCHY_K = 2.3849
#: GNC: a reading is an inlier while its whitened squared error is within this chi-square
#: probability for its dimension.
GNC_INLIER_PROBABILITY = 0.999
GNC_MAX_STEPS = 100
GNC_MU_STEP = 1.4
GNC_WEIGHT_TOL = 1e-4
#: Re-solve when the estimate's rotation moved this far [rad] from where the noise was
#: evaluated (encoder covariances turn with the base; a smaller move changes them by less
#: than 0.1 %, far below what changes the estimate).
NOISE_REEVALUATION_ANGLE = 1e-3


@dataclass
class _Factors:
    """The graph, and for each factor the reading indices behind it (several for a batch)
    and its dimension (kept as plain lists: building 10^4 factors must stay cheap)."""

    graph: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    indices: list[tuple[int, ...]] = field(default_factory=list)
    dims: list[int] = field(default_factory=list)
    batches: list[CameraBatch] = field(default_factory=list)

    def add(self, factor: gtsam.NonlinearFactor, indices: tuple[int, ...], dim: int) -> None:
        self.graph.add(factor)
        self.indices.append(indices)
        self.dims.append(dim)


def graph(
    models: Sequence[MeasurementModel],
    *,
    robust: str = "none",
    unknowns: Sequence[str] = ("base",),
    unobservable: str = "prior",
    initial: gtsam.Pose3 | None = None,
    max_iterations: int = 100,
    relative_tolerance: float = 1e-10,
) -> Estimate:
    """Maximum-likelihood base error from all readings (GTSAM factor graph).

    Args:
        models: the readings' measurement models.
        robust: ``none``, ``huber``, ``cauchy`` or ``gnc`` (truncated least squares).
        unknowns: what is estimated: ``base`` (always) and ``target`` (each tracker's
            target on the tool, :mod:`fusion.estimators.joint`).
        unobservable: ``prior``, ``fix`` or ``error``: directions the readings do not
            determine (with unknowns beyond the base; :func:`joint_graph`).
        initial: the starting pose; the closed-form estimate when None.
        max_iterations: Levenberg-Marquardt iterations per solve.
        relative_tolerance: LM's relative error decrease at which it stops.
    """
    if robust not in ROBUST_LOSSES:
        raise UsageError(
            "unknown robust loss", path="--robust", value=robust, expected=f"one of {ROBUST_LOSSES}"
        )
    if tuple(unknowns) != ("base",) or not all(m.noise_stated for m in models):
        from fusion.estimators.joint import joint_graph

        return joint_graph(
            models,
            unknowns=unknowns,
            robust=robust,
            unobservable=unobservable,
            initial=initial,
            max_iterations=max_iterations,
            relative_tolerance=relative_tolerance,
        )
    start = time.perf_counter()
    T = initial if initial is not None else closed_form_pose(models)
    history = [T]
    converged, iterations, weights = False, 0, None
    for _ in range(3):
        T_noise = T
        if robust == "gnc":
            T, steps, converged, weights = _gnc(models, T, max_iterations, relative_tolerance)
            factors = _factors(models, T, robust)
            factor_graph = _factors(models, T, robust, weights).graph
        else:
            factors = _factors(models, T_noise, robust)
            factor_graph = factors.graph
            T, steps, converged = _levenberg_marquardt(
                factor_graph, T, max_iterations, relative_tolerance
            )
            weights = _robust_weights(factor_graph, T, robust) if robust != "none" else None
        history += steps
        iterations += len(steps)
        if rotation_angle(T_noise.rotation(), T.rotation()) <= NOISE_REEVALUATION_ANGLE:
            break
    values = gtsam.Values()
    values.insert(KEY, T)
    covariance = _covariance(factor_graph, values, models)
    outliers = _outliers(factors, weights)
    return Estimate(
        estimator="graph",
        T_planned_actual=T,
        covariance=covariance,
        converged=converged,
        iterations=iterations,
        history=tuple(history),
        residuals=residual_statistics(models, T, exclude=outliers, batches=factors.batches),
        outliers=outliers,
        elapsed_s=time.perf_counter() - start,
        sensors=sensors_of(models),
        diagnostics={"robust": robust, "weights": _reading_weights(factors, weights)},
    )


# -- building the graph -------------------------------------------------------------------


def _factors(
    models: Sequence[MeasurementModel], T: gtsam.Pose3, robust: str, weights=None
) -> _Factors:
    """One factor per reading, in the readings' order; without a robust loss the point
    readings (encoders, lasers) are one batched factor and each camera's readings another
    (a robust loss weighs each reading, so it keeps one factor each). Noise evaluated at T.

    ``weights`` (GNC) scale each reading's information; a reading of weight 0 is left out.
    """
    weights = np.ones(len(models)) if weights is None else np.asarray(weights, dtype=float)
    stack = _PointStack.of(models, weights)
    sqrt_information = _point_sqrt_information(stack, T, weights)
    factors, cameras = _Factors(), {}
    per_reading: dict[int, np.ndarray] = {}
    if robust == "none" and stack.indices:
        factors.add(*_point_batch_factor(models, stack, sqrt_information))
    else:
        per_reading = dict(zip(stack.indices, sqrt_information, strict=True))
    in_batch = set(stack.indices) if robust == "none" else set()
    for i, model in enumerate(models):
        if weights[i] <= 0 or i in in_batch:
            continue
        if i in per_reading:
            noise = _robust(gtsam.noiseModel.Gaussian.SqrtInformation(per_reading[i]), robust)
            pair = model.point_pair()
            factor = gtsam.GPSFactorArm(KEY, pair.p_planned, pair.p_actual, noise)
        elif isinstance(model, CameraMeasurement) and robust == "none":
            cameras.setdefault(id(model.camera), []).append(model)
            continue
        else:
            factor = _custom_factor(model, _noise(model.covariance(T) / weights[i], robust))
        factors.add(factor, (model.index,), model.dim)
    factors.batches = [CameraBatch(group) for group in cameras.values()]
    for batch in factors.batches:
        factors.add(*_camera_batch_factor(batch, T))
    return factors


def _is_point_factor(model: MeasurementModel) -> bool:
    """Readings whose residual is ``GPSFactorArm``'s error ``T p_actual - p_planned``."""
    if isinstance(model, EncoderMeasurement):
        return not model.has_orientation
    return isinstance(model, LaserMeasurement)


@dataclass(frozen=True)
class _PointStack:
    """The point readings (``GPSFactorArm``'s error; weight > 0) and their pairs, stacked
    once per solve: ``indices`` into the models, ``p_planned``, ``p_actual`` (n, 3) and
    ``covariance_actual`` (n, 3, 3)."""

    indices: list[int]
    p_planned: np.ndarray
    p_actual: np.ndarray
    covariance_actual: np.ndarray

    @classmethod
    def of(cls, models: Sequence[MeasurementModel], weights: np.ndarray) -> _PointStack:
        indices = [i for i, m in enumerate(models) if weights[i] > 0 and _is_point_factor(m)]
        pairs = [models[i].point_pair() for i in indices]
        if not pairs:
            return cls([], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)))
        return cls(
            indices,
            np.concatenate([p.p_planned for p in pairs]).reshape(-1, 3),
            np.concatenate([p.p_actual for p in pairs]).reshape(-1, 3),
            np.concatenate([p.covariance_actual for p in pairs]).reshape(-1, 3, 3),
        )


def _point_sqrt_information(stack: _PointStack, T: gtsam.Pose3, weights) -> np.ndarray:
    """Upper-triangular square-root information (n, 3, 3) of the point factors, vectorised.

    The planned-frame covariance of ``T p_actual - p_planned`` is ``R Sigma_actual R^T``:
    the encoder model's covariance (:meth:`EncoderMeasurement.covariance`), and the laser's
    isotropic one, which rotation leaves as it is.
    """
    if not stack.indices:
        return np.zeros((0, 3, 3))
    R = T.rotation().matrix()
    Sigma_planned = R @ stack.covariance_actual @ R.T / weights[stack.indices][:, None, None]
    information = np.linalg.inv(Sigma_planned)
    # chol(information) = L with L L^T = information; R_sqrt = L^T has R^T R = information.
    return np.linalg.cholesky(information).transpose(0, 2, 1)


def _noise(covariance: np.ndarray, robust: str) -> gtsam.noiseModel.Base:
    return _robust(gtsam.noiseModel.Gaussian.Covariance(covariance), robust)


def _robust(noise: gtsam.noiseModel.Base, robust: str) -> gtsam.noiseModel.Base:
    if robust == "huber":
        return gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K), noise
        )
    if robust == "cauchy":
        return gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Cauchy.Create(CAUCHY_K), noise
        )
    return noise  # none, or GNC (which weighs Gaussian factors itself)


def _custom_factor(model: MeasurementModel, noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    def error(_, values: gtsam.Values, jacobians) -> np.ndarray:
        pose = values.atPose3(KEY)
        if jacobians is not None:
            jacobians[0] = model.jacobian(pose)
        return model.residual(pose)

    return gtsam.CustomFactor(noise, [KEY], error)


def _point_batch_factor(models, stack: _PointStack, L: np.ndarray):
    """The point readings as one whitened factor: ``L (T p_actual - p_planned)`` per
    reading (``GPSFactorArm``'s error), vectorised; Jacobian ``L R [-[p_actual]x, I]``."""
    p_planned, p_actual = stack.p_planned, stack.p_actual
    minus_skew = -skew_rows(p_actual)
    n = len(stack.indices)

    def error(_, values: gtsam.Values, jacobians) -> np.ndarray:
        pose = values.atPose3(KEY)
        R = pose.rotation().matrix()
        residuals = p_actual @ R.T + pose.translation() - p_planned
        if jacobians is not None:
            J = np.empty((n, 3, 6))
            J[:, :, :3] = R @ minus_skew
            J[:, :, 3:] = R
            jacobians[0] = (L @ J).reshape(3 * n, 6)
        return (L @ residuals[:, :, None]).reshape(3 * n)

    factor = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3 * n), [KEY], error)
    return factor, tuple(models[i].index for i in stack.indices), 3 * n


def _camera_batch_factor(batch: CameraBatch, T: gtsam.Pose3):
    """All readings of one camera as one whitened factor (noise fixed at T)."""
    whitening = np.linalg.inv(np.linalg.cholesky(batch.covariances(T)))
    n = len(batch)

    def error(_, values: gtsam.Values, jacobians) -> np.ndarray:
        pose = values.atPose3(KEY)
        if jacobians is None:
            return (whitening @ batch.residuals(pose)[:, :, None]).reshape(3 * n)
        residuals, J = batch.residuals_and_jacobians(pose)
        jacobians[0] = (whitening @ J).reshape(3 * n, 6)
        return (whitening @ residuals[:, :, None]).reshape(3 * n)

    factor = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3 * n), [KEY], error)
    return factor, tuple(m.index for m in batch.models), 3 * n


# -- solving ------------------------------------------------------------------------------


def _levenberg_marquardt(factor_graph, T, max_iterations, relative_tolerance):
    """LM from T; returns the pose, the iterates and whether it converged."""
    values = gtsam.Values()
    values.insert(KEY, T)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_tolerance)
    params.setAbsoluteErrorTol(0.0)
    optimizer = gtsam.LevenbergMarquardtOptimizer(factor_graph, values, params)
    steps, error, converged = [], optimizer.error(), False
    for _ in range(max_iterations):
        optimizer.iterate()
        steps.append(optimizer.values().atPose3(KEY))
        new_error = optimizer.error()
        if new_error == 0 or gtsam.checkConvergence(relative_tolerance, 0.0, 0.0, error, new_error):
            converged = True
            break
        error = new_error
    return optimizer.values().atPose3(KEY), steps, converged


def _gnc(models, T, max_iterations, relative_tolerance):
    """Graduated non-convexity with a truncated-least-squares loss (Yang et al. 2020).

    The algorithm of GTSAM's ``GncOptimizer`` (its mu initialisation, TLS weight update
    and mu step 1.4), run here because that class cannot clone Python ``CustomFactor``s,
    which the camera and orientation factors are. Each outer step is a weighted GTSAM LM.
    """
    from scipy.stats import chi2

    unweighted = _factors(models, T, "gnc")
    thresholds = chi2.ppf(GNC_INLIER_PROBABILITY, np.array(unweighted.dims)) / 2
    weights = np.ones(len(models))
    T, steps, converged = _levenberg_marquardt(
        unweighted.graph, T, max_iterations, relative_tolerance
    )
    costs = _factor_costs(unweighted, T)
    if np.all(costs <= thresholds):
        return T, steps, converged, weights
    mu = thresholds.max() / (2 * costs.max() - thresholds.max())
    for _ in range(GNC_MAX_STEPS):
        weights = _tls_weights(_factor_costs(unweighted, T), thresholds, mu)
        T, inner, converged = _levenberg_marquardt(
            _factors(models, T, "gnc", weights).graph, T, max_iterations, relative_tolerance
        )
        steps += inner
        if np.all((weights < GNC_WEIGHT_TOL) | (weights > 1 - GNC_WEIGHT_TOL)):
            break
        mu *= GNC_MU_STEP
    return T, steps, converged, _tls_weights(_factor_costs(unweighted, T), thresholds, mu)


def _factor_costs(factors: _Factors, T: gtsam.Pose3) -> np.ndarray:
    """Each factor's cost ``0.5 |whitened error|^2`` at T."""
    values = gtsam.Values()
    values.insert(KEY, T)
    return np.array([factors.graph.at(i).error(values) for i in range(factors.graph.size())])


def _tls_weights(costs: np.ndarray, thresholds: np.ndarray, mu: float) -> np.ndarray:
    """GNC-TLS weights (Yang et al. 2020, eq. 14), as GTSAM computes them."""
    upper = (mu + 1) / mu * thresholds
    lower = mu / (mu + 1) * thresholds
    with np.errstate(divide="ignore"):
        weights = np.sqrt(thresholds * mu * (mu + 1) / costs) - mu
    weights = np.where(costs >= upper, 0.0, weights)
    weights = np.where(costs <= lower, 1.0, weights)
    return np.clip(weights, 0.0, 1.0)


def _robust_weights(factor_graph, T: gtsam.Pose3, robust: str) -> np.ndarray:
    """The M-estimator weight of each factor at T."""
    kernel = (
        gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K)
        if robust == "huber"
        else gtsam.noiseModel.mEstimator.Cauchy.Create(CAUCHY_K)
    )
    values = gtsam.Values()
    values.insert(KEY, T)
    weights = []
    for i in range(factor_graph.size()):
        factor = factor_graph.at(i)
        whitened = factor.noiseModel().noise().whiten(factor.unwhitenedError(values))
        weights.append(kernel.weight(float(np.linalg.norm(whitened))))
    return np.array(weights)


def _covariance(factor_graph, values, models) -> np.ndarray:
    """GTSAM's marginal covariance, or DegenerateGrid when the readings leave a direction
    open (Marginals then fails, or returns a covariance whose inverse is singular)."""
    try:
        covariance = gtsam.Marginals(factor_graph, values).marginalCovariance(KEY)
    except RuntimeError:
        information, _ = factor_graph.linearize(values).hessian()
        check_observable(information, models, what="the readings")
        raise
    covariance = 0.5 * (covariance + covariance.T)
    check_observable(np.linalg.inv(covariance), models, what="the readings")
    return covariance


def _outliers(factors: _Factors, weights) -> tuple[int, ...]:
    if weights is None:
        return ()
    return tuple(
        sorted(
            i
            for indices, w in zip(factors.indices, weights, strict=True)
            if w < OUTLIER_WEIGHT
            for i in indices
        )
    )


def _reading_weights(factors: _Factors, weights) -> dict[int, float]:
    if weights is None:
        return {}
    return {
        i: float(w) for indices, w in zip(factors.indices, weights, strict=True) for i in indices
    }
