"""A set's headline: can the calibration be used, in one glance.

From the runs of a results document (:mod:`fusion.report`): the recommended estimate (the
fused graph, ``graph`` on ``all``, unless it failed: then the first graph run that
succeeded, then any), its 3-sigma bounds (widened where the noise is estimated from few
degrees of freedom), how far the other estimators and the other sensor subsets lie from
it (the largest, in sigmas: the Mahalanobis length of ``Log(T_rec^-1 T_other)`` under the
sum of the two covariances), the per-sensor model-adequacy tests, the cross-validated
accuracy where it was run, identifiability warnings and outliers; and the verdict —
``use``, ``check`` or ``not determined`` — of :mod:`fusion.estimators.verdict` (the one
place it is decided), with estimators or subsets further apart than
:data:`AGREEMENT_SIGMA` as one more reason to check.
"""

from __future__ import annotations

import math
from typing import Any

import gtsam
import numpy as np

from fusion.estimators.verdict import NOT_DETERMINED, Verdict, combined, decide

#: Estimates further apart than this many sigmas disagree.
AGREEMENT_SIGMA = 3.0


def headline(entry: dict[str, Any]) -> dict[str, Any] | None:
    """The headline of one set entry of a results document; None when no run succeeded."""
    ok = [r for r in entry["runs"] if r["status"] == "ok"]
    if not ok:
        return None
    best = _recommended(ok)
    estimators = [r for r in ok if r["sensors_requested"] == best["sensors_requested"]]
    subsets = [r for r in ok if r["estimator"] == best["estimator"]]
    agreement = {
        "estimators": _largest_disagreement(best, estimators),
        "sensor_subsets": _largest_disagreement(best, subsets),
    }
    disagreements = [
        f"{what.replace('_', ' ')} disagree: {found['with']} lies {found['sigma']:.1f} sigma away"
        for what, found in agreement.items()
        if found is not None and found["sigma"] > AGREEMENT_SIGMA
    ]
    verdict = combined(_verdict_of(best), disagreements)
    factor = verdict.interval_factor
    return {
        "estimator": best["estimator"],
        "sensors_requested": best["sensors_requested"],
        "why": _why(best, ok),
        "pose": best["pose"],
        # The run's bounds are widened by its verdict's factor already (fusion.report).
        "sigma3_position_m": best["sigma3_position_m"],
        "sigma3_rotation_rad": best["sigma3_rotation_rad"],
        "sigma3_rpy_zyx_rad": best.get("sigma3_rpy_zyx_rad"),
        "interval_factor": factor if math.isfinite(factor) else None,
        "agreement": agreement,
        "adequacy": best.get("adequacy") or {},
        "cross_validation": best.get("cross_validation"),
        "identifiability": list(best.get("identifiability") or []),
        "outliers": best["outliers"],
        "verdict": verdict.status,
        "reasons": list(verdict.reasons),
        "notes": list(verdict.notes),
    }


def _verdict_of(run: dict) -> Verdict:
    """The run's own verdict (older results documents have none: their adequacy and
    identifiability decide, as they did)."""
    found = run.get("verdict")
    if found:
        factor = found.get("interval_factor")
        undetermined = found["reasons"] if found["status"] == NOT_DETERMINED else []
        checks = [] if found["status"] == NOT_DETERMINED else found["reasons"]
        return decide(
            undetermined, checks, found.get("notes", []), math.inf if factor is None else factor
        )
    checks = [
        f"the model does not explain {sensor}"
        for sensor, test in (run.get("adequacy") or {}).items()
        if not test["consistent"]
    ]
    if run.get("identifiability"):
        checks.append("some parameters are not identifiable")
    return decide([], checks)


def _recommended(ok: list[dict]) -> dict:
    for test in (
        lambda r: r["estimator"] == "graph" and r["sensors_requested"] == "all",
        lambda r: r["estimator"] == "graph",
        lambda r: r["sensors_requested"] == "all",
        lambda r: True,
    ):
        found = [r for r in ok if test(r)]
        if found:
            return found[0]
    raise AssertionError("unreachable: ok is not empty")


def _why(best: dict, ok: list[dict]) -> str:
    if best["estimator"] == "graph" and best["sensors_requested"] == "all":
        return "the fused factor graph (maximum likelihood over every sensor)"
    return "the first of the runs that succeeded (no fused factor graph among them)"


def _pose3(run: dict) -> gtsam.Pose3:
    pose = run["pose"]
    w, x, y, z = pose["orientation_wxyz"]
    return gtsam.Pose3(gtsam.Rot3.Quaternion(w, x, y, z), np.asarray(pose["position"]))


def _largest_disagreement(best: dict, others: list[dict]) -> dict | None:
    """The run of ``others`` furthest from ``best``, in sigmas of the two together."""
    covariance = np.asarray(best["covariance"], dtype=float)
    T_best, found = _pose3(best), None
    for run in others:
        if run is best:
            continue
        xi = gtsam.Pose3.Logmap(T_best.between(_pose3(run)))
        both = covariance + np.asarray(run["covariance"], dtype=float)
        sigma = float(np.sqrt(max(xi @ np.linalg.solve(both, xi), 0.0)))
        if found is None or sigma > found["sigma"]:
            found = {"sigma": sigma, "with": f"{run['estimator']} [{run['sensors_requested']}]"}
    return found
