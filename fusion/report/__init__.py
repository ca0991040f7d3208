"""Comparison reports: estimators x sensor subsets, Monte Carlo campaigns, figures.

``fusion compare`` (and :func:`compare_sets` + :func:`write_report`) estimates each
calibration set with every estimator on every sensor subset, optionally runs a Monte
Carlo campaign around the set's truth (:mod:`fusion.evaluation.montecarlo`: noise re-draw,
campaigns, CRLB, NEES, serial or on dask.distributed; the estimator specs and sensor subsets
are :mod:`fusion.estimators.registry`'s) and writes ``report.html`` (self-contained), ``report.md``,
``results.json`` and the figures (PNG) into one folder (:mod:`fusion.report.document`).
``fusion demo`` adds replanned runs to the same report (:mod:`fusion.report.replanning`).

Modules: :mod:`~fusion.report.comparison` (the runs and the results document),
:mod:`~fusion.report.headline` (a set's recommended estimate and verdict),
:mod:`~fusion.report.tables` (the tables as text), :mod:`~fusion.report.figures`
(the plots: matplotlib, Agg), :mod:`~fusion.report.figure_files` (the figures a report
places), :mod:`~fusion.report.text` (the headline's rows, the terminal's summary),
:mod:`~fusion.report.document` (HTML and Markdown from ``templates/``, the files
written), :mod:`~fusion.report.replanning` (replanned runs as entries and figures).

``results.json`` (format ``fusion-comparison``, version 1)
-----------------------------------------------------------

SI units throughout (m, rad, s; px for camera residuals). Tangent vectors and 6x6
covariances are over ``xi = [omega (rad), v (m)]`` with ``T_true = T_est * Exp(xi)``
(right perturbation, body frame), in the order of ``axes``. ``null`` marks a value that
does not exist (a degenerate subset, a failed estimator; JSON has no NaN)::

    {
      "format": "fusion-comparison", "version": 1, "fusion_version": "0.1.0",
      "estimators": ["newton", "closed-form", "graph", "ekf", "velocity-space",
                     "graph:gnc", ...],
      "sensor_subsets": ["all", "encoders", "camera,laser", ...],
      "trials": N, "seed": S, "outliers_fraction": 0.0,
      "axes": ["omega_x", "omega_y", "omega_z", "v_x", "v_y", "v_z"],
      "nees_probability": 0.95,
      "unknowns": ["base", ...],       # what the recorded-set estimates estimated
      "cross_validate": K,             # folds (0: no cross-validation)
      "tables": ["estimates", "bounds", "residuals", "truth-errors", "cross-validation",
                 "montecarlo",
                 "rmse", "crlb", "efficiency", "replanning"],  # the HTML table ids written
      "figures": [{"file": "set1-NAME-convergence.png", "title": "...",
                   "kind": "readings" | "scene" | "convergence" | "runtime" | "errors"
                           | "ellipses" | "replanning-fig5" | "replanning-fig6", "set": 0}],
      "sets": [{
        "name": "...", "source": "path/to/set.json" | null, "has_truth": true,
        "truth": POSE | null,
        "runs": [{                                     # one per subset x estimator
          "estimator": "graph", "sensors_requested": "all",
          "sensors": ["encoders", "camera", "laser"],  # the instances used
          "status": "ok" | "not-converged" | "degenerate" | "unavailable" | "failed",
          "message": "..." | null,                     # why, when not ok (unavailable:
                                                       # the set lacks the sensor, or the
                                                       # estimator does not use it)
          "converged": bool, "iterations": int, "elapsed_s": s,
          "pose": POSE, "covariance": 6x6,
          # Every sigma3 is widened by the verdict's interval_factor (Student-t, where a
          # noise is estimated from few dof) and null when the verdict is not determined.
          "sigma3_position_m": [3],    # 3 sigma on the planned axes
          "sigma3_rotation_rad": [3],  # 3 sigma on the body axes omega_x, omega_y,
                                       # omega_z (kept for compatibility; they are not
                                       # the sigmas of phi, theta, psi)
          "sigma3_rpy_zyx_rad": [3],   # 3 sigma of the ZYX angles [phi, theta, psi] of
                                       # "pose", rad (the covariance carried to the angles:
                                       # fusion.geometry.rpy_zyx_covariance); each null at
                                       # gimbal lock (theta = +-90 deg)
          "residuals": {"camera": {"n": 50, "rms": 0.49, "unit": "px"}, ...},
          "outliers": [reading indices],
          "error_vs_truth": {"position_m": m, "rotation_rad": rad, "tangent": [6]} | null,
          "fit": null | {...},         # in sample over the pose-tracker readings, the
                                       # fields of a result's fit.in_sample
          "cross_validation": null | {...}, # --cross-validate: a result's
                                       # fit.cross_validation (folds, seed, per_fold, ...)
          "adequacy": {"encoders": {"dof": d, "leverage": l, "chi2_ratio": r | null,
                                    "tested": bool, "consistent": bool,
                                    "finding": "ok" | "too large" | "too small" |
                                               "not tested",
                                    "noise_factor": f | null, "noise_estimated": bool},
                       ...},           # per sensor, two-sided at 1 % (a result's adequacy)
          "identifiability": ["...explanation...", ...],  # unobservable, then weak
          "verdict": {"status": "use" | "check" | "not determined", "reasons": [...],
                      "notes": [...], "interval_factor": f | null}  # a result's verdict
        }],                            # fields after "message" are null unless ok/not-converged
        "headline": null | {           # fusion.report.headline: can it be used?
          "estimator": "graph", "sensors_requested": "all", "why": "...",
          "pose": POSE, "sigma3_position_m": [3], "sigma3_rotation_rad": [3],
          "sigma3_rpy_zyx_rad": [3],   # the run's: what the report shows beside phi,
                                       # theta, psi (absent from earlier documents)
          "agreement": {"estimators": {"sigma": s, "with": "newton [all]"} | null,
                        "sensor_subsets": {...} | null},   # largest, in combined sigmas
          "adequacy": {...}, "cross_validation": {...} | null,
          "identifiability": [...], "outliers": [...],
          "interval_factor": f | null,  # the recommended run's
          "verdict": "use" | "check" | "not determined",  # fusion.estimators.verdict,
          "reasons": ["..."], "notes": ["..."]  # with disagreements beyond 3 sigma
        },
        "montecarlo": null | {
          "trials": N, "seed": S, "runner": "serial" | "dask",
          "runs": [{
            "estimator": "graph", "sensors_requested": "all",
            "status": "ok" | "failed" | "degenerate" | "unavailable", "message": ...,
            # with status ok or failed:
            "successes": int, "failures": int,          # failures = raised + not_converged
            "raised": int, "not_converged": int, "failure_messages": [...],
            "rmse": [6], "bias": [6], "crlb_sigma": [6], "efficiency": [6],  # CRLB / MSE
            "crlb": 6x6, "mean_covariance": 6x6,        # the bound; the mean reported one
            "mean_nees": float, "nees_interval": [low, high],
            "nees_verdict": "consistent" | "optimistic" | "pessimistic" | "n/a",
            "mean_position_error_m": m, "mean_rotation_error_rad": rad,
            "median_elapsed_s": s,
            "outliers": {"injected": int, "found": int, "hit": int},  # over successes
            "trial_errors": [[6] | null per trial], "trial_nees": [float | null per trial]
          }]
        },
        "montecarlo_note": "no truth in the set: no Monte Carlo"
                           | "no Monte Carlo requested for this set" | null,
        "cross_validation_note": "... fewer than the K folds: no cross-validation" | null
      }],
      "replanning": [{                 # optional (fusion demo): replanned runs
        "label": "...", "set": "NAME", "source": "path/to/set.json",
        "method": "position" | "pose" | "velocity-space", "estimator": "graph" | ...,
        "law": "...", "trajectory": "circle" | "path.csv", "duration_s": s, "rate_hz": Hz,
        "truth_known": bool,           # simulated at the set's truth (else at the estimate)
        "estimate": POSE,              # the T_planned_actual the controller used
        "estimate_error_vs_truth": {"position_m": m, "rotation_rad": rad} | null,
        "initial_position_error_m": m, "max_position_error_m": m,
        "max_orientation_error_rad": rad,
        "check_after_s": s,            # the velocity-space horizon
        "max_position_error_after_m": m, "max_orientation_error_after_rad": rad,
        "final_position_error_m": m, "final_orientation_error_rad": rad,
        "converge_time_s": s | null,   # from when the error stays below 1 mm
        "min_singular_value": float,
        "files": {"trajectory": "DIR/trajectory.csv", "tracking": ..., "summary": ...,
                  "fig5": ..., "fig6": ...}  # relative to the report folder
      }]
    }

where ``POSE = {"position_m": [3], "rpy_zyx_rad": [phi, theta, psi],
"quaternion_wxyz": [4]}`` is ``T_planned_actual`` (``R = Rz(phi) Ry(theta) Rx(psi)``).
The Monte Carlo statistics are over the successful trials (no exception, converged);
``nees_interval`` is ``chi2.ppf([0.025, 0.975], 6 n) / n`` for n successes. Every number
except the run times depends only on the sets, the options and the seed.
"""

from fusion.report.comparison import Comparison, compare_sets
from fusion.report.document import markdown_table, write_report
from fusion.report.figure_files import build_figures
from fusion.report.replanning import replanning_entry, replanning_figures
from fusion.report.tables import build_tables
from fusion.report.text import text_summary

__all__ = [
    "Comparison",
    "build_figures",
    "build_tables",
    "compare_sets",
    "markdown_table",
    "replanning_entry",
    "replanning_figures",
    "text_summary",
    "write_report",
]
