"""The sensors' noise draws, shared by the simulator and the Monte Carlo campaigns.

Each draw is the noise model of one sensor type, written once: the synthetic sets of
:mod:`fusion.evaluation.synthesis` are drawn with it, and a model's
:meth:`~fusion.sensors.base.MeasurementModel.redraw` re-draws a campaign's readings with
it. The order of the draws is part of the contract (a seed gives the same set).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion.robot import Robot


@dataclass(frozen=True)
class Outliers:
    """Gross errors: a ``fraction`` of encoder readings has one joint off by 0.05..0.15 rad,
    and the same fraction of camera readings a pixel off by 30..60 px."""

    fraction: float = 0.0
    joint_offset: tuple[float, float] = (0.05, 0.15)
    pixel_offset: tuple[float, float] = (30.0, 60.0)


#: An outlier goes on a joint that moves the tip at least this much [m/rad]: one on a joint
#: whose axis passes through the tip (the tool roll) changes nothing a grid point shows.
OUTLIER_MIN_LEVER = 0.02


def survey_noise(sigma: float, rng: np.random.Generator, *, scale: float = 1.0) -> np.ndarray:
    """A grid point's survey error [m] (3,): ``N(0, sigma)`` per axis."""
    return scale * sigma * rng.normal(size=3)


def encoder_noise(
    q_true: np.ndarray,
    sigmas: np.ndarray,
    rng: np.random.Generator,
    *,
    outliers: Outliers,
    robot: Robot | None,
    scale: float = 1.0,
) -> tuple[np.ndarray, bool]:
    """Encoder readings [rad] at ``q_true``, and whether one joint got a gross error.

    Draws ``N(0, sigma_j)`` per joint, then a uniform for the outlier decision and, for an
    outlier, the joint (among those that move the tip by at least OUTLIER_MIN_LEVER), the
    sign and the offset in ``outliers.joint_offset`` [rad]. ``robot`` is needed for an
    outlier only; given, the readings stay where an encoder can read (:func:`readable`):
    an outlier that would leave its joint's limits goes the other way.
    """
    q = q_true + scale * np.asarray(sigmas) * rng.normal(size=len(q_true))
    gross = bool(rng.uniform() < outliers.fraction)
    if gross:
        levers = np.linalg.norm(robot.position_jacobian(q_true), axis=0)
        candidates = np.flatnonzero(levers >= OUTLIER_MIN_LEVER)
        joint = candidates[rng.integers(len(candidates))]
        offset = rng.choice([-1.0, 1.0]) * rng.uniform(*outliers.joint_offset)
        lower, upper, tolerance, _ = robot.reading_limits
        low, high = lower[joint] - tolerance[joint], upper[joint] + tolerance[joint]
        if not low <= q[joint] + offset <= high:
            offset = -offset
        q[joint] += offset
    return readable(q, robot), gross


def readable(q: np.ndarray, robot: Robot | None) -> np.ndarray:
    """Simulated encoder readings held to what the set format admits: each joint within
    its limits to the tolerance (:attr:`~fusion.robot.Robot.reading_limits`); an encoder at
    its stop reads the stop. Unchanged without a robot, and wherever already within."""
    if robot is None:
        return q
    lower, upper, tolerance, _ = robot.reading_limits
    return np.clip(q, lower - tolerance, upper + tolerance)


def camera_noise(
    pixel: np.ndarray,
    area: float,
    sigma_pixel: float,
    sigma_area: float,
    rng: np.random.Generator,
    *,
    outliers: Outliers,
    scale: float = 1.0,
) -> tuple[np.ndarray, float, bool]:
    """A camera reading's pixel [px] and area [px^2] with noise, and whether it is gross.

    Draws ``N(0, sigma_pixel)`` for u and v, ``N(0, sigma_area)`` for the area, a uniform for
    the outlier decision and, for an outlier, a direction and an offset in
    ``outliers.pixel_offset`` [px].
    """
    pixel = np.asarray(pixel, float) + scale * sigma_pixel * rng.normal(size=2)
    area = area + scale * sigma_area * rng.normal()
    gross = bool(rng.uniform() < outliers.fraction)
    if gross:
        direction = rng.uniform(0, 2 * np.pi)
        pixel = pixel + rng.uniform(*outliers.pixel_offset) * np.array(
            [np.cos(direction), np.sin(direction)]
        )
    return pixel, float(area), gross


def laser_noise(sigma: float, rng: np.random.Generator, *, scale: float = 1.0) -> np.ndarray:
    """A laser reading's error [m] (3,): ``N(0, sigma)`` per axis."""
    return scale * sigma * rng.normal(size=3)
