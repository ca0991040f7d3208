"""``fusion demo``: the paper end to end on the shipped datasets, into one report.

The tool layer behind the command. :func:`run_demo`

1. reads the shipped sets (:data:`DEMO_SETS`: the paper's §6.1 experiment, the same with
   its camera readings as images, and the §6.2 simulation);
2. compares every estimator (:data:`ESTIMATORS`: the paper's Newton baseline, the closed
   form, the factor graph, the EKF and the §5.2 velocity-space calibration, which applies
   to the encoders alone) on each sensor alone and on all fused (:data:`SUBSETS`), with a
   Monte Carlo campaign of ``trials`` noise re-draws around the truth of
   :data:`MONTE_CARLO_SET` (the other two share its geometry or are noise-free); the
   campaign runs in this process, so the demo needs no cluster;
3. replans the paper's circle on :data:`REPLAN_SET` with the §5.3 controller, once with
   the graph's estimate (``pose``) and once driven by the velocity-space calibration
   (``velocity-space``), each simulated at the set's truth;
4. writes the report into the output folder: ``report.html`` (self-contained: the
   comparison's tables and figures, the ``replanning`` table and each run's Fig. 5 and
   Fig. 6), ``report.md``, ``results.json`` (schema in :mod:`fusion.report`), the
   comparison's figures and, per replanned run, a folder with its CSVs, summary and
   figures (as ``fusion replan --out`` writes them).

Every number except the run times depends only on the shipped sets and ``seed``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from fusion.files import check_folder

if TYPE_CHECKING:
    from fusion.report import Comparison
    from fusion.tools.replan import ReplanJob

#: The shipped sets the demo reads (``datasets/<name>.json``), in report order.
DEMO_SETS = ("paper-experiment", "paper-experiment-images", "paper-simulation")
#: The estimators compared (``fusion compare --estimators``).
ESTIMATORS = "newton,closed-form,graph,ekf,velocity-space"
#: The sensor subsets compared (``fusion compare --sensors``): each sensor, then all.
SUBSETS = "encoders;camera;laser;all"
#: The set the Monte Carlo campaign runs on.
MONTE_CARLO_SET = "paper-experiment"
#: Monte Carlo trials and seed by default.
TRIALS = 50
SEED = 0
#: The set the paper's circle is replanned for (§6.2), and the runs: (method, label).
REPLAN_SET = "paper-simulation"
REPLAN_RUNS = (
    ("pose", "pose control with the graph estimate"),
    ("velocity-space", "velocity-space calibration T_c(t)"),
)
#: The comparison run (estimator, sensor subset) whose estimate each replanned run uses.
REPLAN_ESTIMATES = {"pose": ("graph", "all"), "velocity-space": ("velocity-space", "encoders")}
#: The default output folder.
DEFAULT_OUT = Path("fusion-demo")


@dataclass(frozen=True, eq=False)
class DemoResult:
    """A finished demo.

    Attributes:
        directory: the output folder.
        report: ``directory / "report.html"``.
        comparison: the estimator comparison (its ``doc`` is what ``results.json`` holds).
        replanning: the replanned runs (:class:`~fusion.tools.replan.ReplanJob`), in the
            order of :data:`REPLAN_RUNS`.
        files: every file written.
        elapsed_s: wall time of the whole demo [s].
    """

    directory: Path
    report: Path
    comparison: Comparison
    replanning: tuple[ReplanJob, ...]
    files: tuple[Path, ...]
    elapsed_s: float


def check_output(directory: Path) -> None:
    """Refuse an output folder that is an existing file (before any work is done).

    Raises:
        OutputError: ``directory`` exists and is not a folder.
    """
    check_folder(directory, option="--out", what="the demo's output folder")


def run_demo(
    out: str | Path = DEFAULT_OUT,
    *,
    trials: int = TRIALS,
    seed: int = SEED,
    progress: bool | None = False,
) -> DemoResult:
    """Calibrate, compare, replan and report on the shipped datasets (module docstring).

    Args:
        out: the output folder (created; files of an earlier demo are replaced).
        trials: Monte Carlo trials on :data:`MONTE_CARLO_SET` (0: no campaign).
        seed: the Monte Carlo seed (>= 0).
        progress: a progress bar on stderr for the campaign (None: when a terminal).

    Raises:
        OutputError: ``out`` is a file, or a file cannot be written.
        UsageError: ``trials`` or ``seed`` below 0.
    """
    from fusion.data import datasets_dir
    from fusion.estimators.registry import parse_estimators, parse_subsets
    from fusion.estimators.velocity_space import HORIZON
    from fusion.format import read_calibration_set
    from fusion.report import compare_sets, replanning_entry, replanning_figures, write_report
    from fusion.report.figure_files import set_slug
    from fusion.tools.replan import replan_job

    start = time.perf_counter()
    directory = Path(out)
    check_output(directory)
    paths = [datasets_dir() / f"{name}.json" for name in DEMO_SETS]
    sets = [read_calibration_set(path) for path in paths]
    comparison = compare_sets(
        sets,
        estimators=parse_estimators(ESTIMATORS),
        subsets=parse_subsets([SUBSETS]),
        trials=trials,
        seed=seed,
        serial=True,
        progress=progress,
        monte_carlo_sets=[DEMO_SETS.index(MONTE_CARLO_SET)],
    )
    index = DEMO_SETS.index(REPLAN_SET)
    replan_set = sets[index]
    jobs, entries, figures = [], [], []
    for method, label in REPLAN_RUNS:
        # The comparison has estimated this set already: the run reuses its estimate.
        estimator, subset = REPLAN_ESTIMATES[method]
        job = replan_job(
            replan_set,
            estimate=comparison.estimates[(index, estimator, subset)],
            method=method,
            trajectory="circle",
            out=directory / f"{set_slug(index, replan_set.name)}-replan-{method}",
        )
        entry = replanning_entry(
            job, set_name=replan_set.name, label=label, check_after_s=HORIZON, directory=directory
        )
        jobs.append(job)
        entries.append(entry)
        figures += replanning_figures(job, entry, index)
    comparison.doc["replanning"] = entries
    written = write_report(comparison, directory, protected=paths, figures=figures)
    files = dict.fromkeys([*written, *(Path(p) for job in jobs for p in job.files.values())])
    return DemoResult(
        directory=directory,
        report=directory / "report.html",
        comparison=comparison,
        replanning=tuple(jobs),
        files=tuple(files),
        elapsed_s=time.perf_counter() - start,
    )


def demo_summary(result: DemoResult) -> str:
    """A short summary for the terminal: per set the fused estimates against the truth,
    the headline's verdict, the Monte Carlo headline, the replanned runs, and where the
    report is."""
    doc = result.comparison.doc
    lines = []
    for entry in doc["sets"]:
        runs = [r for r in entry["runs"] if r["pose"] is not None]
        best = {}
        for run in runs:  # per estimator: all sensors, else the subset it applies to
            if run["sensors_requested"] == "all" or run["estimator"] not in best:
                best[run["estimator"]] = run
        parts = []
        for name, run in best.items():
            error = run["error_vs_truth"]
            shown = f"{name} [{run['sensors_requested']}]"
            if error is not None:
                shown += (
                    f" {error['position_m'] * 1e3:.3g} mm/{error['rotation_rad'] * 1e3:.3g} mrad"
                )
            parts.append(shown)
        lines.append(f"{entry['name']}: {len(entry['runs'])} runs; vs truth: " + ", ".join(parts))
        head = entry.get("headline")
        if head is not None:
            reasons = f": {'; '.join(head['reasons'])}" if head["reasons"] else ""
            lines.append(f"  verdict {head['verdict']}{reasons}")
        mc = entry["montecarlo"]
        if mc is not None:
            ok = {(r["estimator"], r["sensors_requested"]): r for r in mc["runs"]}
            graph = ok.get(("graph", "all"))
            if graph is not None and graph["status"] == "ok":
                lines.append(
                    f"  Monte Carlo ({mc['trials']} trials, seed {mc['seed']}): graph [all] "
                    f"efficiency min {min(graph['efficiency']):.3f}, mean NEES "
                    f"{graph['mean_nees']:.2f} ({graph['nees_verdict']}), "
                    f"{graph['failures']} failures"
                )
    for run in doc.get("replanning", []):
        lines.append(
            f"replanning {run['trajectory']} on {run['set']}, {run['method']} "
            f"({run['estimator']}): error from t = {run['check_after_s']:g} s at most "
            f"{run['max_position_error_after_m']:.2e} m, "
            f"final {run['final_position_error_m']:.2e} m"
        )
    lines.append(
        f"demo took {result.elapsed_s:.1f} s; {len(result.files)} files in {result.directory}"
    )
    lines.append(f"report: {result.report}")
    return "\n".join(lines)
