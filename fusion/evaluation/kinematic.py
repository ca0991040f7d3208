"""Simulated kinematic calibration: sets whose robot, targets and sensors are off their
statements, and the Monte Carlo campaign that checks the factor graph's covariance.

Real sites break what the paper assumes known. Here a *design* (a calibration set whose
readings say where the robot stood and what each sensor saw, the values being
placeholders) is re-measured under a *truth*: the base ``T_planned_actual`` and a value of
every unknown the readings depend on (:class:`~fusion.sensors.base.Unknown`: each
tracker's target, each sensor's registration, the encoders' zero offsets, each joint
origin's correction). Readings are what the true world shows, plus noise drawn from the
set's stated sigmas:

- a point tracker: ``T_planned_tracker^-1 T FK_true(q_true) p_tip_target + n``;
- a pose tracker: ``T_planned_tracker^-1 T FK_true(q_true) T_tip_target Exp(n)``;
- a laser: ``T_planned_laser^-1 T reflector + n``;

with ``q_true = q_recorded + offset`` (the recorded joints are what the encoders say) and
``FK_true`` the forward kinematics with the true origin corrections.

:func:`draw_truth` draws the unknowns from their priors (a Bayesian campaign: the priors
the estimator uses are the spread of the truth), so the posterior covariance the graph
reports is the right yardstick even where the readings leave a direction to the priors;
:func:`kinematic_campaign` runs it seed by seed and compares each error with the reported
covariance (NEES, 3-sigma coverage) and with the Bayesian Cramér-Rao bound (the inverse
of the information, priors included, at the truth).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import gtsam
import numpy as np

from fusion.estimators.joint import information_at, joint_graph
from fusion.evaluation.montecarlo import noise_free_set
from fusion.format.records import (
    CalibrationSet,
    LaserReading,
    LaserSpec,
    PointTrackerReading,
    PointTrackerSpec,
    PoseRecord,
    PoseTrackerReading,
    PoseTrackerSpec,
    RobotSpec,
    SensorSpec,
)
from fusion.robot import Robot
from fusion.sensors import build_models, prepare
from fusion.sensors.noise import Outliers
from fusion.sensors.priors import draw_truth, unknowns_of


def remeasure(
    design: CalibrationSet,
    robot: Robot,
    T_planned_actual: gtsam.Pose3,
    truth: Mapping[str, Any],
    rng: np.random.Generator,
) -> CalibrationSet:
    """The design's readings as the true world shows them (module docstring), noise drawn
    from the stated sigmas: each reading's model predicts it at the truth
    (:meth:`~fusion.sensors.base.MeasurementModel.noise_free`) and redraws its noise
    (:meth:`~fusion.sensors.base.MeasurementModel.redraw`), in recording order. ``truth``
    holds the unknowns by name (those absent are as stated). The set's ``truth`` is the
    base.

    Raises:
        UsageError: a sensor whose noise the set does not state, or a truth a sensor's
            simulation cannot give (naming it).
    """
    at_truth = replace(design, truth=PoseRecord.from_pose3(T_planned_actual))
    clean = noise_free_set(at_truth, truth, prepared=prepare(at_truth, robot=robot))
    readings = [model.redraw(rng, Outliers())[0] for model in prepare(clean, robot=robot).models]
    return replace(clean, measurements=tuple(readings))


# -- the campaign ----------------------------------------------------------------------


@dataclass(frozen=True)
class KinematicCampaign:
    """Per seed, the estimate's error and reported sigma of every parameter.

    ``errors[s, i]``: truth minus estimate of parameter ``parameters[i]`` in seed ``s``
    (a pose's over its tangent, ``T_true = T_est Exp(e)``); ``sigmas`` the reported
    1-sigma; ``nees[s]`` the whole state's ``e^T P^-1 e`` with the reported joint
    covariance; ``crlb`` the Bayesian Cramér-Rao 1-sigma of each parameter (root of the
    diagonal of the inverse information at the truth, priors included, averaged over
    seeds); ``converged`` per seed.
    """

    parameters: tuple[str, ...]
    errors: np.ndarray
    sigmas: np.ndarray
    nees: np.ndarray
    crlb: np.ndarray
    converged: np.ndarray

    @property
    def coverage(self) -> np.ndarray:
        """Per parameter, the share of seeds whose error is within 3 reported sigmas."""
        return np.mean(np.abs(self.errors) <= 3.0 * self.sigmas, axis=0)

    @property
    def rmse(self) -> np.ndarray:
        """Per parameter, the root mean square error over the seeds."""
        return np.sqrt(np.mean(np.square(self.errors), axis=0))


def kinematic_campaign(
    design: CalibrationSet,
    robot: Robot,
    T_planned_actual: gtsam.Pose3,
    unknowns: Sequence[str],
    seeds: Sequence[int],
) -> KinematicCampaign:
    """Re-measure ``design`` under a truth drawn from the priors for each seed, estimate
    the base and ``unknowns`` with the graph, and collect the errors (module docstring)."""
    nominal = unknowns_of(build_models(design, robot=robot))
    errors, sigmas, nees, crlb, converged = [], [], [], [], []
    parameters: tuple[str, ...] = ()
    for seed in seeds:
        rng = np.random.default_rng(seed)
        truth = draw_truth(nominal, rng)
        models = build_models(remeasure(design, robot, T_planned_actual, truth, rng), robot=robot)
        estimate = joint_graph(models, unknowns=unknowns)
        parameters = tuple(estimate.diagnostics["identifiability"]["parameters"])
        error = estimate.state_error(T_planned_actual, truth)
        covariance = estimate.state_covariance()
        errors.append(error)
        sigmas.append(np.sqrt(np.diag(covariance)))
        nees.append(float(error @ np.linalg.solve(covariance, error)))
        information = information_at(models, unknowns, T_planned_actual, truth)
        crlb.append(np.diag(np.linalg.inv(information)))
        converged.append(estimate.converged)
    return KinematicCampaign(
        parameters,
        np.array(errors),
        np.array(sigmas),
        np.array(nees),
        np.sqrt(np.mean(crlb, axis=0)),
        np.array(converged),
    )


def design(
    name: str,
    robot: RobotSpec,
    sensors: Mapping[str, SensorSpec],
    configurations: np.ndarray,
    reflectors: Sequence[Sequence[float]] = (),
) -> CalibrationSet:
    """A design to :func:`remeasure`: every tracker read at every configuration (recorded
    joints [rad]), every laser at every reflector (actual frame [m]); the measured values
    are placeholders. Format version 2, no grid."""
    readings: list = []
    for q in np.asarray(configurations, dtype=float):
        for sensor, spec in sensors.items():
            if isinstance(spec, PointTrackerSpec):
                readings.append(PointTrackerReading(sensor, tuple(q), (0.0, 0.0, 0.0)))
            elif isinstance(spec, PoseTrackerSpec):
                readings.append(PoseTrackerReading(sensor, tuple(q), PoseRecord((0.0, 0.0, 0.0))))
    for sensor, spec in sensors.items():
        if isinstance(spec, LaserSpec):
            readings += [
                LaserReading(sensor, tuple(map(float, p)), (0.0, 0.0, 0.0)) for p in reflectors
            ]
    return CalibrationSet(name, robot, (), dict(sensors), tuple(readings))
