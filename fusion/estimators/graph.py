"""The factor-graph estimator (GTSAM): one Pose3 variable, the readings' factors.

The base error ``T_planned_actual`` is the graph's only variable. Factors, all built
from the shared sensor models:

- encoders + FK (paper eq. 4): the error ``T * p_actual_tip - p_planned`` (that of GTSAM's
  ``GPSFactorArm``, evaluated here in the fused factor below), exactly the encoder model's
  residual. Readings whose grid point has an orientation use
  a ``CustomFactor`` over the model's 6-D residual.
- laser: the reading in the planned frame, ``T_planned_laser * position``, against the
  reflector: again that error; the model's residual is that error rotated into the
  laser frame, and its isotropic noise makes the two identical in likelihood.
- camera (paper eq. 7-17): pixel projection plus area-derived depth, over the camera
  model (:class:`~fusion.sensors.camera.CameraBatch`).

The point readings and every camera's readings are evaluated vectorised, block by block,
in one ``CustomFactor`` (one Python call per evaluation, each pose evaluated once);
without a robust loss the point readings' rows are compressed to 13 with the same cost
and normal equations. Readings with an orientation keep a factor each. Huber and Cauchy
weigh each reading inside that factor as GTSAM's robust noise model would weigh its own
factor; GNC scales each reading's rows by the square root of its weight between its steps.

Noise comes from the models' covariances, evaluated at the linearisation pose; the
graph is solved with Levenberg-Marquardt from the closed-form estimate (so it needs no
initial guess), and re-solved once if the covariances moved with the estimate. Robust
options: Huber, Cauchy, and GNC with a truncated-least-squares loss for gross outliers.
Readings whose final weight is below 10 % are reported as outliers. The covariance is
the inverse of the graph's information at the estimate (its linearisation: for one
variable, GTSAM's marginal).

What all this must compute is written plainly, one factor per reading, in
:mod:`fusion.estimators.reference_graph`: the tests hold this graph to it.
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
    covariance_from_information,
    residual_statistics,
    sensors_of,
)
from fusion.estimators.closed_form import closed_form_pose, stack_pairs
from fusion.estimators.graph_common import (
    BASE_KEY,
    NOISE_REEVALUATION_ANGLE,
    OUTLIER_WEIGHT,
    base_factor,
    gaussian_noise,
    levenberg_marquardt_params,
    robust_loss,
    robust_weight,
)
from fusion.estimators.joint import joint_graph
from fusion.estimators.registry import ROBUST_LOSSES
from fusion.geometry import inverse_cholesky, rotation_angle
from fusion.sensors.base import MeasurementModel, derived
from fusion.sensors.camera import CameraBatch

#: GNC: a reading is an inlier while its whitened squared error is within this chi-square
#: probability for its dimension.
GNC_INLIER_PROBABILITY = 0.999
GNC_MAX_STEPS = 100
GNC_MU_STEP = 1.4
GNC_WEIGHT_TOL = 1e-4
#: Rows of the compressed point block (:func:`_compressed_point_block`): 12 and a constant.
COMPRESSED_POINT_ROWS = 13


@dataclass
class _Factors:
    """The graph, and for each factor the reading indices behind it (several for the
    fused factor)."""

    graph: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    indices: list[tuple[int, ...]] = field(default_factory=list)
    batches: list[CameraBatch] = field(default_factory=list)
    fused: tuple[int, _Fused] | None = None  # the fused factor: its position, its blocks

    def add(self, factor: gtsam.NonlinearFactor, indices: tuple[int, ...]) -> None:
        self.graph.add(factor)
        self.indices.append(indices)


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

    With unknowns beyond the base, or readings whose noise the set does not state, the
    readings go to :func:`~fusion.estimators.joint.joint_graph` (which imports nothing of
    this module: what both graphs share is :mod:`fusion.estimators.graph_common`).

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
            solved = _factors(models, stack, T, robust, weights)
            weight_of = {m.index: w for m, w in zip(models, weights, strict=True)}
            weights = [np.array([weight_of[i] for i in idx]) for idx in factors.indices]
        else:
            factors = solved = _factors(models, stack, T_noise, robust)
            T, steps, converged = _levenberg_marquardt(
                factors.graph, T, max_iterations, relative_tolerance
            )
            weights = _robust_weights(factors, T, robust) if robust != "none" else None
        history += steps
        iterations += len(steps)
        if rotation_angle(T_noise.rotation(), T.rotation()) <= NOISE_REEVALUATION_ANGLE:
            break
    covariance = _covariance(solved, T, models, robust)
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
    if weights is not None:
        weights = np.asarray(weights, dtype=float)
        stack = stack.weighted(weights)
    factors = _Factors()
    factors.batches, others = derived(models, "graph:blocks", lambda: _blocks(models, stack))
    # Without a loss the point rows can be compressed (worth it beyond 13 rows); a loss
    # weighs each reading's own.
    compressed = robust == "none" and 3 * len(stack.indices) > COMPRESSED_POINT_ROWS
    point_block = _compressed_point_block if compressed else _point_block
    blocks = [point_block(stack, T)] if stack.indices else []
    blocks += [_camera_block(batch, T) for batch in factors.batches]
    if blocks:
        camera_indices = derived(
            models,
            "graph:camera-indices",
            lambda: tuple(m.index for batch in factors.batches for m in batch.models),
        )
        indices = stack.reading_indices + camera_indices
        root = None
        if weights is not None:  # GNC: each reading's information scaled by its weight
            position = {m.index: k for k, m in enumerate(models)}
            root = np.sqrt(np.repeat([weights[position[i]] for i in indices], 3))
        point_rows = COMPRESSED_POINT_ROWS if compressed else 3 * len(stack.indices)
        fused = _Fused(blocks, point_rows + 3 * len(camera_indices), root)
        factors.fused = (factors.graph.size(), fused)
        if robust in ("huber", "cauchy"):
            factors.add(_robust_fused_factor(fused, robust), indices)
        else:
            factors.add(_fused_factor(fused), indices)
    for i in others:
        model = models[i]
        weight = 1.0 if weights is None else weights[i]
        if weight > 0:
            factor = base_factor(model, gaussian_noise(model.covariance(T) / weight, robust))
            factors.add(factor, (model.index,))
    return factors


def _blocks(models: Sequence[MeasurementModel], stack: _PointStack) -> tuple[list, list[int]]:
    """The readings this graph evaluates in blocks (``block_graph == "base"``: a camera's)
    as one block per :attr:`~MeasurementModel.block_key`, and the indices of the readings
    in no block and not in the point stack."""
    groups: dict = {}
    in_stack, others = set(stack.indices), []
    for i, model in enumerate(models):
        if model.block_graph == "base":
            groups.setdefault(model.block_key, []).append(model)
        elif i not in in_stack:
            others.append(i)
    return [type(group[0]).block(group) for group in groups.values()], others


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
    _last_residuals: list = field(default_factory=lambda: [None], repr=False, compare=False)

    @classmethod
    def of(cls, models: Sequence[MeasurementModel], indices=None) -> _PointStack:
        if indices is None:
            indices = [i for i, m in enumerate(models) if m.point_factor]
        pairs = [models[i].point_pair() for i in indices]
        if not pairs:
            return cls(models, [], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)))
        p_planned, p_actual, covariance_actual = stack_pairs(pairs)
        return cls(models, indices, p_planned, p_actual, covariance_actual)

    @cached_property
    def reading_indices(self) -> tuple[int, ...]:
        """The readings' indices in the set (``MeasurementModel.index``)."""
        return tuple(self.models[i].index for i in self.indices)

    @cached_property
    def p_actual_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """``[p_actual; 1]`` repeated for each of its 3 residual rows (3n, 4), and its first
        three columns, each contiguous (3, 3n)."""
        rows = np.repeat(np.hstack([self.p_actual, np.ones((len(self.p_actual), 1))]), 3, axis=0)
        return rows, rows.T[:3].copy()

    @cached_property
    def sqrt_information_actual(self) -> np.ndarray:
        """``L`` (n, 3, 3) with ``L^T L = covariance_actual^-1``: ``chol(Sigma)^-1``."""
        return inverse_cholesky(self.covariance_actual)

    @cached_property
    def compressed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What reduces the point rows to 13 (:func:`_compressed_point_block`): ``Q`` (3n, 12)
        and ``Rq`` (12, 12) of the QR factorisation of the rows' coefficients of
        ``x = vec([M | c])``, ``A = [L_actual (x) [p_actual; 1]^T]``, and ``G`` (72, 9)
        with ``Rq dx/dxi = (G vec(M)).reshape(12, 6)``."""
        p_homogeneous = np.hstack([self.p_actual, np.ones((len(self.p_actual), 1))])
        # Row k of reading n: sum_ab L[n, k, a] [p; 1][n, b] x[4a + b].
        A = np.einsum("nka,nb->nkab", self.sqrt_information_actual, p_homogeneous)
        Q, Rq = np.linalg.qr(A.reshape(-1, 12))
        Rq_ab = Rq.reshape(12, 3, 4)
        # Right perturbation: M -> M (I + [omega]x), c -> c + M v. Column b < 3 of M moves
        # by M [omega]x e_b = -M [e_b]x omega; c by M v.
        G = np.zeros((12, 6, 3, 3))  # [row, xi, a, k] multiplying M[a, k]
        G[:, :3] = np.einsum("iab,bkj->ijak", Rq_ab[:, :, :3], _LEVI_CIVITA)
        G[:, 3:] = np.einsum("ia,jk->ijak", Rq_ab[:, :, 3], np.eye(3))
        return Q, Rq, G.reshape(72, 9)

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
        """``T p_actual - p_planned`` [m], (n, 3), read-only; remembered for the last pose
        (each sensor's statistics ask for them at the same pose)."""
        key = T_planned_actual.matrix().tobytes()
        last = self._last_residuals[0]  # one read: replaced whole, never changed
        if last is not None and last[0] == key:
            return last[1]
        R = T_planned_actual.rotation().matrix()
        residuals = self.p_actual @ R.T + T_planned_actual.translation() - self.p_planned
        residuals.setflags(write=False)
        self._last_residuals[0] = (key, residuals)
        return residuals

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


def _point_block(stack: _PointStack, T_noise: gtsam.Pose3):
    """The point readings' whitened residuals ``L (T p_actual - p_planned)`` per reading
    (``GPSFactorArm``'s error), vectorised; Jacobian ``L R [-[p_actual]x, I]``.

    The planned-frame covariance at ``T_noise`` is ``R0 Sigma_actual R0^T``, so
    ``L = L_actual R0^T`` whitens it (``L_actual^T L_actual = Sigma_actual^-1``, computed
    once per stack). Every product is then one (3n, 3) by 3x4 one: with
    ``[M | c] = R0^T [R | t]``, each row ``l`` of ``L_actual [M | c]`` holds a row of
    ``L R`` (the translation columns) and ``l . c``; the whitened residual is that row
    dotted with ``[p_actual; 1]`` less ``L_actual R0^T p_planned`` (fixed), and the
    rotation columns are ``-l^T [p]x = (p x l)^T``.
    """
    R0_T = np.ascontiguousarray(T_noise.rotation().matrix().T)
    L_rows = stack.sqrt_information_actual.reshape(-1, 3)
    p_homogeneous, (p0, p1, p2) = stack.p_actual_rows
    L_p_planned = np.einsum("nij,nj->ni", stack.sqrt_information_actual, stack.p_planned @ R0_T.T)
    L_p_planned = L_p_planned.ravel()

    def evaluate(pose: gtsam.Pose3):
        LRc = L_rows @ (R0_T @ pose.matrix()[:3])  # rows [l^T M, l . c]
        whitened = np.einsum("ij,ij->i", LRc, p_homogeneous) - L_p_planned
        J = np.empty((len(L_rows), 6))
        l0, l1, l2 = LRc[:, 0], LRc[:, 1], LRc[:, 2]
        np.subtract(p1 * l2, p2 * l1, out=J[:, 0])
        np.subtract(p2 * l0, p0 * l2, out=J[:, 1])
        np.subtract(p0 * l1, p1 * l0, out=J[:, 2])
        J[:, 3:] = LRc[:, :3]
        return whitened, J

    return evaluate


#: ``eps[b, k, j]``, the Levi-Civita symbol: ``[e_b]x[k, j] = -eps[b, k, j]``.
_LEVI_CIVITA = -np.array([gtsam.Rot3.Hat(e) for e in np.eye(3)])


def _compressed_point_block(stack: _PointStack, T_noise: gtsam.Pose3):
    """The point readings as 13 rows with the same cost and normal equations as their
    3n rows of :func:`_point_block`, for any n >= 5 (fewer gain nothing and are not compressed).

    Those rows are linear in ``x = vec([M | c])`` (12 numbers, ``[M | c] = R0^T [R | t]``):
    ``A x - y`` with ``A`` fixed per stack and ``y = L_actual R0^T p_planned``. With
    ``A = Q Rq`` (QR, once per stack), ``|A x - y|^2 = |Rq x - Q^T y|^2 + |y - Q Q^T y|^2``:
    the first 12 rows are ``Rq x - Q^T y``, the 13th the constant ``|y - Q Q^T y|`` (zero
    Jacobian), so the LM steps, the error and the information are those of the 3n rows.
    """
    R0_T = np.ascontiguousarray(T_noise.rotation().matrix().T)
    y = np.einsum("nij,nj->ni", stack.sqrt_information_actual, stack.p_planned @ R0_T.T).ravel()
    Q, Rq, G = stack.compressed
    z = Q.T @ y
    rho = float(np.linalg.norm(y - Q @ z))

    def evaluate(pose: gtsam.Pose3):
        Mc = R0_T @ pose.matrix()[:3]  # [M | c]
        r = np.empty(13)
        r[:12] = Rq @ Mc.ravel() - z
        r[12] = rho
        J = np.zeros((13, 6))
        J[:12] = (G @ Mc[:, :3].ravel()).reshape(12, 6)
        return r, J

    return evaluate


def _camera_block(batch: CameraBatch, T: gtsam.Pose3):
    """All readings of one camera, whitened with their covariance at T."""
    whitening = batch.whitening(T)

    def evaluate(pose: gtsam.Pose3):
        residuals, J = batch.residuals_and_jacobians(pose)
        whitened = np.einsum("nij,nj->ni", whitening, residuals).ravel()
        return whitened, (whitening @ J).reshape(-1, 6)

    return evaluate


class _Fused:
    """The blocks' whitened residuals (3 rows a reading) and Jacobian, each row scaled by
    ``root_weights`` when given (GNC's fixed weights, square-rooted).

    The Jacobian is computed with every residual and both are kept for the last pose: LM
    asks for the error at each new pose and then linearises there, and the covariance,
    the weights and the costs are asked at the final pose, so each pose is evaluated once.
    """

    def __init__(self, blocks, dim: int, root_weights=None) -> None:
        self.blocks = blocks
        self.dim = dim
        self.scale = None if root_weights is None else np.asarray(root_weights, dtype=float)
        self._last: tuple[bytes, np.ndarray, np.ndarray] | None = None

    def __call__(self, pose: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray]:
        key = pose.matrix().tobytes()
        last = self._last  # one read: replaced whole, never changed
        if last is not None and last[0] == key:
            return last[1], last[2]
        parts = [block(pose) for block in self.blocks]
        if len(parts) == 1:
            r, J = parts[0]
        else:
            r = np.concatenate([p[0] for p in parts])
            J = np.concatenate([p[1] for p in parts])
        if self.scale is not None:
            r = r * self.scale
            J = J * self.scale[:, None]
        r.setflags(write=False)  # shared by every caller at this pose
        J.setflags(write=False)
        self._last = (key, r, J)
        return r, J


def _fused_factor(fused: _Fused) -> gtsam.CustomFactor:
    """The fused blocks as one factor: one Python call per evaluation."""

    def error(_, values: gtsam.Values, jacobians) -> np.ndarray:
        r, J = fused(values.atPose3(BASE_KEY))
        if jacobians is not None:
            jacobians[0] = J
        return r

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(fused.dim), [BASE_KEY], error)


def _robust_fused_factor(fused: _Fused, robust: str) -> gtsam.CustomFactor:
    """The blocks as one factor under an M-estimator that weighs each reading (each 3 rows):
    as GTSAM's Robust noise model does per factor, the linearisation is scaled by
    ``sqrt(w(u))`` and the error is ``rho(u)`` (u the reading's whitened error norm), so
    the LM steps are those of one robust factor per reading."""

    def error(_, values: gtsam.Values, jacobians) -> np.ndarray:
        r, J = fused(values.atPose3(BASE_KEY))
        if jacobians is None:  # 0.5 |e_i|^2 = rho(u_i): the robust cost LM compares
            r = r.reshape(-1, 3)
            u = np.linalg.norm(r, axis=1)
            scale = np.sqrt(2.0 * robust_loss(u, robust)) / np.where(u > 0, u, 1.0)
            return (r * scale[:, None]).ravel()
        r, jacobians[0] = _robust_rows(r, J, robust)
        return r

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(fused.dim), [BASE_KEY], error)


def _robust_rows(r: np.ndarray, J: np.ndarray, robust: str) -> tuple[np.ndarray, np.ndarray]:
    """Each reading's rows (3 each) of a whitened residual and Jacobian scaled by the square
    root of its M-estimator weight: GTSAM's Robust noise model's linearisation."""
    r = r.reshape(-1, 3)
    root = np.sqrt(robust_weight(np.linalg.norm(r, axis=1), robust))
    J = (J.reshape(-1, 3, 6) * root[:, None, None]).reshape(-1, 6)
    return (r * root[:, None]).ravel(), J


# -- solving ------------------------------------------------------------------------------


def _levenberg_marquardt(factor_graph, T, max_iterations, relative_tolerance):
    """LM from T; returns the pose, the iterates and whether it converged."""
    values = gtsam.Values()
    values.insert(BASE_KEY, T)
    params = levenberg_marquardt_params(max_iterations, relative_tolerance)
    optimizer = gtsam.LevenbergMarquardtOptimizer(factor_graph, values, params)
    steps, error, converged = [], optimizer.error(), False
    for _ in range(max_iterations):
        optimizer.iterate()
        steps.append(optimizer.values().atPose3(BASE_KEY))
        new_error = optimizer.error()
        if new_error == 0 or gtsam.checkConvergence(relative_tolerance, 0.0, 0.0, error, new_error):
            converged = True
            break
        error = new_error
    return optimizer.values().atPose3(BASE_KEY), steps, converged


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
    values.insert(BASE_KEY, T)
    cost_of: dict[int, float] = {}
    for k in range(factors.graph.size()):
        indices = factors.indices[k]
        if factors.fused is not None and k == factors.fused[0]:
            r = factors.fused[1](T)[0]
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
    values.insert(BASE_KEY, T)
    weights = []
    for i in range(factors.graph.size()):
        if factors.fused is not None and i == factors.fused[0]:
            r = factors.fused[1](T)[0]
            weights.append(robust_weight(np.linalg.norm(r.reshape(-1, 3), axis=1), robust))
            continue
        factor = factors.graph.at(i)
        whitened = factor.noiseModel().noise().whiten(factor.unwhitenedError(values))
        weights.append(robust_weight(np.array([np.linalg.norm(whitened)]), robust))
    return weights


def _covariance(factors: _Factors, T: gtsam.Pose3, models, robust: str) -> np.ndarray:
    """The marginal covariance from the graph's linearisation at T (one variable: the
    inverse of its information), or DegenerateGrid when the readings leave a direction
    open. A graph of the fused factor alone has the information ``J^T J`` of its
    evaluation at T (the one LM made last, kept); other factors are linearised by GTSAM."""
    if factors.fused is not None and factors.graph.size() == 1:
        r, J = factors.fused[1](T)
        if robust in ("huber", "cauchy"):
            J = _robust_rows(r, J, robust)[1]
        information = J.T @ J
    else:
        values = gtsam.Values()
        values.insert(BASE_KEY, T)
        information, _ = factors.graph.linearize(values).hessian()
    return covariance_from_information(information, models)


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
