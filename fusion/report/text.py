"""The report's words: a set's headline as the page shows it, and the terminal's summary.

:func:`headline_view` turns a set's headline (:mod:`fusion.evaluation.headline`) into the rows
the page and the Markdown show: the recommended estimate in the planned frame (position
[mm], the ZYX angles [deg], each beside its own 3 sigma), agreement, model adequacy,
cross-validation, identifiability, outliers and the verdict (:data:`VERDICT_TEXT`).
:func:`text_summary` is what ``fusion compare`` prints.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from fusion.evaluation.comparison import Comparison
from fusion.report.tables import MISSING, fixed


@dataclass(frozen=True)
class Headline:
    """A set's headline as the page shows it (:mod:`fusion.evaluation.headline`)."""

    id: str
    name: str
    verdict: str
    reasons: tuple[str, ...]
    rows: tuple[tuple[str, str], ...]
    values: dict[str, float | None]  # the numbers shown, by key (None: shown missing)


def headline_view(entry: dict[str, Any], index: int) -> Headline | None:
    """The rows of a set's headline: the estimate with 3 sigma (position [mm]; the ZYX
    angles [deg] with their own 3 sigma [deg]), agreement, adequacy per sensor,
    cross-validation, identifiability, outliers."""
    head = entry.get("headline")  # absent from documents written before it
    if head is None:
        return None
    position, rpy = head["pose"]["position"], head["pose"]["rpy_zyx"]
    # The angles' own 3 sigma (absent from documents written before it; null at gimbal lock)
    # Both null when the verdict is "not determined": no interval holds.
    s_p = head["sigma3_position_m"] or [None] * 3
    s_rpy = head.get("sigma3_rpy_zyx_rad") or [None] * 3
    values = {f"position_mm_{a}": 1e3 * v for a, v in zip("xyz", position, strict=True)}
    values |= {
        f"sigma3_mm_{a}": None if v is None else 1e3 * v for a, v in zip("xyz", s_p, strict=True)
    }
    values |= {f"rpy_deg_{a}": np.rad2deg(v) for a, v in zip("φθψ", rpy, strict=True)}
    values |= {
        f"sigma3_deg_{a}": None if v is None else float(np.rad2deg(v))
        for a, v in zip("φθψ", s_rpy, strict=True)
    }
    rows = (
        ("Recommended", f"{head['estimator']} [{head['sensors_requested']}]: {head['why']}"),
        ("Position (planned frame, ± 3σ)", _position_text(position, s_p)),
        ("Orientation (rpy_zyx, ± 3σ of φ, θ, ψ)", _orientation_text(rpy, s_rpy)),
        ("Estimators agree", _agreement(head["agreement"]["estimators"])),
        ("Sensor subsets agree", _agreement(head["agreement"]["sensor_subsets"])),
        ("Model adequacy (χ²/dof, two-sided 1 %)", _adequacy_text(head["adequacy"])),
        ("Cross-validated accuracy", _cross_validated(head["cross_validation"])),
        ("Identifiability", "; ".join(head["identifiability"]) or "every parameter determined"),
        ("Outliers", _outliers_text(head["outliers"])),
        *((("Intervals", "; ".join(head["notes"])),) if head.get("notes") else ()),
    )
    verdict = VERDICT_TEXT.get(head["verdict"], head["verdict"])
    return Headline(
        f"headline-set{index + 1}",
        entry["name"],
        verdict,
        tuple(head["reasons"]),
        rows,
        values,
    )


def _position_text(position, sigma3) -> str:
    return "   ".join(
        f"{a} {fixed(p, scale=1e3, decimals=3)} ± {fixed(e, scale=1e3, decimals=3)} mm"
        for a, p, e in zip("xyz", position, sigma3, strict=True)
    )


def _orientation_text(rpy, sigma3) -> str:
    """``φ 21.77240° ± 0.00963°``: each ZYX angle beside its own 3 sigma, in degrees."""
    degrees = 180 / np.pi
    return "   ".join(
        f"{a} {fixed(r, scale=degrees, decimals=5)}° ± {fixed(e, scale=degrees, decimals=5)}°"
        for a, r, e in zip("φθψ", rpy, sigma3, strict=True)
    )


#: How the page says each verdict (:mod:`fusion.estimators.verdict`).
VERDICT_TEXT = {
    "use": "use this calibration",
    "check": "check before use",
    "not determined": "not determined",
}


def _adequacy_text(adequacy: dict) -> str:
    return "; ".join(_one_adequacy(sensor, a) for sensor, a in adequacy.items()) or MISSING


def _one_adequacy(sensor: str, test: dict) -> str:
    """``encoders ✓ 1.02``; ``laser ✗ 0.00 (noise overstated)``; ``tracker (noise
    estimated)``: the two-sided test at 1 %, or why it did not judge."""
    ratio = test.get("chi2_ratio")
    shown = f" {ratio:.2f}" if ratio is not None else ""
    if test["noise_estimated"]:
        return f"{sensor}{shown} (noise estimated: not tested)"
    if test.get("finding") == "not tested":
        return f"{sensor} (no degrees of freedom: not tested)"
    why = {"too large": " (residuals too large)", "too small": " (noise overstated)"}
    return f"{sensor} {'✓' if test['consistent'] else '✗'}{shown}{why.get(test.get('finding'), '')}"


def _outliers_text(outliers: list[int]) -> str:
    if not outliers:
        return "none"
    shown = ", ".join(f"#{i}" for i in outliers[:12])
    return f"{len(outliers)}: {shown}{' ...' if len(outliers) > 12 else ''}"


def _agreement(found: dict | None) -> str:
    if found is None:
        return "— (one run only)"
    mark = "✓" if found["sigma"] <= 3.0 else "✗"
    return f"{mark} largest difference {found['sigma']:.2f} σ ({found['with']})"


def _cross_validated(cv: dict | None) -> str:
    if cv is None:
        return "not run (fusion compare --cross-validate K, with pose-tracker readings)"
    return (
        f"held-out pose-tracker readings, {cv['folds']} folds: mean "
        f"{cv['position_mean_m'] * 1e3:.3f} mm, {np.rad2deg(cv['rotation_mean_rad']):.4f}°; "
        f"max {cv['position_max_m'] * 1e3:.3f} mm"
    )


def text_summary(comparison: Comparison) -> str:
    """A few lines per set for the terminal: status, error vs truth, run time, the
    headline's verdict with its reasons, Monte Carlo."""
    lines = []
    for entry in comparison.doc["sets"]:
        lines.append(f"{entry['name']}:")
        for run in entry["runs"]:
            head = f"  {run['estimator']:<14} [{run['sensors_requested']}]"
            if run["pose"] is None:
                lines.append(f"{head} {run['status']}: {run['message']}")
                continue
            error = run["error_vs_truth"]
            vs_truth = ""
            if error:
                vs_truth = (
                    f", vs truth {error['position_m'] * 1e3:.4f} mm "
                    f"{error['rotation_rad'] * 1e3:.4f} mrad"
                )
            lines.append(
                f"{head} {run['status']}, {run['iterations']} it, "
                f"{run['elapsed_s'] * 1e3:.1f} ms{vs_truth}"
            )
            cv = run.get("cross_validation")
            if cv is not None:
                lines.append(
                    f"{' ' * len(head)} cross-validated ({cv['folds']} folds): held-out "
                    f"position mean {cv['position_mean_m'] * 1e3:.4f} mm, rotation mean "
                    f"{np.rad2deg(cv['rotation_mean_rad']):.4f} deg"
                )
        if entry.get("cross_validation_note"):
            lines.append(f"  cross-validation: {entry['cross_validation_note']}")
        head = entry.get("headline")
        if head is not None:
            lines.append(f"  verdict: {VERDICT_TEXT.get(head['verdict'], head['verdict'])}")
            lines += [f"    because {reason}" for reason in head["reasons"]]
            lines += [f"    note: {note}" for note in head.get("notes", [])]
        mc = entry["montecarlo"]
        if entry["montecarlo_note"]:
            lines.append(f"  Monte Carlo: {entry['montecarlo_note']}")
        if mc is None:
            continue
        lines.append(f"  Monte Carlo, {mc['trials']} trials (seed {mc['seed']}):")
        for run in mc["runs"]:
            head = f"    {run['estimator']:<14} [{run['sensors_requested']}]"
            if run["status"] != "ok":
                lines.append(f"{head} {run['status']}")
                continue
            efficiency = min((e for e in run["efficiency"] if e is not None), default=np.nan)
            lines.append(
                f"{head} efficiency min {efficiency:.3f}, mean NEES {run['mean_nees']:.2f} "
                f"({run['nees_verdict']}), {run['failures']} failures"
            )
    return "\n".join(lines)
