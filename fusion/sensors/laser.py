"""A laser tracker fixed in the world, measuring reflectors fixed on the robot base.

The tracker stands at ``T_planned_laser``; a reflector sits at ``reflector`` in the
actual (base) frame and is measured at ``position`` in the laser's own frame:

    r = T_planned_laser^-1 T_planned_actual reflector - position      [m]

(the "laser trackers" of the paper's multi-sensor fusion, end of §3.2). Where the
tracker stands is an unknown of its own, ``registration:<sensor>``
(``--unknowns sensors``): under ``T_planned_laser Exp(eta)`` the prediction ``y`` moves by
``Exp(-eta) y ~ y + [y]x omega - v``, so ``d r / d eta = [[y]x, -I]``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import gtsam
import numpy as np

from fusion.geometry import skew
from fusion.sensors.base import (
    MeasurementModel,
    PointPair,
    Unknown,
    point_pair_residuals,
)
from fusion.sensors.noise import laser_noise
from fusion.sensors.priors import registration_unknown


class LaserMeasurement(MeasurementModel):
    """One reflector measured by the laser tracker.

    Args:
        T_planned_laser: the tracker's pose in the planned (world) frame.
        reflector_actual: the reflector [m] in the actual base frame.
        position_laser: where the tracker measured it [m], in the laser frame.
        sigma: 1-sigma per axis [m].
        registration: the unknown ``registration:<sensor>`` (default: ``T_planned_laser``
            with the documented default prior).
    """

    unit = "m"

    def __init__(
        self,
        T_planned_laser: gtsam.Pose3,
        reflector_actual: Sequence[float],
        position_laser: Sequence[float],
        sigma: float,
        *,
        sensor: str = "laser",
        index: int = -1,
        registration: Unknown | None = None,
    ) -> None:
        self.sensor = sensor
        self.unknowns = (registration or registration_unknown(sensor, T_planned_laser),)
        self.index = index
        self.T_planned_laser = T_planned_laser
        self.reflector_actual = np.asarray(reflector_actual, dtype=float)
        self.position_laser = np.asarray(position_laser, dtype=float)
        self.sigma = float(sigma)

    point_factor = True

    @classmethod
    def from_reading(cls, reading, index: int, prepared) -> LaserMeasurement:
        """A reflector reading, the laser's registration its unknown."""
        spec = prepared.cs.sensors[reading.sensor]
        return cls(
            spec.T_planned_laser.pose3(),
            reading.reflector,
            reading.position,
            spec.sigma,
            sensor=reading.sensor,
            index=index,
            registration=prepared.registration(reading.sensor),
        )

    def noise_free(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]):
        """The reflector as the laser sees it, at its registration in ``values``."""
        seen = self.at(values).predict(T_planned_actual)
        return replace(self.reading, position=tuple(float(c) for c in seen))

    def redraw(self, rng: np.random.Generator, outliers) -> tuple[Any, bool]:
        """``N(0, sigma)`` per axis (:func:`~fusion.sensors.noise.laser_noise`); no gross
        errors (the simulated outliers are the encoders' and the camera's)."""
        position = np.asarray(self.reading.position) + laser_noise(self.sigma, rng)
        return replace(self.reading, position=tuple(float(c) for c in position)), False

    @property
    def dim(self) -> int:
        return 3

    def predict(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """Where the tracker would see the reflector [m, laser frame]."""
        p_planned = T_planned_actual.transformFrom(self.reflector_actual)
        return self.T_planned_laser.transformTo(p_planned)

    def residual(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        return self.predict(T_planned_actual) - self.position_laser

    def residual_and_jacobians(
        self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        name = self.unknowns[0].name
        if name not in values:
            return *self.residual_and_jacobian(T_planned_actual), {}
        at = self.at(values)
        r, J_base = at.residual_and_jacobian(T_planned_actual)
        y = r + self.position_laser
        return r, J_base, {name: np.hstack([skew(y), -np.eye(3)])}

    def at(self, values: Mapping[str, Any]) -> LaserMeasurement:
        if self.unknowns[0].name not in values:
            return self
        moved = self._copy_at(values)
        moved.T_planned_laser = moved.unknowns[0].nominal
        return moved

    def jacobian(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        # T Exp(xi) p = T p + R (omega x p + v), then rotated into the laser frame.
        R_laser_actual = (
            self.T_planned_laser.rotation().inverse().compose(T_planned_actual.rotation()).matrix()
        )
        return R_laser_actual @ np.hstack([-skew(self.reflector_actual), np.eye(3)])

    def covariance(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        return self.sigma**2 * np.eye(3)

    @classmethod
    def squared_unit_residuals(
        cls, models: Sequence[MeasurementModel], T_planned_actual: gtsam.Pose3
    ) -> np.ndarray:
        # The residual is the point pair's rotated into the laser frame: the same length,
        # so each reading's squared norm is shared evenly by its three components.
        squared_norms = np.sum(np.square(point_pair_residuals(models, T_planned_actual)), axis=1)
        return np.repeat(squared_norms / 3, 3)

    def label(self) -> str:
        return f"reflector {[round(float(c), 4) for c in self.reflector_actual]}"

    def _compute_point_pair(self) -> PointPair:
        p_planned = self.T_planned_laser.transformFrom(self.position_laser)
        return PointPair(p_planned, self.reflector_actual, self.sigma**2 * np.eye(3))
