"""The ``fusion`` command.

This module is the single place where a :class:`~fusion.errors.FusionError`
becomes one line on stderr and exit code 2. Any other exception is a bug in the
library: one line naming a crash log (the traceback and the versions), exit code 70.

Argument parsing only: each command hands what it parsed to its tool
(:mod:`fusion.tools`) and prints the text the tool returns. Most options are declared in
:mod:`fusion.tools.options`, as the fields of one dataclass per command, and turned into
options here (:func:`_with_options`).

The command runs NumPy's and SciPy's BLAS on one thread (:mod:`fusion.blas`).
"""

from __future__ import annotations

import fusion.blas  # noqa: F401  (first: it sets the BLAS threads before NumPy loads)

# isort: split

import dataclasses
import functools
import inspect
import sys
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from fusion.errors import FusionError
from fusion.files import (
    DEFAULT_LIMITS,
    FilePolicy,
    file_policy,
    parse_size_limit,
    set_file_policy,
    using_file_policy,
)
from fusion.replan import Method
from fusion.tools.options import (
    CalibrateOptions,
    CompareOptions,
    CsvOptions,
    ExportOptions,
    IndustrialCalibrationOptions,
    PairingOptions,
    RosbagOptions,
    SimulateOptions,
    StreamOptions,
)

app = typer.Typer(
    name="fusion",
    help="Remote calibration and trajectory replanning of robot manipulators.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)

EXIT_BAD_INPUT = 2

#: ``-o`` of the imports; ``--force`` of the commands that write one file
#: (fusion.files.refuse_existing).
Output = Annotated[Path, typer.Option("-o", "--output", help="Calibration set to write.")]
Force = Annotated[bool, typer.Option(help="Overwrite an existing output file.")]


def _with_options(command: Callable[..., None]) -> Callable[..., None]:
    """``command`` with options declared in :mod:`fusion.tools.options`: a parameter
    annotated with an options dataclass stands for that class's fields, one option each
    in field order, and receives one object of the class."""
    signature = inspect.signature(command, eval_str=True)
    groups = {
        p.name: p.annotation
        for p in signature.parameters.values()
        if dataclasses.is_dataclass(p.annotation)
    }
    parameters = []
    for p in signature.parameters.values():
        # keyword-only: typer passes keywords, and a field without a default may follow one
        keyword = p.replace(kind=inspect.Parameter.KEYWORD_ONLY)
        parameters += _option_parameters(p.annotation) if p.name in groups else [keyword]

    @functools.wraps(command)
    def run(**values: Any) -> Any:
        for name, options in groups.items():
            fields = dataclasses.fields(options)
            values[name] = options(**{f.name: values.pop(f.name) for f in fields})
        return command(**values)

    # typer reads the signature (and the annotations) to build the options
    run.__signature__ = signature.replace(parameters=parameters)  # type: ignore[attr-defined]
    run.__annotations__ = {p.name: p.annotation for p in parameters}
    return run


def _option_parameters(options: type) -> list[inspect.Parameter]:
    """The fields of an options dataclass as the parameters typer turns into options."""
    hints = typing.get_type_hints(options)
    parameters = []
    for f in dataclasses.fields(options):
        meta = f.metadata
        declared = typer.Option(
            *meta["flags"], help=meta["help"], min=meta["min"], max=meta["max"],
            metavar=meta["metavar"],
        )  # fmt: skip
        default = inspect.Parameter.empty if f.default is dataclasses.MISSING else f.default
        parameters.append(
            inspect.Parameter(
                f.name,
                inspect.Parameter.KEYWORD_ONLY,
                default=default,
                annotation=Annotated[hints[f.name], declared],
            )
        )
    return parameters


@app.callback()
def _options(
    allow_external_files: Annotated[
        bool,
        typer.Option(
            "--allow-external-files",
            help="Let a set refer to files outside its own folder (an absolute path, '..'). "
            "Off by default: sets travel between sites and people.",
        ),
    ] = False,
    size_limit: Annotated[
        list[str] | None,
        typer.Option(
            metavar="KIND=N",
            help="Raise a size limit: KIND one of "
            f"{', '.join(k for k in DEFAULT_LIMITS if k != 'pixels')} (N in MiB) or pixels "
            "(N in megapixels). Repeatable. Defaults in docs/reliability.md.",
        ),
    ] = None,
) -> None:
    """Remote calibration and trajectory replanning of robot manipulators."""
    limits = dict(parse_size_limit(item) for item in size_limit or ())
    set_file_policy(FilePolicy(allow_external=allow_external_files).with_limits(**limits))


@app.command()
def validate(
    sets: Annotated[list[Path], typer.Argument(help="Calibration set files (JSON) to check.")],
) -> None:
    """Check calibration sets against the file format and print a summary of each."""
    from fusion.tools.validate import validate_set

    for path in sets:
        typer.echo(validate_set(path))


EXIT_NOT_CONVERGED = 3


@app.command()
@_with_options
def calibrate(
    sets: Annotated[list[Path], typer.Argument(help="Calibration set files (JSON).")],
    options: CalibrateOptions,
    output: Annotated[
        Path | None,
        typer.Option(
            "-o",
            "--output",
            help="Result file for one set; a folder for several (<set stem>.result.json each). "
            "Without it, only the summary is printed.",
        ),
    ] = None,
) -> None:
    """Estimate each set's base error T_planned_actual and write calibration results.

    Exit code 3 when an estimator did not converge (its result is still written, with
    converged: false); 2 on bad input.
    """
    from fusion.tools.calibrate import calibrate_command

    if not calibrate_command(sets, output, options, echo=typer.echo):
        raise typer.Exit(EXIT_NOT_CONVERGED)


@app.command()
@_with_options
def stream(options: StreamOptions, pairing: PairingOptions) -> None:
    """Online EKF: read measurement JSON lines from stdin (or a recording, --bag), write
    one estimate line each.

    Each input line is a measurement object of the calibration-set format, optionally
    with a time stamp "t" [s]. Each output line (flushed at once) has the line number,
    status (buffered, initialised, fused, rejected), NIS, and the estimate: position [m],
    rpy_zyx [rad] and the covariance diagonal over [omega, v]. A bad line gives one error
    line on stderr and changes nothing. At end of input the result is written to -o.
    With --bag, the recording's tracker readings (taken where the robot stood still) are
    the lines, in stamp order, for the set's tracker of each topic's kind.
    """
    from fusion.tools.stream import stream_command

    stream_command(options, pairing, sys.stdin, sys.stdout, sys.stderr)


@app.command()
def replan(
    source: Annotated[
        Path, typer.Argument(help="A calibration set, or a calibration result (JSON).")
    ],
    out: Annotated[Path, typer.Option("--out", help="Folder for the CSVs, summary and figures.")],
    method: Annotated[
        Method,
        typer.Option(
            help="position: paper §4; pose: §5.3 with the known T; velocity-space: §5.2 + "
            "§5.3 (needs a set)."
        ),
    ] = Method.pose,
    trajectory: Annotated[
        str,
        typer.Option(
            help="circle (the paper's §6 circle) or a CSV file t,x,y,z[,qw,qx,qy,qz] "
            "(planned frame, SI)."
        ),
    ] = "circle",
    duration: Annotated[
        float | None, typer.Option(min=0.0, help="Run length [s] (the trajectory's by default).")
    ] = None,
    rate: Annotated[float, typer.Option(min=1.0, help="Control rate [Hz].")] = 1000.0,
    online: Annotated[
        Path | None,
        typer.Option(
            help='A recorded measurement stream (JSON lines with "t" [s], as for `fusion '
            "stream`) replayed at its time stamps during the run; SOURCE is then the set "
            "describing the site. Method position or pose."
        ),
    ] = None,
    blend_time: Annotated[
        float,
        typer.Option(min=0.0, help="With --online: blend each new estimate in over this [s]."),
    ] = 0.5,
) -> None:
    """Replan a trajectory for a misplaced base and simulate the arm following it.

    Writes trajectory.csv, tracking.csv, summary.json, fig5.png and fig6.png to --out
    (and estimates.csv with --online). Joint limits, reachability and singularities are
    checked before and during motion.
    """
    from fusion.tools.replan import replan_job, summary_text

    job = replan_job(
        source,
        method=method,
        trajectory=trajectory,
        duration=duration,
        rate=rate,
        out=out,
        online=online,
        blend_time=blend_time,
    )
    typer.echo(summary_text(job))


@app.command()
def demo(
    out: Annotated[
        Path,
        typer.Option("--out", help="Folder for the report and the replanned runs (created)."),
    ] = Path("fusion-demo"),
    trials: Annotated[
        int, typer.Option(help="Monte Carlo trials on the paper's experiment (0: none).")
    ] = 50,
    seed: Annotated[int, typer.Option(help="Seed of the Monte Carlo noise (>= 0).")] = 0,
    progress: Annotated[
        bool | None,
        typer.Option(help="Progress bar on stderr (default: when stderr is a terminal)."),
    ] = None,
) -> None:
    """The paper end to end on the shipped datasets, into one report.

    Calibrates each shipped set with every estimator (newton, closed-form, graph, ekf,
    and velocity-space on the encoders) on each sensor and on all fused, runs a Monte
    Carlo campaign on the paper's experiment, replans the paper's circle on the §6.2
    simulation with the graph estimate (pose control) and with the velocity-space
    calibration, and writes OUT/report.html (self-contained, with Fig. 4-6), report.md,
    results.json and the runs' files. Prints a short summary and the report's path.
    Exit 2 on bad input (e.g. --out an existing file).
    """
    from fusion.tools.demo import check_output, demo_summary, run_demo

    check_output(out)
    result = run_demo(out, trials=trials, seed=seed, progress=progress)
    typer.echo(demo_summary(result))


@app.command()
@_with_options
def simulate(
    output: Annotated[Path, typer.Option("-o", "--output", help="Calibration set file to write.")],
    options: SimulateOptions,
    force: Force = False,
) -> None:
    """Write a synthetic calibration set (and its images) for any serial-chain URDF."""
    from fusion.tools.simulate import simulate_command

    typer.echo(simulate_command(output, options, force=force))


@app.command()
@_with_options
def compare(
    sets: Annotated[list[Path], typer.Argument(help="Calibration set files (JSON).")],
    report: Annotated[
        Path,
        typer.Option(
            help="Folder to write report.html, report.md, results.json and the figures into."
        ),
    ],
    options: CompareOptions,
) -> None:
    """Compare estimators and sensor subsets on calibration sets and write a report.

    Per set, estimator and sensor subset: the estimate, 3-sigma bounds, residual RMS per
    sensor, outliers, iterations, run time and, for sets with a truth, the error in mm
    and mrad; subsets that cannot determine the pose are reported as degenerate. With
    --trials, a Monte Carlo campaign per set with a truth gives RMSE, Cramér-Rao bound
    and efficiency per axis, mean NEES with a chi-square verdict and failures. With
    --cross-validate K, each estimate's held-out accuracy on pose-tracker readings. The
    numbers depend only on the inputs and --seed. Exit 2 on bad input.
    """
    from fusion.tools.compare import compare_command

    typer.echo(compare_command(sets, report, options))


import_app = typer.Typer(
    help="Recorded data from other tools into a calibration set (format version 2).",
    no_args_is_help=True,
    rich_markup_mode=None,
)
app.add_typer(import_app, name="import")


@import_app.command("industrial-calibration")
@_with_options
def import_industrial_calibration(
    measurements: Annotated[
        Path, typer.Argument(help="industrial_calibration's kinematic measurements (YAML).")
    ],
    guesses: Annotated[
        Path, typer.Option(help="Its pose initial guesses (YAML): target_mount_to_target_guess.")
    ],
    output: Output,
    options: IndustrialCalibrationOptions,
    force: Force = False,
) -> None:
    """A kinematic calibration recording of ROS-Industrial industrial_calibration: each
    observation's target_joints and the target's pose in the (fixed) camera frame become
    pose-tracker readings; the camera is the planned frame."""
    from fusion.tools.imports import industrial_calibration_command

    typer.echo(industrial_calibration_command(measurements, guesses, output, options, force=force))


@import_app.command("rosbag")
@_with_options
def import_rosbag(
    bags: Annotated[
        list[Path],
        typer.Argument(help="ROS 1 .bag files, or one ROS 2 bag folder (sqlite3 or MCAP)."),
    ],
    output: Output,
    options: RosbagOptions,
    pairing: PairingOptions,
    force: Force = False,
) -> None:
    """A ROS recording: tracker readings taken while the robot stood still, paired with the
    mean joints over the window around each (by joint name, whatever the message order).
    Prints, and writes into the set's description, how many readings were paired and how
    many were dropped for each reason."""
    from fusion.tools.imports import rosbag_command

    typer.echo(rosbag_command(bags, output, options, pairing, force=force))


@import_app.command("csv")
@_with_options
def import_csv(
    table: Annotated[Path, typer.Argument(help="The CSV file (a header row names the columns).")],
    output: Output,
    options: CsvOptions,
    force: Force = False,
) -> None:
    """A tracker export: one reading per row, with the joints the robot stood at; units as
    the options state them, never guessed."""
    from fusion.tools.imports import csv_command

    typer.echo(csv_command(table, output, options, force=force))


@app.command()
@_with_options
def export(
    result: Annotated[Path, typer.Argument(help="A calibration result (JSON, version 2).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="The file to write.")],
    options: ExportOptions,
    force: Force = False,
) -> None:
    """Write a calibration back into the robot's description: the base error as a new
    root 'planned', encoder offsets and origin corrections into the joints' <origin>,
    each tracker's target as a fixed frame on the tip, each estimated sensor pose as a
    fixed frame."""
    from fusion.tools.export import export_command

    typer.echo(export_command(result, output, options, force=force))


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit code (2 for bad input, one line on stderr)."""
    try:
        # Non-standalone click returns a command's typer.Exit code instead of raising it;
        # the file policy the options set lasts for this call only.
        with using_file_policy(file_policy()):
            code = app(args=argv, prog_name="fusion", standalone_mode=False)
    except FusionError as exc:
        print(f"fusion: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except typer.Exit as exc:
        return exc.exit_code
    except (typer.Abort, KeyboardInterrupt):
        print("fusion: aborted", file=sys.stderr)
        return 130
    except Exception as exc:  # click's usage errors arrive here in non-standalone mode
        if isinstance(exc, _click_exceptions()):
            # one line, always: click lays choices out over several
            print(f"fusion: error: {' '.join(exc.format_message().split())}", file=sys.stderr)
            return EXIT_BAD_INPUT
        return _crashed(exc, argv)
    return code if isinstance(code, int) else 0


EXIT_BUG = 70  # EX_SOFTWARE (sysexits.h): an internal error


def _crashed(exc: Exception, argv: list[str] | None) -> int:
    """An exception no input explains is a bug: one line naming a crash log (the
    traceback, the command and the library versions), exit 70; never a traceback."""
    from fusion.crash import write_crash_log

    log = write_crash_log(exc, sys.argv[1:] if argv is None else argv)
    where = f"details in {log}" if log else "no crash log could be written"
    summary = " ".join(f"{type(exc).__name__}: {exc}".split())[:200]
    print(f"fusion: internal error ({summary}); this is a bug, {where}", file=sys.stderr)
    return EXIT_BUG


def _click_exceptions() -> tuple[type[Exception], ...]:
    """click's exception base: newer typer vendors its own click (typer._click)."""
    import click

    kinds: list[type[Exception]] = [click.ClickException]
    try:
        from typer._click.exceptions import ClickException as VendoredClickException
    except ImportError:
        pass
    else:
        kinds.append(VendoredClickException)
    return tuple(kinds)


if __name__ == "__main__":
    sys.exit(main())
