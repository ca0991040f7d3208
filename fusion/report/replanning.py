"""The replanning section of a report: replanned runs as results entries and figures.

A comparison report can carry replanned runs (``fusion demo`` adds the paper's §6.2
circle): :func:`replanning_entry` turns a finished :class:`~fusion.tools.replan.ReplanJob`
into an entry of the results document's ``replanning`` list (schema in
:mod:`fusion.report`), from which :func:`fusion.report.tables.build_tables` draws the
``replanning`` table; :func:`replanning_figures` gives the run's Fig. 5 and Fig. 6 as
report figures, to pass to :func:`fusion.report.document.write_report`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gtsam
import numpy as np

from fusion.evaluation.comparison import json_floats
from fusion.format.records import PoseRecord
from fusion.format.schema import pose_to_dict
from fusion.geometry import rotation_angle
from fusion.report.figure_files import FigureFile

#: Figure kinds of a replanned run, as ``results.json`` names them.
FIGURE_KINDS = {"fig5": "replanning-fig5", "fig6": "replanning-fig6"}


def _pose(record: dict[str, list[float]]) -> gtsam.Pose3:
    return PoseRecord(tuple(record["position"]), tuple(record["orientation_wxyz"])).pose3()


def _relative(path: Path, directory: Path) -> str:
    try:
        return path.resolve().relative_to(directory.resolve()).as_posix()
    except ValueError:
        return str(path)


def replanning_entry(
    job: Any,
    *,
    set_name: str,
    label: str,
    check_after_s: float,
    directory: str | Path,
) -> dict[str, Any]:
    """A results-document entry (schema in :mod:`fusion.report`) of a replanned run.

    Args:
        job: a :class:`~fusion.tools.replan.ReplanJob` (its ``summary``, ``run``, ``files``).
        set_name: the name of the calibration set the run replanned for.
        label: how the report names the run, e.g. ``pose, graph estimate``.
        check_after_s: the time [s] from which the largest error is reported (the
            velocity-space calibration's horizon: by then the tip must be on the plan).
        directory: the report folder; file paths are given relative to it.
    """
    summary, run = job.summary, job.run
    used = _pose(summary["T_planned_actual_used"])
    error = None
    if summary["truth_known"]:
        simulated = _pose(summary["T_planned_actual_simulated"])
        error = {
            "position_m": float(np.linalg.norm(simulated.translation() - used.translation())),
            "rotation_rad": rotation_angle(simulated.rotation(), used.rotation()),
        }
    directory = Path(directory)
    return {
        "label": label,
        "set": set_name,
        "source": summary["source"],
        "method": summary["method"],
        "estimator": summary["estimator"],
        "law": summary["law"],
        "trajectory": summary["trajectory"],
        "duration_s": json_floats(summary["duration_s"]),
        "rate_hz": json_floats(summary["rate_hz"]),
        "truth_known": bool(summary["truth_known"]),
        "estimate": pose_to_dict(used, rpy=True),
        "estimate_error_vs_truth": error,
        "initial_position_error_m": json_floats(run.position_error_norm[0]),
        "final_position_error_m": json_floats(summary["final_position_error_m"]),
        "final_orientation_error_rad": json_floats(summary["final_orientation_error_rad"]),
        "max_position_error_m": json_floats(summary["max_position_error_m"]),
        "max_orientation_error_rad": json_floats(summary["max_orientation_error_rad"]),
        "check_after_s": float(check_after_s),
        "max_position_error_after_m": run.max_position_error_after(check_after_s),
        "max_orientation_error_after_rad": run.max_orientation_error_after(check_after_s),
        "converge_time_s": summary["converge_time_s"],
        "min_singular_value": json_floats(summary["min_singular_value"]),
        "files": {name: _relative(Path(path), directory) for name, path in job.files.items()},
    }


def replanning_figures(job: Any, entry: dict[str, Any], set_index: int) -> list[FigureFile]:
    """The run's Fig. 5 and Fig. 6 (the PNGs the job wrote) as report figures.

    ``entry`` is the run's :func:`replanning_entry` (names and file paths); ``set_index``
    the index of its set in the comparison.
    """
    head = f"{entry['set']}: {entry['label']}"
    if entry["method"] == "velocity-space":
        fig5 = "(a) v_c(t), (b) ω_c(t), (c) tracking error e(t) (paper Fig. 5)"
    else:
        fig5 = "position and orientation tracking error (paper Fig. 5 c)"
    titles = {"fig5": f"{head}: {fig5}", "fig6": f"{head}: the tracked circle (paper Fig. 6)"}
    return [
        FigureFile(
            entry["files"][name],
            titles[name],
            kind,
            set_index,
            Path(job.files[name]).read_bytes(),
        )
        for name, kind in FIGURE_KINDS.items()
    ]
