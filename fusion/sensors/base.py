"""The measurement-model interface every estimator consumes.

A model describes one recorded reading. Given the base error ``T_planned_actual``
it gives the residual (predicted minus measured, in the sensor's own unit), its
Jacobian with respect to the pose tangent ``xi = [omega, v]`` under a right
perturbation ``T * Exp(xi)`` (GTSAM's Pose3 convention) and the residual's
covariance. Whitening is done once, here, for every model.
"""

from __future__ import annotations

import copy as _copy
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any, TypeVar

import gtsam
import numpy as np

_Derived = TypeVar("_Derived")


class Readings(tuple):
    """The measurement models of a set, in recording order (what :func:`build_models`
    returns): a tuple that also remembers what estimators derive from all of its readings
    (stacked point pairs, camera batches), so each is computed once per set, not once
    per estimator or call. A plain sequence of models works everywhere too."""

    def derived(self, name: str, compute: Callable[[], _Derived]) -> _Derived:
        cache = self.__dict__.setdefault("_derived", {})
        if name not in cache:
            cache[name] = compute()
        return cache[name]


def derived(models: Sequence[Any], name: str, compute: Callable[[], _Derived]) -> _Derived:
    """``compute()``, remembered under ``name`` when ``models`` is a :class:`Readings`
    (the readings are immutable, so whatever depends on all of them is too)."""
    if isinstance(models, Readings):
        return models.derived(name, compute)
    return compute()


@dataclass(frozen=True)
class Unknown:
    """A quantity beyond the base that readings depend on, with what is known of it.

    Attributes:
        name: ``target:<sensor>`` (a tracker's target on the tool), ``registration:<sensor>``
            (where a sensor stands: ``T_planned_tracker``, ``T_planned_laser``,
            ``T_actual_camera``), ``joint-offsets`` or ``joint-origins``.
        kind: ``"pose"`` (a gtsam.Pose3, tangent ``[omega, v]``, right perturbation),
            ``"point"`` (a 3-vector [m], a plain increment) or ``"vector"`` (n numbers, a
            plain increment: the encoders' zero offsets [rad] in ``robot.joint_names``
            order).
        nominal: its value as the set states it (the estimate's start and prior mean).
        prior_sigma: 1-sigma of that knowledge per tangent axis.
        axes: a name per axis of a vector (the joint names), for reports.
        frame: the frame a pose or point is expressed in: ``tip`` (a target),
            ``planned`` (a laser's or tracker's registration), ``actual`` (a camera's).
    """

    name: str
    kind: str
    nominal: Any
    prior_sigma: np.ndarray
    axes: tuple[str, ...] = ()
    frame: str = ""

    @property
    def dim(self) -> int:
        """Tangent dimension: 6 for a pose, 3 for a point, n for a vector."""
        return len(self.prior_sigma)

    @property
    def option(self) -> str:
        """The ``--unknowns`` word that selects it (:func:`unknown_option`)."""
        return unknown_option(self.name)


def unknown_option(name: str) -> str:
    """The ``--unknowns`` word that selects the unknown ``name`` (``target:board`` is
    ``target``, ``registration:laser`` is ``sensors``)."""
    prefix = name.split(":")[0]
    return "sensors" if prefix == "registration" else prefix


@dataclass(frozen=True)
class PointPair:
    """One point known in both frames, for point-based estimators (paper eq. 3).

    ``p_planned`` [m] in the planned frame, ``p_actual`` [m] in the actual frame, and the
    3x3 covariance [m^2] of ``p_actual`` (the planned point's survey variance folded in).
    """

    p_planned: np.ndarray
    p_actual: np.ndarray
    covariance_actual: np.ndarray


class MeasurementModel(ABC):
    """One reading of one sensor instance.

    Attributes:
        sensor: the sensor instance's name in the set (``"camera"``, ``"encoders"``...).
        index: the reading's 0-based index in the set's ``measurements``.
        unit: the residual's unit, for reports (``"m"``, ``"px"``...).
    """

    sensor: str
    index: int
    unit: str
    #: The unknowns beyond the base this reading depends on (none for most sensors).
    unknowns: tuple[Unknown, ...] = ()
    #: False when the set does not state this reading's noise: its covariance is then
    #: provisional and the factor graph estimates the sensor's sigmas from the residuals.
    noise_stated: bool = True
    #: The set's record this model was built from (:meth:`from_reading`).
    reading: Any = None
    #: The readings of one block are evaluated together by ``type(model).block(group)``
    #: (:attr:`block_key`) in the graph named here: ``"base"`` (the base-only graph,
    #: ``residuals_and_jacobians(T)``) or ``"joint"`` (the joint graph, with the unknowns'
    #: values); empty: a factor of its own.
    block_graph: str = ""
    #: Its residual is the point factor's ``T p_actual - p_planned`` (:meth:`point_pair`):
    #: the base-only graph stacks these readings into one factor.
    point_factor: bool = False
    #: It measures a pose (the cross-validation holds these readings out).
    measures_pose: bool = False

    @classmethod
    @abstractmethod
    def from_reading(cls, reading: Any, index: int, prepared: Any) -> MeasurementModel:
        """The model of ``reading`` (``measurements[index]`` of a set), built with what
        :class:`~fusion.sensors.prepared.PreparedSet` holds (robot, cameras, priors)."""

    @abstractmethod
    def noise_free(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]) -> Any:
        """The reading this sensor would give without noise, a record like :attr:`reading`,
        with the base at ``T_planned_actual`` and the unknowns at ``values`` (their nominal
        where absent).

        Raises:
            UsageError: a truth this sensor's simulation cannot give.
        """

    @abstractmethod
    def redraw(self, rng: np.random.Generator, outliers: Any) -> tuple[Any, bool]:
        """:attr:`reading` plus fresh noise drawn from the stated noise
        (:mod:`fusion.sensors.noise`), and whether a gross error (``outliers``, a
        :class:`~fusion.sensors.noise.Outliers`) was injected."""

    @property
    def block_key(self) -> Any:
        """The block this reading is evaluated in (:attr:`block_graph`), None when none."""
        return None

    @classmethod
    def block(cls, models: Sequence[MeasurementModel]) -> Any:
        """The readings of one :attr:`block_key`, evaluated together (a model with a
        :attr:`block_graph` gives them; the others are factors of their own).

        Raises:
            TypeError: this model's readings are not evaluated in blocks.
        """
        raise TypeError(f"{cls.__name__} readings are not evaluated in blocks")

    def base_alone(self) -> gtsam.Pose3 | None:
        """The base this one reading determines by itself (a pose reading), else None."""
        return None

    @property
    @abstractmethod
    def dim(self) -> int:
        """Number of residual components."""

    @abstractmethod
    def residual(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """Predicted minus measured, shape (dim,)."""

    @abstractmethod
    def jacobian(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """d residual / d xi, shape (dim, 6), xi = [omega, v], right perturbation."""

    @abstractmethod
    def covariance(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """Covariance of the residual at the truth, shape (dim, dim)."""

    def residual_and_jacobian(self, T_planned_actual: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray]:
        """Both at once (a model may share the work between them)."""
        return self.residual(T_planned_actual), self.jacobian(T_planned_actual)

    def residual_and_jacobians(
        self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """The residual with every :attr:`unknowns` at ``values`` (its nominal where absent),
        its Jacobian in the base ``(dim, 6)`` and in each unknown by name ``(dim, u.dim)``."""
        r, J = self.residual_and_jacobian(T_planned_actual)
        return r, J, {}

    def unit_residual(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """The residual components in the sensor's own unit (``unit``), for statistics."""
        return self.residual(T_planned_actual)

    def at(self, values: Mapping[str, Any]) -> MeasurementModel:
        """This reading with its unknowns at ``values`` as their nominal (a copy), so that
        :meth:`residual` and the statistics see the estimate; itself when none is there."""
        return self

    def _copy_at(self, values: Mapping[str, Any]) -> MeasurementModel:
        """A copy whose unknowns take their value from ``values`` where given, with the
        caches of the nominal model dropped (subclasses then move what depends on them)."""
        moved = _copy.copy(self)
        moved.unknowns = tuple(
            replace(u, nominal=values[u.name]) if u.name in values else u for u in self.unknowns
        )
        for cached in ("_point_pair", "_batch"):
            moved.__dict__.pop(cached, None)
        return moved

    def _unknown(self, prefix: str) -> Unknown | None:
        return next((u for u in self.unknowns if u.name.startswith(prefix)), None)

    @classmethod
    def chi_square(cls, models: Sequence[MeasurementModel], T_planned_actual: gtsam.Pose3) -> float:
        """``sum r^T Sigma^-1 r`` over ``models`` (readings of this class) at
        ``T_planned_actual``: their share of the fit's chi-square. A sensor type whose
        readings can be evaluated together overrides this with one vectorised call."""
        total = 0.0
        for model in models:
            w = model.whitening(T_planned_actual) @ model.residual(T_planned_actual)
            total += float(w @ w)
        return total

    @classmethod
    def squared_unit_residuals(
        cls, models: Sequence[MeasurementModel], T_planned_actual: gtsam.Pose3
    ) -> np.ndarray:
        """The squares of every :meth:`unit_residual` component of ``models`` (readings of
        this class), flat: what residual statistics are made of. A sensor type whose
        readings can be evaluated together overrides this with one vectorised call."""
        return np.concatenate([np.square(m.unit_residual(T_planned_actual)) for m in models])

    def label(self) -> str:
        """What this reading is about, for messages (a grid id, a reflector)."""
        return f"measurements[{self.index}]"

    def point_pair(self) -> PointPair | None:
        """The reading as a point known in both frames, or None if it is not one.

        Computed once: a reading does not change, and point-based estimators ask often.
        """
        return self._point_pair

    @cached_property
    def _point_pair(self) -> PointPair | None:
        return self._compute_point_pair()

    def _compute_point_pair(self) -> PointPair | None:
        return None

    def whitening(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """``L^-1`` with ``covariance = L L^T``: whitened residual = ``L^-1 r``."""
        L = np.linalg.cholesky(self.covariance(T_planned_actual))
        return np.linalg.inv(L)

    def whitened(self, T_planned_actual: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray]:
        """Whitened residual (dim,) and Jacobian (dim, 6) at ``T_planned_actual``."""
        W = self.whitening(T_planned_actual)
        return W @ self.residual(T_planned_actual), W @ self.jacobian(T_planned_actual)

    def fisher_information(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """``J^T Sigma^-1 J`` (6x6), this reading's share of the Fisher information."""
        _, Jw = self.whitened(T_planned_actual)
        return Jw.T @ Jw

    @classmethod
    def information(
        cls, models: Sequence[MeasurementModel], T_planned_actual: gtsam.Pose3
    ) -> np.ndarray:
        """The Fisher information of readings of this class over the base (6x6)."""
        return sum((m.fisher_information(T_planned_actual) for m in models), np.zeros((6, 6)))


def point_pair_residuals(
    models: Sequence[MeasurementModel], T_planned_actual: gtsam.Pose3
) -> np.ndarray:
    """``T p_actual - p_planned`` [m] (n, 3) of readings that are point pairs, vectorised."""
    pairs = [m.point_pair() for m in models]
    p_planned = np.array([p.p_planned for p in pairs])
    p_actual = np.array([p.p_actual for p in pairs])
    R = T_planned_actual.rotation().matrix()
    return p_actual @ R.T + T_planned_actual.translation() - p_planned


def kinematics_at(
    robot: Any, joints: np.ndarray, values: Mapping[str, Any]
) -> tuple[gtsam.Pose3, dict[str, np.ndarray]] | None:
    """The tip pose at ``joints`` with the robot's kinematic unknowns in ``values``
    (``joint-offsets``: ``q + offsets``; ``joint-origins``: the corrected origins), and its
    tip-frame Jacobians over ``[omega, v]`` in those of them given; None when neither is."""
    offsets = values.get("joint-offsets")
    origins = values.get("joint-origins")
    if offsets is None and origins is None:
        return None
    q = joints + (0.0 if offsets is None else np.asarray(offsets, dtype=float))
    corrections = None if origins is None else np.asarray(origins, float).reshape(-1, 6)
    T_tip, J_q, J_o = robot.tip_with_corrections(q, corrections)
    jacobians = {}
    if offsets is not None:
        jacobians["joint-offsets"] = J_q
    if origins is not None:
        jacobians["joint-origins"] = J_o
    return T_tip, jacobians
