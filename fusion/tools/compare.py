"""``fusion compare``: estimators x sensor subsets on calibration set files, into a report.

The tool layer between the comparison (:mod:`fusion.report`) and the command: the option
texts (``newton,graph:gnc``, ``encoders;camera,laser``) are parsed by the registry, the
sets read, compared (with a Monte Carlo campaign when asked) and the report written.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from fusion.estimators.registry import check_unknowns, parse_estimators, parse_subsets
from fusion.files import check_folder
from fusion.format import read_calibration_set
from fusion.report import Comparison, compare_sets, text_summary, write_report
from fusion.sensors.noise import Outliers
from fusion.sensors.plausible import check_expected_noise, parse_expected_noise
from fusion.tools.options import CompareOptions, comma_list


def compare_files(
    paths: Sequence[Path],
    report: Path,
    *,
    estimators: str,
    sensors: Sequence[str] | None = None,
    trials: int = 0,
    seed: int = 0,
    scheduler: str | None = None,
    serial: bool = False,
    outliers: float | None = None,
    progress: bool | None = None,
    unknowns: Sequence[str] = ("base",),
    cross_validate: int = 0,
    expected_noise: Mapping[str, tuple[float, float]] | None = None,
) -> tuple[Comparison, list[Path]]:
    """Compare the sets at ``paths`` and write the report into ``report``.

    Returns the comparison and the files written.

    Raises:
        OutputError: ``report`` is a file, or a report file would replace an input.
        UsageError: a bad estimator list, sensor subset or Monte Carlo option.
    """
    check_folder(report, option="--report", what="the report folder")
    specs = parse_estimators(estimators)
    subsets = parse_subsets(sensors)
    sets = [read_calibration_set(path) for path in paths]
    check_expected_noise(expected_noise or {}, [cs.sensors for cs in sets])
    comparison = compare_sets(
        sets,
        estimators=specs,
        subsets=subsets,
        trials=trials,
        seed=seed,
        scheduler=scheduler,
        serial=serial,
        outliers=Outliers(outliers) if outliers else None,
        progress=progress,
        unknowns=check_unknowns(unknowns),
        cross_validate=cross_validate,
        expected_noise=expected_noise,
    )
    return comparison, write_report(comparison, report, protected=paths)


def compare_command(sets: Sequence[Path], report: Path, options: CompareOptions) -> str:
    """``fusion compare``: :func:`compare_files` with the command's options; returns the
    text to print (the comparison's summary, and what was written where)."""
    comparison, written = compare_files(
        sets,
        report,
        estimators=options.estimators,
        sensors=options.sensors,
        trials=options.trials,
        seed=options.seed,
        scheduler=options.scheduler,
        serial=options.serial,
        outliers=options.outliers,
        progress=options.progress,
        unknowns=tuple(comma_list(options.unknowns)),
        cross_validate=options.cross_validate,
        expected_noise=parse_expected_noise(options.expected_noise or []),
    )
    return "\n".join(
        [
            text_summary(comparison),
            f"wrote {report / 'report.html'} and {len(written) - 1} more files in {report}",
        ]
    )
