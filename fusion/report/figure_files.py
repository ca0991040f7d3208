"""The figures a report places: each set's PNG files, and where on the page each stands.

:func:`build_figures` draws them (with :mod:`fusion.report.figures`) from a
:class:`~fusion.evaluation.comparison.Comparison`'s estimates and Monte Carlo campaigns, per set
and named after it (:func:`set_slug`): the recommended estimate's per-reading residuals and
the 3-D scene in the planned frame (:func:`headline_figures`, beside the set's headline),
convergence (paper Fig. 4) and run times; with a campaign, the error distributions and the
covariance ellipses. :data:`FIGURE_SECTION` says which section each kind stands beside.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fusion.evaluation.comparison import Comparison
from fusion.format.records import CalibrationSet
from fusion.report.figures import (
    convergence_figure,
    ellipse_figure,
    error_distribution_figure,
    png_bytes,
    reading_residual_figure,
    runtime_figure,
    scene_figure,
)
from fusion.sensors import build_models, load_robot
from fusion.sensors.encoders import EncoderMeasurement


@dataclass(frozen=True)
class FigureFile:
    """A rendered figure: file name, title, kind, the set's index and the PNG bytes."""

    file: str
    title: str
    kind: str
    set_index: int
    png: bytes


def set_slug(index: int, name: str) -> str:
    """``set<index + 1>-<name>`` with the name made file-safe: how a set's files are named."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip("-.") or "set"
    return f"set{index + 1}-{safe}"


def _main_subset(labels: Sequence[str]) -> str:
    """The subset the per-estimator figures show: all sensors if compared, else the first."""
    return "all" if "all" in labels else labels[0]


def build_figures(comparison: Comparison) -> list[FigureFile]:
    """The figures of every set: convergence (Fig. 4) and run times; with a campaign, the
    error distributions and the covariance ellipses.

    Convergence and ellipses show the estimators on the fused subset ``all`` when it is
    compared, else on the first subset; the others show every estimator and subset.
    """
    figures = []
    for i, cs in enumerate(comparison.sets):
        entry = comparison.doc["sets"][i]
        slug = set_slug(i, cs.name)
        figures += headline_figures(comparison, i, slug)
        runs = [r for r in entry["runs"] if r["pose"] is not None]
        first = _main_subset(comparison.doc["sensor_subsets"])
        histories = [
            (label, comparison.estimates[(i, label, subset)].history)
            for (j, label, subset) in comparison.estimates
            if j == i
            and subset == first
            and len(comparison.estimates[(j, label, subset)].history) > 1
        ]
        if histories:
            title = f"{cs.name}: convergence, sensors {first} (paper Fig. 4)"
            truth = cs.truth.pose3() if cs.truth is not None else None
            fig = convergence_figure(histories, truth=truth, title=title)
            figures.append(
                FigureFile(f"{slug}-convergence.png", title, "convergence", i, png_bytes(fig))
            )
        campaign = comparison.campaigns.get(i)
        mc_runs = {
            (r["estimator"], r["sensors_requested"]): r
            for r in (entry["montecarlo"] or {}).get("runs", [])
            if r["status"] == "ok"
        }
        if runs:
            labels = [f"{r['estimator']} [{r['sensors_requested']}]" for r in runs]
            medians = None
            if mc_runs:
                medians = [
                    mc_runs.get((r["estimator"], r["sensors_requested"]), {}).get(
                        "median_elapsed_s"
                    )
                    for r in runs
                ]
                medians = [np.nan if m is None else m for m in medians]
            title = f"{cs.name}: run time"
            fig = runtime_figure(labels, [r["elapsed_s"] for r in runs], medians, title=title)
            figures.append(FigureFile(f"{slug}-runtime.png", title, "runtime", i, png_bytes(fig)))
        if campaign is None:
            continue
        ok = campaign.ok()
        labels = [f"{e.label} [{s.label}]" for e, s in campaign.combos]
        title = f"{cs.name}: Monte Carlo errors ({campaign.trials} trials)"
        fig = error_distribution_figure(
            labels,
            [campaign.position_error[ok[:, k], k] for k in range(len(labels))],
            [campaign.rotation_error[ok[:, k], k] for k in range(len(labels))],
            title=title,
        )
        figures.append(FigureFile(f"{slug}-errors.png", title, "errors", i, png_bytes(fig)))
        fused = [s for _, s in campaign.combos if s.label == first]
        subset = fused[0] if fused else campaign.combos[0][1]
        rows = [
            (
                e.label,
                campaign.errors[ok[:, k], k],
                campaign.statistics[k].mean_covariance,
                campaign.crlb[k],
            )
            for k, (e, s) in enumerate(campaign.combos)
            if s == subset
        ]
        title = f"{cs.name}: Monte Carlo errors and 3σ ellipses, sensors {subset.label}"
        fig = ellipse_figure(rows, title=title)
        figures.append(FigureFile(f"{slug}-ellipses.png", title, "ellipses", i, png_bytes(fig)))
    return figures


#: The arm is drawn at this many grid poses in the scene.
SCENE_POSES = 4


def headline_figures(comparison: Comparison, i: int, slug: str) -> list[FigureFile]:
    """The recommended estimate's per-reading residuals and the 3-D scene of the set."""
    cs, head = comparison.sets[i], comparison.doc["sets"][i].get("headline")
    if head is None:
        return []
    estimate = comparison.estimates[(i, head["estimator"], head["sensors_requested"])]
    subset = None if head["sensors_requested"] == "all" else head["sensors_requested"].split(",")
    models = build_models(cs, sensors=subset)
    T = estimate.T_planned_actual
    values = {name: u.value for name, u in estimate.unknowns.items()}
    moved = [m.at(values) for m in models] if values else list(models)
    whitened = np.array(
        [np.linalg.norm(m.whitened(T)[0]) / np.sqrt(m.dim) for m in moved], dtype=float
    )
    label = f"{head['estimator']} [{head['sensors_requested']}]"
    title = f"{cs.name}: each reading's whitened residual at the {label} estimate"
    fig = reading_residual_figure(
        np.array([m.index for m in moved]),
        [m.sensor for m in moved],
        whitened,
        estimate.outliers,
        title=title,
    )
    figures = [FigureFile(f"{slug}-readings.png", title, "readings", i, png_bytes(fig))]
    title = f"{cs.name}: the site in the planned frame, {label} estimate"
    fig = scene_figure(*_scene(cs, moved, T), title=title)
    figures.append(FigureFile(f"{slug}-scene.png", title, "scene", i, png_bytes(fig)))
    return figures


def _scene(cs: CalibrationSet, models, T):
    """The grid, the base, the arm at a few encoder poses and the encoder residuals, in
    the planned frame."""
    grid = np.array([p.position for p in cs.grid], dtype=float).reshape(-1, 3)
    encoders = [m for m in models if isinstance(m, EncoderMeasurement)]
    robot = load_robot(cs)
    T_matrix = T.matrix()
    picks = encoders[:: max(len(encoders) // SCENE_POSES, 1)][:SCENE_POSES]
    arms = [T_matrix @ robot.link_frames(m.joints) for m in picks]
    residuals = None
    if encoders:
        start = np.array([m.p_planned_grid for m in encoders])
        residuals = (start, np.array([m.residual(T)[:3] for m in encoders]))
    return grid, T_matrix, arms, residuals


#: Which section each kind of figure stands beside.
FIGURE_SECTION = {
    "readings": "headline",
    "scene": "headline",
    "convergence": "estimates",
    "runtime": "bounds",
    "errors": "montecarlo",
    "ellipses": "rmse",
    "replanning-fig5": "replanning",
    "replanning-fig6": "replanning",
}
