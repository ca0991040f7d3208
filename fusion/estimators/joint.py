"""The factor graph with unknowns beyond the base, and sensor noise estimated from the data.

The base error ``T_planned_actual`` stays the graph's central Pose3 variable; what the
paper assumes known joins it as more variables of the same graph, each with its prior:

- ``target``: each tool tracker's target on the tool (``target:<sensor>``, a Pose3 for a
  pose tracker, a Point3 for a point tracker), prior from the set's ``target`` (or the
  weak defaults of :mod:`fusion.sensors`);
- ``joint-offsets``, ``joint-origins``: the encoders' zero offsets (a Vector) and each
  joint origin's 6-parameter correction (a Vector of 6 per joint), priors from the set's
  ``robot.joint_offsets`` / ``robot.joint_origins`` (or the defaults);
- ``sensors``: where each camera, laser and tracker stands (``registration:<sensor>``, a
  Pose3: ``T_actual_camera``, ``T_planned_laser``, ``T_planned_tracker``), prior from the
  sensor's ``registration`` (or the defaults).

Every reading is one ``CustomFactor`` over the base and the unknowns it touches, with the
residual and Jacobians of its own model (:meth:`MeasurementModel.residual_and_jacobians`).

Noise not stated (a tracker without sigmas, as real recordings often come): the sensor's
noise is estimated from the residuals by variance components — per sensor and residual
block (a pose tracker's rotation and position apart), each variance is scaled by the
whitened residual sum of squares over its share of the redundancy,
``sigma^2 <- sigma^2 * chi2_g / (n_g - u * n_g / n)`` (``u`` parameters, ``n`` residual rows),
and the graph re-solved, until the factors change by less than
:data:`VARIANCE_TOLERANCE`. The covariance is then consistent with the scatter the data
show.

The result is an :class:`~fusion.estimators.base.Estimate` whose ``unknowns`` hold each
estimated unknown with its marginal covariance, and whose ``diagnostics`` hold the noise
(stated or estimated, per sensor) and, for pose trackers, the fit: translation and
rotation of ``T_predicted^-1 T_measured`` per reading (mean, sd, max).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import gtsam
import numpy as np

from fusion.errors import DegenerateGrid, UsageError
from fusion.estimators.base import Estimate, EstimatedUnknown, residual_statistics, sensors_of
from fusion.estimators.closed_form import closed_form_pose
from fusion.estimators.graph_common import (
    BASE_KEY,
    NOISE_REEVALUATION_ANGLE,
    OUTLIER_WEIGHT,
    levenberg_marquardt_params,
    robust_noise,
)
from fusion.estimators.identifiability import (
    adequacy,
    correlations,
    identifiability,
    interval_factor,
    leverages,
    parameter_names,
)
from fusion.estimators.registry import UNOBSERVABLE_POLICIES, check_unknowns
from fusion.geometry import rotation_angle
from fusion.sensors.base import MeasurementModel, Unknown, derived

#: Variance components are re-estimated until every factor changes by less than this.
VARIANCE_TOLERANCE = 1e-4
VARIANCE_STEPS = 20
#: A noise group with less redundancy than this cannot estimate its variance.
MIN_REDUNDANCY = 1.0
#: ...and leaves a parameter's bound open only where it carries more than this share of
#: the parameter's variance (:func:`_intervals`).
NEGLIGIBLE_SHARE = 0.01
#: ``fix`` holds an unknown at its prior by shrinking the prior's sigma by this factor.
FIXED_SIGMA = 1e-9


@dataclass
class _Problem:
    """The readings, the estimated unknowns and their keys, the variance factors, and how
    the readings split into factors (fixed for a solve: asked once, not each re-solve)."""

    models: Sequence[MeasurementModel]
    unknowns: dict[str, Unknown]  # the estimated ones, by name
    keys: dict[str, int]
    scales: dict[tuple[str, int], float]  # (sensor, block) -> variance factor
    #: (sensor, block) -> redundancy of an estimated group (rows less leverage)
    redundancy: dict[tuple[str, int], float] = field(default_factory=dict)
    #: The base the readings' noise is evaluated at: an encoder's point covariance turns
    #: with the base's rotation (a tracker's does not).
    T_noise: gtsam.Pose3 = field(default_factory=gtsam.Pose3)
    #: The unknowns ``--unobservable fix`` holds at their priors.
    fixed: tuple[str, ...] = ()
    #: The robust loss, and the readings (by index) whose weight under it is below
    #: OUTLIER_WEIGHT at the last evaluation: outliers, left out of the statistics.
    robust: str = "none"
    outliers: set[int] = field(default_factory=set)

    @cached_property
    def names(self) -> list[list[str]]:
        """Per reading, the estimated unknowns it depends on."""
        return [[u.name for u in m.unknowns if u.name in self.unknowns] for m in self.models]

    @cached_property
    def others(self) -> list[tuple[MeasurementModel, list[str]]]:
        """The readings that are not trackers' (a factor each), with :attr:`names`."""
        pairs = zip(self.models, self.names, strict=True)
        return [(m, names) for m, names in pairs if m.block_graph != "joint"]

    @cached_property
    def tracker_groups(self) -> dict[tuple[str, tuple[str, ...]], list[MeasurementModel]]:
        """The trackers' readings by sensor and unknowns (one block factor each)."""
        groups: dict[tuple[str, tuple[str, ...]], list[MeasurementModel]] = {}
        for model, names in zip(self.models, self.names, strict=True):
            if model.block_graph == "joint":
                groups.setdefault((model.sensor, tuple(names)), []).append(model)
        return groups

    @cached_property
    def n_rows(self) -> int:
        return sum(m.dim for m in self.models)


def joint_graph(
    models: Sequence[MeasurementModel],
    *,
    unknowns: Sequence[str] = ("base",),
    robust: str = "none",
    unobservable: str = "prior",
    initial: gtsam.Pose3 | None = None,
    max_iterations: int = 100,
    relative_tolerance: float = 1e-10,
) -> Estimate:
    """The base and the chosen unknowns by maximum likelihood (module docstring).

    ``unobservable``: what to do with directions the readings do not determine
    (:mod:`fusion.estimators.identifiability`): ``prior`` (they are held by the unknowns'
    priors, and reported), ``fix`` (each such unknown is held at its prior value: the
    estimate then says nothing of it) or ``error`` (refused, naming them).

    Raises:
        UsageError: an unknown kind not known, ``gnc`` (not with more unknowns), an
            unknown no reading sees, or an unobservable direction under ``error``.
        DegenerateGrid: the readings leave a direction of the state undetermined.
    """
    start = time.perf_counter()
    chosen = _chosen(models, unknowns)
    if robust == "gnc":
        raise UsageError(
            "the GNC loss runs on the base alone",
            path="--robust",
            value=robust,
            expected="none, huber or cauchy with --unknowns beyond base",
        )
    problem = _Problem(
        models,
        chosen,
        {name: gtsam.symbol("u", i) for i, name in enumerate(chosen)},
        {group: 1.0 for m in models if not m.noise_stated for group in _groups(m)},
        robust=robust,
    )
    if unobservable not in UNOBSERVABLE_POLICIES:
        raise UsageError(
            "unknown policy",
            path="--unobservable",
            value=unobservable,
            expected=f"one of {UNOBSERVABLE_POLICIES}",
        )
    values = _initial_values(problem, initial)
    iterations, history, fixed = 0, [values.atPose3(BASE_KEY)], ()
    problem.T_noise = values.atPose3(BASE_KEY)
    while True:
        for _ in range(VARIANCE_STEPS):
            factor_graph = _factor_graph(problem, robust, fixed)
            values, steps, converged = _solve(
                factor_graph, values, max_iterations, relative_tolerance
            )
            iterations += steps
            history.append(values.atPose3(BASE_KEY))
            moved = _noise_moved(problem, values.atPose3(BASE_KEY))
            if not _rescale(problem, values) and not moved:
                break
        analysis = _analyse(problem, values)
        found = analysis["identifiability"]["unobservable"]
        if not found or unobservable == "prior" or fixed:
            break
        if unobservable == "error":
            raise UsageError(
                "the readings cannot determine every parameter",
                path="--unknowns",
                value=[d["explanation"] for d in found],
                expected="readings that separate them, fewer --unknowns, or "
                "--unobservable prior|fix",
            )
        fixed = problem.fixed = _to_fix(found, problem)
        if not fixed:
            break
    T = values.atPose3(BASE_KEY)
    joint_covariance = _joint_covariance(factor_graph, values, problem)
    covariances = _marginals(joint_covariance, problem)
    names = analysis["identifiability"]["parameters"]
    analysis["identifiability"]["correlations"] = correlations(joint_covariance, names)
    analysis["identifiability"]["covariance"] = joint_covariance.tolist()
    analysis["identifiability"]["held_at_prior"] = list(fixed)
    intervals = _intervals(problem, values)
    kept = _kept(models, problem.outliers)
    estimated = {
        name: EstimatedUnknown(
            name, u.kind, _value(values, problem.keys[name], u), covariances[name], u.axes, u.frame
        )
        for name, u in chosen.items()
    }
    return Estimate(
        estimator="graph",
        T_planned_actual=T,
        covariance=covariances["base"],
        converged=converged,
        iterations=iterations,
        history=tuple(history),
        residuals=_residual_statistics(kept, T, {n: e.value for n, e in estimated.items()}),
        outliers=tuple(sorted(problem.outliers)),
        elapsed_s=time.perf_counter() - start,
        sensors=sensors_of(models),
        unknowns=estimated,
        diagnostics={
            "robust": robust,
            "unknowns": ["base", *chosen],
            "noise": _noise(problem),
            "fit": pose_fit(kept, T, {n: e.value for n, e in estimated.items()}),
            "identifiability": analysis["identifiability"],
            "adequacy": analysis["adequacy"],
            "intervals": intervals,
        },
    )


def information_at(
    models: Sequence[MeasurementModel],
    unknowns: Sequence[str],
    T_planned_actual: gtsam.Pose3,
    values: dict,
) -> np.ndarray:
    """The information (Fisher information of the readings plus the priors') over
    ``[base, unknowns...]`` at the given point (``values`` by unknown name, the nominal
    where absent), in the order of the estimate's parameters: its inverse is the Bayesian
    Cramér-Rao bound there. The readings' noise is taken as stated."""
    chosen = _chosen(models, unknowns)
    problem = _Problem(models, chosen, {n: gtsam.symbol("u", i) for i, n in enumerate(chosen)}, {})
    problem.T_noise = T_planned_actual
    at = gtsam.Values()
    at.insert(BASE_KEY, T_planned_actual)
    for name, unknown in chosen.items():
        value = values.get(name, unknown.nominal)
        at.insert(problem.keys[name], value if unknown.kind == "pose" else np.asarray(value))
    return _information(_factor_graph(problem, "none"), at, problem)


def _chosen(models: Sequence[MeasurementModel], unknowns: Sequence[str]) -> dict[str, Unknown]:
    check_unknowns(unknowns)
    seen = {u.name: u for m in models for u in m.unknowns}
    chosen = {name: u for name, u in seen.items() if u.option in unknowns}
    asked = {u.option for u in chosen.values()}
    missing = [kind for kind in unknowns if kind != "base" and kind not in asked]
    if missing:
        raise UsageError(
            "no reading depends on this unknown",
            path="--unknowns",
            value=missing[0],
            expected="an unknown some sensor sees (target: a point or pose tracker's readings; "
            "sensors: a camera, laser or tracker's)",
        )
    return chosen


def _groups(model: MeasurementModel) -> list[tuple[str, int]]:
    """The noise groups of a reading: a pose tracker's rotation (0) and position (1)."""
    return [(model.sensor, 0), (model.sensor, 1)] if model.dim == 6 else [(model.sensor, 0)]


def _rows(model: MeasurementModel, block: int) -> slice:
    return slice(3 * block, 3 * block + 3) if model.dim == 6 else slice(0, model.dim)


def _covariance(problem: _Problem, model: MeasurementModel, T: gtsam.Pose3) -> np.ndarray:
    covariance = np.array(model.covariance(T), dtype=float)
    if model.noise_stated:
        return covariance
    for group in _groups(model):
        rows = _rows(model, group[1])
        covariance[rows, :] *= np.sqrt(problem.scales[group])
        covariance[:, rows] *= np.sqrt(problem.scales[group])
    return covariance


def _block_whitener(problem: _Problem, block) -> Callable[[np.ndarray], np.ndarray]:
    """``A -> W @ A`` over a block's readings (A (N, dim, k)), W each reading's whitening
    ``chol(Sigma)^-1`` under :func:`_covariance`'s variance factors.

    An unstated reading's covariance is scaled to ``D Sigma D`` (D diagonal, positive), and
    ``chol(D Sigma D) = D chol(Sigma)``: its W is the block's stated whitening with its
    columns divided by D, no factorisation per variance step. Where every W is diagonal
    (uncorrelated noise, as trackers without stated noise have) it is a row scaling: the
    same numbers, without NumPy's batched matrix product."""
    divisors = np.ones((len(block), block.dim))
    unstated = block.noise_unstated
    if unstated.any():
        scales = [problem.scales[group] for group in _groups(block.models[0])]
        divisors[unstated] = np.sqrt(np.repeat(scales, 3))
    diagonal = block.whitening_diagonal
    if diagonal is not None:
        scale = (diagonal / divisors)[:, :, None]
        return lambda A: scale * A
    W = block.whitening / divisors[:, None, :]
    return lambda A: W @ A


def _initial_values(problem: _Problem, initial: gtsam.Pose3 | None) -> gtsam.Values:
    values = gtsam.Values()
    values.insert(BASE_KEY, initial if initial is not None else _initial_base(problem.models))
    for name, unknown in problem.unknowns.items():
        values.insert(problem.keys[name], unknown.nominal)
    return values


def state_parameters(models: Sequence[MeasurementModel], unknowns: Sequence[str]) -> list[str]:
    """The names of the state's parameters, one per tangent axis, in the order of the
    joint graph's estimate and of :func:`information_at`: the base, then each unknown."""
    return _unknown_names(_chosen(models, unknowns))


def _names(problem: _Problem) -> list[str]:
    return _unknown_names(problem.unknowns)


def _unknown_names(unknowns: dict[str, Unknown]) -> list[str]:
    names = parameter_names([("base", "pose")])
    for name, unknown in unknowns.items():
        if unknown.kind == "vector":
            names += [f"{name}.{axis}" for axis in unknown.axes]
        else:
            names += parameter_names([(name, unknown.kind)])
    return names


def _whitened_groups(
    problem: _Problem, values: gtsam.Values
) -> dict[tuple[str, int], tuple[np.ndarray, np.ndarray]]:
    """Per noise group ``(sensor, block)`` (:func:`_groups`), the whitened residual rows and
    the whitened Jacobian rows over ``[base, unknowns...]`` at ``values``, under the
    current variance factors (a robust loss's weights left out)."""
    T = values.atPose3(BASE_KEY)
    at = {name: _value(values, problem.keys[name], u) for name, u in problem.unknowns.items()}
    offsets, column = {}, 6
    for name, unknown in problem.unknowns.items():
        offsets[name] = column
        column += unknown.dim
    parts: dict[tuple[str, int], list[tuple[np.ndarray, np.ndarray]]] = {}

    outliers = problem.outliers = set()

    def add(models: Sequence[MeasurementModel], r: np.ndarray, J: np.ndarray) -> None:
        """Readings' whitened rows r (N, dim), J (N, dim, column), a robust loss's
        outliers left out (as the base graph's statistics leave them)."""
        keep = _robust_weights(problem.robust, r) >= OUTLIER_WEIGHT
        outliers.update(m.index for m, kept in zip(models, keep, strict=True) if not kept)
        for group in _groups(models[0]):
            rows = _rows(models[0], group[1])
            part = (r[keep][:, rows].ravel(), _rows_of(J[keep], rows, column))
            parts.setdefault(group, []).append(part)

    for model, _ in problem.others:
        r, J_base, J_unknowns = model.residual_and_jacobians(T, at)
        W = np.linalg.inv(np.linalg.cholesky(_covariance(problem, model, problem.T_noise)))
        add([model], (W @ r)[None], W @ _columns(J_base[None], J_unknowns, offsets, column, 1))
    for sensor in dict.fromkeys(sensor for sensor, _ in problem.tracker_groups):
        block = _tracker_blocks(problem.models)[sensor]
        r, J_base, J_unknowns = block.residuals_and_jacobians(T, at)
        J = _columns(J_base, J_unknowns, offsets, column, 2)
        whiten = _block_whitener(problem, block)
        add(block.models, whiten(r[:, :, None])[:, :, 0], whiten(J))
    parts = {group: found for group, found in parts.items() if any(r.size for r, _ in found)}
    return {
        group: (np.concatenate([r for r, _ in found]), np.vstack([J for _, J in found]))
        for group, found in parts.items()
    }


def _robust_weights(robust: str, whitened: np.ndarray) -> np.ndarray:
    """Each reading's weight under the robust loss (1 without one), from its whitened
    residual (N, dim): the IRLS weight of its norm."""
    if robust in ("none", "gnc"):
        return np.ones(len(whitened))
    loss = robust_noise(gtsam.noiseModel.Unit.Create(1), robust).robust()
    return np.array([loss.weight(float(np.linalg.norm(r))) for r in whitened])


def _columns(J_base, J_unknowns, offsets, column: int, axis: int) -> np.ndarray:
    """A reading's (or a block's, ``axis`` 2) Jacobians laid out over every parameter."""
    J = np.zeros((*J_base.shape[:-1], column))
    J[..., :6] = J_base
    for name, J_u in J_unknowns.items():
        if name in offsets:
            J[..., offsets[name] : offsets[name] + J_u.shape[axis]] = J_u
    return J


def _rows_of(J: np.ndarray, rows: slice, column: int) -> np.ndarray:
    """The rows ``rows`` of each reading's (..., dim, column) Jacobian, stacked."""
    return J[..., rows, :].reshape(-1, column)


def _analyse(problem: _Problem, values: gtsam.Values) -> dict:
    """Identifiability of the whitened Jacobian and each sensor's chi-square over its
    degrees of freedom (rows less leverage, :func:`leverages`), at ``values``."""
    groups = _whitened_groups(problem, values)
    by_sensor: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for (sensor, _), part in groups.items():
        by_sensor.setdefault(sensor, []).append(part)
    J_all = np.vstack([J for _, J in groups.values()])
    information_of = {sensor: sum(J.T @ J for _, J in parts) for sensor, parts in by_sensor.items()}
    leverage_of = leverages(_information_of(problem, values, groups), information_of)
    estimated = {m.sensor for m in problem.models if not m.noise_stated}
    return {
        "identifiability": identifiability(J_all, _names(problem)),
        "adequacy": {
            sensor: adequacy(
                float(sum(r @ r for r, _ in parts)),
                sum(r.size for r, _ in parts),
                leverage_of[sensor],
                noise_estimated=sensor in estimated,
            )
            for sensor, parts in by_sensor.items()
        },
    }


def _tracker_blocks(models: Sequence[MeasurementModel]) -> dict[str, Any]:
    """The readings the joint graph evaluates in blocks (:attr:`MeasurementModel.block_graph`,
    a tracker's), one block per sensor (its model's ``block``), once per readings."""

    def blocks():
        members: dict[str, list] = {}
        for model in models:
            if model.block_graph == "joint":
                members.setdefault(model.sensor, []).append(model)
        return {sensor: type(group[0]).block(group) for sensor, group in members.items()}

    return derived(models, "joint:tracker-blocks", blocks)


@dataclass(frozen=True)
class _BlockAt:
    """A tracker block with the unknowns at ``values``, as a ModelBatch for statistics."""

    block: Any
    values: dict

    @property
    def models(self):
        return self.block.models

    def squared_unit_residuals(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        return self.block.squared_unit_residuals(T_planned_actual, self.values)


def _residual_statistics(models, T: gtsam.Pose3, values: dict):
    """:func:`residual_statistics` at the estimate: trackers through their blocks, the
    other readings moved to ``values`` (:func:`at_estimate`)."""
    blocks = _tracker_blocks(models)
    batches = [_BlockAt(block, values) for block in blocks.values()]
    moved = [m if m.block_graph == "joint" else m.at(values) for m in models]
    return residual_statistics(moved, T, batches=batches)


def _kept(models: Sequence[MeasurementModel], outliers: set[int]) -> Sequence[MeasurementModel]:
    """The readings a robust loss did not reject (the same sequence when it rejected
    none, so what was derived from it is reused)."""
    return [m for m in models if m.index not in outliers] if outliers else models


def _to_fix(directions: list[dict], problem: _Problem) -> tuple[str, ...]:
    """For each unobservable direction, the unknown (not the base) that carries most of it."""
    fixed = []
    for direction in directions:
        owners = [p.rsplit(".", 1)[0] for p in direction["parameters"]]
        candidates = [o for o in owners if o in problem.unknowns and o not in fixed]
        if candidates:
            fixed.append(candidates[0])
    return tuple(dict.fromkeys(fixed))


def _initial_base(models: Sequence[MeasurementModel]) -> gtsam.Pose3:
    """The closed form on the point pairs; where they do not span a plane (every reading at
    one configuration), one pose-tracker reading, which gives the base by itself:
    ``T = T_planned_tracker T_measured T_tip_target^-1 FK(q)^-1``."""
    try:
        return closed_form_pose(models)
    except DegenerateGrid:
        alone = next((T for m in models if (T := m.base_alone()) is not None), None)
        if alone is None:
            raise
        return alone


def _factor_graph(
    problem: _Problem, robust: str, fixed: Sequence[str] = ()
) -> gtsam.NonlinearFactorGraph:
    factor_graph = gtsam.NonlinearFactorGraph()
    T0 = problem.T_noise
    if robust == "none":  # a tracker's readings as one block
        blocks, singles = problem.tracker_groups, problem.others
    else:  # a robust loss weighs each reading: a factor each
        blocks, singles = {}, zip(problem.models, problem.names, strict=True)
    for model, names in singles:
        noise = gtsam.noiseModel.Gaussian.Covariance(_covariance(problem, model, T0))
        keys = [BASE_KEY, *(problem.keys[n] for n in names)]
        factor_graph.add(
            gtsam.CustomFactor(robust_noise(noise, robust), keys, _error(model, names))
        )
    for (sensor, names), members in blocks.items():
        block = _tracker_blocks(problem.models)[sensor]
        assert len(block) == len(members)  # a tracker's readings share their unknowns
        factor_graph.add(_block_factor(problem, block, list(names)))
    for prior in _priors(problem, fixed).values():
        factor_graph.add(prior)
    return factor_graph


def _priors(problem: _Problem, fixed: Sequence[str] = ()) -> dict[str, Any]:
    """Each estimated unknown's prior factor, by name (``fixed`` ones held tight)."""
    priors = {}
    for name, unknown in problem.unknowns.items():
        prior_sigma = unknown.prior_sigma * (FIXED_SIGMA if name in fixed else 1.0)
        sigmas = gtsam.noiseModel.Diagonal.Sigmas(prior_sigma, False)  # never "constrained"
        key = problem.keys[name]
        if unknown.kind == "pose":
            priors[name] = gtsam.PriorFactorPose3(key, unknown.nominal, sigmas)
        elif unknown.kind == "vector":
            priors[name] = gtsam.PriorFactorVector(key, np.asarray(unknown.nominal), sigmas)
        else:
            priors[name] = gtsam.PriorFactorPoint3(key, np.asarray(unknown.nominal), sigmas)
    return priors


def _information_of(problem: _Problem, values: gtsam.Values, groups: dict) -> np.ndarray:
    """The information over ``[base, unknowns...]``: the whitened rows of every reading
    (``groups``, :func:`_whitened_groups`) and each prior's block at ``values`` — the
    graph's Gaussian information, without linearising its factors again."""
    information = sum(J.T @ J for _, J in groups.values())
    start = 6
    for name, prior in _priors(problem, problem.fixed).items():
        dim = problem.unknowns[name].dim
        information[start : start + dim, start : start + dim] += prior.linearize(
            values
        ).information()
        start += dim
    return information


def _block_factor(problem: _Problem, block, names: list[str]):
    """All readings of one tracker as one whitened factor (a robust loss weighs each
    reading, so it keeps one factor each): the same error as their single factors."""
    whiten = _block_whitener(problem, block)
    kinds = {u.name: u for u in block.models[0].unknowns}
    rows = block.dim * len(block)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        T, at = _unpacked(this.keys(), values, names, kinds)
        if jacobians is None:
            return whiten(block.residuals(T, at)[:, :, None]).reshape(rows)
        r, J_base, J_unknowns = block.residuals_and_jacobians(T, at)
        jacobians[0] = whiten(J_base).reshape(rows, 6)
        for i, name in enumerate(names, start=1):
            J = J_unknowns[name]
            jacobians[i] = whiten(J).reshape(rows, J.shape[2])
        return whiten(r[:, :, None]).reshape(rows)

    keys = [BASE_KEY, *(problem.keys[n] for n in names)]
    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(rows), keys, error)


def _unpacked(keys, values: gtsam.Values, names: list[str], kinds: dict[str, Unknown]):
    """A factor's base and its unknowns ``names`` (by name) at ``values``."""
    T = values.atPose3(keys[0])
    return T, {
        name: _value(values, key, kinds[name]) for name, key in zip(names, keys[1:], strict=True)
    }


def _error(model: MeasurementModel, names: list[str]):
    """The CustomFactor error of a reading over the base and its unknowns ``names``."""
    kinds = {u.name: u for u in model.unknowns}

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        T, at = _unpacked(this.keys(), values, names, kinds)
        r, J_base, J_unknowns = model.residual_and_jacobians(T, at)
        if jacobians is not None:
            jacobians[0] = J_base
            for i, name in enumerate(names, start=1):
                jacobians[i] = J_unknowns[name]
        return r

    return error


def _solve(factor_graph, values, max_iterations, relative_tolerance):
    params = levenberg_marquardt_params(max_iterations, relative_tolerance)
    optimizer = gtsam.LevenbergMarquardtOptimizer(factor_graph, values, params)
    result = optimizer.optimize()
    converged = optimizer.iterations() < max_iterations
    return result, optimizer.iterations(), converged


def _noise_moved(problem: _Problem, T: gtsam.Pose3) -> bool:
    """Move where the noise is evaluated to ``T`` when its rotation is further than
    :data:`~fusion.estimators.graph_common.NOISE_REEVALUATION_ANGLE` (the graph then re-solves)."""
    if rotation_angle(problem.T_noise.rotation(), T.rotation()) <= NOISE_REEVALUATION_ANGLE:
        return False
    problem.T_noise = T
    return True


def _rescale(problem: _Problem, values: gtsam.Values) -> bool:
    """One variance-component step; False when no group changed by VARIANCE_TOLERANCE.

    Each estimated group's variance factor is multiplied by its whitened residual sum of
    squares over its redundancy, its rows less its leverage ``trace(N^-1 J_g^T J_g)``
    (Förstner's estimator: its expectation at the solution is the redundancy, so the
    estimate is unbiased, and directions only the priors hold charge no group). A group
    with less than :data:`MIN_REDUNDANCY` cannot estimate its noise: its factor stays, and
    :attr:`_Problem.redundancy` says so."""
    if not problem.scales:
        return False
    groups = _whitened_groups(problem, values)
    estimated = {g: part for g, part in groups.items() if g in problem.scales}
    leverage_of = leverages(
        _information_of(problem, values, groups), {g: J.T @ J for g, (_, J) in estimated.items()}
    )
    changed = False
    for group in problem.scales:
        if group not in estimated:  # every reading of it rejected by the robust loss
            problem.redundancy[group] = 0.0
    for group, (r, _) in estimated.items():
        redundancy = r.size - leverage_of[group]
        problem.redundancy[group] = redundancy
        if redundancy < MIN_REDUNDANCY:
            continue
        factor = float(r @ r) / redundancy
        problem.scales[group] *= factor
        changed |= abs(factor - 1.0) > VARIANCE_TOLERANCE
    return changed


def _joint_covariance(factor_graph, values, problem: _Problem) -> np.ndarray:
    """The inverse of the linearised information over ``[base, unknowns...]`` (dense: the
    state is small). GTSAM's ``Marginals`` refuses systems whose priors hold a direction a
    million times looser than the data do (condition ~1e10), which is what a weak prior on
    an unobservable direction is; the inverse itself is well defined."""
    information = _information(factor_graph, values, problem)
    eigenvalues = np.linalg.eigvalsh(information)
    if not eigenvalues[0] > 1e-14 * eigenvalues[-1]:
        raise DegenerateGrid(
            "the readings cannot determine the base and the unknowns together",
            value=list(problem.keys),
            expected="readings that fix every parameter (or tighter priors)",
        )
    covariance = np.linalg.inv(information)
    return 0.5 * (covariance + covariance.T)


def _information(factor_graph, values: gtsam.Values, problem: _Problem) -> np.ndarray:
    """The linearised information ``J^T Sigma^-1 J`` over ``[base, unknowns...]``."""
    ordering = gtsam.Ordering()
    for key in [BASE_KEY, *problem.keys.values()]:
        ordering.push_back(key)
    information, _ = factor_graph.linearize(values).hessian(ordering)
    return 0.5 * (information + information.T)


def _intervals(problem: _Problem, values: gtsam.Values) -> dict:
    """How far an estimated noise leaves each estimate's bounds open (none: every noise
    stated), per quantity (``base`` and each unknown) and per estimated noise group.

    A parameter's variance is a sum over the readings' groups, ``diag(C F_g C)`` with
    ``F_g = J_g^T J_g`` (and the priors'); a group's *share* is its part of it. With each
    estimated variance on ``r_g`` degrees of freedom, the parameter's variance has the
    Welch-Satterthwaite effective dof ``1 / sum_g (share_g^2 / r_g)`` (stated noise: none
    lost), which sets the Student-t factor of its 3-sigma bounds
    (:func:`~fusion.estimators.identifiability.interval_factor`); where a group without
    redundancy (< :data:`MIN_REDUNDANCY`) carries more than :data:`NEGLIGIBLE_SHARE` of
    it, the bound is not determined (inf). A quantity takes its parameters' worst.

    Returns ``{"quantities": {name: {"factor", "dof"}}, "shares": {sensor: the largest
    share of a base variance of its groups without redundancy}}``; empty when no noise
    is estimated."""
    if not problem.scales:
        return {}
    groups = _whitened_groups(problem, values)
    # The shares of the same (unweighted, outliers out) information add up to 1; the
    # graph's covariance carries a robust loss's weights.
    covariance = np.linalg.inv(_information_of(problem, values, groups))
    variances = np.diag(covariance)
    inverse_dof = np.zeros(len(variances))
    undetermined = np.zeros(len(variances), dtype=bool)
    base_shares: dict[str, float] = {}
    for group in problem.scales:
        if group not in groups:  # every reading of it rejected: it carries nothing
            base_shares.setdefault(group[0], 0.0)
            continue
        share = np.sum(np.square(covariance @ groups[group][1].T), axis=1) / variances
        redundancy = problem.redundancy.get(group, 0.0)
        if redundancy < MIN_REDUNDANCY:
            undetermined |= share > NEGLIGIBLE_SHARE
            base_shares[group[0]] = max(base_shares.get(group[0], 0.0), float(share[:6].max()))
        else:
            inverse_dof += np.square(share) / redundancy
    dof = np.where(inverse_dof > 0, 1.0 / np.maximum(inverse_dof, 1e-300), np.inf)
    factors = np.array([interval_factor(d) if np.isfinite(d) else 1.0 for d in dof])
    factors[undetermined], dof[undetermined] = np.inf, 0.0
    quantities, start = {}, 0
    for name, dim in [("base", 6), *((n, u.dim) for n, u in problem.unknowns.items())]:
        part = slice(start, start + dim)
        quantities[name] = {"factor": float(factors[part].max()), "dof": float(dof[part].min())}
        start += dim
    return {"quantities": quantities, "shares": base_shares}


def _marginals(covariance: np.ndarray, problem: _Problem) -> dict[str, np.ndarray]:
    """The base's and each unknown's blocks of the joint covariance."""
    blocks, start = {"base": covariance[:6, :6]}, 6
    for name, unknown in problem.unknowns.items():
        blocks[name] = covariance[start : start + unknown.dim, start : start + unknown.dim]
        start += unknown.dim
    return blocks


def _value(values: gtsam.Values, key: int, unknown: Unknown):
    if unknown.kind == "pose":
        return values.atPose3(key)
    if unknown.kind == "vector":
        return np.asarray(values.atVector(key))
    return np.asarray(values.atPoint3(key))


def _noise(problem: _Problem) -> dict[str, dict[str, float | bool]]:
    """Per tracker: the 1-sigma used (estimated or stated) [m, rad]; for an estimated one,
    the redundancy it was estimated from and whether that sufficed (``determined``)."""
    noise: dict[str, dict[str, float | bool]] = {}
    for model in problem.models:
        if model.sensor in noise or model.block_graph != "joint":
            continue
        C = _covariance(problem, model, problem.T_noise)
        entry: dict[str, float | bool] = {"estimated": not model.noise_stated}
        redundancy = [r for (sensor, _), r in problem.redundancy.items() if sensor == model.sensor]
        if entry["estimated"] and redundancy:
            # The smallest of its groups': the noise is only as determined as its worst part.
            entry["redundancy"] = float(max(min(redundancy), 0.0))
            entry["determined"] = bool(min(redundancy) >= MIN_REDUNDANCY)
        if model.dim == 6:
            entry["sigma_rotation"] = float(np.sqrt(np.trace(C[:3, :3]) / 3))
            entry["sigma_position"] = float(np.sqrt(np.trace(C[3:, 3:]) / 3))
        else:
            entry["sigma"] = float(np.sqrt(np.trace(C) / 3))
        noise[model.sensor] = entry
    return noise


def at_estimate(models: Sequence[MeasurementModel], values: dict) -> list[MeasurementModel]:
    """The models with their unknowns at ``values`` (:meth:`MeasurementModel.at`)."""
    return [model.at(values) for model in models]


def pose_differences(
    models: Sequence[MeasurementModel], T: gtsam.Pose3, values: dict
) -> list[tuple[float, float]]:
    """Per pose-tracker reading: translation [m] and rotation angle [rad] of
    ``T_pred^-1 T_meas`` with the base ``T`` and the unknowns at ``values``."""
    pairs = []
    for block in _tracker_blocks(models).values():
        if not block.measures_pose:
            continue
        # T_measured^-1 T_predicted: the same translation length and angle as its inverse.
        D = block.differences(T, values)
        R = D[:, :3, :3]
        vee = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]])
        cos = (np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0
        angles = np.arctan2(np.linalg.norm(vee, axis=0) / 2.0, cos)  # exact near 0 and pi
        pairs += zip(np.linalg.norm(D[:, :3, 3], axis=1).tolist(), angles.tolist(), strict=True)
    return pairs


def difference_statistics(pairs: Sequence[tuple[float, float]]) -> dict[str, float]:
    """``n`` and the mean, sd and max of the translations [m] and rotations [rad]."""
    position, rotation = np.array(pairs, dtype=float).reshape(-1, 2).T
    spread = {"ddof": 1} if len(pairs) > 1 else {}
    return {
        "n": len(pairs),
        "position_mean_m": float(position.mean()),
        "position_sd_m": float(position.std(**spread)),
        "position_max_m": float(position.max()),
        "rotation_mean_rad": float(rotation.mean()),
        "rotation_sd_rad": float(rotation.std(**spread)),
        "rotation_max_rad": float(rotation.max()),
    }


def pose_fit(
    models: Sequence[MeasurementModel], T: gtsam.Pose3, values: dict
) -> dict[str, float] | None:
    """Over every pose-tracker reading, :func:`difference_statistics` of
    :func:`pose_differences` (how the peers judge a kinematic calibration); None without
    pose trackers."""
    pairs = pose_differences(models, T, values)
    return difference_statistics(pairs) if pairs else None
