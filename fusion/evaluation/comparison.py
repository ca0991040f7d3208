"""Compare estimators and sensor subsets on calibration sets (what ``fusion compare`` runs).

For every set, estimator and sensor subset it estimates ``T_planned_actual`` once on the
recorded readings; for sets with a truth and ``trials > 0`` it runs a Monte Carlo
campaign (:mod:`fusion.evaluation.montecarlo`). The outcome is a :class:`Comparison`: the
results document (``results.json``, schema in :mod:`fusion.report`) plus the estimates
and campaigns the figures are drawn from.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

import fusion
from fusion.errors import DegenerateGrid, UsageError
from fusion.estimators.base import Estimate, sensor_adequacy
from fusion.estimators.registry import (
    BASE_ONLY,
    EstimateOptions,
    EstimatorSpec,
    SensorSubset,
    check_subsets,
    run_estimator,
)
from fusion.estimators.verdict import assess
from fusion.evaluation.campaign_entries import CampaignRun, note_skipped, set_campaign
from fusion.evaluation.crossval import cross_validate
from fusion.evaluation.headline import headline
from fusion.evaluation.montecarlo import (
    AXES,
    NEES_PROBABILITY,
    TRIAL_FAILURES,
    Campaign,
    Combo,
)
from fusion.evaluation.runners import SERIAL_BELOW, TrialRunner, trial_runner
from fusion.format.records import CalibrationSet
from fusion.format.schema import json_floats, pose_to_dict
from fusion.geometry import rotation_angle, rpy_zyx_covariance
from fusion.robot import Robot
from fusion.sensors import build_models, load_robot
from fusion.sensors.base import MeasurementModel
from fusion.sensors.noise import Outliers

RESULTS_FORMAT = "fusion-comparison"
RESULTS_VERSION = 2


@dataclass(eq=False)
class Comparison:
    """The outcome of :func:`compare_sets`.

    ``doc`` is the results document (JSON-ready); ``estimates[(set index, estimator label,
    subset label)]`` the estimates of the recorded sets; ``campaigns[set index]`` the
    Monte Carlo campaigns; ``sets`` the sets, in order.
    """

    doc: dict[str, Any]
    sets: list[CalibrationSet]
    estimates: dict[tuple[int, str, str], Estimate] = field(default_factory=dict)
    campaigns: dict[int, Campaign] = field(default_factory=dict)


def compare_sets(
    sets: Sequence[CalibrationSet],
    *,
    estimators: Sequence[EstimatorSpec],
    subsets: Sequence[SensorSubset] = (SensorSubset(),),
    trials: int = 0,
    seed: int = 0,
    scheduler: str | None = None,
    serial: bool = False,
    outliers: Outliers | None = None,
    progress: bool | None = None,
    runner: TrialRunner | None = None,
    monte_carlo_sets: Collection[int] | None = None,
    unknowns: Sequence[str] = ("base",),
    cross_validate: int = 0,
    expected_noise: Mapping[str, tuple[float, float]] | None = None,
) -> Comparison:
    """Estimate each set with every estimator on every sensor subset; Monte Carlo if asked.

    Args:
        sets: the calibration sets.
        estimators: the estimators (:func:`fusion.estimators.registry.parse_estimators`).
        subsets: the sensor subsets (:func:`fusion.estimators.registry.parse_subsets`).
        trials: Monte Carlo trials per set with a truth (0: none).
        seed: the Monte Carlo seed (>= 0).
        scheduler: a dask scheduler address; without it a local cluster is started, unless
            ``serial`` or fewer than ``SERIAL_BELOW`` trials, which run in-process.
        serial: run the trials in this process.
        outliers: gross errors injected into the Monte Carlo trials, or None.
        progress: progress bar on stderr (None: when stderr is a terminal).
        runner: a runner to use instead of starting one (for callers that hold a cluster).
        monte_carlo_sets: the indices (into ``sets``) of the sets to run a campaign on;
            None: every set with a truth. A set with a truth left out is noted as such.
        unknowns: what the recorded-set estimates estimate besides the base
            (:data:`~fusion.estimators.registry.UNKNOWNS`); an estimator that cannot is
            reported unavailable, saying so. The Monte Carlo estimates the same unknowns,
            each trial drawing their truth from their priors (a base-only estimator is unavailable).
        cross_validate: K >= 2: each estimate of a set with pose-tracker readings is
            cross-validated over K folds (seeded by ``seed``,
            :func:`~fusion.evaluation.crossval.cross_validate`); 0: none.
        expected_noise: plausible noise ranges by ``SENSOR`` or ``SENSOR.QUANTITY``
            (:mod:`fusion.sensors.plausible`) for the verdicts.

    Raises:
        UsageError: bad options, or a sensor name no set knows.
    """
    if trials < 0 or seed < 0:
        raise UsageError(
            "bad Monte Carlo size or seed",
            path="--trials" if trials < 0 else "--seed",
            value=trials if trials < 0 else seed,
            expected="trials >= 0 and seed >= 0",
        )
    if outliers is not None and not 0.0 <= outliers.fraction <= 1.0:
        raise UsageError(
            "bad outlier fraction", path="--outliers", value=outliers.fraction, expected="0..1"
        )
    if not estimators:
        raise UsageError("no estimator given", path="--estimators", value=[], expected="one")
    check_subsets(subsets, sets)
    if cross_validate < 0 or cross_validate == 1:
        raise UsageError(
            "bad number of folds",
            path="--cross-validate",
            value=cross_validate,
            expected="0 (none) or 2 and more folds",
        )
    combos = tuple((e, s) for s in subsets for e in estimators)
    header = _header(estimators, subsets, trials, seed, outliers)
    estimate_options = EstimateOptions(tuple(unknowns))  # checked once, for every run
    unknowns = estimate_options.unknowns
    header |= {"unknowns": list(unknowns), "cross_validate": int(cross_validate)}
    comparison = Comparison(header, list(sets))
    options = _RunOptions(estimate_options, int(cross_validate), int(seed), expected_noise)
    for i, cs in enumerate(sets):
        comparison.doc["sets"].append(_set_entry(cs, combos, comparison.estimates, i, options))
    chosen = set(range(len(sets))) if monte_carlo_sets is None else set(monte_carlo_sets)
    if not chosen <= set(range(len(sets))):
        raise UsageError(
            "no such set for a Monte Carlo campaign",
            path="monte_carlo_sets",
            value=sorted(chosen),
            expected=f"indices below {len(sets)}",
        )
    wants_campaign = trials > 0 and any(
        cs.truth is not None for i, cs in enumerate(sets) if i in chosen
    )
    if not wants_campaign:
        if trials > 0:
            note_skipped(comparison.sets, comparison.doc["sets"], chosen)
        return comparison
    in_process = serial or (scheduler is None and trials < SERIAL_BELOW)
    if runner is not None:
        _campaigns(comparison, combos, trials, seed, runner, outliers, progress, chosen, unknowns)
    else:
        with trial_runner(scheduler=scheduler, serial=in_process) as opened:
            _campaigns(
                comparison, combos, trials, seed, opened, outliers, progress, chosen, unknowns
            )
    return comparison


def _header(
    estimators: Sequence[EstimatorSpec],
    subsets: Sequence[SensorSubset],
    trials: int,
    seed: int,
    outliers: Outliers | None,
) -> dict[str, Any]:
    return {
        "format": RESULTS_FORMAT,
        "version": RESULTS_VERSION,
        "fusion_version": fusion.__version__,
        "estimators": [e.label for e in estimators],
        "sensor_subsets": [s.label for s in subsets],
        "trials": int(trials),
        "seed": int(seed),
        "outliers_fraction": outliers.fraction if outliers is not None else 0.0,
        "axes": list(AXES),
        "nees_probability": NEES_PROBABILITY,
        "sets": [],
        "figures": [],
    }


# -- single estimates -------------------------------------------------------------------------


@dataclass(frozen=True)
class _RunOptions:
    """What every recorded-set estimate of a comparison shares."""

    estimate: EstimateOptions = BASE_ONLY
    folds: int = 0
    seed: int = 0
    #: ``--expected-noise`` ranges (:mod:`fusion.sensors.plausible`), for the verdicts.
    expected_noise: Mapping[str, tuple[float, float]] | None = None


def _set_entry(
    cs: CalibrationSet,
    combos: Sequence[Combo],
    estimates: dict[tuple[int, str, str], Estimate],
    index: int,
    options: _RunOptions = _RunOptions(),
) -> dict[str, Any]:
    robot = load_robot(cs)
    models_of: dict[SensorSubset, list] = {}
    runs = []
    for estimator, subset in combos:
        run, estimate = _single_run(cs, estimator, subset, robot, models_of, options)
        runs.append(run)
        if estimate is not None:
            estimates[(index, estimator.label, subset.label)] = estimate
    entry = {
        "name": cs.name,
        "source": str(cs.source) if cs.source is not None else None,
        "has_truth": cs.truth is not None,
        "truth": pose_to_dict(cs.truth, rpy=True) if cs.truth is not None else None,
        "runs": runs,
        "montecarlo": None,
        "montecarlo_note": None,
        "cross_validation_note": _cross_validation_note(cs, options),
    }
    entry["headline"] = headline(entry)
    return entry


def _cross_validation_note(cs: CalibrationSet, options: _RunOptions) -> str | None:
    if not options.folds:
        return None
    n_pose = sum(cs.sensors[r.sensor].type == "pose-tracker" for r in cs.measurements)
    if n_pose < options.folds:
        return (
            f"{n_pose} pose-tracker readings, fewer than the {options.folds} folds: "
            "no cross-validation (it predicts held-out pose-tracker readings)"
        )
    return None


def _single_run(
    cs: CalibrationSet,
    estimator: EstimatorSpec,
    subset: SensorSubset,
    robot: Robot,
    models_of: dict[SensorSubset, list[MeasurementModel]],
    options: _RunOptions = _RunOptions(),
) -> tuple[dict[str, Any], Estimate | None]:
    """One estimate on the recorded set, as a results-document run (schema in
    :mod:`fusion.report`); the estimate too unless it could not be made."""
    run: dict[str, Any] = {
        "estimator": estimator.label,
        "sensors_requested": subset.label,
        "sensors": [],
        "status": "ok",
        "message": None,
        "converged": None,
        "iterations": None,
        "elapsed_s": None,
        "pose": None,
        "covariance": None,
        "sigma3_position_m": None,
        "sigma3_rotation_rad": None,
        "sigma3_rpy_zyx_rad": None,
        "residuals": {},
        "outliers": [],
        "error_vs_truth": None,
        "fit": None,
        "cross_validation": None,
        "adequacy": {},
        "identifiability": [],
        "verdict": None,
    }
    missing = subset.missing(cs)
    if missing:
        run["status"] = "unavailable"
        run["message"] = f"the set has no sensor {missing[0]!r}"
        return run, None
    reason = estimator.unavailable_on(subset, cs)
    if reason is not None:
        run["status"] = "unavailable"
        run["message"] = reason
        return run, None
    try:
        if subset not in models_of:
            models_of[subset] = build_models(cs, robot=robot, sensors=subset.names())
        models = models_of[subset]
        estimate = run_estimator(models, estimator, options.estimate)
    except UsageError as exc:  # an estimator that cannot estimate these unknowns
        run["status"] = "unavailable"
        run["message"] = str(exc)
        return run, None
    except DegenerateGrid as exc:
        run["status"] = "degenerate"
        run["message"] = str(exc)
        return run, None
    except TRIAL_FAILURES as exc:
        run["status"] = "failed"
        run["message"] = f"{type(exc).__name__}: {exc}"
        return run, None
    T = estimate.T_planned_actual
    R = T.rotation().matrix()
    adequacy = estimate.diagnostics.get("adequacy") or sensor_adequacy(
        [m for m in models if m.sensor in estimate.sensors],
        T,
        exclude=estimate.outliers,
        weighted=estimator.entry.weighted,
    )
    estimate = replace(estimate, diagnostics={**estimate.diagnostics, "adequacy": adequacy})
    verdict = assess(estimate, cs, robot, expected_noise=options.expected_noise)
    run.update(
        sensors=list(estimate.sensors),
        status="ok" if estimate.converged else "not-converged",
        converged=bool(estimate.converged),
        iterations=int(estimate.iterations),
        elapsed_s=float(estimate.elapsed_s),
        pose=pose_to_dict(T, rpy=True),
        covariance=json_floats(estimate.covariance),
        # The position bound on the planned axes; the rotation's on the body axes (kept
        # for older readers) and that of the ZYX angles themselves (what the headline and
        # ``fusion calibrate`` show beside phi, theta, psi; null at gimbal lock).
        sigma3_position_m=_widened(
            3 * np.sqrt(np.diag(R @ estimate.covariance[3:, 3:] @ R.T)), verdict
        ),
        sigma3_rotation_rad=_widened(3 * np.sqrt(np.diag(estimate.covariance[:3, :3])), verdict),
        sigma3_rpy_zyx_rad=_widened(
            3 * np.sqrt(np.diag(rpy_zyx_covariance(T.rotation(), estimate.covariance))), verdict
        ),
        residuals={
            name: {"n": int(r.n), "rms": float(r.rms), "unit": _unit(models, name)}
            for name, r in estimate.residuals.items()
        },
        outliers=[int(i) for i in estimate.outliers],
        fit=(estimate.diagnostics.get("fit") or None),
        cross_validation=_cross_validation(models, estimator, options),
        adequacy=_adequacy(adequacy),
        identifiability=_identifiability_warnings(estimate),
        verdict=verdict.to_dict(),
    )
    if cs.truth is not None:
        T_true = cs.truth.pose3()
        run["error_vs_truth"] = {
            "position_m": float(np.linalg.norm(T_true.translation() - T.translation())),
            "rotation_rad": rotation_angle(T_true.rotation(), T.rotation()),
            "tangent": json_floats(estimate.error_to(T_true)),
        }
    return run, estimate


def _widened(sigma3: np.ndarray, verdict) -> list | None:
    """3-sigma bounds times the verdict's Student-t factor; None where not determined."""
    factor = verdict.interval_factor
    return json_floats(sigma3 * factor) if np.isfinite(factor) else None


def _adequacy(found: dict[str, dict]) -> dict[str, Any]:
    """Per sensor, the chi-square test of its whitened residuals at the estimate
    (:func:`fusion.estimators.identifiability.adequacy`), as plain JSON values."""
    return {
        sensor: {
            key: (float(v) if isinstance(v, float | np.floating) else v)
            for key, v in a.items()
            if key != "chi2"
        }
        for sensor, a in found.items()
    }


def _identifiability_warnings(estimate: Estimate) -> list[str]:
    found = estimate.diagnostics.get("identifiability") or {}
    return [d["explanation"] for d in (*found.get("unobservable", []), *found.get("weak", []))]


def _cross_validation(
    models: Sequence[MeasurementModel], estimator: EstimatorSpec, options: _RunOptions
) -> dict[str, Any] | None:
    n_pose = sum(m.measures_pose for m in models)
    if not options.folds or n_pose < options.folds:
        return None
    return cross_validate(
        models,
        estimator,
        folds=options.folds,
        seed=options.seed,
        options=options.estimate,
    )


def _unit(models: Sequence[MeasurementModel], sensor: str) -> str:
    """The unit a sensor's residual statistics are in: its model's."""
    return next(m.unit for m in models if m.sensor == sensor)


# -- Monte Carlo ------------------------------------------------------------------------------


def _campaigns(
    comparison: Comparison,
    combos: Sequence[Combo],
    trials: int,
    seed: int,
    runner: TrialRunner,
    outliers: Outliers | None,
    progress: bool | None,
    chosen: Collection[int],
    unknowns: Sequence[str] = ("base",),
) -> None:
    """Run a campaign per chosen set with a truth and put its entry into the results
    document (:func:`~fusion.evaluation.campaign_entries.set_campaign`)."""
    note_skipped(comparison.sets, comparison.doc["sets"], chosen)
    run = CampaignRun(trials, seed, runner, outliers, progress, tuple(unknowns))
    for i, cs in enumerate(comparison.sets):
        if cs.truth is None or i not in chosen:
            continue
        entry, campaign = set_campaign(cs, combos, run)
        comparison.doc["sets"][i]["montecarlo"] = entry
        if campaign is not None:
            comparison.campaigns[i] = campaign
