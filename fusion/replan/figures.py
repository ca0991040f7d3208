"""Figures of a replanned run in the style of the paper's Fig. 5 and Fig. 6 (PNG bytes).

Drawn on matplotlib's Agg canvas without pyplot (no global state, safe in workers).
"""

from __future__ import annotations

import io

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator


def _png(figure: Figure) -> bytes:
    FigureCanvasAgg(figure)
    buffer = io.BytesIO()
    # "tight": every label inside the picture, whatever the tick labels' widths
    figure.savefig(buffer, format="png", dpi=110, bbox_inches="tight", pad_inches=0.12)
    return buffer.getvalue()


def figure5(run, calibration=None) -> bytes:
    """Fig. 5: (a) v_c, (b) omega_c of the velocity-space calibration when there is one,
    and (c) the tracking error e(t) = |p_tip - p_bd| in the planned frame."""
    panels = 3 if calibration is not None else 2
    figure = Figure(figsize=(7.5, 2.4 * panels), layout="constrained")
    axes = figure.subplots(panels, 1, sharex=True)
    if calibration is not None:
        t_k, v_c, omega_c = calibration.control_signals()
        for j, name in enumerate("xyz"):
            axes[0].stairs(v_c[:, j] * 1e3, t_k, label=f"$v_{{c,{name}}}$")
            axes[1].stairs(omega_c[:, j], t_k, label=rf"$\omega_{{c,{name}}}$")
        axes[0].set_ylabel("v_c [mm/s]")
        axes[1].set_ylabel("ω_c [rad/s]")
        for ax, tag in zip(axes[:2], "ab", strict=True):
            ax.legend(loc="upper right", fontsize=8)
            ax.set_title(f"({tag}) calibration control signal", fontsize=9, loc="left")
    error_axes = axes[-2] if calibration is None else axes[2]
    error_axes.semilogy(run.t, np.maximum(run.position_error_norm, 1e-12) * 1e3)
    error_axes.set_ylabel("|e| [mm]")
    error_axes.set_title(
        "(c) tracking error, planned frame" if calibration else "position error",
        fontsize=9,
        loc="left",
    )
    if calibration is None:
        axes[-1].semilogy(run.t, np.maximum(run.orientation_error, 1e-12) * 1e3)
        axes[-1].set_ylabel("orientation [mrad]")
        axes[-1].set_title("orientation error", fontsize=9, loc="left")
    axes[-1].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    figure.align_ylabels(axes)
    return _png(figure)


def figure6(run, trajectory) -> bytes:
    """Fig. 6: the planned path p_bd(t) (dash-dot) and the tip's path (solid), xz-plane and 3-D."""
    planned = trajectory.sample(run.t).p
    tip = run.p_planned_tip
    figure = Figure(figsize=(10, 4.5), layout="constrained")
    flat = figure.add_subplot(1, 2, 1)
    flat.plot(planned[:, 0] * 1e3, planned[:, 2] * 1e3, "-.", label="planned $p_{bd}$")
    flat.plot(tip[:, 0] * 1e3, tip[:, 2] * 1e3, "-", lw=1, label="tracked (actual base)")
    flat.set_xlabel("x [mm]")
    flat.set_ylabel("z [mm]")
    flat.set_aspect("equal", adjustable="datalim")
    flat.legend(fontsize=8)
    flat.grid(True, alpha=0.3)
    space = figure.add_subplot(1, 2, 2, projection="3d")
    space.plot(*(planned.T * 1e3), "-.", label="planned")
    space.plot(*(tip.T * 1e3), "-", lw=1, label="tracked")
    equal_axes_3d(space, np.vstack([planned, tip]) * 1e3)
    space.set_xlabel("x [mm]", labelpad=8)
    space.set_ylabel("y [mm]", labelpad=8)
    space.set_zlabel("z [mm]", labelpad=8)
    return _png(figure)


def equal_axes_3d(ax, points: np.ndarray) -> None:
    """One scale on the three axes, a cube around ``points`` (n, 3), and tick labels
    without an offset: a path a few millimetres thick in y stays readable."""
    low, high = points.min(axis=0), points.max(axis=0)
    centre, half = (low + high) / 2, max(float(np.max(high - low)) / 2, 1e-9)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.get_major_formatter().set_useOffset(False)
        axis.set_major_locator(MaxNLocator(5))
