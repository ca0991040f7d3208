"""Figures of a comparison, drawn with matplotlib's Agg canvas (no GUI, no global state).

Every function returns a :class:`matplotlib.figure.Figure`; :func:`png_bytes` renders it.
Figures are built on their own :class:`~matplotlib.backends.backend_agg.FigureCanvasAgg`,
never through ``pyplot``, so they work the same in a script, a worker and a notebook
(show one there with ``IPython.display.Image(png_bytes(fig))``).

Units on the axes: positions in mm, rotations in mrad (tangent errors) or rad (Fig. 4's
ZYX Euler angles), run times in ms.
"""

from __future__ import annotations

import io
from collections.abc import Sequence

import gtsam
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from fusion.geometry import rpy_zyx_from_rot

#: 2-D projections of the tangent ``[omega, v]`` drawn by :func:`ellipse_figure`:
#: (axis indices, axis labels, scale to display units, unit).
ELLIPSE_PANELS = (
    ((3, 4), ("v_x", "v_y"), 1e3, "mm"),
    ((0, 1), ("omega_x", "omega_y"), 1e3, "mrad"),
    ((1, 2), ("omega_y", "omega_z"), 1e3, "mrad"),
)
#: The ellipses are drawn at this many sigma (3 sigma holds 98.9 % of a 2-D Gaussian).
ELLIPSE_SIGMAS = 3.0
_COMPONENT_COLOURS = ("tab:blue", "tab:orange", "tab:green")


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def png_bytes(fig: Figure, *, dpi: int = 100) -> bytes:
    """The figure as PNG bytes."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


def convergence_figure(
    histories: Sequence[tuple[str, Sequence[gtsam.Pose3]]],
    *,
    truth: gtsam.Pose3 | None = None,
    max_iterations: int | None = None,
    title: str = "",
) -> Figure:
    """The paper's Fig. 4 per estimator: (a) position [mm], (b) orientation [rad, ZYX].

    Args:
        histories: ``(label, iterates)`` per estimator, the initial guess first.
        truth: drawn as dashed lines when given.
        max_iterations: show at most this many iterations (the paper shows 16).
        title: the figure's title.
    """
    rows = max(len(histories), 1)
    fig = _figure(10.0, 2.6 * rows + 0.6)
    axes = fig.subplots(rows, 2, squeeze=False)
    for row, (label, history) in enumerate(histories):
        poses = list(history)[: None if max_iterations is None else max_iterations + 1]
        k = np.arange(len(poses))
        position = np.array([np.asarray(T.translation()) for T in poses]) * 1e3
        rpy = np.array([rpy_zyx_from_rot(T.rotation()) for T in poses])
        for col, (values, names, unit) in enumerate(
            (
                (position, ("x", "y", "z"), "mm"),
                (rpy, ("phi (z)", "theta (y)", "psi (x)"), "rad"),
            )
        ):
            ax = axes[row, col]
            for c in range(3):
                ax.plot(
                    k, values[:, c], marker="o", ms=3, color=_COMPONENT_COLOURS[c], label=names[c]
                )
            if truth is not None:
                reference = (
                    np.asarray(truth.translation()) * 1e3
                    if col == 0
                    else rpy_zyx_from_rot(truth.rotation())
                )
                for c in range(3):
                    ax.axhline(reference[c], color=_COMPONENT_COLOURS[c], ls="--", lw=0.8)
            part = "(a) position" if col == 0 else "(b) orientation"
            ax.set_title(f"{label}: {part}", fontsize=10)
            ax.set_xlabel("iteration" if label != "ekf" else "update")
            ax.set_ylabel(f"[{unit}]")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8, loc="best")
    if title:
        fig.suptitle(title)
    return fig


def error_distribution_figure(
    labels: Sequence[str],
    position_errors: Sequence[np.ndarray],
    rotation_errors: Sequence[np.ndarray],
    *,
    title: str = "",
) -> Figure:
    """Box plots of the Monte Carlo errors per estimator: position [m] and rotation [rad]
    (drawn in mm and mrad)."""
    fig = _figure(max(6.0, 0.9 * len(labels) + 3.0), 4.2)
    axes = fig.subplots(1, 2)
    for ax, values, name in (
        (axes[0], position_errors, "position error [mm]"),
        (axes[1], rotation_errors, "rotation error [mrad]"),
    ):
        data = [np.asarray(v, float)[np.isfinite(v)] * 1e3 for v in values]
        ax.boxplot(data, tick_labels=list(labels), showmeans=True)
        ax.set_ylabel(name)
        ax.set_yscale("log")
        ax.tick_params(axis="x", labelrotation=45, labelsize=8)
        ax.grid(alpha=0.3, axis="y")
    if title:
        fig.suptitle(title)
    return fig


def _ellipse(covariance_2d: np.ndarray, sigmas: float) -> np.ndarray:
    """Points (2, 100) of the ``sigmas``-sigma ellipse of a 2x2 covariance, centred at 0."""
    values, vectors = np.linalg.eigh(0.5 * (covariance_2d + covariance_2d.T))
    t = np.linspace(0.0, 2 * np.pi, 100)
    circle = np.vstack([np.cos(t), np.sin(t)])
    return sigmas * vectors @ (np.sqrt(np.clip(values, 0.0, None))[:, None] * circle)


def ellipse_figure(
    rows: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray]],
    *,
    title: str = "",
) -> Figure:
    """Covariance ellipses against the scatter of Monte Carlo errors.

    Args:
        rows: ``(label, errors (n, 6), covariance (6, 6), crlb (6, 6))`` per estimator:
            tangent errors ``[omega (rad), v (m)]``, the mean covariance the estimator
            reported, and the Cramér–Rao bound.
        title: the figure's title.

    Each row shows the projections of :data:`ELLIPSE_PANELS`: the errors as dots, the
    reported covariance (solid) and the bound (dashed) as 3-sigma ellipses.
    """
    n = max(len(rows), 1)
    fig = _figure(11.0, 3.3 * n + 0.6)
    axes = fig.subplots(n, len(ELLIPSE_PANELS), squeeze=False)
    for r, (label, errors, covariance, bound) in enumerate(rows):
        errors = np.asarray(errors, float)
        errors = errors[np.all(np.isfinite(errors), axis=1)]
        for c, ((i, j), names, scale, unit) in enumerate(ELLIPSE_PANELS):
            ax = axes[r, c]
            ax.scatter(errors[:, i] * scale, errors[:, j] * scale, s=6, alpha=0.5, color="tab:gray")
            idx = np.ix_([i, j], [i, j])
            for matrix, style, name in ((covariance, "-", "reported"), (bound, "--", "CRLB")):
                if np.all(np.isfinite(matrix)):
                    curve = _ellipse(np.asarray(matrix)[idx], ELLIPSE_SIGMAS) * scale
                    ax.plot(curve[0], curve[1], style, lw=1.2, label=f"{name} 3σ")
            ax.set_xlabel(f"{names[0]} [{unit}]")
            ax.set_ylabel(f"{names[1]} [{unit}]")
            ax.set_title(label, fontsize=10)
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
            if c == 0:
                ax.legend(fontsize=8, loc="upper right")
    if title:
        fig.suptitle(title)
    return fig


def runtime_figure(
    labels: Sequence[str],
    single_s: Sequence[float],
    monte_carlo_median_s: Sequence[float] | None = None,
    *,
    title: str = "",
) -> Figure:
    """Run time per estimator [s] (drawn in ms, log scale): the recorded set's run and,
    when given, the Monte Carlo median."""
    fig = _figure(8.0, 0.45 * len(labels) + 1.6)
    ax = fig.subplots()
    y = np.arange(len(labels))
    height = 0.4 if monte_carlo_median_s is not None else 0.7
    ax.barh(y, np.asarray(single_s, float) * 1e3, height=height, label="recorded set")
    if monte_carlo_median_s is not None:
        ax.barh(
            y + height,
            np.asarray(monte_carlo_median_s, float) * 1e3,
            height=height,
            label="Monte Carlo median",
        )
    ax.set_yticks(y + (height / 2 if monte_carlo_median_s is not None else 0.0), labels)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("run time [ms]")
    ax.grid(alpha=0.3, axis="x")
    ax.legend(fontsize=8, loc="best")
    if title:
        fig.suptitle(title)
    return fig


#: Sensors' colours in the per-reading figures (in the order the set lists them).
SENSOR_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:cyan")


def reading_residual_figure(
    readings: np.ndarray,
    sensors: Sequence[str],
    whitened: np.ndarray,
    outliers: Sequence[int],
    *,
    title: str,
) -> Figure:
    """Each reading's whitened residual ``|L^-1 r| / sqrt(dim)`` (about 1 for a reading
    that fits its noise) against its index, coloured by sensor, outliers marked: the bad
    reading is found by eye."""
    fig = _figure(9.0, 3.2)
    ax = fig.subplots()
    names = list(dict.fromkeys(sensors))
    sensors = np.asarray(sensors)
    for k, name in enumerate(names):
        mine = sensors == name
        colour = SENSOR_COLOURS[k % len(SENSOR_COLOURS)]
        ax.scatter(readings[mine], whitened[mine], s=9, color=colour, label=name)
    bad = np.isin(readings, list(outliers))
    if bad.any():
        ax.scatter(readings[bad], whitened[bad], s=70, facecolors="none", edgecolors="red",
                   linewidths=1.5, label="outlier")  # fmt: skip
        for i, w in zip(readings[bad][:12], whitened[bad][:12], strict=True):
            ax.annotate(f"#{i}", (i, w), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.axhline(3.0, color="0.4", lw=0.8, ls="--", label="3 σ")
    if whitened.max() > 30:
        ax.set_yscale("log")
    else:
        ax.set_ylim(0.0, max(3.6, 1.1 * float(whitened.max())))
    ax.set_xlabel("reading (measurements[i])")
    ax.set_ylabel("whitened residual [σ]")
    ax.set_title(title, fontsize=10, loc="left")
    ax.legend(fontsize=8, ncols=min(len(names) + 2, 6), loc="upper right")
    ax.grid(True, alpha=0.3)
    return fig


def scene_figure(
    grid_planned: np.ndarray,
    T_planned_actual: np.ndarray,
    arms_planned: Sequence[np.ndarray],
    residuals: tuple[np.ndarray, np.ndarray] | None,
    *,
    title: str,
) -> Figure:
    """The site in the planned frame [mm]: the grid, the planned and the estimated base
    frames, the arm at a few grid poses (its joint frames, from Pinocchio) and the
    encoder residuals magnified (the scale in the legend)."""
    from fusion.replan.figures import equal_axes_3d

    fig = _figure(7.0, 6.0)
    ax = fig.add_subplot(projection="3d")
    mm = 1e3
    ax.scatter(*(grid_planned.T * mm), s=8, color="tab:blue", label="grid (planned)")
    points = [grid_planned * mm, np.zeros((1, 3)), T_planned_actual[None, :3, 3] * mm]
    for frames in arms_planned:
        origins = frames[:, :3, 3] * mm
        ax.plot(*origins.T, "-o", color="0.35", lw=1.2, ms=2.5)
        points.append(origins)
    if arms_planned:
        ax.plot([], [], "-o", color="0.35", label=f"arm at {len(arms_planned)} grid poses")
    extent = float(np.ptp(np.vstack(points), axis=0).max()) or 1.0
    length = 0.12 * extent
    for H, name in ((np.eye(4), "planned"), (T_planned_actual, "actual (estimated)")):
        origin = H[:3, 3] * mm
        for axis, colour in zip(H[:3, :3].T, ("red", "green", "blue"), strict=True):
            ax.quiver(*origin, *(axis * length), color=colour, lw=1.5 if name == "planned" else 2.5)
        ax.text(*origin, f"  {name}", fontsize=8)
    if residuals is not None:
        start, vector = residuals
        size = float(np.max(np.linalg.norm(vector, axis=1))) or 1.0
        scale = 0.1 * extent / (size * mm)
        ax.quiver(*(start.T * mm), *(vector.T * mm * scale), color="tab:red", lw=0.8,
                  arrow_length_ratio=0.2, label=f"encoder residuals x{scale:.3g}")  # fmt: skip
    equal_axes_3d(ax, np.vstack(points))
    ax.set_xlabel("x [mm]", labelpad=8)
    ax.set_ylabel("y [mm]", labelpad=8)
    ax.set_zlabel("z [mm]", labelpad=8)
    ax.set_title(title, fontsize=10, loc="left")
    ax.legend(fontsize=8, loc="upper left")
    return fig
