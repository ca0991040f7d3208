"""The estimators by name: what each is, which options and sensors it takes.

One table (:data:`ESTIMATORS`) that ``fusion calibrate``, ``fusion compare``, the demo,
the Monte Carlo campaigns and the CLI's choices all read, so adding an estimator is one
entry here. Each :class:`EstimatorEntry` holds the function (models in, an
:class:`~fusion.estimators.base.Estimate` out), its one-line description, the options
the command line exposes (the graph's robust loss) and the sensor types it consumes
(None: every one).

An :class:`EstimatorSpec` is an estimator name with, for the graph, a robust loss
written after a colon (``graph:gnc``). A :class:`SensorSubset` is a set of sensor
instance names or types, or ``all``. The velocity-space calibration (paper §5.2)
consumes encoder readings only, so it applies only to subsets of encoders
(:meth:`EstimatorSpec.unavailable_on`).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

from fusion.errors import UsageError
from fusion.format.records import CalibrationSet
from fusion.format.sensor_types import SENSOR_TYPES

if TYPE_CHECKING:
    from fusion.estimators.base import Estimate
    from fusion.sensors.base import MeasurementModel

#: The graph's robust losses: none (Gaussian), Huber, Cauchy, GNC with truncated least
#: squares (:func:`fusion.estimators.graph.graph`).
ROBUST_LOSSES = ("none", "huber", "cauchy", "gnc")
#: What an estimator may estimate: the base always; ``target``, each tool tracker's target
#: on the tool; ``joint-offsets``, the encoders' zero offsets (the graph only,
#: :mod:`fusion.estimators.joint`).
UNKNOWNS = ("base", "target", "joint-offsets", "joint-origins", "sensors")
#: What the joint graph does with directions the readings do not determine
#: (``--unobservable``; :func:`fusion.estimators.joint.joint_graph`).
UNOBSERVABLE_POLICIES = ("prior", "fix", "error")

#: The keyword of the subset of every sensor in a set.
ALL = "all"


@dataclass(frozen=True)
class EstimatorEntry:
    """One estimator of the registry.

    Attributes:
        name: how commands, tables and result files name it.
        function: ``"module:function"`` of ``function(models, **options) -> Estimate``,
            imported on first use (the command line's help needs no estimator loaded).
        summary: one line for help texts.
        robust: whether it takes the graph's robust losses (``robust=``).
        sensor_types: the sensor types it consumes, or None for every type.
        iterative: whether it iterates (has a convergence history, paper Fig. 4).
        beyond_base: whether it estimates unknowns beyond the base and noise the set does
            not state (the graph); the others take the set's values and sigmas as known.
        weighted: whether its estimate minimises the readings' whitened residuals (weighted
            least squares: maximum likelihood, or its sequential form), so that the
            residuals' chi-square tests the model; the paper's Newton baseline and the
            velocity-space calibration do not weigh the readings by their noise.
    """

    name: str
    function: str
    summary: str
    robust: bool = False
    sensor_types: tuple[str, ...] | None = None
    iterative: bool = True
    beyond_base: bool = False
    weighted: bool = True

    @property
    def run(self) -> Callable[..., Estimate]:
        """The estimator function: ``run(models, **options) -> Estimate``."""
        module, _, name = self.function.partition(":")
        return getattr(importlib.import_module(module), name)


#: Every estimator, in the order reports list them.
ESTIMATORS: dict[str, EstimatorEntry] = {
    entry.name: entry
    for entry in (
        EstimatorEntry(
            "newton",
            "fusion.estimators.newton:newton",
            "the paper's Newton baseline (§3.1, eq. 4-6)",
            weighted=False,
        ),
        EstimatorEntry(
            "closed-form",
            "fusion.estimators.closed_form:closed_form",
            "weighted Horn/Umeyama on point pairs (the others' initializer)",
            iterative=False,
        ),
        EstimatorEntry(
            "graph",
            "fusion.estimators.graph:graph",
            "GTSAM factor graph, maximum likelihood (default)",
            robust=True,
            beyond_base=True,
        ),
        EstimatorEntry(
            "ekf", "fusion.estimators.ekf:ekf", "error-state EKF on Pose3, one update per reading"
        ),
        EstimatorEntry(
            "velocity-space",
            "fusion.estimators.velocity_space:velocity_space",
            "the paper's §5.2 calibration in the velocity space (encoders only)",
            sensor_types=("encoders",),
            weighted=False,
        ),
    )
}

#: The estimator and robust-loss choices of the command line (help, validation, completion).
EstimatorName = StrEnum("EstimatorName", {name: name for name in ESTIMATORS})
RobustLoss = StrEnum("RobustLoss", {name: name for name in ROBUST_LOSSES})


def estimator(name: str, *, option: str = "--estimator") -> EstimatorEntry:
    """The registry entry of ``name``.

    Raises:
        UsageError: no estimator has that name (the message lists them).
    """
    if name not in ESTIMATORS:
        raise UsageError(
            "unknown estimator", path=option, value=name, expected=f"one of {tuple(ESTIMATORS)}"
        )
    return ESTIMATORS[name]


def help_text() -> str:
    """The estimators with their one-line summaries, for ``--help``."""
    return "; ".join(f"{entry.name}: {entry.summary}" for entry in ESTIMATORS.values())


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
    def entry(self) -> EstimatorEntry:
        """The estimator's registry entry."""
        return ESTIMATORS[self.name]

    @property
    def iterative(self) -> bool:
        """Whether the estimator iterates (has a convergence history, paper Fig. 4)."""
        return self.entry.iterative

    def unavailable_on(self, subset: SensorSubset, cs: CalibrationSet) -> str | None:
        """Why this estimator cannot run on ``subset`` of ``cs``, or None when it can.

        An estimator restricted to some sensor types (the velocity-space calibration:
        encoders) does not apply to a subset holding other sensors: it would drop them
        silently, and its Monte Carlo efficiency would be measured against a bound that
        counts readings it never used.
        """
        allowed = self.entry.sensor_types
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
        entry = estimator(name, option=option)
        if robust not in ROBUST_LOSSES:
            raise UsageError(
                "unknown robust loss",
                path=option,
                value=text,
                expected=f"graph:LOSS with LOSS one of {ROBUST_LOSSES[1:]}",
            )
        check_robust(
            entry,
            robust,
            option=option,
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


def check_robust(
    entry: EstimatorEntry,
    robust: str,
    *,
    option: str = "--robust",
    value: str | None = None,
    expected: str = "none, or --estimator graph",
) -> None:
    """Refuse a robust loss for an estimator that takes none.

    Raises:
        UsageError: ``robust`` is not ``none`` and ``entry`` has no robust losses.
    """
    if robust != "none" and not entry.robust:
        raise UsageError(
            "robust losses are options of the graph estimator",
            path=option,
            value=robust if value is None else value,
            expected=expected,
        )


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


def check_unknowns(unknowns: Sequence[str], *, option: str = "--unknowns") -> tuple[str, ...]:
    """The unknowns as given, checked: known kinds, ``base`` among them.

    Raises:
        UsageError: an unknown kind, or no base.
    """
    wrong = [u for u in unknowns if u not in UNKNOWNS]
    if wrong or "base" not in unknowns:
        raise UsageError(
            "unknowns that cannot be estimated",
            path=option,
            value=",".join(unknowns),
            expected=f"a comma-separated list of {UNKNOWNS}, with base",
        )
    return tuple(dict.fromkeys(unknowns))


@dataclass(frozen=True)
class EstimateOptions:
    """What an estimate estimates beyond the estimator's own settings, checked once when
    made: every estimator, campaign, cross-validation and command takes this one record.

    Attributes:
        unknowns: ``base`` and the unknowns beyond it (:data:`UNKNOWNS`), each once, in
            the order given.
        unobservable: what the joint graph does with directions the readings leave open
            (:data:`UNOBSERVABLE_POLICIES`).

    Raises:
        UsageError: an unknown kind, no base, or an unknown policy (naming the option).
    """

    unknowns: tuple[str, ...] = ("base",)
    unobservable: str = "prior"

    def __post_init__(self) -> None:
        object.__setattr__(self, "unknowns", check_unknowns(tuple(self.unknowns)))
        if self.unobservable not in UNOBSERVABLE_POLICIES:
            raise UsageError(
                "unknown policy",
                path="--unobservable",
                value=self.unobservable,
                expected=f"one of {UNOBSERVABLE_POLICIES}",
            )

    @property
    def beyond_base(self) -> tuple[str, ...]:
        """The unknowns besides the base."""
        return tuple(u for u in self.unknowns if u != "base")


#: The options of an estimate of the base alone (the default everywhere).
BASE_ONLY = EstimateOptions()


def run_estimator(
    models: Sequence[MeasurementModel],
    spec: EstimatorSpec,
    options: EstimateOptions = BASE_ONLY,
) -> Estimate:
    """Run one estimator with its defaults (as ``fusion calibrate``) on the models.

    Raises:
        UsageError: unknowns beyond the base, or readings whose noise the set does not
            state, for an estimator that takes both as known (the message names graph).
    """
    entry = spec.entry
    if not entry.beyond_base:
        beyond = options.beyond_base
        unstated = sorted({m.sensor for m in models if not m.noise_stated})
        if beyond or unstated:
            raise UsageError(
                f"{entry.name} estimates the base alone, with every sensor's noise known",
                path="--unknowns" if beyond else "--estimator",
                value=",".join(beyond) if beyond else f"{entry.name} (no sigmas: {unstated})",
                expected="--estimator graph, which estimates them",
            )
    keywords: dict[str, object] = {"robust": spec.robust} if entry.robust else {}
    if entry.beyond_base:
        keywords |= {"unknowns": options.unknowns, "unobservable": options.unobservable}
    return entry.run(models, **keywords)
