"""Tool trackers: a tracker fixed in the world measures a target on the robot's tool.

The robot stands at recorded joints ``q``; the target sits at ``T_tip_target`` on the tool
(a reflector at ``p_tip_target`` for a point tracker); the tracker stands at
``T_planned_tracker``. What the tracker sees is predicted through the base error and the
forward kinematics (paper eq. 18 and eq. 3 in the tracker's frame):

    T_tracker_target = T_planned_tracker^-1 T_planned_actual FK(q) T_tip_target

- point tracker (a laser tracker on a tool reflector):
  ``r = T_planned_tracker^-1 T_planned_actual FK(q) p_tip_target - p_measured``  [m];
- pose tracker (a marker board seen by a camera, motion capture, a 6-DoF probe):
  ``r = Log(T_measured^-1 T_predicted)``  over ``[omega (rad), v (m)]``.

The target is an unknown of its own (:class:`~fusion.sensors.base.Unknown`
``target:<sensor>``): base-only estimators use its value as the set states it, the factor
graph estimates it with the base (``--unknowns base,target``). Jacobians are with respect
to right perturbations, ``T Exp(xi)`` and ``T_tip_target Exp(eta)`` (a plain increment of
``p_tip_target``): with ``E = FK(q) T_tip_target`` and ``P = T_predicted``,
``P(T Exp(xi)) = P Exp(Ad(E^-1) xi)`` and ``P(T_tip_target Exp(eta)) = P Exp(eta)``, so the
pose residual's Jacobians are ``Jr^-1(r) Ad(E^-1)`` and ``Jr^-1(r)``.

Where the tracker stands is an unknown too, ``registration:<sensor>`` (``--unknowns
sensors``): under ``T_planned_tracker Exp(eta)`` the prediction becomes
``Exp(-eta) P = P Exp(-Ad(P^-1) eta)`` (pose: Jacobian ``-Jr^-1(r) Ad(P^-1)``), a predicted
point ``y`` becomes ``y + [y]x omega - v`` (Jacobian ``[[y]x, -I]``).
"""

from __future__ import annotations

import functools
from abc import abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import gtsam
import numpy as np

from fusion.format.records import PoseRecord
from fusion.geometry import (
    inverse_adjoints,
    inverse_cholesky,
    pose_log_derivatives,
    pose_logs,
    skew,
    skew_rows,
    stack_times,
)
from fusion.robot import Robot
from fusion.sensors.base import (
    MeasurementModel,
    PointPair,
    Unknown,
    kinematics_at,
)
from fusion.sensors.priors import registration_unknown

#: Provisional 1-sigma of a tracker whose noise the set does not state, until the graph
#: estimates it from the residuals [m, rad].
PROVISIONAL_SIGMA_POSITION = 1e-3
PROVISIONAL_SIGMA_ROTATION = 1e-3


class _ToolTracker(MeasurementModel):
    """What both trackers share: the robot's tip at the recorded joints, the tracker's
    pose, the measurement's covariance, the target and registration unknowns."""

    unit = "m"

    def __init__(
        self,
        robot: Robot,
        joints: Sequence[float],
        T_planned_tracker: gtsam.Pose3,
        measured: Any,
        covariance: np.ndarray,
        target: Unknown,
        *,
        sensor: str,
        index: int = -1,
        registration: Unknown | None = None,
    ) -> None:
        self.sensor = sensor
        self.index = index
        self.joints = np.asarray(joints, dtype=float)
        self.T_actual_tip = robot.T_actual_tip(self.joints)
        self.T_planned_tracker = T_planned_tracker
        self._measured = measured
        self._covariance = np.asarray(covariance, dtype=float)
        self.target = target
        self.registration = registration or registration_unknown(sensor, T_planned_tracker)
        self._robot = robot
        self.unknowns = (target, self.registration)

    block_graph = "joint"

    @classmethod
    def from_reading(cls, reading, index: int, prepared) -> _ToolTracker:
        """A tracker reading: its covariance the reading's own, else the stated sigmas,
        else provisional ones (:attr:`noise_stated` False: the graph estimates them); its
        target, registration and the robot's kinematics its unknowns."""
        spec = prepared.cs.sensors[reading.sensor]
        stated = cls.stated_sigmas(spec)
        if reading.covariance is not None:
            covariance = np.array(reading.covariance, dtype=float)
        else:
            covariance = np.diag(np.square(cls.provisional_sigmas if stated is None else stated))
        model = cls(
            prepared.robot,
            reading.joints,
            spec.T_planned_tracker.pose3(),
            cls.measured_of(reading),
            covariance,
            prepared.target(reading.sensor),
            sensor=reading.sensor,
            index=index,
            registration=prepared.registration(reading.sensor),
        )
        model.noise_stated = reading.covariance is not None or stated is not None
        model.with_kinematic_unknowns(*prepared.kinematics)
        return model

    #: The per-axis 1-sigma used while a tracker's noise is not stated.
    provisional_sigmas: np.ndarray

    @staticmethod
    @abstractmethod
    def stated_sigmas(spec) -> np.ndarray | None:
        """The per-axis 1-sigma the spec states (None: left to be estimated)."""

    @staticmethod
    @abstractmethod
    def measured_of(reading) -> Any:
        """What a reading measured, as the model holds it."""

    @property
    def block_key(self) -> Any:
        """One block per tracker (:meth:`block`)."""
        return ("tracker", self.sensor)

    def _noise(self, rng: np.random.Generator) -> np.ndarray:
        """A reading's error: ``chol(covariance) z`` where the reading reports a covariance,
        else ``sigma * z`` per axis (``z`` standard normal) from the stated sigmas."""
        z = rng.normal(size=self.dim)
        if self.reading.covariance is not None:
            return np.linalg.cholesky(self._covariance) @ z
        return np.sqrt(np.diag(self._covariance)) * z

    def at(self, values: Mapping[str, Any]) -> _ToolTracker:
        if not any(u.name in values for u in self.unknowns):
            return self
        moved = self._copy_at(values)
        moved.target, moved.registration = moved.unknowns[:2]
        moved.T_planned_tracker = moved.registration.nominal
        moved.T_actual_tip = self.tip_at(values)[0]  # the kinematics as estimated
        return moved

    def with_kinematic_unknowns(self, *unknowns: Unknown) -> None:
        """Make the robot's ``joint-offsets`` and ``joint-origins`` unknowns of this reading."""
        self.unknowns = (self.target, self.registration, *unknowns)

    def tracker_at(self, values: Mapping[str, Any]) -> gtsam.Pose3:
        """``T_planned_tracker`` with the registration in ``values`` (as stated without)."""
        return values.get(self.registration.name, self.T_planned_tracker)

    def tip_at(self, values: Mapping[str, Any]) -> tuple[gtsam.Pose3, dict[str, np.ndarray]]:
        """FK with the kinematic unknowns in ``values`` and the tip-frame Jacobians in them
        (:func:`~fusion.sensors.base.kinematics_at`); the recorded FK without them."""
        return kinematics_at(self._robot, self.joints, values) or (self.T_actual_tip, {})

    def jacobian(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        return self.residual_and_jacobians(T_planned_actual, {})[1]

    def covariance(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        return self._covariance


class PointTrackerMeasurement(_ToolTracker):
    """A reflector on the tool measured at ``position_tracker`` [m] with the robot at ``joints``.

    Args:
        robot: the arm.
        joints: the recorded joint values [rad], ``robot.joint_names`` order.
        T_planned_tracker: the tracker's pose in the planned frame.
        position_tracker: the measured reflector position [m], tracker frame.
        covariance: 3x3 [m^2] of the measurement, tracker frame.
        target: the reflector's unknown (``target:<sensor>``, a point in the tip frame).
        registration: the unknown ``registration:<sensor>`` (default: ``T_planned_tracker``
            with the documented default prior).
    """

    def __init__(
        self,
        robot: Robot,
        joints: Sequence[float],
        T_planned_tracker: gtsam.Pose3,
        position_tracker: Sequence[float],
        covariance: np.ndarray,
        target: Unknown,
        *,
        sensor: str = "point-tracker",
        index: int = -1,
        registration: Unknown | None = None,
    ) -> None:
        position = np.asarray(position_tracker, dtype=float)
        super().__init__(
            robot,
            joints,
            T_planned_tracker,
            position,
            covariance,
            target,
            sensor=sensor,
            index=index,
            registration=registration,
        )
        self.position_tracker = position

    provisional_sigmas = np.full(3, PROVISIONAL_SIGMA_POSITION)

    @staticmethod
    def stated_sigmas(spec) -> np.ndarray | None:
        return None if spec.sigma is None else np.full(3, spec.sigma)

    @staticmethod
    def measured_of(reading) -> Any:
        return reading.position

    @classmethod
    def block(cls, models: Sequence[MeasurementModel]) -> PointTrackerBlock:
        return PointTrackerBlock(models)

    def noise_free(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]):
        """The reflector where the tracker sees it with the unknowns at ``values``."""
        seen = self.predicted(T_planned_actual, values)
        return replace(self.reading, position=tuple(float(c) for c in seen))

    def redraw(self, rng: np.random.Generator, outliers) -> tuple[Any, bool]:
        """The position plus ``chol(covariance) z`` (the reading's), else ``sigma z``."""
        position = np.asarray(self.reading.position) + self._noise(rng)
        return replace(self.reading, position=tuple(float(c) for c in position)), False

    def predicted(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]) -> np.ndarray:
        """Where the tracker would see the reflector with every unknown at ``values`` (its
        nominal where absent) [m, tracker frame]."""
        p_tip_target = np.asarray(values.get(self.target.name, self.target.nominal), float)
        p_actual = self.tip_at(values)[0].transformFrom(p_tip_target)
        return self.tracker_at(values).transformTo(T_planned_actual.transformFrom(p_actual))

    @property
    def dim(self) -> int:
        return 3

    def predict(self, T_planned_actual: gtsam.Pose3, p_tip_target: np.ndarray) -> np.ndarray:
        """Where the tracker would see the reflector [m, tracker frame]."""
        p_actual = self.T_actual_tip.transformFrom(np.asarray(p_tip_target, dtype=float))
        return self.T_planned_tracker.transformTo(T_planned_actual.transformFrom(p_actual))

    def residual(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        return self.predict(T_planned_actual, self.target.nominal) - self.position_tracker

    def residual_and_jacobians(
        self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        p_tip_target = np.asarray(values.get(self.target.name, self.target.nominal), float)
        T_tip, J_tips = self.tip_at(values)
        T_planned_tracker = self.tracker_at(values)
        p_actual = T_tip.transformFrom(p_tip_target)
        R_tracker_actual = (
            T_planned_tracker.rotation().inverse().compose(T_planned_actual.rotation())
        ).matrix()
        y = T_planned_tracker.transformTo(T_planned_actual.transformFrom(p_actual))
        r = y - self.position_tracker
        # T Exp(xi) p = T p + R (omega x p + v), seen in the tracker frame.
        J_base = R_tracker_actual @ np.hstack([-skew(p_actual), np.eye(3)])
        R_tracker_tip = R_tracker_actual @ T_tip.rotation().matrix()
        jacobians = {
            self.target.name: R_tracker_tip,
            self.registration.name: np.hstack([skew(y), -np.eye(3)]),
        }
        for name, J_tip in J_tips.items():  # FK = FK Exp(J_tip d): the tip moves the reflector
            jacobians[name] = R_tracker_tip @ (-skew(p_tip_target) @ J_tip[:3] + J_tip[3:])
        return r, J_base, jacobians

    def _compute_point_pair(self) -> PointPair:
        p_planned = self.T_planned_tracker.transformFrom(self.position_tracker)
        p_actual = self.T_actual_tip.transformFrom(np.asarray(self.target.nominal, float))
        # Closed forms want one frame's covariance; the isotropic part is rotation-invariant.
        return PointPair(p_planned, p_actual, np.trace(self._covariance) / 3 * np.eye(3))


class PoseTrackerMeasurement(_ToolTracker):
    """A target on the tool measured at ``T_tracker_target`` with the robot at ``joints``.

    Args:
        robot: the arm.
        joints: the recorded joint values [rad], ``robot.joint_names`` order.
        T_planned_tracker: the tracker's pose in the planned frame.
        T_tracker_target: the measured pose of the target, tracker frame.
        covariance: 6x6 over ``[omega (rad), v (m)]`` of the measurement
            (``T_measured = T_true Exp(n)``).
        target: the target's unknown (``target:<sensor>``, a pose in the tip frame).
        registration: as for the point tracker.
    """

    def __init__(
        self,
        robot: Robot,
        joints: Sequence[float],
        T_planned_tracker: gtsam.Pose3,
        T_tracker_target: gtsam.Pose3,
        covariance: np.ndarray,
        target: Unknown,
        *,
        sensor: str = "pose-tracker",
        index: int = -1,
        registration: Unknown | None = None,
    ) -> None:
        super().__init__(
            robot,
            joints,
            T_planned_tracker,
            T_tracker_target,
            covariance,
            target,
            sensor=sensor,
            index=index,
            registration=registration,
        )
        self.T_tracker_target = T_tracker_target

    provisional_sigmas = np.array(
        [PROVISIONAL_SIGMA_ROTATION] * 3 + [PROVISIONAL_SIGMA_POSITION] * 3
    )
    measures_pose = True

    @staticmethod
    def stated_sigmas(spec) -> np.ndarray | None:
        if spec.sigma_position is None:
            return None
        return np.array([spec.sigma_rotation] * 3 + [spec.sigma_position] * 3)

    @staticmethod
    def measured_of(reading) -> Any:
        return reading.pose.pose3()

    @classmethod
    def block(cls, models: Sequence[MeasurementModel]) -> PoseTrackerBlock:
        return PoseTrackerBlock(models)

    def noise_free(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]):
        """The target's pose as the tracker sees it with the unknowns at ``values``."""
        seen = self.predicted(T_planned_actual, values)
        return replace(self.reading, pose=PoseRecord.from_pose3(seen))

    def redraw(self, rng: np.random.Generator, outliers) -> tuple[Any, bool]:
        """``T_measured Exp(n)``, ``n`` from the reading's covariance, else the sigmas."""
        noisy = self.reading.pose.pose3().compose(gtsam.Pose3.Expmap(self._noise(rng)))
        return replace(self.reading, pose=PoseRecord.from_pose3(noisy)), False

    def base_alone(self) -> gtsam.Pose3:
        """``T = T_planned_tracker T_measured T_tip_target^-1 FK(q)^-1``: one pose reading
        gives the base by itself."""
        T_planned_target = self.T_planned_tracker.compose(self.T_tracker_target)
        return T_planned_target.compose(self.target.nominal.inverse()).compose(
            self.T_actual_tip.inverse()
        )

    @property
    def dim(self) -> int:
        return 6

    def predict(self, T_planned_actual: gtsam.Pose3, T_tip_target: gtsam.Pose3) -> gtsam.Pose3:
        """The pose the tracker would measure: ``T_planned_tracker^-1 T FK(q) T_tip_target``."""
        T_planned_target = T_planned_actual.compose(self.T_actual_tip).compose(T_tip_target)
        return self.T_planned_tracker.between(T_planned_target)

    def predicted(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]) -> gtsam.Pose3:
        """The pose the tracker would measure with every unknown at ``values`` (its
        nominal where absent): the target, the joint offsets, the origin corrections."""
        T_tip_target = values.get(self.target.name, self.target.nominal)
        T_tip, _ = self.tip_at(values)
        T_planned_target = T_planned_actual.compose(T_tip).compose(T_tip_target)
        return self.tracker_at(values).between(T_planned_target)

    def residual(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        predicted = self.predict(T_planned_actual, self.target.nominal)
        return gtsam.Pose3.Logmap(self.T_tracker_target.between(predicted))

    def residual_and_jacobians(
        self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        T_tip_target = values.get(self.target.name, self.target.nominal)
        T_tip, J_tips = self.tip_at(values)
        predicted = self.predicted(T_planned_actual, values)
        r = gtsam.Pose3.Logmap(self.T_tracker_target.between(predicted))
        # Log(E Exp(d)) ~ Log E + Jr^-1(Log E) d; the block's closed form, not GTSAM's
        # LogmapDerivative, which loses 1e-8 within 1e-3 rad of 180 degrees (tested).
        J_log = pose_log_derivatives(r[None])[0]
        E = T_tip.compose(T_tip_target)
        J_base = J_log @ E.inverse().AdjointMap()
        jacobians = {
            self.target.name: J_log,
            self.registration.name: -J_log @ predicted.inverse().AdjointMap(),
        }
        Ad_target = T_tip_target.inverse().AdjointMap()
        for name, J_tip in J_tips.items():  # FK = FK Exp(J_tip d): P -> P Exp(Ad(X^-1) J_tip d)
            jacobians[name] = J_log @ Ad_target @ J_tip
        return r, J_base, jacobians

    def unit_residual(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """The translation error [m] of the predicted pose, in the measured target's frame."""
        predicted = self.predict(T_planned_actual, self.target.nominal)
        return np.asarray(self.T_tracker_target.between(predicted).translation())

    def _compute_point_pair(self) -> PointPair:
        p_planned = self.T_planned_tracker.transformFrom(self.T_tracker_target.translation())
        p_actual = self.T_actual_tip.transformFrom(self.target.nominal.translation())
        sigma2 = np.trace(self._covariance[3:, 3:]) / 3
        return PointPair(p_planned, p_actual, sigma2 * np.eye(3))


#: How many points a tracker block remembers what it computed at (:class:`_TrackerBlock`).
REMEMBERED = 2


class _TrackerBlock:
    """What the blocks of both tracker kinds share: the readings, the robot, the unknowns,
    the recorded joints, the covariances and the forward kinematics of every reading in
    one numpy pass (:meth:`Robot.tips_with_corrections`).

    What a block computes at a point (the base and the unknowns) is remembered for the last
    :data:`REMEMBERED` points, residuals and Jacobians apart, and returned read-only: an
    optimiser evaluates the error at a point and then linearises there, and variance
    components, covariances and statistics ask again at the same point (two: LM's last
    trial step, rejected at convergence, comes between the solution and those questions)."""

    dim: int

    def __init__(self, models: Sequence[_ToolTracker]) -> None:
        first = models[0]
        self.models = list(models)
        self.robot = first._robot
        self.target, self.registration = first.target, first.registration
        self.joints = np.array([m.joints for m in models])
        self.T_planned_tracker = first.T_planned_tracker
        self._nominal_tips = np.array([m.T_actual_tip.matrix() for m in models])
        #: Each reading's covariance (N, dim, dim) as the set states it (or provisional).
        self.covariances = np.array([m._covariance for m in models])
        self._last: dict[str, tuple[tuple[tuple, Any], ...]] = {}

    def __len__(self) -> int:
        return len(self.models)

    @functools.cached_property
    def whitening(self) -> np.ndarray:
        """``chol(Sigma)^-1`` of each reading's covariance as the set states it (N, dim,
        dim), read-only: the factor graph scales it, it never changes."""
        W = inverse_cholesky(self.covariances)
        W.setflags(write=False)
        return W

    @functools.cached_property
    def whitening_diagonal(self) -> np.ndarray | None:
        """The diagonals (N, dim) of :attr:`whitening` when every one is diagonal, else None."""
        diagonal = np.diagonal(self.whitening, axis1=1, axis2=2)
        if not np.array_equal(self.whitening, diagonal[:, :, None] * np.eye(self.dim)):
            return None
        return diagonal

    @functools.cached_property
    def noise_unstated(self) -> np.ndarray:
        """Per reading, whether its noise is to be estimated (not stated), (N,)."""
        return np.array([not m.noise_stated for m in self.models])

    def _point(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]) -> tuple:
        """What the readings depend on at a point, as bytes (a key of :meth:`_remembered`):
        the base, and each unknown of theirs in ``values`` (or its absence)."""
        names = (self.target.name, self.registration.name, "joint-offsets", "joint-origins")
        return (T_planned_actual.matrix().tobytes(), *(_bytes(values.get(n)) for n in names))

    def _remembered(self, what: str, point: tuple, compute):
        """``compute()``, remembered as ``what`` for ``point`` (arrays read-only)."""
        last = self._last.get(what, ())  # one read: replaced whole, never changed
        for seen, result in last:
            if seen == point:
                return result
        result = compute()
        for array in _arrays(result):
            array.setflags(write=False)
        self._last[what] = ((point, result), *last[: REMEMBERED - 1])
        return result

    def _tips(self, values: Mapping[str, Any], jacobians: bool = True):
        """The tips (N, 4, 4) with the kinematic unknowns in ``values``, and the tip-frame
        Jacobians in those of them there (by name; none when not ``jacobians``)."""
        offsets, origins = values.get("joint-offsets"), values.get("joint-origins")
        if offsets is None and origins is None:
            return self._nominal_tips, {}
        Q = self.joints + (0.0 if offsets is None else np.asarray(offsets, dtype=float))
        corrections = None if origins is None else np.asarray(origins, float).reshape(-1, 6)
        R, p, _, _ = self.robot.tips_with_corrections(Q, corrections, jacobians=False)
        tips = np.zeros((len(R), 4, 4))
        tips[:, :3, :3], tips[:, :3, 3], tips[:, 3, 3] = R, p, 1.0
        if not jacobians:
            return tips, {}
        J_q, J_o = self.robot.tip_jacobians(
            Q, corrections, joints=offsets is not None, origins=origins is not None
        )
        named = {"joint-offsets": J_q, "joint-origins": J_o}
        return tips, {name: J for name, J in named.items() if J is not None}


def _bytes(value: Any) -> bytes | None:
    """A pose's or an array's value as bytes (None stays None)."""
    if value is None:
        return None
    if isinstance(value, gtsam.Pose3):
        return value.matrix().tobytes()
    return np.asarray(value, dtype=float).tobytes()


def _arrays(result: Any) -> list[np.ndarray]:
    """The arrays in a block's result: an array, or a tuple of arrays and dicts of them."""
    if isinstance(result, np.ndarray):
        return [result]
    if isinstance(result, dict):
        return [a for v in result.values() for a in _arrays(v)]
    if isinstance(result, tuple):
        return [a for v in result for a in _arrays(v)]
    return []


class PoseTrackerBlock(_TrackerBlock):
    """The readings of one pose tracker evaluated together (the factor graph's block): the
    same residuals and Jacobians as each :class:`PoseTrackerMeasurement`, with the forward
    kinematics, the SE(3) logs and their derivatives vectorised
    (:func:`fusion.geometry.pose_logs`). Shapes: N readings, residual 6 each."""

    dim = 6
    measures_pose = True

    def __init__(self, models: Sequence[PoseTrackerMeasurement]) -> None:
        super().__init__(models)
        self._measured_inverse = np.array([m.T_tracker_target.inverse().matrix() for m in models])

    def residuals_and_jacobians(
        self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Residuals (N, 6), Jacobians in the base (N, 6, 6) and in each unknown in
        ``values`` that the readings depend on (N, 6, dim), as the single models give."""
        point = self._point(T_planned_actual, values)
        return self._remembered(
            "jacobians", point, lambda: self._jacobians(T_planned_actual, values, point)
        )

    def _jacobians(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any], point):
        X, A, E, _, r = self._evaluated(T_planned_actual, values, point)
        _, J_tips = self._tips(values)  # the robot remembers the chain just walked
        J_log = pose_log_derivatives(r)
        jacobians = {}
        if self.target.name in values:
            jacobians[self.target.name] = J_log
        if self.registration.name in values:
            jacobians[self.registration.name] = -J_log @ inverse_adjoints(A @ E)
        if J_tips:
            J_target_frame = stack_times(J_log, X.inverse().AdjointMap())
            for name, J_tip in J_tips.items():
                jacobians[name] = J_target_frame @ J_tip
        return r, J_log @ inverse_adjoints(E), jacobians

    def residuals(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]) -> np.ndarray:
        """The residuals (N, 6) alone (no Jacobians: an error evaluation)."""
        return self._evaluated(T_planned_actual, values)[4]

    def _evaluated(
        self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any], point: tuple | None = None
    ) -> tuple:
        """The target on the tip ``X``, ``A = T_planned_tracker^-1 T_planned_actual``, the
        target in the actual frame ``E`` (what the tracker should see is ``A E``),
        ``T_measured^-1 A E`` and its log (the residuals), per reading (N, 4, 4; N, 6),
        remembered for the last points."""
        point = self._point(T_planned_actual, values) if point is None else point
        return self._remembered(
            "residuals", point, lambda: self._evaluate(T_planned_actual, values)
        )

    def _evaluate(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]) -> tuple:
        X = values.get(self.target.name, self.target.nominal)
        T_tracker = values.get(self.registration.name, self.T_planned_tracker)
        tips, _ = self._tips(values, jacobians=False)
        A = T_tracker.inverse().compose(T_planned_actual).matrix()
        E = stack_times(tips, X.matrix())
        D = stack_times(self._measured_inverse, A) @ E  # (T_measured^-1 A) E: A once per reading
        return X, A, E, D, pose_logs(D)

    def differences(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]) -> np.ndarray:
        """``T_measured^-1 T_predicted`` (N, 4, 4) with the unknowns at ``values``."""
        return self._evaluated(T_planned_actual, values)[3]

    def squared_unit_residuals(
        self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]
    ) -> np.ndarray:
        """:meth:`PoseTrackerMeasurement.unit_residual` squared, every reading, flat."""
        return np.square(self.differences(T_planned_actual, values)[:, :3, 3]).ravel()


class PointTrackerBlock(_TrackerBlock):
    """The readings of one point tracker evaluated together: the same residuals and
    Jacobians as each :class:`PointTrackerMeasurement`, vectorised. Residual 3 each."""

    dim = 3
    measures_pose = False

    def __init__(self, models: Sequence[PointTrackerMeasurement]) -> None:
        super().__init__(models)
        self.measured = np.array([m.position_tracker for m in models])

    def residuals_and_jacobians(
        self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Residuals (N, 3) and Jacobians, as :meth:`PoseTrackerBlock.residuals_and_jacobians`."""
        return self._remembered(
            "jacobians",
            self._point(T_planned_actual, values),
            lambda: self._jacobians(T_planned_actual, values),
        )

    def _jacobians(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]):
        p_tip_target = np.asarray(values.get(self.target.name, self.target.nominal), float)
        T_tracker = values.get(self.registration.name, self.T_planned_tracker)
        tips, J_tips = self._tips(values)
        R_tip = tips[:, :3, :3]
        p_actual = (R_tip @ p_tip_target) + tips[:, :3, 3]
        R_tracker_actual = (
            T_tracker.rotation().inverse().compose(T_planned_actual.rotation()).matrix()
        )
        A = T_tracker.inverse().compose(T_planned_actual).matrix()
        y = p_actual @ A[:3, :3].T + A[:3, 3]
        n = len(self)
        J_base = np.empty((n, 3, 6))
        J_base[:, :, :3] = R_tracker_actual @ -skew_rows(p_actual)
        J_base[:, :, 3:] = R_tracker_actual
        R_tracker_tip = R_tracker_actual @ R_tip
        jacobians = {}
        if self.target.name in values:
            jacobians[self.target.name] = R_tracker_tip
        if self.registration.name in values:
            J_reg = np.empty((n, 3, 6))
            J_reg[:, :, :3] = skew_rows(y)
            J_reg[:, :, 3:] = -np.eye(3)
            jacobians[self.registration.name] = J_reg
        for name, J_tip in J_tips.items():  # the tip moves the reflector
            moved = -skew(p_tip_target) @ J_tip[:, :3] + J_tip[:, 3:]
            jacobians[name] = R_tracker_tip @ moved
        return y - self.measured, J_base, jacobians

    def residuals(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]) -> np.ndarray:
        """The residuals (N, 3) alone (no Jacobians: an error evaluation)."""
        return self._remembered(
            "residuals",
            self._point(T_planned_actual, values),
            lambda: self._residuals(T_planned_actual, values),
        )

    def _residuals(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]) -> np.ndarray:
        p_tip_target = np.asarray(values.get(self.target.name, self.target.nominal), float)
        T_tracker = values.get(self.registration.name, self.T_planned_tracker)
        tips, _ = self._tips(values, jacobians=False)
        p_actual = (tips[:, :3, :3] @ p_tip_target) + tips[:, :3, 3]
        A = T_tracker.inverse().compose(T_planned_actual).matrix()
        return p_actual @ A[:3, :3].T + A[:3, 3] - self.measured

    def squared_unit_residuals(
        self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]
    ) -> np.ndarray:
        """The residuals [m] squared, every reading, flat (the statistics' unit)."""
        return np.square(self.residuals(T_planned_actual, values)).ravel()
