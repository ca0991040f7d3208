"""Calibrating a set: pick the readings, run an estimator, summarise the estimate.

The tool layer between the estimators and the ``fusion calibrate`` command.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from fusion.errors import FusionError, UsageError
from fusion.estimators import registry
from fusion.estimators.base import Estimate, sensor_adequacy
from fusion.estimators.verdict import NOT_DETERMINED, assess
from fusion.evaluation.crossval import cross_validate
from fusion.files import FilePolicy, file_policy, using_file_policy
from fusion.format import read_calibration_set, write_calibration_result
from fusion.format.records import CalibrationResult, CalibrationSet
from fusion.format.sensor_types import REGISTRATION_FIELDS
from fusion.geometry import rpy_zyx_covariance, rpy_zyx_from_rot
from fusion.sensors import PreparedSet, build_models, load_robot, prepare
from fusion.sensors.base import unknown_option
from fusion.sensors.encoders import kinematic_warnings
from fusion.sensors.plausible import check_expected_noise, parse_expected_noise
from fusion.tools.options import CalibrateOptions, comma_list


def estimate_set(
    cs: CalibrationSet,
    *,
    estimator: str = "graph",
    sensors: Sequence[str] | None = None,
    robust: str = "none",
    unknowns: Sequence[str] = ("base",),
    unobservable: str = "prior",
    expected_noise: Mapping[str, tuple[float, float]] | None = None,
    prepared: PreparedSet | None = None,
) -> Estimate:
    """Estimate ``T_planned_actual`` of a set with one estimator of the registry.

    Args:
        cs: the calibration set.
        estimator: a name of :data:`fusion.estimators.registry.ESTIMATORS` (``graph``
            by default).
        sensors: sensor instance names or types to use; all in the set when None.
        robust: ``none``, ``huber``, ``cauchy`` or ``gnc`` (the graph only).
        unknowns: ``base`` and, for the graph, ``target``, ``joint-offsets``,
            ``joint-origins``, ``sensors`` (:data:`registry.UNKNOWNS`).
        unobservable: ``prior``, ``fix`` or ``error`` for directions the readings do not
            determine (:func:`fusion.estimators.joint.joint_graph`).
        expected_noise: plausible noise ranges by ``SENSOR`` or ``SENSOR.QUANTITY``
            (:mod:`fusion.sensors.plausible`), beside the sensor kinds' own.
        prepared: ``prepare(cs)`` if already built (a cross-validation shares it).

    The estimate's ``diagnostics["adequacy"]`` holds each sensor's chi-square test, and
    ``diagnostics["verdict"]`` whether to use it (:mod:`fusion.estimators.verdict`).

    Raises:
        UsageError: an unknown estimator, a robust loss for one that takes none, or
            unknowns it cannot estimate.
    """
    spec, options = _checked(estimator, robust, unknowns, unobservable)  # before the robot
    prepared = prepared or prepare(cs)
    models = prepared.models_of(sensors)
    estimate = registry.run_estimator(models, spec, options)
    if "adequacy" not in estimate.diagnostics:
        # Base-only estimators leave the test to us (it would cost their benchmarks a pass).
        used = [m for m in models if m.sensor in estimate.sensors]
        adequacy = sensor_adequacy(
            used, estimate.T_planned_actual, exclude=estimate.outliers, weighted=spec.entry.weighted
        )
        estimate = replace(estimate, diagnostics={**estimate.diagnostics, "adequacy": adequacy})
    verdict = assess(estimate, cs, prepared.robot, expected_noise=expected_noise)
    return replace(estimate, diagnostics={**estimate.diagnostics, "verdict": verdict.to_dict()})


def cross_validate_set(
    cs: CalibrationSet,
    *,
    folds: int,
    seed: int = 0,
    estimator: str = "graph",
    sensors: Sequence[str] | None = None,
    robust: str = "none",
    unknowns: Sequence[str] = ("base",),
    unobservable: str = "prior",
    expected_noise: Mapping[str, tuple[float, float]] | None = None,
    prepared: PreparedSet | None = None,
) -> dict:
    """:func:`fusion.evaluation.crossval.cross_validate` of the calibration
    :func:`estimate_set` makes with the same options (``expected_noise`` only shapes
    the verdict), on the same prepared set when given."""
    spec, options = _checked(estimator, robust, unknowns, unobservable)
    models = (prepared or prepare(cs)).models_of(sensors)
    return cross_validate(models, spec, folds=folds, seed=seed, options=options)


def _checked(estimator, robust, unknowns, unobservable):
    """The estimator and the options, checked once: what every calibration starts from."""
    entry = registry.estimator(str(estimator))
    registry.check_robust(entry, str(robust))
    options = registry.EstimateOptions(tuple(unknowns), str(unobservable))
    return registry.EstimatorSpec(entry.name, str(robust)), options


def with_cross_validation(result: CalibrationResult, cross_validation: dict) -> CalibrationResult:
    """The result with ``fit.cross_validation``."""
    return replace(result, fit={**result.fit, "cross_validation": cross_validation})


def summary(estimate: Estimate, cs: CalibrationSet, cross_validation: dict | None = None) -> str:
    """A short human summary: mm, degrees, 3-sigma bounds, residual RMS, outliers, the fit
    to pose-tracker readings and, when given, its cross-validation."""
    T = estimate.T_planned_actual
    R = T.rotation().matrix()
    sigma_position = np.sqrt(np.diag(R @ estimate.covariance[3:, 3:] @ R.T))
    sigma_rpy = np.sqrt(np.diag(rpy_zyx_covariance(T.rotation(), estimate.covariance)))
    status = "converged" if estimate.converged else "NOT CONVERGED"
    verdict = estimate.diagnostics.get("verdict") or {}
    factor = verdict.get("interval_factor", 1.0) if verdict else 1.0
    lines = [
        f"{cs.name}: {estimate.estimator} ({', '.join(estimate.sensors)}), {status} after "
        f"{estimate.iterations} iterations, {estimate.elapsed_s * 1e3:.1f} ms",
        f"  position  {_vector(np.asarray(T.translation()) * 1e3, 3)} mm"
        f"   3-sigma {_bound(3e3 * sigma_position, 3, factor)} mm",
        f"  rpy_zyx   {_vector(np.rad2deg(rpy_zyx_from_rot(T.rotation())), 4)} deg"
        f"   3-sigma of phi, theta, psi {_bound(np.rad2deg(3 * sigma_rpy), 4, factor)} deg",
        "  residuals "
        + ", ".join(
            f"{name} {_rms(name, cs, stats.rms)} ({stats.n})"
            for name, stats in estimate.residuals.items()
        ),
        f"  outliers  {list(estimate.outliers) if estimate.outliers else 'none'}",
        *_locked_lines(cs),
        *(f"  warning   {w}" for w in _kinematic_warnings(cs)),
        *_unknown_lines(estimate, _factors(estimate, factor)),
        *_noise_lines(estimate),
        *_fit_lines(estimate),
        *_cross_validation_lines(cross_validation),
        *_identifiability_lines(estimate),
        *_adequacy_lines(estimate, cs),
    ]
    if cs.truth is not None:
        result = estimate.to_result(cs)
        position_error, rotation_error = result.error_vs_truth
        lines.append(f"  vs truth  {position_error * 1e3:.4f} mm, {rotation_error * 1e3:.4f} mrad")
    return "\n".join([*lines, *verdict_lines(verdict)])


def verdict_lines(verdict: dict) -> list[str]:
    """The verdict (:mod:`fusion.estimators.verdict`), each reason and note on a line."""
    if not verdict:
        return []
    return [
        f"  verdict   {verdict['status'].upper()}",
        *(f"  because   {reason}" for reason in verdict["reasons"]),
        *(f"  note      {note}" for note in verdict["notes"]),
    ]


def _bound(values: np.ndarray, decimals: int, factor: float | None) -> str:
    """3-sigma bounds widened by the verdict's factor; none when it is not determined."""
    if factor is None:
        return f"{NOT_DETERMINED} (the noise is not)"
    widened = _vector(values * factor, decimals)
    return widened if factor < 1.005 else f"{widened} (x{factor:.2f}, Student-t)"


def _kinematic_warnings(cs: CalibrationSet) -> list[str]:
    """:func:`kinematic_warnings` of the set's encoder readings (only those are built)."""
    encoders = [name for name, spec in cs.sensors.items() if spec.type == "encoders"]
    return kinematic_warnings(build_models(cs, sensors=encoders)) if encoders else []


def _locked_lines(cs: CalibrationSet) -> list[str]:
    """The joints off the chain to the tip, and what they are locked at."""
    locked = load_robot(cs).locked_joints
    if not locked:
        return []
    values = ", ".join(f"{name} = {value:g}" for name, value in locked.items())
    return [f"  locked    {values} (off the chain to {cs.robot.tip_frame})"]


def _factors(estimate: Estimate, base_factor: float | None) -> dict[str, float | None]:
    """Each unknown's interval factor (the joint graph's, None: not determined), else the
    base's."""
    quantities = (estimate.diagnostics.get("intervals") or {}).get("quantities", {})
    found = {}
    for name in estimate.unknowns:
        factor = quantities.get(name, {}).get("factor", base_factor)
        found[name] = None if factor is None or not math.isfinite(factor) else factor
    return found


def _unknown_lines(estimate: Estimate, factors: dict[str, float | None]) -> list[str]:
    """Each estimated unknown with its 3-sigma (a pose's ZYX angles with their own),
    widened by its interval factor (None: not determined)."""
    lines = []
    for name, unknown in estimate.unknowns.items():
        sigma, factor = unknown.sigma(), factors.get(name, 1.0)
        if unknown.kind == "pose":
            T = unknown.value
            sigma_rpy = np.sqrt(np.diag(rpy_zyx_covariance(T.rotation(), unknown.covariance)))
            lines.append(
                f"  {name}  position {_vector(np.asarray(T.translation()) * 1e3, 3)} mm "
                f"(3-sigma {_bound(3e3 * sigma[3:], 3, factor)}), rpy_zyx "
                f"{_vector(np.rad2deg(rpy_zyx_from_rot(T.rotation())), 4)} deg "
                f"(3-sigma of phi, theta, psi {_bound(np.rad2deg(3 * sigma_rpy), 4, factor)})"
            )
        elif unknown.kind == "vector":
            values = _vector(np.asarray(unknown.value) * 1e3, 3)
            lines.append(
                f"  {name}  {', '.join(unknown.axes)} {values} mrad "
                f"(3-sigma {_bound(3e3 * sigma, 3, factor)})"
            )
        else:
            lines.append(
                f"  {name}  {_vector(np.asarray(unknown.value) * 1e3, 3)} mm "
                f"(3-sigma {_bound(3e3 * sigma, 3, factor)})"
            )
    return lines


def _noise_lines(estimate: Estimate) -> list[str]:
    parts = []
    for sensor, noise in estimate.diagnostics.get("noise", {}).items():
        how = "estimated" if noise["estimated"] else "stated"
        if not noise.get("determined", True):
            parts.append(f"{sensor} not determined (no redundancy)")
        elif "sigma_position" in noise:
            parts.append(
                f"{sensor} {noise['sigma_position'] * 1e3:.4f} mm, "
                f"{noise['sigma_rotation'] * 1e3:.4f} mrad ({how})"
            )
        else:
            parts.append(f"{sensor} {noise['sigma'] * 1e3:.4f} mm ({how})")
    return ["  noise     " + "; ".join(parts)] if parts else []


def _fit_lines(estimate: Estimate) -> list[str]:
    fit = estimate.diagnostics.get("fit")
    if fit is None:
        return []
    return [
        f"  fit       T_pred^-1 T_meas over {fit['n']} pose readings: position mean "
        f"{fit['position_mean_m'] * 1e3:.4f} mm (sd {fit['position_sd_m'] * 1e3:.4f}, max "
        f"{fit['position_max_m'] * 1e3:.4f}), rotation mean "
        f"{np.rad2deg(fit['rotation_mean_rad']):.4f} deg (max "
        f"{np.rad2deg(fit['rotation_max_rad']):.4f})"
    ]


def _identifiability_lines(estimate: Estimate) -> list[str]:
    found = estimate.diagnostics.get("identifiability")
    if found is None:
        return []
    lines = [
        f"  identify  rank {found['rank']} of {len(found['parameters'])}, condition number "
        f"{found['condition_number']:.3g}"
    ]
    lines += [f"  WARNING   {d['explanation']}" for d in found["unobservable"] + found["weak"]]
    if found.get("held_at_prior"):
        lines.append(f"  held      at their priors: {', '.join(found['held_at_prior'])}")
    return lines


def _adequacy_lines(estimate: Estimate, cs: CalibrationSet) -> list[str]:
    lines = []
    for sensor, test in estimate.diagnostics.get("adequacy", {}).items():
        if test["noise_estimated"]:
            continue  # the ratio is 1 by construction: the test cannot judge
        if test.get("finding") == "too small":
            lines.append(
                f"  ADEQUACY  {sensor}: residuals {np.sqrt(test['chi2_ratio']):.3g}x the stated "
                f"noise (chi2/dof {test['chi2_ratio']:.3g}): the noise is overstated by about "
                f"{1 / np.sqrt(test['chi2_ratio']):.3g}x"
            )
        elif not test["consistent"]:
            lines.append(
                f"  ADEQUACY  {sensor}: residuals {np.sqrt(test['chi2_ratio']):.1f}x the stated "
                f"noise (chi2/dof {test['chi2_ratio']:.3g}): unmodelled error; "
                f"{_remedy(cs, estimate)}"
            )
    return lines


def _remedy(cs: CalibrationSet, estimate: Estimate) -> str:
    """The next unknown worth estimating: the tool target (with trackers), then the joint
    origins (with readings at recorded joints), then where the sensors stand."""
    estimated = [u for u in estimate.diagnostics.get("unknowns", ["base"]) if u != "base"]
    kinds = list(dict.fromkeys(unknown_option(name) for name in estimated))
    types = {spec.type for spec in cs.sensors.values()}
    candidates = [
        ("target", bool(types & {"point-tracker", "pose-tracker"})),
        ("joint-origins", bool(types & {"encoders", "point-tracker", "pose-tracker"})),
        ("sensors", bool(types & set(REGISTRATION_FIELDS))),
    ]
    for kind, applies in candidates:
        if applies and kind not in kinds:
            return f"consider --unknowns {','.join(['base', *kinds, kind])}"
    return "check the sensors' registration and the robot's kinematics, or their sigmas"


def _cross_validation_lines(cv: dict | None) -> list[str]:
    if cv is None:
        return []
    folds = ", ".join(f"{f['position_mean_m'] * 1e3:.4f}" for f in cv["per_fold"])
    return [
        f"  cross-val {cv['folds']} folds (seed {cv['seed']}), held-out T_pred^-1 T_meas over "
        f"{cv['n']} readings: position mean {cv['position_mean_m'] * 1e3:.4f} mm (sd "
        f"{cv['position_sd_m'] * 1e3:.4f}, max {cv['position_max_m'] * 1e3:.4f}; folds "
        f"{folds}), rotation mean {np.rad2deg(cv['rotation_mean_rad']):.4f} deg"
    ]


def _vector(values: np.ndarray, decimals: int) -> str:
    return "[" + ", ".join(f"{v:.{decimals}f}" for v in values) + "]"


def _rms(sensor: str, cs: CalibrationSet, rms: float) -> str:
    if cs.sensors[sensor].type == "camera":
        return f"{rms:.3f} px"
    if cs.sensors[sensor].type == "pose-tracker":
        return f"{rms * 1e3:.4f} mm (position)"
    return f"{rms * 1e3:.4f} mm"


def result_paths(sets: list[Path], output: Path | None) -> list[Path | None]:
    """Where each set's result goes: ``output`` for one set, ``output/<stem>.result.json``
    for several (None each without ``output``).

    Raises:
        UsageError: ``output`` is a file for several sets, or two sets share a stem.
    """
    if output is None:
        return [None] * len(sets)
    if len(sets) == 1 and not output.is_dir():
        return [output]
    if output.exists() and not output.is_dir():
        raise UsageError(
            "-o must be a folder when several sets are calibrated",
            path="-o",
            value=str(output),
            expected="a folder (created if missing)",
        )
    stems = [p.stem for p in sets]
    if len(set(stems)) != len(stems):
        raise UsageError(
            "two sets would write the same result file",
            path="SET",
            value=[str(p) for p in sets],
            expected="sets with distinct file names",
        )
    return [output / f"{stem}.result.json" for stem in stems]


def calibrate_command(
    sets: list[Path],
    output: Path | None,
    options: CalibrateOptions,
    echo: Callable[[str], object],
) -> bool:
    """``fusion calibrate``: each set calibrated (:func:`calibrate_files`), its summary
    given to ``echo`` as it finishes and its result written where :func:`result_paths`
    puts it. Returns whether every estimator converged.

    Raises:
        UsageError: a bad option, or as :func:`result_paths`.
    """
    estimator_options = {
        "estimator": options.estimator,
        "sensors": comma_list(options.sensors) if options.sensors else None,
        "robust": options.robust,
        "unknowns": comma_list(options.unknowns),
        "unobservable": options.unobservable.value,
        "expected_noise": parse_expected_noise(options.expected_noise or []),
    }
    targets = result_paths(sets, output)
    all_converged = True
    for done in calibrate_files(
        sets,
        estimator_options,
        folds=options.cross_validate,
        seed=options.seed,
        workers=options.workers,
        scheduler=options.scheduler,
    ):
        echo(done.summary)
        target = targets[done.index]
        if target is not None:
            write_calibration_result(done.result, target, input_sets=sets)
            echo(f"  wrote     {target}")
        all_converged &= done.converged
    return all_converged


# -- fleets: many sets at once ----------------------------------------------------------------


@dataclass(frozen=True)
class Calibrated:
    """One set's calibration as the command reports it: its summary, its result (with the
    cross-validation when asked) and whether the estimator converged."""

    index: int
    summary: str
    result: CalibrationResult
    converged: bool


def calibrate_file(
    index: int,
    path: Path,
    options: dict,
    folds: int = 0,
    seed: int = 0,
    policy: FilePolicy | None = None,
):
    """Read, calibrate (and cross-validate) one set file: what a worker does, under the
    caller's file ``policy`` (a worker process does not share the command's)."""
    with using_file_policy(policy or file_policy()):
        cs = read_calibration_set(path)
        check_expected_noise(options.get("expected_noise") or {}, [cs.sensors])
        prepared = prepare(cs)  # the robot and the models once, for both
        estimate = estimate_set(cs, **options, prepared=prepared)
        cv = (
            cross_validate_set(cs, folds=folds, seed=seed, **options, prepared=prepared)
            if folds
            else None
        )
    result = estimate.to_result(cs)
    if cv is not None:
        result = with_cross_validation(result, cv)
    return Calibrated(index, summary(estimate, cs, cv), result, estimate.converged)


#: Sets per Dask task: about this many tasks per worker, at most :data:`MAX_SETS_PER_TASK`
#: sets each. A task costs Dask about 5 ms here, a paper-size set about 20 ms of work: one
#: set a task made 2 workers take 0.65x the serial time, 5 to 25 sets a task 0.53-0.56x.
TASKS_PER_WORKER = 8
MAX_SETS_PER_TASK = 25


def calibrate_files(
    paths: Sequence[Path],
    options: dict,
    *,
    folds: int = 0,
    seed: int = 0,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool | None = None,
) -> Iterator[Calibrated]:
    """Each set calibrated, yielded as it finishes: in this process for one set, one core
    or ``workers=1``; else on Dask — ``scheduler`` (a running cluster) or a local cluster
    of ``workers`` processes (default: one per core, at most one per set), a few sets a
    task (:data:`TASKS_PER_WORKER`), each task's sets yielded when it finishes. The results
    do not depend on where they were computed. A progress bar on stderr when it is a
    terminal (``progress`` None)."""
    n_workers = workers or min(os.cpu_count() or 1, len(paths))
    if scheduler is None and (len(paths) < 2 or n_workers < 2):
        for i, path in enumerate(paths):
            yield calibrate_file(i, path, options, folds, seed)
        return
    # Dask and tqdm cost a cold start: imported only for a fleet
    from dask.distributed import as_completed
    from tqdm import tqdm

    from fusion.evaluation.runners import dask_client

    show = sys.stderr.isatty() if progress is None else progress
    with dask_client(scheduler=scheduler, n_workers=n_workers) as client:
        if scheduler is not None:  # the running cluster's size (none known: a set a task)
            n_workers = sum(client.nthreads().values()) or len(paths)
        # absolute: a remote scheduler's workers start elsewhere
        items = [(i, Path(path).resolve()) for i, path in enumerate(paths)]
        size = _sets_per_task(len(items), n_workers)
        futures = [
            client.submit(
                calibrate_chunk,
                items[k : k + size],
                options,
                folds,
                seed,
                file_policy(),
                pure=False,
            )
            for k in range(0, len(items), size)
        ]
        with tqdm(total=len(paths), disable=not show, file=sys.stderr, unit="set") as bar:
            try:
                for _, chunk in as_completed(futures, with_results=True):
                    for calibrated in chunk:
                        if isinstance(calibrated, FusionError):
                            raise calibrated  # the task's sets before it are out already
                        bar.update()
                        yield calibrated
            finally:
                client.cancel(futures)


def _sets_per_task(n_sets: int, n_workers: int) -> int:
    return max(1, min(MAX_SETS_PER_TASK, math.ceil(n_sets / (n_workers * TASKS_PER_WORKER))))


def calibrate_chunk(
    items: Sequence[tuple[int, Path]],
    options: dict,
    folds: int,
    seed: int,
    policy: FilePolicy | None,
) -> list[Calibrated | FusionError]:
    """:func:`calibrate_file` on each ``(index, path)``: one Dask task's work. A set's
    FusionError ends the list (the sets before it still count, as when run one by one)."""
    done: list[Calibrated | FusionError] = []
    for i, path in items:
        try:
            done.append(calibrate_file(i, path, options, folds, seed, policy))
        except FusionError as error:
            done.append(error)
            break
    return done
