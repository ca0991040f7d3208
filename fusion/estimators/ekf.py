"""Sequential fusion of every reading with an error-state EKF on Pose3 (paper §3.2, §7).

The paper closes §3.2 with multi-sensor fusion by a Kalman filter ("encoders, cameras
and laser trackers") and names the Extended Kalman Filter as its future work (§7).
This is that filter, over the same measurement models as every other estimator.

State. The base error ``T_planned_actual`` is a pose, and filterpy's
``ExtendedKalmanFilter`` adds ``K y`` to a vector state, so the filter runs on an
*error state*: a nominal pose ``T`` (gtsam.Pose3) and a 6-D error ``dx = [omega (rad),
v (m)]`` with ``T_true = T * Exp(dx)`` (right perturbation, GTSAM's convention, the
tangent of every model's Jacobian). ``dx`` is zero between updates; ``P`` (6x6) is its
covariance.

Process. A base settling on soft ground is a random walk: each reading is preceded by
a predict step ``F = I``, ``Q = diag(process_sigma^2)``, so ``P += Q``. Without
``process_sigma`` the base is static and the filter gives the batch answer to first
order.

Update. A model's residual is predicted minus measured, so the measurement is "the
residual is zero": ``z = 0``, ``h(dx) = r(T) + H dx`` with ``H = model.jacobian(T)``,
``R = model.covariance(T)`` (both at the nominal before the update), innovation
``y = -r(T)``. After the update the error is retracted, ``T <- T * Exp(dx)``, and
reset to zero *without* a reset Jacobian, which is what gtsam's
``ExtendedKalmanFilter`` does (:func:`gtsam_ekf` is that filter, fed the same readings;
the tests hold the two to 1e-9).

Gate. Each update's normalised innovation squared ``NIS = y^T S^-1 y``,
``S = H P H^T + R``, is compared with the chi-square quantile of the reading's
dimension; a reading above it is rejected (an outlier) and leaves the state as it is.

Initial state. From a given prior, or from the closed form (weighted Horn, the global
initializer) on the shortest prefix of the point-pair readings that fixes the rotation
to :data:`INIT_MAX_ROTATION_SIGMA`, refined by Gauss-Newton to that prefix's
maximum-likelihood pose, with the inverse Fisher information of the prefix there as
covariance. Those readings are not fed again as updates. (The refinement matters: the
inverse Fisher information is the covariance of the maximum-likelihood pose, and Horn's
is not that when a camera's depth is worse than its pixels or an encoder reading also
measures the tool's orientation.)

Cost. Per update, the models' residual, Jacobian and covariance (about 9 us for an
encoder reading, 12 us for a laser one, 26 us for a camera one) plus the filter: the
update factors S by Cholesky (filterpy's own ``update`` inverts it with
``scipy.linalg.inv`` and copies z, x and P: 21 us); a predict adds about 5 us.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import ArrayLike
from scipy.linalg.lapack import dpotrf, dpotrs
from scipy.stats import chi2

from fusion.errors import DegenerateGrid, UsageError
from fusion.estimators.base import (
    CONDITION_LIMIT,
    Estimate,
    check_observable,
    covariance_from_information,
    residual_statistics,
    sensors_of,
)
from fusion.estimators.closed_form import closed_form_pose
from fusion.geometry import retract, skew
from fusion.sensors.base import MeasurementModel

#: The automatic initialisation takes the shortest prefix of point pairs whose
#: information fixes every rotation direction to this 1-sigma [rad] (about 0.57 deg):
#: a collinear first row of the grid, or two readings of one point, leave a rotation
#: open that the closed form would fill with noise, and the filter's linearisation
#: needs the initial error well below a radian.
INIT_MAX_ROTATION_SIGMA = 0.01

#: Gauss-Newton passes at most refining the closed form of the initial prefix to its
#: maximum-likelihood pose; they end when a step's Mahalanobis length falls below
#: INIT_STEP_SIGMAS (the reweighting by pose-dependent covariances makes convergence
#: linear, about 100x per pass).
INIT_GAUSS_NEWTON_STEPS = 10
INIT_STEP_SIGMAS = 1e-4

InitPoints = int | Literal["auto"]


@dataclass(frozen=True)
class UpdateRecord:
    """What one update did.

    Attributes:
        index: the reading's index in the set's ``measurements`` (``model.index``).
        nis: normalised innovation squared ``y^T S^-1 y`` (chi-square with ``dim`` dof).
        accepted: False when the chi-square gate rejected the reading.
        dim: the reading's residual dimension.
    """

    index: int
    nis: float
    accepted: bool
    dim: int


@dataclass(frozen=True)
class InitialState:
    """Where a filter starts.

    Attributes:
        T_planned_actual: the initial nominal pose.
        covariance: 6x6 over ``[omega (rad), v (m)]`` (right perturbation).
        indices: ``model.index`` of the readings that made it (empty for a given prior).
        rejected: ``model.index`` of prefix readings dropped as outliers.
        positions: positions in the models sequence of both (not fed as updates).
        well_conditioned: False when even all point pairs missed
            :data:`INIT_MAX_ROTATION_SIGMA` (then all of them make the start).
    """

    T_planned_actual: gtsam.Pose3
    covariance: np.ndarray
    indices: tuple[int, ...] = ()
    rejected: tuple[int, ...] = ()
    positions: frozenset[int] = frozenset()
    well_conditioned: bool = True


class _CholeskyEKF(ExtendedKalmanFilter):
    """filterpy's EKF (its state, ``P``, ``Q`` and predict), with an update for the
    error state's linear measurement that factors ``S`` by Cholesky instead of inverting
    it (filterpy's ``update`` calls ``scipy.linalg.inv`` and copies z, x and P each time),
    and hands back the posterior for the gate to accept or drop.

    The gain is filterpy's, ``K = P H^T S^-1``; with that optimal gain the posterior is
    ``P - K (P H^T)^T`` (the Joseph form filterpy uses equals it but for round-off).
    The random walk's predict is ``P + Q``: ``F`` is the identity and ``dx`` is zero.
    """

    def predict(self, u=None) -> None:
        """``P <- P + Q`` (filterpy's ``u`` is unused: there is no control input)."""
        self.P = self.P + self.Q

    def linear_update(
        self, innovation: np.ndarray, H: np.ndarray, R: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """``(dx, P_posterior, NIS)`` for innovation ``y`` (dim,), Jacobian ``H`` (dim, 6)
        and noise ``R`` at ``dx = 0``; ``P`` itself is not changed."""
        P = self.P
        PHT = P @ H.T
        S = H @ PHT + R
        # LAPACK directly: numpy's linalg wrappers cost more than the 3x3 work itself.
        factor, info = dpotrf(S, lower=1)
        if info != 0:
            raise np.linalg.LinAlgError("innovation covariance not positive definite")
        right = np.empty((len(innovation), 7))
        right[:, 0] = innovation
        right[:, 1:] = PHT.T
        solved, _ = dpotrs(factor, right, lower=1)  # S^-1 [y, (P H^T)^T]
        nis = float(innovation @ solved[:, 0])
        K = solved[:, 1:].T
        P_posterior = P - K @ PHT.T
        return K @ innovation, 0.5 * (P_posterior + P_posterior.T), nis


class PoseErrorStateEKF:
    """Error-state EKF on Pose3 with filterpy's ``ExtendedKalmanFilter`` as the engine.

    filterpy holds the error state ``dx`` (a column ``(6, 1)``, zero between updates),
    its covariance ``P`` and ``Q``; this class holds the nominal pose, builds the
    linearised measurement of each model, gates it, and retracts after each update.

    Args:
        T_initial: initial nominal ``T_planned_actual``.
        P_initial: 6x6 initial covariance over ``[omega (rad), v (m)]``.
        process_sigma: random-walk 1-sigma per predict step ``[rad, rad, rad, m, m, m]``,
            or None for a static base (predict does nothing).
        gate_probability: chi-square gate probability per update, or None (no gate).
    """

    def __init__(
        self,
        T_initial: gtsam.Pose3,
        P_initial: np.ndarray,
        *,
        process_sigma: ArrayLike | None = None,
        gate_probability: float | None = 0.999,
    ) -> None:
        self._T = T_initial
        self._gate_probability = _check_gate_probability(gate_probability)
        self._gates: dict[int, float] = {}
        sigma = _check_process_sigma(process_sigma)
        # dim_z only sizes filterpy's defaults: every update passes its own R and z.
        kf = _CholeskyEKF(dim_x=6, dim_z=3)
        kf.x = np.zeros((6, 1))
        kf.P = _check_covariance(P_initial, "P_initial").copy()
        kf.Q = np.diag(np.square(sigma)) if sigma is not None else np.zeros((6, 6))
        self._kf = kf
        self._static = sigma is None

    @property
    def pose(self) -> gtsam.Pose3:
        """The current estimate ``T_planned_actual`` (the nominal; dx is zero)."""
        return self._T

    @property
    def covariance(self) -> np.ndarray:
        """6x6 covariance over ``[omega (rad), v (m)]`` (a symmetrised copy of ``P``)."""
        P = self._kf.P
        return 0.5 * (P + P.T)

    @property
    def P(self) -> np.ndarray:
        """A copy of the filter's ``P`` as it is (for a saved state that resumes exactly)."""
        return self._kf.P.copy()

    def gate(self, dim: int) -> float:
        """The NIS threshold for a reading of dimension ``dim`` (inf without a gate)."""
        if self._gate_probability is None:
            return np.inf
        if dim not in self._gates:
            self._gates[dim] = float(chi2.ppf(self._gate_probability, dim))
        return self._gates[dim]

    def predict(self) -> None:
        """One random-walk step: ``dx = F dx = 0``, ``P <- P + Q`` (F = I)."""
        if not self._static:
            self._kf.predict()

    def update(self, model: MeasurementModel) -> UpdateRecord:
        """Fuse one reading at the current nominal; the gate may reject it.

        The update (:meth:`_CholeskyEKF.linear_update`) gives the NIS from the same
        factor of ``S`` as the gain, and a posterior the gate keeps or drops: a rejected
        reading leaves the state as it was (``dx`` is reset either way).
        """
        T = self._T
        r, H = model.residual_and_jacobian(T)
        R = model.covariance(T)
        dim = r.shape[0]
        kf = self._kf
        # The linearised measurement of the error state: h(dx) = r(T) + H dx and z = 0,
        # so the innovation is y = -r(T) (the residual is predicted minus measured).
        dx, P_posterior, nis = kf.linear_update(-r, H, R)
        accepted = nis <= self.gate(dim)
        if accepted:
            self._T = retract(T, dx)
            kf.P = P_posterior
        # dx is reset (kf.x stays zero), no reset Jacobian (as gtsam's EKF)
        return UpdateRecord(model.index, nis, accepted, dim)


def ekf(
    models: Sequence[MeasurementModel],
    *,
    process_sigma: ArrayLike | None = None,
    gate_probability: float | None = 0.999,
    prior: tuple[gtsam.Pose3, np.ndarray] | None = None,
    init_points: InitPoints = "auto",
) -> Estimate:
    """Fuse the readings one by one, in recording order, with :class:`PoseErrorStateEKF`.

    Args:
        models: the readings' models in recording order (``build_models``).
        process_sigma: random walk of the base per reading ``[rad, rad, rad, m, m, m]``
            (a base settling on soft ground), or None for a static base.
        gate_probability: chi-square gate per update, or None to accept everything.
        prior: ``(T_planned_actual, 6x6 covariance [omega, v])`` to start from; then every
            reading is an update.
        init_points: without a prior, how many point-pair readings initialise the filter
            by the closed form: ``"auto"`` (the shortest well-conditioned prefix) or a count.

    Returns:
        An Estimate (``estimator="ekf"``): the pose after the last update, the final
        ``P``, the pose after each update (initial first), gate rejections as outliers;
        ``diagnostics`` holds ``nis`` (every update, rejected ones too), ``mean_nis``,
        ``mean_nis_per_dof`` (~1 when consistent), ``rejected`` (gate and
        initialisation rejections, reading indices), ``init_indices``, ``init_rejected``,
        ``update_indices``, ``init_well_conditioned`` and ``process_sigma``.

    Raises:
        DegenerateGrid: without a prior, the point pairs cannot fix the pose.
        UsageError: an argument out of its range.
    """
    start = time.perf_counter()
    initial = initial_state(
        models, prior=prior, init_points=init_points, gate_probability=gate_probability
    )
    updates = [m for position, m in enumerate(models) if position not in initial.positions]
    filt = PoseErrorStateEKF(
        initial.T_planned_actual,
        initial.covariance,
        process_sigma=process_sigma,
        gate_probability=gate_probability,
    )
    history = [filt.pose]
    records = []
    for model in updates:
        filt.predict()
        records.append(filt.update(model))
        history.append(filt.pose)
    return ekf_estimate(
        "ekf",
        models,
        initial,
        records,
        history,
        filt.covariance,
        update_indices=[m.index for m in updates],
        elapsed_s=time.perf_counter() - start,
        process_sigma=process_sigma,
    )


def gtsam_ekf(
    models: Sequence[MeasurementModel],
    *,
    process_sigma: ArrayLike | None = None,
    gate_probability: float | None = 0.999,
    prior: tuple[gtsam.Pose3, np.ndarray] | None = None,
    init_points: InitPoints = "auto",
) -> Estimate:
    """The same filter on ``gtsam.ExtendedKalmanFilterPose3``: the reference for :func:`ekf`.

    Same arguments and initial state as :func:`ekf`. Each reading is a predict with
    ``BetweenFactorPose3(k, k+1, identity, Q)`` (when ``process_sigma`` is given, all
    positive) and an update with a ``CustomFactor`` whose error is ``model.residual`` and
    Jacobian ``model.jacobian``, its noise ``model.covariance`` at the nominal before the
    update. The gate uses ``P`` from the filter's density (an inversion per update, so
    this is slower than :func:`ekf`; it is for tests and benchmarks).
    """
    start = time.perf_counter()
    initial = initial_state(
        models, prior=prior, init_points=init_points, gate_probability=gate_probability
    )
    updates = [m for position, m in enumerate(models) if position not in initial.positions]
    sigma = _check_process_sigma(process_sigma)
    probability = _check_gate_probability(gate_probability)
    motion_noise = None
    if sigma is not None:
        if np.any(sigma <= 0):
            raise UsageError(
                "gtsam's EKF needs a positive process noise on every axis",
                path="process_sigma",
                value=sigma.tolist(),
                expected="six positive sigmas [rad, rad, rad, m, m, m]",
            )
        motion_noise = gtsam.noiseModel.Gaussian.Covariance(np.diag(np.square(sigma)))
    gates: dict[int, float] = {}
    key = 0
    T = initial.T_planned_actual
    filt = gtsam.ExtendedKalmanFilterPose3(
        key, T, gtsam.noiseModel.Gaussian.Covariance(initial.covariance)
    )
    history = [T]
    records = []
    for model in updates:
        if motion_noise is not None:
            filt.predict(gtsam.BetweenFactorPose3(key, key + 1, gtsam.Pose3(), motion_noise))
            key += 1
        r, H, R = model.residual(T), model.jacobian(T), model.covariance(T)
        P = np.linalg.inv(filt.Density().information())
        nis = float(r @ np.linalg.solve(H @ P @ H.T + R, r))
        if probability is not None and model.dim not in gates:
            gates[model.dim] = chi2.ppf(probability, model.dim)
        accepted = probability is None or nis <= gates[model.dim]
        records.append(UpdateRecord(model.index, nis, bool(accepted), model.dim))
        if accepted:
            noise = gtsam.noiseModel.Gaussian.Covariance(R)
            T = filt.update(gtsam.CustomFactor(noise, [key], _custom_error(model)))
        history.append(T)
    covariance = np.linalg.inv(filt.Density().information())
    return ekf_estimate(
        "gtsam-ekf",
        models,
        initial,
        records,
        history,
        0.5 * (covariance + covariance.T),
        update_indices=[m.index for m in updates],
        elapsed_s=time.perf_counter() - start,
        process_sigma=process_sigma,
    )


def _custom_error(model: MeasurementModel):
    """A CustomFactor error function: the model's residual and Jacobian at the key's pose."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        T = values.atPose3(this.keys()[0])
        if H is not None:
            H[0] = model.jacobian(T)
        return model.residual(T)

    return error


def ekf_estimate(
    name: str,
    models: Sequence[MeasurementModel],
    initial: InitialState,
    records: Sequence[UpdateRecord],
    history: Sequence[gtsam.Pose3],
    covariance: np.ndarray,
    *,
    update_indices: Sequence[int],
    elapsed_s: float = 0.0,
    process_sigma: ArrayLike | None = None,
) -> Estimate:
    """The :class:`Estimate` of a filter's state: the batch EKF's and the online one's.

    Args:
        name: the estimator's name (``ekf``, ``gtsam-ekf``).
        models: the readings the filter was given (a rejected one may be left out: its
            index is in ``records``).
        initial: where the filter started.
        records: one per update, in order.
        history: the pose after each update, the initial one first.
        covariance: the filter's covariance now.
        update_indices: the reading indices fed as updates.
        elapsed_s: wall time [s].
        process_sigma: the random walk per reading, or None.
    """
    if hasattr(records, "arrays"):  # a long stream's compact log: no object per update
        indices, nis_values, accepted, dims = records.arrays()
        rejected = tuple(indices[~accepted].tolist())
        nis: Sequence[float] = nis_values
        n_accepted, n_dims = int(accepted.sum()), int(dims.sum())
        update_indices = indices
    else:
        rejected = tuple(r.index for r in records if not r.accepted)
        nis = [r.nis for r in records]
        n_accepted = sum(r.accepted for r in records)
        n_dims = sum(r.dim for r in records)
        update_indices = tuple(update_indices)
    outliers = tuple(sorted((*initial.rejected, *rejected)))
    T = history[-1]
    skip = set(outliers)
    used = [m for m in models if m.index not in skip]
    return Estimate(
        estimator=name,
        T_planned_actual=T,
        covariance=covariance,
        converged=not len(records) or n_accepted > 0,
        iterations=len(records),
        history=tuple(history),
        residuals=residual_statistics(models, T, exclude=outliers) if models else {},
        outliers=outliers,
        elapsed_s=elapsed_s,
        sensors=sensors_of(used),
        diagnostics={
            "nis": nis,
            "mean_nis": float(np.mean(nis)) if len(nis) else float("nan"),
            "mean_nis_per_dof": float(np.sum(nis) / n_dims) if len(nis) else float("nan"),
            "rejected": (*initial.rejected, *rejected),
            "init_indices": initial.indices,
            "init_rejected": initial.rejected,
            "init_well_conditioned": initial.well_conditioned,
            "update_indices": update_indices,
            "process_sigma": (
                None if process_sigma is None else np.asarray(process_sigma, float).tolist()
            ),
        },
    )


# -- initial state ----------------------------------------------------------------------


def initial_state(
    models: Sequence[MeasurementModel],
    *,
    prior: tuple[gtsam.Pose3, np.ndarray] | None = None,
    init_points: InitPoints = "auto",
    gate_probability: float | None = 0.999,
    complete: bool = True,
) -> InitialState | None:
    """The filter's start: the prior, or the closed form on a prefix of point pairs.

    ``complete=False`` says more readings may follow (a stream): the last reading is then
    not the end of the set, and None means "not yet" instead of an error.

    Point-pair readings are taken in recording order until their information fixes
    every rotation direction to :data:`INIT_MAX_ROTATION_SIGMA` (``"auto"``) or until
    ``init_points`` of them are taken. The closed form (weighted Horn) on them, refined
    by Gauss-Newton to their maximum-likelihood pose, is the initial pose, the inverse
    of their Fisher information there its covariance. With a gate, a prefix reading
    whose chi-square at that pose exceeds the gate is dropped (the worst first, then
    refit), so a gross outlier cannot bend the start.

    Raises:
        DegenerateGrid: the point pairs cannot fix the pose (or ``init_points`` of
            them cannot).
        UsageError: ``init_points`` is neither ``"auto"`` nor a count >= 3.
    """
    if prior is not None:
        T, P = prior
        return InitialState(T, _check_covariance(P, "prior covariance"))
    fixed = _check_init_points(init_points)
    probability = _check_gate_probability(gate_probability)
    candidates = [(position, m) for position, m in enumerate(models) if m.point_pair() is not None]
    if fixed is not None and fixed > len(candidates):
        raise DegenerateGrid(
            f"init_points = {fixed} but only {len(candidates)} readings are point pairs",
            value=fixed,
            expected=f"at most {len(candidates)}",
        )
    active: list[tuple[int, MeasurementModel]] = []
    rejected: list[tuple[int, MeasurementModel]] = []
    information = np.zeros((6, 6))
    for count, candidate in enumerate(candidates, start=1):
        active.append(candidate)
        information += _pair_information(candidate[1])
        if fixed is not None and count < fixed:
            continue
        last = fixed is not None or (complete and count == len(candidates))
        while len(active) >= 3 and (last or _rotation_fixed(information)):
            try:
                fit = _fit(active)
            except DegenerateGrid:
                if fixed is not None:
                    raise
                break
            worst = _worst_outlier(active, fit, probability)
            if worst is None:
                return InitialState(
                    fit.T_planned_actual,
                    fit.covariance,
                    indices=tuple(m.index for _, m in active),
                    rejected=tuple(m.index for _, m in rejected),
                    positions=frozenset(p for p, _ in (*active, *rejected)),
                    well_conditioned=_rotation_fixed(information),
                )
            rejected.append(active.pop(worst))
            information -= _pair_information(rejected[-1][1])
        if fixed is not None:
            break
    if not complete:
        return None
    raise DegenerateGrid(
        "the point-pair readings cannot initialise the filter",
        value=[m.label() for _, m in active[:6]],
        expected="readings that fix all six pose directions (>= 3 non-collinear points)",
    )


def _pair_information(model: MeasurementModel) -> np.ndarray:
    """A point pair's information over the body tangent (independent of the pose).

    ``d (T Exp(xi) p) / d xi = R [-[p]x, I]`` and the planned-frame covariance is
    ``R Sigma R^T``, so ``R`` cancels: ``J^T Sigma^-1 J`` with ``J = [-[p]x, I]``.
    """
    pair = model.point_pair()
    J = np.hstack([-skew(pair.p_actual), np.eye(3)])
    return J.T @ np.linalg.solve(pair.covariance_actual, J)


def _rotation_fixed(information: np.ndarray) -> bool:
    """Whether the information fixes every rotation to INIT_MAX_ROTATION_SIGMA."""
    eigenvalues = np.linalg.eigvalsh(information)
    if eigenvalues[-1] <= 0 or eigenvalues[0] <= CONDITION_LIMIT * eigenvalues[-1]:
        return False
    rotation = np.linalg.inv(information)[:3, :3]
    return bool(np.sqrt(np.linalg.eigvalsh(rotation)[-1]) <= INIT_MAX_ROTATION_SIGMA)


@dataclass(frozen=True)
class _Fit:
    """A prefix's maximum-likelihood pose, its covariance and each reading's chi-square."""

    T_planned_actual: gtsam.Pose3
    covariance: np.ndarray
    chi_squares: np.ndarray


def _fit(active: Sequence[tuple[int, MeasurementModel]]) -> _Fit:
    """The prefix's maximum-likelihood pose and its inverse Fisher information.

    The closed form starts it; Gauss-Newton on the readings' own models finishes it,
    because the closed form is the maximum likelihood only of isotropic point pairs:
    a camera's depth is worse than its pixels, and an encoder reading at an oriented
    grid point measures the rotation too, which the point pair leaves out. The inverse
    Fisher information is the covariance of the maximum-likelihood pose, not of Horn's
    (without the refinement, paper-simulation's noisy sets start 10-100x overconfident).
    The information and chi-squares are those at the returned pose.
    """
    used = [m for _, m in active]
    T = closed_form_pose(used)
    for _ in range(INIT_GAUSS_NEWTON_STEPS):
        information, gradient = np.zeros((6, 6)), np.zeros(6)
        chi_squares = np.empty(len(used))
        for i, model in enumerate(used):
            r, J = model.whitened(T)
            information += J.T @ J
            gradient += J.T @ r
            chi_squares[i] = r @ r
        check_observable(information, used, what="the initialisation readings")
        step = -np.linalg.solve(information, gradient)
        if step @ information @ step < INIT_STEP_SIGMAS**2:
            break
        T = retract(T, step)
    covariance = covariance_from_information(information, used, what="the initialisation readings")
    return _Fit(T, covariance, chi_squares)


def _worst_outlier(
    active: Sequence[tuple[int, MeasurementModel]], fit: _Fit, probability: float | None
) -> int | None:
    """Position in ``active`` of the reading furthest beyond the gate, or None."""
    if probability is None:
        return None
    gates = {dim: chi2.ppf(probability, dim) for dim in {m.dim for _, m in active}}
    excess = fit.chi_squares / np.array([gates[m.dim] for _, m in active])
    worst = int(np.argmax(excess))
    return worst if excess[worst] > 1.0 else None


# -- argument checks ----------------------------------------------------------------


def _check_process_sigma(process_sigma: ArrayLike | None) -> np.ndarray | None:
    if process_sigma is None:
        return None
    sigma = np.asarray(process_sigma, dtype=float)
    if sigma.shape != (6,) or not np.all(np.isfinite(sigma)) or np.any(sigma < 0):
        raise UsageError(
            "process_sigma must be six non-negative sigmas",
            path="process_sigma",
            value=np.asarray(process_sigma).tolist(),
            expected="[rad, rad, rad, m, m, m], each >= 0",
        )
    return sigma


def _check_gate_probability(gate_probability: float | None) -> float | None:
    if gate_probability is not None and not 0.0 < gate_probability < 1.0:
        raise UsageError(
            "gate_probability must lie strictly between 0 and 1",
            path="gate_probability",
            value=gate_probability,
            expected="a probability in (0, 1), or None to disable the gate",
        )
    return gate_probability


def _check_init_points(init_points: InitPoints) -> int | None:
    if init_points == "auto":
        return None
    if isinstance(init_points, int) and not isinstance(init_points, bool) and init_points >= 3:
        return init_points
    raise UsageError(
        "init_points must be 'auto' or a count of point-pair readings",
        path="init_points",
        value=init_points,
        expected="'auto' or an int >= 3",
    )


def _check_covariance(P: np.ndarray, what: str) -> np.ndarray:
    P = np.asarray(P, dtype=float)
    if P.shape != (6, 6) or not np.all(np.isfinite(P)) or not np.allclose(P, P.T, atol=0.0):
        raise UsageError(
            f"{what} must be a finite symmetric 6x6 matrix",
            path=what,
            value=f"shape {P.shape}",
            expected="6x6 over [omega (rad), v (m)]",
        )
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        raise UsageError(
            f"{what} is not positive definite",
            path=what,
            value=np.linalg.eigvalsh(P).tolist(),
            expected="positive eigenvalues",
        ) from None
    return P
