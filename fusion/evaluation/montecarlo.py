"""Monte Carlo campaigns around a recorded set's truth, serial or on dask.distributed.

A campaign asks how an estimator behaves on *this* set's geometry when only the
sensor noise changes. From a set with ``truth`` it builds the noise-free readings
(:func:`noise_free_set`) and then, for each trial, draws fresh noise from the sensors'
own sigmas (:func:`redraw_noise`):

- encoders: the true joints of a recorded set are unknown, so they are solved by
  inverse kinematics toward the grid touch seen from the actual frame,
  ``T_truth^-1 * grid pose`` (a position only for grid points without orientation),
  starting from the recorded joints (the same arm configuration, the set's geometry);
  each trial adds ``N(0, sigma_joint)`` per joint [rad];
- camera: the true pixel and area from the camera model at the truth (readings recorded
  as images become pixel + area readings), plus ``N(0, sigma_pixel)`` [px] per pixel
  axis and ``N(0, sigma_area)`` [px^2];
- laser: the reflector seen at the truth, plus ``N(0, sigma)`` [m] per axis;
- point tracker: its reflector (at the set's target) seen at the truth, plus
  ``N(0, sigma)`` [m] per axis; pose tracker: its target's pose at the truth,
  ``T Exp(n)`` with ``n ~ N(0, diag(sigma_rotation^2, sigma_position^2))`` — both from
  the sigmas the set states (a tracker whose noise is left to be estimated is refused);
- surveyed grid points (``sigma > 0``): the recorded position is taken as the true one
  and each trial records it with ``N(0, sigma)`` [m] per axis.

Gross errors recorded in the set do not carry over (the campaign draws clean noise);
``outliers`` injects fresh ones as :mod:`fusion.evaluation.synthesis` does.

Trial ``i`` of seed ``S`` draws from ``numpy.random.SeedSequence(S, spawn_key=(i,))``,
which is ``SeedSequence(S).spawn(n)[i]``: every number of a campaign depends on the seed
and the trial indices only, never on the number of workers or the order in which trials
finish (where they run is a runner's choice, :mod:`fusion.evaluation.runners`). Only run
times vary.

Per estimator and sensor subset a campaign gives the RMSE per tangent axis
``[omega (rad), v (m)]`` (``T_true = T_est * Exp(xi)``, body frame), the Cramér–Rao
bound (inverse Fisher information of the noise-free models at the truth), the efficiency
``CRLB / MSE`` per axis, the mean NEES with a chi-square verdict (:func:`nees_verdict`)
and the failures (an estimator raised, or did not converge; failed trials are left out
of the statistics).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.stats import chi2

from fusion.errors import FusionError, JointReadingError, UsageError
from fusion.estimators.base import covariance_from_information, fisher_information
from fusion.estimators.joint import information_at, state_parameters
from fusion.estimators.registry import (
    EstimateOptions,
    EstimatorSpec,
    SensorSubset,
    run_estimator,
)
from fusion.evaluation.runners import SerialRunner, TrialRunner
from fusion.files import FilePolicy, file_policy, using_file_policy
from fusion.format.records import CalibrationSet, PoseRecord
from fusion.format.schema import floats
from fusion.geometry import rotation_angle
from fusion.sensors import PreparedSet, check_joints, prepare
from fusion.sensors.base import MeasurementModel
from fusion.sensors.noise import Outliers, survey_noise
from fusion.sensors.priors import draw_truth, unknowns_of

#: Tangent axes, in the order of every per-axis array.
AXES = ("omega_x", "omega_y", "omega_z", "v_x", "v_y", "v_z")
#: The two-sided probability of the NEES consistency interval.
NEES_PROBABILITY = 0.95

Combo = tuple[EstimatorSpec, SensorSubset]


# -- noise ----------------------------------------------------------------------------------


def noise_free_set(
    cs: CalibrationSet,
    values: Mapping[str, Any] | None = None,
    *,
    prepared: PreparedSet | None = None,
) -> CalibrationSet:
    """The set's readings as its sensors would give them without noise, at ``cs.truth``
    and the unknowns at ``values`` (their nominal, as the set states them, where absent):
    each reading's model predicts it (:meth:`MeasurementModel.noise_free`; module
    docstring). Grid and sensors are kept as recorded.

    Raises:
        UsageError: the set has no truth, a tracker's noise is not stated, or a sensor
            cannot simulate the truth asked (naming it).
        fusion.robot.UnreachableError: a grid touch the arm cannot reach at the truth.
    """
    if cs.truth is None:
        raise UsageError(
            "a Monte Carlo campaign needs a set with a truth",
            file=cs.source,
            path="truth",
            value=None,
            expected="a set with 'truth' (a simulated set), or no --trials",
        )
    T_true = cs.truth.pose3()
    models = (prepared or prepare(cs)).models
    check_noise_stated(cs, models)
    values = {} if values is None else dict(values)
    readings = tuple(model.noise_free(T_true, values) for model in models)
    return replace(cs, measurements=readings)


def check_noise_stated(cs: CalibrationSet, models: Sequence[MeasurementModel]) -> None:
    """A campaign draws each reading's noise from what the set states of it; a sensor
    whose noise is left to be estimated cannot be drawn.

    Raises:
        UsageError: naming the sensor.
    """
    unstated = next((m.sensor for m in models if not m.noise_stated), None)
    if unstated is not None:
        raise UsageError(
            "a Monte Carlo campaign draws a tracker's noise from its stated sigma",
            file=cs.source,
            path=f"sensors.{unstated}",
            value=None,
            expected="a tracker with its sigma(s), or no --trials",
        )


@dataclass(frozen=True)
class RedrawnSet:
    """A set with fresh noise, and the indices of the readings given gross errors."""

    calibration_set: CalibrationSet
    outliers: tuple[int, ...] = ()


def redraw_noise(
    clean: CalibrationSet,
    rng: np.random.Generator,
    *,
    outliers: Outliers | None = None,
    prepared: PreparedSet | None = None,
) -> RedrawnSet:
    """Add fresh sensor noise to a noise-free set (:func:`noise_free_set`).

    In this order: the survey error of each grid point (grid order; zero where ``sigma``
    is 0, :func:`~fusion.sensors.noise.survey_noise`), then per reading in recording order
    its model's :meth:`~fusion.sensors.base.MeasurementModel.redraw` (its noise, then its
    outlier decision).

    Args:
        clean: the noise-free set.
        rng: the generator of this trial.
        outliers: gross errors to inject, or None.
        prepared: ``prepare(clean)`` if already built.
    """
    gross_errors = outliers if outliers is not None else Outliers()
    models = (prepared or prepare(clean)).models
    grid = tuple(
        replace(p, position=floats(np.asarray(p.position) + survey_noise(p.sigma, rng)))
        for p in clean.grid
    )
    readings, gross = [], []
    for index, model in enumerate(models):
        reading, is_gross = model.redraw(rng, gross_errors)
        readings.append(reading)
        gross += [index] if is_gross else []
    return RedrawnSet(replace(clean, grid=grid, measurements=tuple(readings)), tuple(gross))


def trial_rng(seed: int, trial: int) -> np.random.Generator:
    """The generator of trial ``trial`` of ``seed``: ``SeedSequence(seed).spawn(n)[trial]``."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(trial,)))


def stated_truth(models: Sequence[MeasurementModel]) -> dict[str, Any]:
    """Every unknown's value as the set states it (its prior mean)."""
    return {u.name: u.nominal for m in models for u in m.unknowns}


def trial_truth(
    clean: CalibrationSet,
    prepared: PreparedSet,
    unknowns: Sequence[str],
    rng: np.random.Generator,
) -> tuple[CalibrationSet, dict[str, Any]]:
    """A trial's truth and its noise-free set. The base is the set's truth; each unknown
    a campaign estimates is drawn from its prior (``rng``'s first draws;
    :func:`~fusion.sensors.priors.draw_truth`), as the estimator's priors say the world
    varies, so the posterior covariance is the yardstick even where the readings leave a
    direction to a prior (a truth at the prior mean would make those errors zero). A
    draw whose readings the set format would refuse (an encoder offset carrying a reading
    past the URDF's limits) is drawn again, up to :data:`TRUTH_DRAWS` times: the world is
    one a set can record (the prior truncated there). The others stay as stated.
    Base-only campaigns draw nothing: ``clean`` itself.

    Raises:
        UsageError: a sensor that cannot simulate the drawn truth (naming it), or no
            draw within the limits.
    """
    stated = stated_truth(prepared.models)
    estimated = {
        name: u for name, u in unknowns_of(prepared.models).items() if u.option in unknowns
    }
    if not estimated:
        return clean, stated
    for _ in range(TRUTH_DRAWS):
        truth = stated | draw_truth(estimated, rng)
        drawn = noise_free_set(clean, truth, prepared=prepared)
        try:
            check_joints(drawn, prepared.robot)
        except JointReadingError:
            continue
        return drawn, truth
    raise UsageError(
        "no truth drawn from the priors keeps the encoder readings within the joint limits",
        file=clean.source,
        path="--unknowns",
        value=",".join(estimated),
        expected="tighter priors (robot.joint_offsets.sigma), or a campaign without them",
    )


#: How many truths :func:`trial_truth` draws before it gives up.
TRUTH_DRAWS = 20


def parameters_of(
    prepared: PreparedSet, subset: SensorSubset, unknowns: Sequence[str]
) -> tuple[str, ...]:
    """The state a combo on ``subset`` estimates, one name per tangent axis: the base's
    :data:`AXES`, then each unknown's (:func:`~fusion.estimators.joint.state_parameters`).

    Raises:
        UsageError: an unknown no reading of the subset depends on.
    """
    if tuple(unknowns) == ("base",):
        return AXES
    names = state_parameters(prepared.models_of(subset.names()), unknowns)
    return tuple(name.removeprefix("base.") for name in names)


# -- one trial --------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CampaignSpec:
    """Everything a worker needs for a trial: small, picklable, the same for every trial.

    ``combos`` are the (estimator, sensor subset) pairs each trial runs.
    """

    clean: CalibrationSet
    combos: tuple[Combo, ...]
    seed: int
    outliers: Outliers | None = None
    #: What every combo estimates (``--unknowns``): the base, and the unknowns beyond it,
    #: whose truth each trial draws from their priors (:func:`trial_truth`).
    unknowns: tuple[str, ...] = ("base",)
    # The caller's file policy: a worker process does not share the command's.
    policy: FilePolicy = field(default_factory=file_policy)


@dataclass(frozen=True, eq=False)
class TrialResult:
    """One trial's outcome per combo (arrays indexed by combo; NaN where a combo failed).

    ``errors`` (n, p): the error of the state ``[base, unknowns...]``, truth minus estimate
    over its tangent (the base's ``xi`` with ``T_true = T_est * Exp(xi)`` first [rad, m]),
    padded with NaN beyond a combo's own parameters (:attr:`Campaign.parameters`);
    ``covariances`` (n, p, p) the estimators' own of that state; ``nees`` (n,) over it;
    ``position_error`` [m] and ``rotation_error`` [rad] (n,) of the base; ``converged``
    (n,) bool; ``failures`` a message per combo that raised (None otherwise);
    ``iterations`` (n,); ``elapsed_s`` (n,) [s]; ``outliers_found`` and ``outliers_hit``
    (found and among the injected) per combo; ``outliers_injected`` this trial's gross
    errors.
    """

    trial: int
    errors: np.ndarray
    covariances: np.ndarray
    nees: np.ndarray
    position_error: np.ndarray
    rotation_error: np.ndarray
    converged: np.ndarray
    failures: tuple[str | None, ...]
    iterations: np.ndarray
    elapsed_s: np.ndarray
    outliers_found: np.ndarray
    outliers_hit: np.ndarray
    outliers_injected: int


#: What a failing estimator may raise on a trial: bad geometry or numerics, never a bug.
TRIAL_FAILURES = (FusionError, RuntimeError, ArithmeticError, ValueError, np.linalg.LinAlgError)


def run_trial(trial: int, spec: CampaignSpec) -> TrialResult:
    """Draw trial ``trial``'s noise and run every combo on it (pure: seed and index only)."""
    with using_file_policy(spec.policy):
        return _run_trial(trial, spec)


def _run_trial(trial: int, spec: CampaignSpec) -> TrialResult:
    rng = trial_rng(spec.seed, trial)
    prepared = prepare(spec.clean)
    clean, truth = trial_truth(spec.clean, prepared, spec.unknowns, rng)
    if clean is not spec.clean:
        prepared = prepare(clean, robot=prepared.robot)
    redrawn = redraw_noise(clean, rng, outliers=spec.outliers, prepared=prepared)
    cs = redrawn.calibration_set
    T_true = cs.truth.pose3()
    injected = set(redrawn.outliers)
    noisy = prepare(cs, robot=prepared.robot)
    n = len(spec.combos)
    p = max((len(parameters_of(prepared, s, spec.unknowns)) for _, s in spec.combos), default=6)
    errors = np.full((n, p), np.nan)
    covariances = np.full((n, p, p), np.nan)
    nees, position_error, rotation_error, elapsed = (np.full(n, np.nan) for _ in range(4))
    converged = np.zeros(n, dtype=bool)
    iterations, found, hit = (np.zeros(n, dtype=int) for _ in range(3))
    failures: list[str | None] = [None] * n
    for k, (estimator, subset) in enumerate(spec.combos):
        try:
            models = noisy.models_of(subset.names())
            estimate = run_estimator(models, estimator, EstimateOptions(spec.unknowns))
            error = estimate.state_error(T_true, truth)
            covariance = estimate.state_covariance()
            nees[k] = float(error @ np.linalg.solve(covariance, error))
        except TRIAL_FAILURES as exc:
            failures[k] = f"{type(exc).__name__}: {exc}"
            continue
        d = len(error)
        errors[k, :d] = error
        covariances[k, :d, :d] = covariance
        T_est = estimate.T_planned_actual
        position_error[k] = np.linalg.norm(T_true.translation() - T_est.translation())
        rotation_error[k] = rotation_angle(T_true.rotation(), T_est.rotation())
        converged[k] = estimate.converged
        iterations[k] = estimate.iterations
        elapsed[k] = estimate.elapsed_s
        found[k] = len(estimate.outliers)
        hit[k] = len(injected & set(estimate.outliers))
    return TrialResult(
        trial,
        errors,
        covariances,
        nees,
        position_error,
        rotation_error,
        converged,
        tuple(failures),
        iterations,
        elapsed,
        found,
        hit,
        len(injected),
    )


# -- campaigns --------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ComboStatistics:
    """The Monte Carlo statistics of one (estimator, sensor subset) over the successful trials.

    Per-parameter arrays are over the combo's state (:attr:`Campaign.parameters`): the base's
    ``[omega (rad), v (m)]`` first, then each unknown's axes; ``efficiency = CRLB / MSE``
    per parameter (1 for an efficient estimator); ``nees_interval`` is the two-sided 95 %
    interval of the mean of ``successes`` chi-square(p) draws, p the state's size.
    """

    successes: int
    failures: int
    rmse: np.ndarray
    bias: np.ndarray
    crlb_sigma: np.ndarray
    efficiency: np.ndarray
    mean_nees: float
    nees_interval: tuple[float, float]
    nees_verdict: str
    mean_position_error: float
    mean_rotation_error: float
    median_elapsed_s: float
    mean_covariance: np.ndarray


@dataclass(frozen=True, eq=False)
class Campaign:
    """A campaign's trials, stacked by trial index (axis 0) and combo (axis 1).

    ``parameters`` names each combo's state, one name per tangent axis (the base's
    :data:`AXES`, then ``<unknown>.<axis>``); ``unknowns`` what was estimated
    (``--unknowns``; each trial draws their truth from their priors). ``crlb`` (n_combos, p, p)
    is the Cramér–Rao bound of each combo's state (with unknowns beyond the base, the
    Bayesian one: priors included) [rad^2, m^2, ...], NaN-padded beyond its parameters;
    the other arrays are those of :class:`TrialResult`, stacked.
    """

    set_name: str
    seed: int
    trials: int
    combos: tuple[Combo, ...]
    truth: PoseRecord
    crlb: np.ndarray
    errors: np.ndarray
    covariances: np.ndarray
    nees: np.ndarray
    position_error: np.ndarray
    rotation_error: np.ndarray
    converged: np.ndarray
    failures: tuple[tuple[str | None, ...], ...]
    iterations: np.ndarray
    elapsed_s: np.ndarray
    outliers_found: np.ndarray
    outliers_hit: np.ndarray
    outliers_injected: np.ndarray
    outliers: Outliers | None = None
    runner: str = "serial"
    parameters: tuple[tuple[str, ...], ...] = ()
    unknowns: tuple[str, ...] = ("base",)
    statistics: tuple[ComboStatistics, ...] = field(default=(), compare=False)

    def ok(self) -> np.ndarray:
        """(trials, n_combos) bool: the estimator did not raise and converged."""
        raised = np.array([[f is not None for f in row] for row in self.failures], dtype=bool)
        return self.converged & ~raised.reshape(self.converged.shape)

    def index(self, estimator: str, subset: str = "all") -> int:
        """The combo index of an estimator label and a subset label."""
        for k, (e, s) in enumerate(self.combos):
            if e.label == estimator and s.label == subset:
                return k
        raise KeyError((estimator, subset))


def crlb(
    clean: CalibrationSet,
    subset: SensorSubset,
    unknowns: Sequence[str] = ("base",),
    *,
    prepared: PreparedSet | None = None,
) -> np.ndarray:
    """Cramér–Rao bound of the state a combo on ``subset`` estimates, at the truth: over
    ``[omega, v]`` [rad^2, m^2] the inverse Fisher information of the subset's noise-free
    models; with unknowns beyond the base the Bayesian bound, the inverse of the
    information with the unknowns' priors (:func:`~fusion.estimators.joint.information_at`,
    the unknowns at the values the set states).

    Raises:
        DegenerateGrid: the subset cannot determine the pose.
    """
    models = (prepared or prepare(clean)).models_of(subset.names())
    T_true = clean.truth.pose3()
    if tuple(unknowns) == ("base",):
        information = fisher_information(models, T_true)
        return covariance_from_information(information, models, what="the readings of the subset")
    information = information_at(models, unknowns, T_true, stated_truth(models))
    return covariance_from_information(
        information, models, what="the readings of the subset with the unknowns' priors"
    )


def nees_interval(
    n: int, dof: int = 6, probability: float = NEES_PROBABILITY
) -> tuple[float, float]:
    """Two-sided interval of the mean of n chi-square(dof) draws:
    ``chi2.ppf([(1 - p) / 2, (1 + p) / 2], dof n) / n``."""
    low, high = chi2.ppf([(1 - probability) / 2, (1 + probability) / 2], dof * n) / n
    return float(low), float(high)


def nees_verdict(
    mean_nees: float, n: int, dof: int = 6, probability: float = NEES_PROBABILITY
) -> str:
    """``consistent`` when the mean NEES of n trials lies in :func:`nees_interval`;
    ``optimistic`` above it (the covariance claims more certainty than the errors show),
    ``pessimistic`` below it (the covariance is too large); ``n/a`` without trials."""
    if n <= 0 or not np.isfinite(mean_nees):
        return "n/a"
    low, high = nees_interval(n, dof, probability)
    if mean_nees > high:
        return "optimistic"
    if mean_nees < low:
        return "pessimistic"
    return "consistent"


def combo_statistics(campaign: Campaign, k: int) -> ComboStatistics:
    """The statistics of combo ``k`` over its successful trials (:class:`ComboStatistics`)."""
    ok = campaign.ok()[:, k]
    n = int(ok.sum())
    p = len(campaign.parameters[k]) if campaign.parameters else 6
    bound = campaign.crlb[k][:p, :p]
    crlb_sigma = np.sqrt(np.diag(bound))
    if n == 0:
        nan = np.full(p, np.nan)
        return ComboStatistics(
            0, campaign.trials, nan, nan, crlb_sigma, nan, np.nan, (np.nan, np.nan), "n/a",
            np.nan, np.nan, np.nan, np.full((p, p), np.nan),
        )  # fmt: skip
    errors = campaign.errors[ok, k, :p]
    mse = np.mean(errors**2, axis=0)
    mean_nees = float(np.mean(campaign.nees[ok, k]))
    return ComboStatistics(
        successes=n,
        failures=campaign.trials - n,
        rmse=np.sqrt(mse),
        bias=np.mean(errors, axis=0),
        crlb_sigma=crlb_sigma,
        efficiency=np.diag(bound) / mse,
        mean_nees=mean_nees,
        nees_interval=nees_interval(n, p),
        nees_verdict=nees_verdict(mean_nees, n, p),
        mean_position_error=float(np.mean(campaign.position_error[ok, k])),
        mean_rotation_error=float(np.mean(campaign.rotation_error[ok, k])),
        median_elapsed_s=float(np.median(campaign.elapsed_s[ok, k])),
        mean_covariance=np.mean(campaign.covariances[ok, k, :p, :p], axis=0),
    )


def run_campaign(
    cs: CalibrationSet,
    combos: Sequence[Combo],
    trials: int,
    seed: int = 0,
    *,
    runner: TrialRunner | None = None,
    outliers: Outliers | None = None,
    progress: bool | None = None,
    clean: CalibrationSet | None = None,
    unknowns: Sequence[str] = ("base",),
) -> Campaign:
    """Run ``trials`` trials of every combo around ``cs.truth``, each estimating
    ``unknowns`` (the base, and those beyond it at the values the set states).

    Args:
        cs: a set with truth.
        combos: (estimator, sensor subset) pairs; every subset must determine the pose.
        trials: number of trials (>= 1).
        seed: the campaign's seed (>= 0).
        runner: where to run (:func:`~fusion.evaluation.runners.trial_runner`);
            in-process when None.
        outliers: gross errors to inject in every trial, or None.
        progress: a progress bar on stderr; None shows one when stderr is a terminal.
        clean: ``noise_free_set(cs)`` if already computed.

    Raises:
        UsageError: no truth, or trials / seed out of range.
        DegenerateGrid: a subset cannot determine the pose.
    """
    if trials < 1 or seed < 0:
        raise UsageError(
            "bad Monte Carlo size or seed",
            path="--trials" if trials < 1 else "--seed",
            value=trials if trials < 1 else seed,
            expected="trials >= 1 and seed >= 0",
        )
    clean = clean if clean is not None else noise_free_set(cs)
    combos = tuple(combos)
    unknowns = EstimateOptions(tuple(unknowns)).unknowns  # checked before any trial
    prepared = prepare(clean)
    trial_truth(clean, prepared, unknowns, trial_rng(seed, 0))  # a truth it cannot simulate
    bounds = {subset: crlb(clean, subset, unknowns, prepared=prepared) for _, subset in combos}
    parameters = tuple(parameters_of(prepared, subset, unknowns) for _, subset in combos)
    spec = CampaignSpec(clean, combos, int(seed), outliers, unknowns)
    runner = runner if runner is not None else SerialRunner()
    from tqdm import tqdm

    show = sys.stderr.isatty() if progress is None else progress
    with tqdm(
        total=trials, desc=f"{cs.name} Monte Carlo", unit="trial", disable=not show, file=sys.stderr
    ) as bar:
        results = runner.run(run_trial, spec, range(trials), lambda: bar.update(1))
    results = sorted(results, key=lambda r: r.trial)
    if [r.trial for r in results] != list(range(trials)):
        raise RuntimeError("the runner lost or repeated trials")

    def stack(name: str) -> np.ndarray:
        return np.stack([getattr(r, name) for r in results])

    p = max(len(names) for names in parameters)
    padded = np.full((len(combos), p, p), np.nan)
    for k, (_, subset) in enumerate(combos):
        d = len(bounds[subset])
        padded[k, :d, :d] = bounds[subset]

    campaign = Campaign(
        set_name=cs.name,
        seed=int(seed),
        trials=trials,
        combos=combos,
        truth=cs.truth,
        crlb=padded,
        errors=stack("errors"),
        covariances=stack("covariances"),
        nees=stack("nees"),
        position_error=stack("position_error"),
        rotation_error=stack("rotation_error"),
        converged=stack("converged"),
        failures=tuple(r.failures for r in results),
        iterations=stack("iterations"),
        elapsed_s=stack("elapsed_s"),
        outliers_found=stack("outliers_found"),
        outliers_hit=stack("outliers_hit"),
        outliers_injected=np.array([r.outliers_injected for r in results]),
        outliers=outliers,
        runner=runner.kind,
        parameters=parameters,
        unknowns=unknowns,
    )
    statistics = tuple(combo_statistics(campaign, k) for k in range(len(combos)))
    return replace(campaign, statistics=statistics)
