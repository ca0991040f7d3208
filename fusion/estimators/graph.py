"""The factor-graph estimator (GTSAM): one Pose3 variable, the readings' factors.

The base error ``T_planned_actual`` is the graph's only variable. Factors, all built
from the shared sensor models:

- encoders + FK (paper eq. 4): ``GPSFactorArm``'s error ``T * p_actual_tip - p_planned``,
  exactly the encoder model's residual. Readings whose grid point has an orientation use
  a ``CustomFactor`` over the model's 6-D residual.
- laser: the reading in the planned frame, ``T_planned_laser * position``, against the
  reflector: again that error; the model's residual is that error rotated into the
  laser frame, and its isotropic noise makes the two identical in likelihood.
- camera (paper eq. 7-17): pixel projection plus area-derived depth, over the camera
  model (:class:`~fusion.sensors.camera.CameraBatch`).

The point readings and every camera's readings are evaluated vectorised, block by block,
in one ``CustomFactor`` (one Python call per evaluation); readings with an orientation
keep a factor each. Huber and Cauchy weigh each reading inside that factor as GTSAM's
robust noise model would weigh its own factor; GNC scales each reading's rows by the
square root of its weight between its steps.

Noise comes from the models' covariances, evaluated at the linearisation pose; the
graph is solved with Levenberg-Marquardt from the closed-form estimate (so it needs no
initial guess), and re-solved once if the covariances moved with the estimate. Robust
options: Huber, Cauchy, and GNC with a truncated-least-squares loss for gross outliers.
Readings whose final weight is below 10 % are reported as outliers. The covariance is
the inverse of the graph's information at the estimate (its linearisation: for one
variable, GTSAM's marginal).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import gtsam
import numpy as np

from fusion.errors import UsageError
from fusion.estimators.base import (
    Estimate,
    check_observable,
    residual_statistics,
    sensors_of,
)
from fusion.estimators.closed_form import closed_form_pose, stack_pairs
from fusion.estimators.registry import ROBUST_LOSSES
from fusion.geometry import rotation_angle
from fusion.sensors.base import MeasurementModel, derived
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
    fused: tuple[int, list] | None = None  # a robust fused factor: its position, its blocks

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
    if tuple(unknowns) != ("base",) or not _noise_stated(models):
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
    stack = derived(models, "graph:point-stack", lambda: _PointStack.of(models))
    T = initial if initial is not None else closed_form_pose(models)
    history = [T]
    converged, iterations, weights = False, 0, None
    for _ in range(3):
        T_noise = T
        if robust == "gnc":
            T, steps, converged, weights = _gnc(
                models, stack, T, max_iterations, relative_tolerance
            )
            factors = _factors(models, stack, T, robust)  # every reading, for the weights
            factor_graph = _factors(models, stack, T, robust, weights).graph
            weight_of = {m.index: w for m, w in zip(models, weights, strict=True)}
            weights = [np.array([weight_of[i] for i in idx]) for idx in factors.indices]
        else:
            factors = _factors(models, stack, T_noise, robust)
            factor_graph = factors.graph
            T, steps, converged = _levenberg_marquardt(
                factor_graph, T, max_iterations, relative_tolerance
            )
            weights = _robust_weights(factors, T, robust) if robust != "none" else None
        history += steps
        iterations += len(steps)
        if rotation_angle(T_noise.rotation(), T.rotation()) <= NOISE_REEVALUATION_ANGLE:
            break
    covariance = _covariance(factor_graph, T, models)
    outliers = _outliers(factors, weights)
    batches = [] if outliers else factors.batches + stack.batches
    return Estimate(
        estimator="graph",
        T_planned_actual=T,
        covariance=covariance,
        converged=converged,
        iterations=iterations,
        history=tuple(history),
        residuals=residual_statistics(models, T, exclude=outliers, batches=batches),
        outliers=outliers,
        elapsed_s=time.perf_counter() - start,
        sensors=sensors_of(models),
        diagnostics={"robust": robust, "weights": _reading_weights(factors, weights)},
    )


def _noise_stated(models: Sequence[MeasurementModel]) -> bool:
    return derived(models, "noise-stated", lambda: all(m.noise_stated for m in models))


# -- building the graph -------------------------------------------------------------------


def _factors(
    models: Sequence[MeasurementModel],
    stack: _PointStack,
    T: gtsam.Pose3,
    robust: str,
    weights=None,
) -> _Factors:
    """One factor for all point readings (encoders, lasers) and camera readings, evaluated
    vectorised per block, plus one per other reading (an orientation). Noise evaluated at T.

    Huber and Cauchy weigh each reading inside the fused factor (:func:`_robust_fused_factor`).
    ``weights`` (GNC, in the models' order) scale each reading's information; a point
    reading or a single factor of weight 0 is left out.
    """
    weights = np.ones(len(models)) if weights is None else np.asarray(weights, dtype=float)
    stack = stack.weighted(weights)
    factors = _Factors()
    if robust in ("none", "huber", "cauchy", "gnc"):
        factors.batches, others = derived(models, "graph:blocks", lambda: _blocks(models, stack))
        blocks = [_point_block(stack, T)] if stack.indices else []
        blocks += [_camera_block(batch, T) for batch in factors.batches]
        if blocks:
            indices = tuple(models[i].index for i in stack.indices) + tuple(
                m.index for batch in factors.batches for m in batch.models
            )
            dim = 3 * len(indices)
            if robust == "gnc":  # each reading's information scaled by its GNC weight
                position = {m.index: k for k, m in enumerate(models)}
                root = np.sqrt(np.repeat([weights[position[i]] for i in indices], 3))
                factors.fused = (factors.graph.size(), blocks)
                factors.add(_fused_factor(blocks, dim, root), indices, dim)
            elif robust == "none":
                factors.add(_fused_factor(blocks, dim), indices, dim)
            else:
                factors.fused = (factors.graph.size(), blocks)
                factors.add(_robust_fused_factor(blocks, dim, robust), indices, dim)
        per_reading: dict[int, np.ndarray] = {}
    else:
        others = range(len(models))
        sqrt_information = _point_sqrt_information(stack, T, weights)
        per_reading = dict(zip(stack.indices, sqrt_information, strict=True))
    for i in others:
        model = models[i]
        if weights[i] <= 0:
            continue
        if i in per_reading:
            noise = _robust(gtsam.noiseModel.Gaussian.SqrtInformation(per_reading[i]), robust)
            pair = model.point_pair()
            factor = gtsam.GPSFactorArm(KEY, pair.p_planned, pair.p_actual, noise)
        else:
            factor = _custom_factor(model, _noise(model.covariance(T) / weights[i], robust))
        factors.add(factor, (model.index,), model.dim)
    return factors


def _blocks(
    models: Sequence[MeasurementModel], stack: _PointStack
) -> tuple[list[CameraBatch], list[int]]:
    """Each camera's readings as a batch, and the indices of the readings in no block."""
    cameras: dict[int, list[CameraMeasurement]] = {}
    in_stack, others = set(stack.indices), []
    for i, model in enumerate(models):
        if isinstance(model, CameraMeasurement):
            cameras.setdefault(id(model.camera), []).append(model)
        elif i not in in_stack:
            others.append(i)
    return [CameraBatch(group) for group in cameras.values()], others


def _is_point_factor(model: MeasurementModel) -> bool:
    """Readings whose residual is ``GPSFactorArm``'s error ``T p_actual - p_planned``."""
    if isinstance(model, EncoderMeasurement):
        return not model.has_orientation
    return isinstance(model, LaserMeasurement)


@dataclass(frozen=True)
class _PointStack:
    """The point readings (``GPSFactorArm``'s error) and their pairs, stacked once per
    call: ``indices`` into the models, ``p_planned``, ``p_actual`` (n, 3) and
    ``covariance_actual`` (n, 3, 3)."""

    models: Sequence[MeasurementModel]
    indices: list[int]
    p_planned: np.ndarray
    p_actual: np.ndarray
    covariance_actual: np.ndarray

    @classmethod
    def of(cls, models: Sequence[MeasurementModel], indices=None) -> _PointStack:
        if indices is None:
            indices = [i for i, m in enumerate(models) if _is_point_factor(m)]
        pairs = [models[i].point_pair() for i in indices]
        if not pairs:
            return cls(models, [], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)))
        p_planned, p_actual, covariance_actual = stack_pairs(pairs)
        return cls(models, indices, p_planned, p_actual, covariance_actual)

    @cached_property
    def sqrt_information_actual(self) -> np.ndarray:
        """``L`` (n, 3, 3) with ``L^T L = covariance_actual^-1``: ``chol(Sigma)^-1``."""
        return np.linalg.inv(np.linalg.cholesky(self.covariance_actual))

    def weighted(self, weights: np.ndarray) -> _PointStack:
        """The readings of weight > 0 (GNC drops those of weight 0)."""
        keep = weights[self.indices] > 0
        if keep.all():
            return self
        return _PointStack(
            self.models,
            [i for i, k in zip(self.indices, keep, strict=True) if k],
            self.p_planned[keep],
            self.p_actual[keep],
            self.covariance_actual[keep],
        )

    def residuals(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """``T p_actual - p_planned`` [m], (n, 3)."""
        R = T_planned_actual.rotation().matrix()
        return self.p_actual @ R.T + T_planned_actual.translation() - self.p_planned

    @cached_property
    def batches(self) -> list[_PointSensorBatch]:
        """Per sensor, its readings in the stack (residual statistics reuse the stack)."""
        rows: dict[str, list[int]] = {}
        for row, i in enumerate(self.indices):
            rows.setdefault(self.models[i].sensor, []).append(row)
        # A sensor with readings outside the stack (an encoder point with an orientation)
        # is left to the statistics' own grouping, which sees all of its readings.
        count = Counter(m.sensor for m in self.models)
        return [_PointSensorBatch(self, np.array(r)) for s, r in rows.items() if len(r) == count[s]]


@dataclass(frozen=True)
class _PointSensorBatch:
    """One sensor's rows of a point stack, as a ModelBatch for residual statistics.

    Every point reading's residual is the pair's ``T p_actual - p_planned`` (the laser's is
    that rotated into its frame: the same length), so the squared components have the
    mean each model class reports."""

    stack: _PointStack
    rows: np.ndarray

    @cached_property
    def models(self) -> list[MeasurementModel]:
        return [self.stack.models[self.stack.indices[r]] for r in self.rows]

    def squared_unit_residuals(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        return np.square(self.stack.residuals(T_planned_actual)[self.rows]).ravel()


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


def _point_block(stack: _PointStack, T_noise: gtsam.Pose3):
    """The point readings' whitened residuals ``L (T p_actual - p_planned)`` per reading
    (``GPSFactorArm``'s error), vectorised; Jacobian ``L R [-[p_actual]x, I]``.

    The planned-frame covariance at ``T_noise`` is ``R0 Sigma_actual R0^T``, so
    ``L = L_actual R0^T`` whitens it (``L_actual^T L_actual = Sigma_actual^-1``, computed
    once per stack). Every product is then a (3n, 3) by 3x3 one: with ``M = R0^T R``,
    ``L R = L_actual M``, and each row ``l`` of it gives the rotation columns
    ``-l^T [p]x = (p x l)^T``.
    """
    R0 = T_noise.rotation().matrix()
    L_actual = stack.sqrt_information_actual
    n = len(stack.indices)
    p_actual = stack.p_actual
    p_planned_R0 = stack.p_planned @ R0  # rows R0^T p_planned
    p_rows = np.repeat(p_actual, 3, axis=0)

    def evaluate(pose: gtsam.Pose3, with_jacobian: bool):
        M = R0.T @ pose.rotation().matrix()
        residuals_R0 = p_actual @ M.T + R0.T @ pose.translation() - p_planned_R0
        whitened = np.einsum("nij,nj->ni", L_actual, residuals_R0).reshape(3 * n)
        if not with_jacobian:
            return whitened, None
        LR = L_actual.reshape(3 * n, 3) @ M
        J = np.empty((3 * n, 6))
        J[:, 0] = p_rows[:, 1] * LR[:, 2] - p_rows[:, 2] * LR[:, 1]
        J[:, 1] = p_rows[:, 2] * LR[:, 0] - p_rows[:, 0] * LR[:, 2]
        J[:, 2] = p_rows[:, 0] * LR[:, 1] - p_rows[:, 1] * LR[:, 0]
        J[:, 3:] = LR
        return whitened, J

    return evaluate


def _camera_block(batch: CameraBatch, T: gtsam.Pose3):
    """All readings of one camera, whitened with their covariance at T."""
    whitening = np.linalg.inv(np.linalg.cholesky(batch.covariances(T)))
    n = len(batch)

    def evaluate(pose: gtsam.Pose3, with_jacobian: bool):
        if not with_jacobian:
            return (whitening @ batch.residuals(pose)[:, :, None]).reshape(3 * n), None
        residuals, J = batch.residuals_and_jacobians(pose)
        whitened = (whitening @ residuals[:, :, None]).reshape(3 * n)
        return whitened, (whitening @ J).reshape(3 * n, 6)

    return evaluate


def _fused_factor(blocks, dim: int, root_weights=None) -> gtsam.CustomFactor:
    """The blocks' whitened residuals as one factor: one Python call per evaluation; each
    row scaled by ``root_weights`` when given (GNC's fixed weights, square-rooted)."""

    if len(blocks) == 1 and root_weights is None:
        return _block_factor(blocks[0], dim)
    scale = 1.0 if root_weights is None else np.asarray(root_weights, dtype=float)

    def error(_, values: gtsam.Values, jacobians) -> np.ndarray:
        pose = values.atPose3(KEY)
        parts = [block(pose, jacobians is not None) for block in blocks]
        if jacobians is not None:
            jacobians[0] = np.concatenate([J for _, J in parts]) * np.reshape(scale, (-1, 1))
        return np.concatenate([r for r, _ in parts]) * scale

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(dim), [KEY], error)


def _robust_fused_factor(blocks, dim: int, robust: str) -> gtsam.CustomFactor:
    """The blocks as one factor under an M-estimator that weighs each reading (each 3 rows):
    as GTSAM's Robust noise model does per factor, the linearisation is scaled by
    ``sqrt(w(u))`` and the error is ``rho(u)`` (u the reading's whitened error norm), so
    the LM steps are those of one robust factor per reading."""

    def error(_, values: gtsam.Values, jacobians) -> np.ndarray:
        pose = values.atPose3(KEY)
        parts = [block(pose, jacobians is not None) for block in blocks]
        r = np.concatenate([p[0] for p in parts]).reshape(-1, 3)
        u = np.linalg.norm(r, axis=1)
        if jacobians is None:  # 0.5 |e_i|^2 = rho(u_i): the robust cost LM compares
            scale = np.sqrt(2.0 * robust_loss(u, robust)) / np.where(u > 0, u, 1.0)
            return (r * scale[:, None]).ravel()
        root = np.sqrt(robust_weight(u, robust))
        J = np.concatenate([p[1] for p in parts]).reshape(-1, 3, 6)
        jacobians[0] = (J * root[:, None, None]).reshape(-1, 6)
        return (r * root[:, None]).ravel()

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(dim), [KEY], error)


def robust_loss(u: np.ndarray, robust: str) -> np.ndarray:
    """GTSAM's ``mEstimator`` loss rho(u) of whitened error norms u, vectorised."""
    if robust == "huber":
        return np.where(u <= HUBER_K, 0.5 * u**2, HUBER_K * u - 0.5 * HUBER_K**2)
    return 0.5 * CAUCHY_K**2 * np.log1p((u / CAUCHY_K) ** 2)


def robust_weight(u: np.ndarray, robust: str) -> np.ndarray:
    """GTSAM's ``mEstimator`` weight w(u) = rho'(u) / u, vectorised."""
    if robust == "huber":
        return np.where(u <= HUBER_K, 1.0, HUBER_K / np.maximum(u, HUBER_K))
    return 1.0 / (1.0 + (u / CAUCHY_K) ** 2)


def _block_factor(block, dim: int) -> gtsam.CustomFactor:
    def error(_, values: gtsam.Values, jacobians) -> np.ndarray:
        whitened, J = block(values.atPose3(KEY), jacobians is not None)
        if jacobians is not None:
            jacobians[0] = J
        return whitened

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(dim), [KEY], error)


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


def _gnc(models, stack, T, max_iterations, relative_tolerance):
    """Graduated non-convexity with a truncated-least-squares loss (Yang et al. 2020).

    The algorithm of GTSAM's ``GncOptimizer`` (its mu initialisation, TLS weight update
    and mu step 1.4), run here because that class cannot clone Python ``CustomFactor``s,
    which the camera and orientation factors are. Each outer step is a weighted GTSAM LM.
    """
    from scipy.stats import chi2

    unweighted = _factors(models, stack, T, "gnc")
    thresholds = chi2.ppf(GNC_INLIER_PROBABILITY, np.array([m.dim for m in models])) / 2
    weights = np.ones(len(models))
    T, steps, converged = _levenberg_marquardt(
        unweighted.graph, T, max_iterations, relative_tolerance
    )
    costs = _reading_costs(unweighted, T, models)
    if np.all(costs <= thresholds):
        return T, steps, converged, weights
    mu = thresholds.max() / (2 * costs.max() - thresholds.max())
    for _ in range(GNC_MAX_STEPS):
        weights = _tls_weights(_reading_costs(unweighted, T, models), thresholds, mu)
        T, inner, converged = _levenberg_marquardt(
            _factors(models, stack, T, "gnc", weights).graph, T, max_iterations, relative_tolerance
        )
        steps += inner
        if np.all((weights < GNC_WEIGHT_TOL) | (weights > 1 - GNC_WEIGHT_TOL)):
            break
        mu *= GNC_MU_STEP
    final = _tls_weights(_reading_costs(unweighted, T, models), thresholds, mu)
    return T, steps, converged, final


def _reading_costs(factors: _Factors, T: gtsam.Pose3, models) -> np.ndarray:
    """Each reading's cost ``0.5 |whitened error|^2`` at T, in the models' order (a fused
    factor's readings each their own, 3 rows each)."""
    values = gtsam.Values()
    values.insert(KEY, T)
    cost_of: dict[int, float] = {}
    for k in range(factors.graph.size()):
        indices = factors.indices[k]
        if factors.fused is not None and k == factors.fused[0]:
            r = np.concatenate([block(T, False)[0] for block in factors.fused[1]])
            costs = 0.5 * np.sum(r.reshape(-1, 3) ** 2, axis=1)
            cost_of.update(zip(indices, costs.tolist(), strict=True))
        else:
            cost_of[indices[0]] = factors.graph.at(k).error(values)
    return np.array([cost_of[m.index] for m in models])


def _tls_weights(costs: np.ndarray, thresholds: np.ndarray, mu: float) -> np.ndarray:
    """GNC-TLS weights (Yang et al. 2020, eq. 14), as GTSAM computes them."""
    upper = (mu + 1) / mu * thresholds
    lower = mu / (mu + 1) * thresholds
    with np.errstate(divide="ignore"):
        weights = np.sqrt(thresholds * mu * (mu + 1) / costs) - mu
    weights = np.where(costs >= upper, 0.0, weights)
    weights = np.where(costs <= lower, 1.0, weights)
    return np.clip(weights, 0.0, 1.0)


def _robust_weights(factors: _Factors, T: gtsam.Pose3, robust: str) -> list[np.ndarray]:
    """The M-estimator weight of each reading at T, per factor (a fused factor's readings
    each have their own)."""
    values = gtsam.Values()
    values.insert(KEY, T)
    weights = []
    for i in range(factors.graph.size()):
        if factors.fused is not None and i == factors.fused[0]:
            r = np.concatenate([block(T, False)[0] for block in factors.fused[1]])
            weights.append(robust_weight(np.linalg.norm(r.reshape(-1, 3), axis=1), robust))
            continue
        factor = factors.graph.at(i)
        whitened = factor.noiseModel().noise().whiten(factor.unwhitenedError(values))
        weights.append(robust_weight(np.array([np.linalg.norm(whitened)]), robust))
    return weights


def _covariance(factor_graph, T: gtsam.Pose3, models) -> np.ndarray:
    """The marginal covariance from the graph's linearisation at T (one variable: the
    inverse of its information), or DegenerateGrid when the readings leave a direction
    open."""
    values = gtsam.Values()
    values.insert(KEY, T)
    information, _ = factor_graph.linearize(values).hessian()
    check_observable(information, models, what="the readings")
    covariance = np.linalg.inv(information)
    return 0.5 * (covariance + covariance.T)


def _outliers(factors: _Factors, weights) -> tuple[int, ...]:
    weights_of = _reading_weights(factors, weights)
    return tuple(sorted(i for i, w in weights_of.items() if w < OUTLIER_WEIGHT))


def _reading_weights(factors: _Factors, weights) -> dict[int, float]:
    """Each reading's weight: ``weights`` per factor, one number (every reading of the
    factor) or one per reading (a robust fused factor)."""
    if weights is None:
        return {}
    found = {}
    for indices, w in zip(factors.indices, weights, strict=True):
        w = np.broadcast_to(np.asarray(w, dtype=float), (len(indices),))
        found.update(zip(indices, w.tolist(), strict=True))
    return found
