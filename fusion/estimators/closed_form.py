"""Closed-form base error from point pairs: weighted Horn/Umeyama (SVD).

The paper's eq. (3) for points: ``p_planned_i = R p_actual_i + t``. Minimising
``sum w_i |p_planned_i - R p_actual_i - t|^2`` has the closed-form solution of
Horn (1987) and Umeyama (1991) through the SVD of the weighted cross-covariance.
No initial guess is needed, so this is the global initializer of the factor
graph and the EKF. Weights are ``w_i = 3 / trace(Sigma_i)`` (the isotropic part of
each pair's covariance); the reported covariance is the sandwich
``A^-1 B A^-1`` of that weighted least-squares problem, exact to first order.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import gtsam
import numpy as np

from fusion.errors import DegenerateGrid
from fusion.estimators.base import (
    Estimate,
    check_observable,
    residual_statistics,
    sensors_of,
)
from fusion.geometry import skew_rows
from fusion.sensors.base import MeasurementModel, PointPair, derived

#: Singular-value ratio of the centred points below which a grid counts as collinear.
COLLINEAR_RATIO = 1e-6


def point_pairs(
    models: Sequence[MeasurementModel],
) -> tuple[list[MeasurementModel], list[PointPair]]:
    """The readings that are point pairs, and their pairs."""
    used, pairs = [], []
    for model in models:
        pair = model.point_pair()
        if pair is not None:
            used.append(model)
            pairs.append(pair)
    return used, pairs


def horn(
    p_planned: np.ndarray,
    p_actual: np.ndarray,
    weights: np.ndarray,
    models: Sequence[MeasurementModel] = (),
) -> gtsam.Pose3:
    """Weighted rigid fit ``p_planned ~ T p_actual`` (Umeyama 1991, without scale).

    ``models`` (the readings behind the points) only name the points in errors.

    Raises:
        DegenerateGrid: fewer than 3 points, or the points are collinear.
    """
    if len(p_actual) < 3:
        raise DegenerateGrid(
            f"{len(p_actual)} usable points, at least 3 are needed",
            value=_labels(models),
            expected=">= 3 non-collinear calibration points",
        )
    return horn_from_moments(*weighted_moments(p_planned, p_actual, weights), models)


def weighted_moments(
    p_planned: np.ndarray, p_actual: np.ndarray, weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The weighted means of the planned and actual points [m] and their cross-covariance
    ``H = sum w (p_actual - mean_actual)(p_planned - mean_planned)^T`` [m^2], w normalised:
    all Horn's fit needs of the points."""
    w = weights / np.sum(weights)
    mean_planned = w @ p_planned
    mean_actual = w @ p_actual
    H = (p_actual - mean_actual).T @ (w[:, None] * (p_planned - mean_planned))
    return mean_planned, mean_actual, H


def horn_from_moments(
    mean_planned: np.ndarray,
    mean_actual: np.ndarray,
    H: np.ndarray,
    models: Sequence[MeasurementModel] = (),
) -> gtsam.Pose3:
    """Horn's fit from the points' :func:`weighted_moments` (the SVD of ``H``)."""
    U, singular, Vt = np.linalg.svd(H)
    # Collinear points give a rank-1 cross-covariance: its second singular value vanishes.
    if singular[0] <= 0 or singular[1] <= COLLINEAR_RATIO * singular[0]:
        raise DegenerateGrid(
            f"the calibration points are collinear (cross-covariance singular values "
            f"{np.array2string(singular, precision=3)} m^2)",
            value=_labels(models),
            expected="points spanning a plane or a volume",
        )
    R = Vt.T @ U.T
    if np.linalg.det(R) < 0:  # a reflection: flip the weakest axis (Umeyama's D)
        R = Vt.T @ np.diag([1.0, 1.0, -1.0]) @ U.T
    return gtsam.Pose3(gtsam.Rot3(R), mean_planned - R @ mean_actual)


def _labels(models: Sequence[MeasurementModel]) -> list[str]:
    return list(dict.fromkeys(m.label() for m in models))[:8]


def closed_form_pose(models: Sequence[MeasurementModel]) -> gtsam.Pose3:
    """Only the pose of :func:`closed_form`: the initializer of the graph and the EKF."""
    used, p_planned, p_actual, _, weights = _stacked(models)
    if len(used) < 3:
        return horn(p_planned, p_actual, weights, used)  # which says why it cannot
    moments = derived(
        models, "closed-form:moments", lambda: weighted_moments(p_planned, p_actual, weights)
    )
    return horn_from_moments(*moments, used)


def _stacked(models: Sequence[MeasurementModel]):
    """The point pairs stacked with their weights ``3 / trace(Sigma)``, once per readings."""

    def stack():
        used, pairs = point_pairs(models)
        p_planned, p_actual, covariances = stack_pairs(pairs)
        weights = 3.0 / np.trace(covariances, axis1=1, axis2=2)
        return used, p_planned, p_actual, covariances, weights

    return derived(models, "closed-form:pairs", stack)


def closed_form(models: Sequence[MeasurementModel]) -> Estimate:
    """The weighted Horn/Umeyama estimate from every reading that is a point pair."""
    start = time.perf_counter()
    used, p_planned, p_actual, covariances, weights = _stacked(models)
    T = horn(p_planned, p_actual, weights, used)
    covariance = sandwich_covariance(T, p_actual, covariances, weights, used)
    return Estimate(
        estimator="closed-form",
        T_planned_actual=T,
        covariance=covariance,
        converged=True,
        iterations=1,
        history=(T,),
        residuals=residual_statistics(used, T),
        elapsed_s=time.perf_counter() - start,
        sensors=sensors_of(used),
    )


def stack_pairs(pairs: Sequence[PointPair]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(p_planned (N,3), p_actual (N,3), covariance_actual (N,3,3))`` of the pairs."""
    if not pairs:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3))
    return (  # concatenate: np.array inspects each small array, this copies them
        np.concatenate([p.p_planned for p in pairs]).reshape(-1, 3),
        np.concatenate([p.p_actual for p in pairs]).reshape(-1, 3),
        np.concatenate([p.covariance_actual for p in pairs]).reshape(-1, 3, 3),
    )


def sandwich_covariance(
    T: gtsam.Pose3,
    p_actual: np.ndarray,
    covariances_actual: np.ndarray,
    weights: np.ndarray,
    models: Sequence[MeasurementModel],
) -> np.ndarray:
    """Covariance ``A^-1 B A^-1`` of a weighted point fit, over ``[omega, v]``.

    ``A = sum w J^T J`` and ``B = sum w^2 J^T Sigma J`` with the pose Jacobian of a pair in
    the planned frame, ``d (T Exp(xi) p_actual) / d xi = [-R [p]x, R]``; the rotation drops
    out (``J^T R Sigma R^T J`` = the same in the actual frame), so it is built there.
    """
    n = len(p_actual)
    J = np.zeros((n, 3, 6))
    J[:, :, :3] = -skew_rows(p_actual)
    J[:, :, 3:] = np.eye(3)
    J_flat = J.reshape(3 * n, 6)
    w_rows = np.repeat(weights, 3)[:, None]
    A = (w_rows * J_flat).T @ J_flat
    Sigma_J = np.matmul(covariances_actual, J).reshape(3 * n, 6)
    B = (w_rows**2 * J_flat).T @ Sigma_J
    check_observable(A, models, what="the point pairs")
    A_inv = np.linalg.inv(A)
    covariance = A_inv @ B @ A_inv
    return 0.5 * (covariance + covariance.T)
