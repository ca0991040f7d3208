"""A comparison's Monte Carlo campaigns as entries of its results document.

Per set with a truth, :func:`set_campaign` decides which (estimator, sensor subset) combos
can take part (the set has the sensors, the estimator uses them and estimates the
unknowns asked, the subset determines the state), runs the campaign
(:func:`fusion.evaluation.montecarlo.run_campaign`) and writes each combo's statistics as
``docs/results-format.md`` spells them.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fusion.errors import DegenerateGrid, UsageError
from fusion.estimators.registry import EstimatorSpec, SensorSubset
from fusion.evaluation.montecarlo import Campaign, Combo, crlb, noise_free_set, run_campaign
from fusion.evaluation.runners import TrialRunner
from fusion.format.records import CalibrationSet
from fusion.format.schema import json_floats
from fusion.sensors import prepare
from fusion.sensors.noise import Outliers

#: How many distinct failure messages a Monte Carlo entry keeps.
MAX_FAILURE_MESSAGES = 3


@dataclass(frozen=True)
class CampaignRun:
    """How every campaign of a comparison runs: trials, seed, where, gross errors, a
    progress bar, and the unknowns estimated (each trial's truth of them drawn from
    their priors)."""

    trials: int
    seed: int
    runner: TrialRunner
    outliers: Outliers | None = None
    progress: bool | None = None
    unknowns: tuple[str, ...] = ("base",)


def set_campaign(
    cs: CalibrationSet, combos: Sequence[Combo], run: CampaignRun
) -> tuple[dict[str, Any], Campaign | None]:
    """The set's ``montecarlo`` entry and its campaign (None when no combo could run)."""
    clean = noise_free_set(cs)
    prepared = prepare(clean)
    rows: list[dict[str, Any] | None] = []
    runnable: list[Combo] = []
    for estimator, subset in combos:
        missing = subset.missing(cs)
        if missing:
            rows.append(_mc_row(estimator, subset, "unavailable", f"no sensor {missing[0]!r}"))
            continue
        reason = estimator.unavailable_on(subset, cs) or _estimates(estimator, run.unknowns)
        if reason is not None:
            rows.append(_mc_row(estimator, subset, "unavailable", reason))
            continue
        try:
            crlb(clean, subset, run.unknowns, prepared=prepared)
        except DegenerateGrid as exc:
            rows.append(_mc_row(estimator, subset, "degenerate", str(exc)))
            continue
        except UsageError as exc:  # an unknown no reading of the subset depends on
            rows.append(_mc_row(estimator, subset, "unavailable", str(exc)))
            continue
        rows.append(None)
        runnable.append((estimator, subset))
    campaign = None
    if runnable:
        campaign = run_campaign(
            cs,
            runnable,
            run.trials,
            run.seed,
            runner=run.runner,
            outliers=run.outliers,
            progress=run.progress,
            clean=clean,
            unknowns=run.unknowns,
        )
    ran = iter(range(len(runnable)))
    return {
        "trials": int(run.trials),
        "seed": int(run.seed),
        "runner": campaign.runner if campaign is not None else None,
        "runs": [row if row is not None else _mc_entry(campaign, next(ran)) for row in rows],
    }, campaign


def _estimates(estimator: EstimatorSpec, unknowns: Sequence[str]) -> str | None:
    """Why an estimator cannot take part in a campaign estimating ``unknowns``, or None."""
    beyond = [u for u in unknowns if u != "base"]
    if beyond and not estimator.entry.beyond_base:
        return f"{estimator.label} estimates the base alone, not {','.join(beyond)}"
    return None


def note_skipped(
    sets: Sequence[CalibrationSet], entries: Sequence[dict[str, Any]], chosen: Collection[int]
) -> None:
    """Say in each set's entry without a campaign why it has none."""
    for i, cs in enumerate(sets):
        entry = entries[i]
        if cs.truth is None:
            entry["montecarlo_note"] = "no truth in the set: no Monte Carlo"
        elif i not in chosen:
            entry["montecarlo_note"] = "no Monte Carlo requested for this set"


def _mc_row(
    estimator: EstimatorSpec, subset: SensorSubset, status: str, message: str
) -> dict[str, Any]:
    return {
        "estimator": estimator.label,
        "sensors_requested": subset.label,
        "status": status,
        "message": message,
    }


def _mc_entry(campaign: Campaign, k: int) -> dict[str, Any]:
    estimator, subset = campaign.combos[k]
    stats = campaign.statistics[k]
    messages = [m for m in dict.fromkeys(row[k] for row in campaign.failures) if m is not None]
    not_converged = int(np.sum(~campaign.converged[:, k])) - sum(
        row[k] is not None for row in campaign.failures
    )
    ok = campaign.ok()[:, k]
    return {
        "estimator": estimator.label,
        "sensors_requested": subset.label,
        "status": "ok" if stats.successes else "failed",
        "message": messages[0] if messages and not stats.successes else None,
        "successes": stats.successes,
        "failures": stats.failures,
        "raised": sum(row[k] is not None for row in campaign.failures),
        "not_converged": not_converged,
        "failure_messages": messages[:MAX_FAILURE_MESSAGES],
        "parameters": list(campaign.parameters[k]),
        "rmse": json_floats(stats.rmse),
        "bias": json_floats(stats.bias),
        "crlb_sigma": json_floats(stats.crlb_sigma),
        "efficiency": json_floats(stats.efficiency),
        "crlb": json_floats(campaign.crlb[k][: len(stats.rmse), : len(stats.rmse)]),
        "mean_covariance": json_floats(stats.mean_covariance),
        "mean_nees": json_floats(stats.mean_nees),
        "nees_interval": json_floats(stats.nees_interval),
        "nees_verdict": stats.nees_verdict,
        "mean_position_error_m": json_floats(stats.mean_position_error),
        "mean_rotation_error_rad": json_floats(stats.mean_rotation_error),
        "median_elapsed_s": json_floats(stats.median_elapsed_s),
        "outliers": {
            "injected": int(np.sum(campaign.outliers_injected[ok])),
            "found": int(np.sum(campaign.outliers_found[ok, k])),
            "hit": int(np.sum(campaign.outliers_hit[ok, k])),
        },
        "trial_errors": [
            json_floats(e[: len(stats.rmse)]) if good else None
            for e, good in zip(campaign.errors[:, k], ok, strict=True)
        ],
        "trial_nees": [
            json_floats(v) if good else None
            for v, good in zip(campaign.nees[:, k], ok, strict=True)
        ],
    }
