"""The measurement-model interface every estimator consumes.

A model describes one recorded reading. Given the base error ``T_planned_actual``
it gives the residual (predicted minus measured, in the sensor's own unit), its
Jacobian with respect to the pose tangent ``xi = [omega, v]`` under a right
perturbation ``T * Exp(xi)`` (GTSAM's Pose3 convention) and the residual's
covariance. Whitening is done once, here, for every model.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import gtsam
import numpy as np


@dataclass(frozen=True)
class PointPair:
    """One point known in both frames, for point-based estimators (paper eq. 3).

    ``p_planned`` [m] in the planned frame, ``p_actual`` [m] in the actual frame, and the
    3x3 covariance [m^2] of ``p_actual`` (the planned point's survey variance folded in).
    """

    p_planned: np.ndarray
    p_actual: np.ndarray
    covariance_actual: np.ndarray


class MeasurementModel(ABC):
    """One reading of one sensor instance.

    Attributes:
        sensor: the sensor instance's name in the set (``"camera"``, ``"encoders"``...).
        index: the reading's 0-based index in the set's ``measurements``.
        unit: the residual's unit, for reports (``"m"``, ``"px"``...).
    """

    sensor: str
    index: int
    unit: str

    @property
    @abstractmethod
    def dim(self) -> int:
        """Number of residual components."""

    @abstractmethod
    def residual(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """Predicted minus measured, shape (dim,)."""

    @abstractmethod
    def jacobian(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """d residual / d xi, shape (dim, 6), xi = [omega, v], right perturbation."""

    @abstractmethod
    def covariance(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """Covariance of the residual at the truth, shape (dim, dim)."""

    def residual_and_jacobian(self, T_planned_actual: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray]:
        """Both at once (a model may share the work between them)."""
        return self.residual(T_planned_actual), self.jacobian(T_planned_actual)

    def unit_residual(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """The residual components in the sensor's own unit (``unit``), for statistics."""
        return self.residual(T_planned_actual)

    def label(self) -> str:
        """What this reading is about, for messages (a grid id, a reflector)."""
        return f"measurements[{self.index}]"

    def point_pair(self) -> PointPair | None:
        """The reading as a point known in both frames, or None if it is not one.

        Computed once: a reading does not change, and point-based estimators ask often.
        """
        if not hasattr(self, "_point_pair_cache"):
            self._point_pair_cache = self._compute_point_pair()
        return self._point_pair_cache

    def _compute_point_pair(self) -> PointPair | None:
        return None

    def whitening(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """``L^-1`` with ``covariance = L L^T``: whitened residual = ``L^-1 r``."""
        L = np.linalg.cholesky(self.covariance(T_planned_actual))
        return np.linalg.inv(L)

    def whitened(self, T_planned_actual: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray]:
        """Whitened residual (dim,) and Jacobian (dim, 6) at ``T_planned_actual``."""
        W = self.whitening(T_planned_actual)
        return W @ self.residual(T_planned_actual), W @ self.jacobian(T_planned_actual)

    def fisher_information(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """``J^T Sigma^-1 J`` (6x6), this reading's share of the Fisher information."""
        _, Jw = self.whitened(T_planned_actual)
        return Jw.T @ Jw
