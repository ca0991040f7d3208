"""The report's tables: a results document (schema in :mod:`fusion.report`) as rows of text.

:func:`build_tables` gives the tables (HTML ``<table id=...>``, in this order, rows in the
order of ``results.json``: sets, then runs): ``estimates``, ``bounds``, ``residuals``,
``truth-errors`` (sets with a truth), with cross-validation (``fusion compare
--cross-validate K``) ``cross-validation``, with a Monte Carlo campaign ``montecarlo``,
``rmse``, ``crlb``, ``efficiency``, and with replanned runs (``results.json``'s
``replanning``) ``replanning``. Runs that do not apply (status ``unavailable``) are left
out of the rows, said in one line under the table (:attr:`Table.left_out`); tables longer
than :data:`COLLAPSE_ROWS` are shown collapsed to the fused subset's rows.

Numbers are shown in mm, mrad, deg, ms or px as the headers say (:func:`number`,
:func:`fixed`); :data:`MISSING` marks a value that does not exist (a degenerate subset, a
failed estimator).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

#: The cell of a value that does not exist.
MISSING = "—"
#: Tables longer than this are collapsed (``<details>``), their summary rows shown.
COLLAPSE_ROWS = 12
#: The tangent axes as column headers, in the order of ``results.json``'s ``axes``.
AXIS_HEADERS = ("ωx", "ωy", "ωz", "vx", "vy", "vz")


@dataclass(frozen=True)
class Table:
    """A named table: ``id`` (HTML id), title, one line saying what it shows, cells as text."""

    id: str
    title: str
    description: str
    columns: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    left_out: str = ""  # one line: the rows that do not apply, and why

    @property
    def summary_rows(self) -> tuple[tuple[str, ...], ...]:
        """The rows shown while a long table is collapsed: the fused subset's (``all``)."""
        if len(self.rows) <= COLLAPSE_ROWS:
            return self.rows
        fused = tuple(r for r in self.rows if len(r) > 2 and r[2] == "all")
        return fused[:COLLAPSE_ROWS] or self.rows[: COLLAPSE_ROWS // 2]

    @property
    def collapsed(self) -> bool:
        """Whether the page shows :attr:`summary_rows`, the rest in ``<details>``."""
        return len(self.rows) > COLLAPSE_ROWS


def number(value: float | None, *, scale: float = 1.0, digits: int = 4) -> str:
    """``value * scale`` with ``digits`` significant digits, or the missing mark."""
    if value is None or not np.isfinite(value):
        return MISSING
    return f"{value * scale:.{digits}g}"


def fixed(value: float | None, *, scale: float = 1.0, decimals: int = 3) -> str:
    """``value * scale`` with ``decimals`` decimals (one column, one precision; a
    round-off ``-0.000`` shows as ``0.000``), or the missing mark."""
    if value is None or not np.isfinite(value):
        return MISSING
    text = f"{value * scale:.{decimals}f}"
    return text[1:] if text.startswith("-") and not text.strip("-0.") else text


def _key(entry: dict, run: dict) -> tuple[str, str, str]:
    return entry["name"], run["estimator"], run["sensors_requested"]


def _fixed_vector(values: Sequence[float | None] | None, n: int, **options) -> tuple[str, ...]:
    if values is None:
        return (MISSING,) * n
    return tuple(fixed(v, **options) for v in values)


def _left_out(doc: dict[str, Any]) -> str:
    """One line naming the runs that do not apply (status unavailable), and why."""
    why: dict[str, list[str]] = {}
    for entry in doc["sets"]:
        for run in entry["runs"]:
            if run["status"] == "unavailable":
                label = f"{run['estimator']} [{run['sensors_requested']}]"
                why.setdefault(run["message"] or "unavailable", []).append(label)
    if not why:
        return ""
    n = sum(len(v) for v in why.values())
    reasons = "; ".join(
        f"{', '.join(dict.fromkeys(labels))}: {reason}" for reason, labels in why.items()
    )
    return f"{n} runs left out, as they do not apply ({reasons})."


def _vector(values: Sequence[float | None] | None, n: int, **options) -> tuple[str, ...]:
    if values is None:
        return (MISSING,) * n
    return tuple(number(v, **options) for v in values)


def build_tables(doc: dict[str, Any]) -> list[Table]:
    """The report's tables from a results document (:mod:`fusion.report` schema)."""
    sets = doc["sets"]
    estimates, bounds, residuals, errors = [], [], [], []
    for entry in sets:
        for run in entry["runs"]:
            pose = run["pose"]
            if run["status"] == "unavailable":
                continue  # said once, under the table
            estimates.append(
                (
                    *_key(entry, run),
                    run["status"],
                    number(run["iterations"], digits=6),
                    fixed(run["elapsed_s"], scale=1e3, decimals=2),
                    *_fixed_vector(pose and pose["position"], 3, scale=1e3, decimals=4),
                    *_fixed_vector(pose and pose["rpy_zyx"], 3, scale=180 / np.pi, decimals=5),
                    str(len(run["outliers"])) if pose else MISSING,
                )
            )
            bounds.append(
                (
                    *_key(entry, run),
                    *_fixed_vector(run["sigma3_position_m"], 3, scale=1e3, decimals=4),
                    *_fixed_vector(run.get("sigma3_rpy_zyx_rad"), 3, scale=180 / np.pi, decimals=5),
                    *_fixed_vector(run["sigma3_rotation_rad"], 3, scale=1e3, decimals=4),
                )
            )
            for sensor, stats in run["residuals"].items():
                unit = stats["unit"]
                residuals.append(
                    (
                        *_key(entry, run),
                        sensor,
                        str(stats["n"]),
                        number(stats["rms"], scale=1e3 if unit == "m" else 1.0),
                        "mm" if unit == "m" else unit,
                    )
                )
            if entry["has_truth"]:
                error = run["error_vs_truth"] or {}
                errors.append(
                    (
                        *_key(entry, run),
                        fixed(error.get("position_m"), scale=1e3, decimals=4),
                        fixed(error.get("rotation_rad"), scale=1e3, decimals=4),
                    )
                )
    ident = ("Set", "Estimator", "Sensors")
    tables = [
        Table(
            "estimates",
            "Estimates",
            "T_planned_actual per estimator and sensor subset on the recorded set; "
            "rpy_zyx = [phi, theta, psi], R = Rz(phi) Ry(theta) Rx(psi).",
            (*ident, "Status", "Iterations", "Runtime [ms]", "x [mm]", "y [mm]", "z [mm]",
             "φ [deg]", "θ [deg]", "ψ [deg]", "Outliers"),
            tuple(estimates),
            _left_out(doc),
        ),
        Table(
            "bounds",
            "3-sigma bounds",
            "From the estimator's covariance: position on the planned axes; the ZYX angles "
            "φ, θ, ψ of the estimates table (their own 3σ, in degrees; — at gimbal lock); "
            "the rotation on the body axes.",
            (*ident, "3σ x [mm]", "3σ y [mm]", "3σ z [mm]", "3σ φ [deg]", "3σ θ [deg]",
             "3σ ψ [deg]", "3σ ωx [mrad]", "3σ ωy [mrad]", "3σ ωz [mrad]"),
            tuple(bounds),
            _left_out(doc),
        ),
        Table(
            "residuals",
            "Residuals",
            "RMS of the residuals per sensor at the estimate (pixels for cameras), outliers "
            "excluded.",
            (*ident, "Sensor", "Readings", "RMS", "Unit"),
            tuple(residuals),
            _left_out(doc),
        ),
    ]  # fmt: skip
    if errors:
        tables.append(
            Table(
                "truth-errors",
                "Errors against the truth",
                "|t_true - t_est| and the angle of R_est^T R_true.",
                (*ident, "Position error [mm]", "Rotation error [mrad]"),
                tuple(errors),
            )
        )
    tables += _cross_validation_tables(doc)
    tables += _monte_carlo_tables(doc)
    tables += _replanning_tables(doc)
    return tables


def _cross_validation_tables(doc: dict[str, Any]) -> list[Table]:
    """Held-out accuracy per estimate (``fusion compare --cross-validate K``)."""
    rows = []
    for entry in doc["sets"]:
        for run in entry["runs"]:
            cv = run.get("cross_validation")
            if cv is None:
                continue
            fit = run.get("fit") or {}
            rows.append(
                (
                    *_key(entry, run),
                    str(cv["folds"]),
                    str(cv["n"]),
                    number(fit.get("position_mean_m"), scale=1e3),
                    number(cv["position_mean_m"], scale=1e3),
                    number(cv["position_sd_m"], scale=1e3),
                    number(cv["position_max_m"], scale=1e3),
                    number(fit.get("rotation_mean_rad"), scale=180 / np.pi),
                    number(cv["rotation_mean_rad"], scale=180 / np.pi),
                    number(cv["rotation_max_rad"], scale=180 / np.pi),
                )
            )
    if not rows:
        return []
    return [
        Table(
            "cross-validation",
            "Cross-validation",
            f"Each fold's pose-tracker readings predicted by the estimate fitted to the other "
            f"folds (seed {doc['seed']}, unknowns {','.join(doc.get('unknowns', ['base']))}): "
            "translation and rotation angle of T_pred^-1 T_meas over every held-out reading, "
            "beside the same in sample.",
            ("Set", "Estimator", "Sensors", "Folds", "Readings", "In-sample mean [mm]",
             "Held-out mean [mm]", "Held-out sd [mm]", "Held-out max [mm]",
             "In-sample mean [deg]", "Held-out mean [deg]", "Held-out max [deg]"),
            tuple(rows),
        )
    ]  # fmt: skip


def _monte_carlo_tables(doc: dict[str, Any]) -> list[Table]:
    summary, rmse, crlb, efficiency, beyond = [], [], [], [], []
    trials = doc["trials"]
    for entry in doc["sets"]:
        mc = entry["montecarlo"]
        if mc is None:
            continue
        for run in mc["runs"]:
            if run["status"] == "unavailable":
                continue  # as in the estimates: said once there
            key = _key(entry, run)
            ok = run["status"] == "ok"
            interval = run.get("nees_interval") if ok else None
            summary.append(
                (
                    *key,
                    run["status"],
                    str(mc["trials"]),
                    str(run["failures"]) if "failures" in run else MISSING,
                    number(run.get("mean_nees") if ok else None),
                    *_vector(interval, 2),
                    run.get("nees_verdict", "n/a") if ok else "n/a",
                    number(run.get("mean_position_error_m") if ok else None, scale=1e3),
                    number(run.get("mean_rotation_error_rad") if ok else None, scale=1e3),
                    number(run.get("median_elapsed_s") if ok else None, scale=1e3),
                )
            )
            for rows, name in ((rmse, "rmse"), (crlb, "crlb_sigma"), (efficiency, "efficiency")):
                values = run.get(name) if ok or name == "crlb_sigma" else None
                scale = 1.0 if name == "efficiency" else 1e3
                rows.append((*key, *_vector(values and values[:6], 6, scale=scale)))
            beyond += _beyond_base_rows(key, run, ok)
    if not summary:
        return []
    ident = ("Set", "Estimator", "Sensors")
    mrad_mm = tuple(f"{a} [{'mrad' if a.startswith('ω') else 'mm'}]" for a in AXIS_HEADERS)
    return [
        Table(
            "montecarlo",
            "Monte Carlo",
            f"{trials} trials per set, noise re-drawn around the truth; failures raised or "
            "did not converge; NEES over every estimated parameter, consistent when its "
            "mean lies in the two-sided 95 % interval of the mean of chi-square(p) draws, p "
            "the parameters (6 for the base; optimistic above, pessimistic below).",
            (*ident, "Status", "Trials", "Failures", "Mean NEES", "NEES 95 % low",
             "NEES 95 % high", "Verdict", "Mean position error [mm]",
             "Mean rotation error [mrad]", "Median runtime [ms]"),
            tuple(summary),
        ),
        Table(
            "rmse",
            "RMSE per tangent axis",
            "Root mean square of the tangent error xi, T_true = T_est Exp(xi), body frame.",
            (*ident, *mrad_mm),
            tuple(rmse),
        ),
        Table(
            "crlb",
            "Cramér–Rao bound per tangent axis",
            "Square root of the diagonal of the inverse Fisher information at the truth.",
            (*ident, *mrad_mm),
            tuple(crlb),
        ),
        Table(
            "efficiency",
            "Efficiency per tangent axis",
            "CRLB / MSE per axis: 1 for an efficient estimator.",
            (*ident, *AXIS_HEADERS),
            tuple(efficiency),
        ),
        *_beyond_base_table(beyond),
    ]  # fmt: skip


def _beyond_base_rows(key: tuple[str, ...], run: dict[str, Any], ok: bool) -> list[tuple]:
    """One row per estimated parameter beyond the base (``--unknowns``): its name, RMSE,
    Cramér–Rao bound and efficiency."""
    names = run.get("parameters") or []
    rows = []
    for i, name in enumerate(names[6:], start=6):
        rmse = run["rmse"][i] if ok else None
        efficiency = run["efficiency"][i] if ok else None
        rows.append((*key, name, number(rmse), number(run["crlb_sigma"][i]), number(efficiency)))
    return rows


def _beyond_base_table(rows: list[tuple]) -> list[Table]:
    if not rows:
        return []
    return [
        Table(
            "montecarlo-unknowns",
            "Monte Carlo, every unknown beyond the base",
            "Each estimated parameter beyond the base, its truth drawn from its prior per trial: "
            "RMSE and Cramér–Rao bound (Bayesian: the prior included, at the prior mean) in SI "
            "units (m, rad), and CRLB / MSE (1 for an efficient estimator).",
            ("Set", "Estimator", "Sensors", "Parameter", "RMSE [SI]", "CRLB [SI]",
             "Efficiency"),
            tuple(rows),
        )
    ]  # fmt: skip


def _replanning_tables(doc: dict[str, Any]) -> list[Table]:
    runs = doc.get("replanning") or []
    if not runs:
        return []
    rows = []
    for run in runs:
        error = run["estimate_error_vs_truth"] or {}
        rows.append(
            (
                run["set"],
                run["method"],
                run["estimator"],
                number(error.get("position_m"), scale=1e3),
                number(error.get("rotation_rad"), scale=1e3),
                number(run["initial_position_error_m"], scale=1e3),
                number(run["max_position_error_m"], scale=1e3),
                number(run["check_after_s"]),
                number(run["max_position_error_after_m"], scale=1e3),
                number(run["max_orientation_error_after_rad"], scale=1e3),
                number(run["final_position_error_m"], scale=1e3),
                number(run["final_orientation_error_rad"], scale=1e3),
                number(run["converge_time_s"]),
                number(run["min_singular_value"]),
            )
        )
    return [
        Table(
            "replanning",
            "Replanning (paper §5.3, §6.2)",
            "The planned trajectory followed from the misplaced base: the controller uses the "
            "estimate (pose: eq. 38-42 with the estimated T; velocity-space: eq. 43-44 driven "
            "by the §5.2 calibration T_c(t)); errors of the tip in the planned frame with the "
            "true base error; 'from t' is the velocity-space calibration's horizon.",
            ("Set", "Method", "Estimator", "Estimate error [mm]", "Estimate error [mrad]",
             "Initial position error [mm]", "Max position error [mm]", "From t [s]",
             "Max position error from t [mm]", "Max orientation error from t [mrad]",
             "Final position error [mm]", "Final orientation error [mrad]",
             "Below 1 mm from [s]", "Smallest singular value"),
            tuple(rows),
        )
    ]  # fmt: skip
