"""What noise each sensor kind can plausibly have, and the noise a set's sensors state.

A noise far outside its kind's range is no property of the sensor but a sign that
something else is wrong: the robot model, the units, readings taken while the arm moved,
the tip frame. The ranges are wide on purpose (from the best instrument of the kind to a
poor one), so that only such mistakes leave them:

=============  ==================  ===================  =================================
sensor type    quantity            range                from .. to
=============  ==================  ===================  =================================
encoders       ``sigma`` [rad]     1e-7 .. 1e-2         a 24-bit encoder .. 0.6 deg play
camera         ``sigma_pixel``     0.005 .. 5 px        a sub-pixel board corner .. blur
laser          ``sigma`` [m]       1e-6 .. 2e-3         a laser tracker .. a total station
point-tracker  ``sigma`` [m]       1e-6 .. 5e-3         a laser tracker .. a depth camera
pose-tracker   ``sigma_position``  1e-6 .. 1e-2 m       motion capture .. a depth camera
pose-tracker   ``sigma_rotation``  1e-5 .. 5e-2 rad     motion capture .. a small board
=============  ==================  ===================  =================================

A user who knows better states the expected noise: in the set, a sensor's
``expected_noise`` (format version 2: ``{"sigma": v}`` or ``{"sigma": [low, high]}``,
:attr:`~fusion.format.records.CalibrationSet.expected_noise`), or on the command line
``fusion calibrate --expected-noise SENSOR=VALUE`` (or ``SENSOR.QUANTITY=VALUE``,
``=LOW:HIGH``), which overrides the set's. A value ``v`` means the range
``v / EXPECTED_FACTOR .. v * EXPECTED_FACTOR``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from fusion.errors import UsageError
from fusion.format.records import (
    EXPECTED_FACTOR,
    ExpectedNoise,
    SensorSpec,
    expected_range,
)

#: Per sensor type, per noise quantity: (low, high, unit).
PLAUSIBLE_NOISE: dict[str, dict[str, tuple[float, float, str]]] = {
    "encoders": {"sigma": (1e-7, 1e-2, "rad")},
    "camera": {"sigma_pixel": (5e-3, 5.0, "px")},
    "laser": {"sigma": (1e-6, 2e-3, "m")},
    "point-tracker": {"sigma": (1e-6, 5e-3, "m")},
    "pose-tracker": {
        "sigma_position": (1e-6, 1e-2, "m"),
        "sigma_rotation": (1e-5, 5e-2, "rad"),
    },
}
# EXPECTED_FACTOR (``S=v`` admits ``v / 3 .. 3 v``) is the format layer's, which a set's
# expected_noise needs too; it is re-exported here.
__all__ = [
    "EXPECTED_FACTOR",
    "FROM_COMMAND_LINE",
    "FROM_SET",
    "PLAUSIBLE_NOISE",
    "NoiseRange",
    "check_expected_noise",
    "parse_expected_noise",
    "plausible_range",
    "stated_noise",
]
#: Where a range comes from, as the verdict's reasons say it.
FROM_COMMAND_LINE = "the range --expected-noise gives"
FROM_SET = "the set's expected_noise"


@dataclass(frozen=True)
class NoiseRange:
    """The plausible range of one noise quantity [its unit], and where it comes from."""

    low: float
    high: float
    unit: str
    source: str  # which range: the sensor type's or the user's

    def admits(self, value: float) -> bool:
        return self.low <= value <= self.high


def stated_noise(spec: SensorSpec) -> dict[str, float]:
    """The noise quantities a sensor's spec states (:data:`PLAUSIBLE_NOISE`'s names); an
    encoder's per-joint sigmas by their largest."""
    found = {}
    for quantity in PLAUSIBLE_NOISE.get(spec.type, {}):
        value = getattr(spec, quantity, None)
        if value is not None:
            found[quantity] = float(np.max(np.atleast_1d(value)))
    return found


def plausible_range(
    sensor: str,
    sensor_type: str,
    quantity: str,
    expected: Mapping[str, tuple[float, float]] | None = None,
    *,
    in_set: Mapping[str, ExpectedNoise] | None = None,
) -> NoiseRange | None:
    """The range a noise quantity of ``sensor`` should lie in; None when its type has none.

    First the command line's (``expected``, :func:`parse_expected_noise`'s ranges keyed
    ``SENSOR.QUANTITY``, or ``SENSOR`` for each of its quantities), then the set's
    (``in_set``, :attr:`~fusion.format.records.CalibrationSet.expected_noise`, keyed
    ``SENSOR.QUANTITY``, a value as written), then its type's (:data:`PLAUSIBLE_NOISE`).
    """
    default = PLAUSIBLE_NOISE.get(sensor_type, {}).get(quantity)
    if default is None:
        return None
    for key in (f"{sensor}.{quantity}", sensor):
        if expected and key in expected:
            low, high = expected[key]
            return NoiseRange(low, high, default[2], FROM_COMMAND_LINE)
    key = f"{sensor}.{quantity}"
    if in_set and key in in_set:
        return NoiseRange(*expected_range(in_set[key]), default[2], FROM_SET)
    return NoiseRange(*default, source=f"a {sensor_type}'s plausible range")


def parse_expected_noise(items: list[str] | tuple[str, ...]) -> dict[str, tuple[float, float]]:
    """``["tracker=5e-5", "board.sigma_rotation=1e-3:5e-3"]`` to ranges by key.

    Raises:
        UsageError: an item that is not ``SENSOR[.QUANTITY]=VALUE`` or ``=LOW:HIGH``
            with positive numbers.
    """
    ranges = {}
    for item in items:
        key, _, text = item.partition("=")
        try:
            bounds = [float(v) for v in text.split(":")]
        except ValueError:
            bounds = []
        valid = len(bounds) in (1, 2) and all(np.isfinite(b) and b > 0 for b in bounds)
        if not key or not valid or (len(bounds) == 2 and bounds[0] > bounds[1]):
            raise UsageError(
                "not an expected noise",
                path="--expected-noise",
                value=item,
                expected="SENSOR=VALUE, SENSOR.QUANTITY=VALUE or SENSOR=LOW:HIGH "
                "(positive numbers in SI units: m, rad, px)",
            )
        ranges[key] = expected_range(bounds[0] if len(bounds) == 1 else (bounds[0], bounds[1]))
    return ranges


def check_expected_noise(
    expected: Mapping[str, tuple[float, float]], sensors: Sequence[Mapping[str, SensorSpec]]
) -> None:
    """Every ``--expected-noise`` key names a sensor (and quantity) of some set.

    Raises:
        UsageError: a key no set's sensor has (a typo would silently check nothing).
    """
    for key in expected:
        name, _, quantity = key.partition(".")
        types = {specs[name].type for specs in sensors if name in specs}
        known = {q for t in types for q in PLAUSIBLE_NOISE.get(t, {})}
        if not types or (quantity and quantity not in known):
            choices = sorted(
                {n for specs in sensors for n in specs}
                | {f"{n}.{q}" for specs in sensors for n, spec in specs.items()
                   for q in PLAUSIBLE_NOISE.get(spec.type, {})}
            )  # fmt: skip
            raise UsageError(
                "no such sensor or noise quantity",
                path="--expected-noise",
                value=key,
                expected=f"one of {choices}",
            )
