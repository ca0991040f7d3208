"""What a comparison runs: estimator specs, sensor subsets, and running one on models.

An :class:`EstimatorSpec` is an estimator name (``newton``, ``closed-form``, ``graph``,
``ekf``, ``velocity-space``) with, for the graph, a robust loss written after a colon
(``graph:gnc``). A :class:`SensorSubset` is a set of sensor instance names or types, or
``all``. The velocity-space calibration (paper §5.2) consumes encoder readings only, so
it applies only to subsets of encoders (:meth:`EstimatorSpec.unavailable_on`).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from fusion.errors import UsageError
from fusion.estimators.base import Estimate
from fusion.format.records import CalibrationSet
from fusion.sensors.base import MeasurementModel
from fusion.tools.calibrate import ESTIMATORS

ROBUST_LOSSES = ("none", "huber", "cauchy", "gnc")
SENSOR_TYPES = ("encoders", "camera", "laser")
#: Estimators that consume only the readings of these sensor types.
ONLY_TYPES = {"velocity-space": ("encoders",)}
#: The keyword of the subset of every sensor in a set.
ALL = "all"


@dataclass(frozen=True)
class EstimatorSpec:
    """An estimator and its robust loss (``none`` unless the graph's)."""

    name: str
    robust: str = "none"

    @property
    def label(self) -> str:
        """``graph``, ``graph:gnc``, ...: how tables and files name it."""
        return self.name if self.robust == "none" else f"{self.name}:{self.robust}"

    @property
    def iterative(self) -> bool:
        """Whether the estimator iterates (has a convergence history, paper Fig. 4)."""
        return self.name != "closed-form"

    def unavailable_on(self, subset: SensorSubset, cs: CalibrationSet) -> str | None:
        """Why this estimator cannot run on ``subset`` of ``cs``, or None when it can.

        An estimator restricted to some sensor types (the velocity-space calibration:
        encoders) does not apply to a subset holding other sensors: it would drop them
        silently, and its Monte Carlo efficiency would be measured against a bound that
        counts readings it never used.
        """
        allowed = ONLY_TYPES.get(self.name)
        if allowed is None:
            return None
        names = list(cs.sensors) if subset.sensors is None else subset.sensors
        types = {cs.sensors[n].type if n in cs.sensors else n for n in names}
        others = sorted(types - set(allowed))
        if not others:
            return None
        return (
            f"{self.label} uses {' and '.join(allowed)} readings only, not {', '.join(others)}: "
            f"compare it on the subset '{','.join(allowed)}'"
        )

    @classmethod
    def parse(cls, text: str, *, option: str = "--estimators") -> EstimatorSpec:
        """``NAME`` or ``graph:LOSS``.

        Raises:
            UsageError: an unknown estimator or loss, or a loss on another estimator.
        """
        name, _, robust = text.strip().partition(":")
        robust = robust or "none"
        if name not in ESTIMATORS:
            raise UsageError(
                "unknown estimator", path=option, value=text, expected=f"one of {ESTIMATORS}"
            )
        if robust not in ROBUST_LOSSES:
            raise UsageError(
                "unknown robust loss",
                path=option,
                value=text,
                expected=f"graph:LOSS with LOSS one of {ROBUST_LOSSES[1:]}",
            )
        if robust != "none" and name != "graph":
            raise UsageError(
                "robust losses are options of the graph estimator",
                path=option,
                value=text,
                expected="graph:huber, graph:cauchy or graph:gnc",
            )
        return cls(name, robust)


def parse_estimators(text: str, *, option: str = "--estimators") -> tuple[EstimatorSpec, ...]:
    """Comma-separated estimator specs, in order, without repeats.

    Raises:
        UsageError: an empty list or a bad spec.
    """
    specs = [EstimatorSpec.parse(t, option=option) for t in text.split(",") if t.strip()]
    if not specs:
        raise UsageError(
            "no estimator given", path=option, value=text, expected="e.g. newton,graph"
        )
    return tuple(dict.fromkeys(specs))


@dataclass(frozen=True)
class SensorSubset:
    """Sensor instance names or types to use together; ``sensors`` None means all."""

    sensors: tuple[str, ...] | None = None

    @property
    def label(self) -> str:
        """``all`` or the comma-joined names as given."""
        return ALL if self.sensors is None else ",".join(self.sensors)

    def missing(self, cs: CalibrationSet) -> list[str]:
        """The names of this subset that no sensor of ``cs`` has (as name or type)."""
        if self.sensors is None:
            return []
        known = set(cs.sensors) | {spec.type for spec in cs.sensors.values()}
        return [s for s in self.sensors if s not in known]

    def names(self) -> list[str] | None:
        """What :func:`fusion.sensors.build_models` takes as ``sensors``."""
        return None if self.sensors is None else list(self.sensors)


def parse_subsets(
    values: Iterable[str] | None, *, option: str = "--sensors"
) -> tuple[SensorSubset, ...]:
    """Sensor subsets from ``;``-separated groups of ``,``-separated names (``all`` = every one).

    ``["encoders;camera", "camera,laser"]`` gives three subsets. None or nothing gives the
    one subset ``all``.

    Raises:
        UsageError: an empty group.
    """
    subsets = []
    for value in values or ():
        for group in value.split(";"):
            names = tuple(dict.fromkeys(n.strip() for n in group.split(",") if n.strip()))
            if not names:
                raise UsageError(
                    "empty sensor subset",
                    path=option,
                    value=value,
                    expected="subsets like 'encoders;camera;encoders,camera,laser'",
                )
            subsets.append(SensorSubset(None if ALL in names else names))
    return tuple(dict.fromkeys(subsets)) or (SensorSubset(),)


def check_subsets(subsets: Sequence[SensorSubset], sets: Sequence[CalibrationSet]) -> None:
    """Refuse names that are no sensor type and no sensor of any of the sets (typos).

    A known type that one set lacks is not an error: that set reports it unavailable.

    Raises:
        UsageError: a name no set knows.
    """
    known = set(SENSOR_TYPES)
    for cs in sets:
        known |= set(cs.sensors)
    for subset in subsets:
        unknown = [s for s in subset.sensors or () if s not in known]
        if unknown:
            raise UsageError(
                "unknown sensor",
                path="--sensors",
                value=unknown[0],
                expected=f"a sensor type or name: one of {sorted(known)}, or 'all'",
            )


def run_estimator(models: Sequence[MeasurementModel], spec: EstimatorSpec) -> Estimate:
    """Run one estimator with its defaults (as ``fusion calibrate``) on the models."""
    if spec.name == "graph":
        from fusion.estimators.graph import graph

        return graph(models, robust=spec.robust)
    if spec.name == "closed-form":
        from fusion.estimators.closed_form import closed_form

        return closed_form(models)
    if spec.name == "newton":
        from fusion.estimators.newton import newton

        return newton(models)
    if spec.name == "velocity-space":
        from fusion.estimators.velocity_space import velocity_space

        return velocity_space(models)
    from fusion.estimators.ekf import ekf

    return ekf(models)
