"""A set's headline: can the calibration be used, in one glance.

From the runs of a results document (:mod:`fusion.report`): the recommended estimate (the
fused graph, ``graph`` on ``all``, unless it failed: then the first graph run that
succeeded, then any), its 3-sigma bounds, how far the other estimators and the other
sensor subsets lie from it (the largest, in sigmas: the Mahalanobis length of
``Log(T_rec^-1 T_other)`` under the sum of the two covariances), the per-sensor
model-adequacy verdicts, the cross-validated accuracy where it was run, identifiability
warnings and outliers; and a verdict: ``use`` when the sensors are consistent, the others
agree within :data:`AGREEMENT_SIGMA` and nothing is unidentifiable, else ``check`` with
the reasons.
"""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np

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
    reasons = []
    agreement = {
        "estimators": _largest_disagreement(best, estimators),
        "sensor_subsets": _largest_disagreement(best, subsets),
    }
    for what, found in agreement.items():
        if found is not None and found["sigma"] > AGREEMENT_SIGMA:
            reasons.append(
                f"{what.replace('_', ' ')} disagree: {found['with']} lies "
                f"{found['sigma']:.1f} sigma away"
            )
    inconsistent = [s for s, a in (best.get("adequacy") or {}).items() if not a["consistent"]]
    if inconsistent:
        reasons.append(f"the model does not explain {', '.join(inconsistent)}")
    warnings = list(best.get("identifiability") or [])
    if warnings:
        reasons.append("some parameters are not identifiable")
    return {
        "estimator": best["estimator"],
        "sensors_requested": best["sensors_requested"],
        "why": _why(best, ok),
        "pose": best["pose"],
        "sigma3_position_m": best["sigma3_position_m"],
        "sigma3_rotation_rad": best["sigma3_rotation_rad"],
        "agreement": agreement,
        "adequacy": best.get("adequacy") or {},
        "cross_validation": best.get("cross_validation"),
        "identifiability": warnings,
        "outliers": best["outliers"],
        "verdict": "check" if reasons else "use",
        "reasons": reasons,
    }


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
    w, x, y, z = pose["quaternion_wxyz"]
    return gtsam.Pose3(gtsam.Rot3.Quaternion(w, x, y, z), np.asarray(pose["position_m"]))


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
