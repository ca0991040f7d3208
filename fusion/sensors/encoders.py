"""Joint encoders through forward kinematics (paper §3.1, eq. 3-4).

The tip touches a grid point known in the planned frame; the encoders give the
tip in the actual frame through forward kinematics. The residual is

    r_p = T_planned_actual * FK(q) - p_planned_grid                     (paper eq. 4)

(the paper's f with the opposite sign, the error of GTSAM's ``GPSFactorArm``).
When the grid point has an orientation ``R_planned_grid`` (the tool orientation
it is touched with; the paper's future work, "consider the orientation problem"),

    r_o = Log(R_planned_grid^T R_planned_actual R_actual_tip(q))      (paper eq. 3, rotation part)

joins it. The covariance comes from the encoder sigmas through the FK Jacobian,
plus the grid point's survey sigma.

That propagated covariance ``J Sigma_q J^T`` has the rank of the Jacobian: a chain with
fewer joints than the residual's dimension (a 2-axis positioner) or an arm at a
singularity leaves directions with no noise at all, and every estimator would divide by
zero. The grid's survey sigma fills them; where the set states less, a floor of
:data:`POSITION_NOISE_FLOOR` (and :data:`ORIENTATION_NOISE_FLOOR` for the orientation)
does, so each reading's covariance is positive definite. :func:`kinematic_warnings`
names the readings concerned.
"""

from __future__ import annotations

import copy as _copy
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import gtsam
import numpy as np

from fusion.errors import UsageError
from fusion.geometry import inverse_cholesky, pose, rot_from_quaternion_wxyz, skew
from fusion.robot import Robot
from fusion.sensors.base import (
    MeasurementModel,
    PointPair,
    Unknown,
    kinematics_at,
    point_pair_residuals,
)
from fusion.sensors.noise import encoder_noise

#: The least 1-sigma [m] of an encoder reading's position, in every direction (the grid's
#: survey sigma where the set states more): 1 um, below any survey of a grid.
POSITION_NOISE_FLOOR = 1e-6
#: The least 1-sigma [rad] of an encoder reading's orientation residual, likewise.
ORIENTATION_NOISE_FLOOR = 1e-6
#: A reading is near a singularity when its Jacobian's smallest singular value is below
#: this fraction of its largest (the arm loses a direction of motion there).
SINGULARITY_RATIO = 1e-3


class EncoderMeasurement(MeasurementModel):
    """Encoder readings ``q`` [rad] taken while the tip touches one grid point.

    Args:
        robot: the arm (FK in the actual frame).
        joints: the encoder readings [rad], in ``robot.joint_names`` order.
        joint_sigmas: 1-sigma of each encoder [rad].
        p_planned_grid: the grid point [m] in the planned frame.
        R_planned_grid: the tool orientation at the point, or None (position only).
        survey_sigma: 1-sigma [m] of the grid point's surveyed position.
    """

    unit = "m"

    def __init__(
        self,
        robot: Robot,
        joints: Sequence[float],
        joint_sigmas: Sequence[float],
        p_planned_grid: Sequence[float],
        R_planned_grid: gtsam.Rot3 | None = None,
        survey_sigma: float = 0.0,
        *,
        sensor: str = "encoders",
        index: int = -1,
        point_id: str = "",
    ) -> None:
        self.sensor = sensor
        self.index = index
        self.point_id = point_id
        self.joints = np.asarray(joints, dtype=float)
        T_actual_tip = robot.T_actual_tip(self.joints)
        self.p_actual_tip = np.asarray(T_actual_tip.translation())
        self.R_actual_tip = T_actual_tip.rotation()
        self.p_planned_grid = np.asarray(p_planned_grid, dtype=float)
        self.R_planned_grid = R_planned_grid
        self.survey_sigma = float(survey_sigma)
        self.joint_sigmas = np.asarray(joint_sigmas, dtype=float)
        self._Sigma_q = np.diag(np.square(self.joint_sigmas))
        self._J_position_actual = robot.position_jacobian(self.joints)
        self._J_omega_tip = robot.jacobian_tip(self.joints)[3:]
        self._robot = robot

    @classmethod
    def from_reading(cls, reading, index: int, prepared) -> EncoderMeasurement:
        """An encoder reading at its grid point, the robot's kinematic unknowns its own."""
        cs, robot = prepared.cs, prepared.robot
        point = cs.grid_point(reading.point)
        R_grid = (
            rot_from_quaternion_wxyz(point.orientation_wxyz) if point.orientation_wxyz else None
        )
        model = cls(
            robot,
            reading.joints,
            cs.sensors[reading.sensor].sigmas(robot.dof),
            point.position,
            R_grid,
            point.sigma,
            sensor=reading.sensor,
            index=index,
            point_id=point.id,
        )
        model.with_kinematic_unknowns(*prepared.kinematics)
        return model

    @property
    def point_factor(self) -> bool:
        """A position-only touch is a point factor; one with an orientation is not."""
        return self.R_planned_grid is None

    def noise_free(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]):
        """The joints that put the tip on the grid touch seen from the actual frame,
        ``T^-1 * grid pose`` (its position without an orientation), by inverse kinematics
        from the recorded joints (the same arm configuration), less the true encoder
        offsets (``q_read = q_true - offset``; a reading past the URDF's limits is the
        caller's to refuse: :func:`~fusion.sensors.prepared.check_joints`).

        Raises:
            UsageError: true joint-origin corrections (the inverse kinematics is nominal).
            fusion.robot.UnreachableError: the arm cannot reach the touch.
        """
        origins = values.get("joint-origins")
        if origins is not None and np.any(np.asarray(origins) != 0.0):
            raise UsageError(
                "encoder readings cannot be simulated under joint-origin corrections",
                path=f"sensors.{self.sensor}",
                value="joint-origins",
                expected="a truth with nominal joint origins for a set with encoders",
            )
        if self.R_planned_grid is None:
            touch = T_planned_actual.transformTo(self.p_planned_grid)
        else:
            touch = T_planned_actual.between(pose(self.p_planned_grid, self.R_planned_grid))
        q = self._robot.ik(touch, self.reading.joints)
        q = q - np.asarray(values.get("joint-offsets", 0.0), dtype=float)
        return replace(self.reading, joints=tuple(float(c) for c in q))

    def redraw(self, rng: np.random.Generator, outliers) -> tuple[Any, bool]:
        """``N(0, sigma_j)`` per joint, and a gross error on one joint for a share of
        readings (:func:`~fusion.sensors.noise.encoder_noise`)."""
        q, gross = encoder_noise(
            np.asarray(self.reading.joints, dtype=float),
            self.joint_sigmas,
            rng,
            outliers=outliers,
            robot=self._robot,
        )
        return replace(self.reading, joints=tuple(float(c) for c in q)), gross

    def at(self, values: Mapping[str, Any]) -> EncoderMeasurement:
        kinematics = kinematics_at(self._robot, self.joints, values)
        return self if kinematics is None else self._with_tip(kinematics[0])

    def _with_tip(self, T_actual_tip: gtsam.Pose3) -> EncoderMeasurement:
        moved = _copy.copy(self)
        moved.p_actual_tip = np.asarray(T_actual_tip.translation())
        moved.R_actual_tip = T_actual_tip.rotation()
        moved.__dict__.pop("_point_pair", None)  # the cached point pair was the nominal's
        return moved

    def with_kinematic_unknowns(self, *unknowns: Unknown) -> None:
        """Make the robot's ``joint-offsets`` and ``joint-origins`` unknowns of this reading."""
        self.unknowns = tuple(unknowns)

    def residual_and_jacobians(
        self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """The residual at the encoders' offsets and the joints' origin corrections in
        ``values`` (FK at ``q + offsets`` with corrected origins), with its Jacobians:
        the tip moves by ``T_tip Exp(J dk)``, so the position by ``R R_tip J_v dk`` and the
        orientation residual by ``Jr^-1(r_o) J_omega dk``."""
        kinematics = kinematics_at(self._robot, self.joints, values)
        if kinematics is None:
            r, J = self.residual_and_jacobian(T_planned_actual)
            return r, J, {}
        T_tip, J_tips = kinematics
        r, J_base = self._with_tip(T_tip).residual_and_jacobian(T_planned_actual)
        R_planned_tip = T_planned_actual.rotation().compose(T_tip.rotation()).matrix()
        jacobians = {}
        for name, J_tip in J_tips.items():
            J = [R_planned_tip @ J_tip[3:]]
            if self.has_orientation:
                J.append(gtsam.Rot3.LogmapDerivative(r[3:]) @ J_tip[:3])
            jacobians[name] = np.vstack(J)
        return r, J_base, jacobians

    @property
    def dim(self) -> int:
        return 3 if self.R_planned_grid is None else 6

    @property
    def has_orientation(self) -> bool:
        """True when the grid point's orientation is constrained too."""
        return self.R_planned_grid is not None

    def _orientation_error(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        R_planned_tip = T_planned_actual.rotation().compose(self.R_actual_tip)
        return gtsam.Rot3.Logmap(self.R_planned_grid.between(R_planned_tip))

    def residual(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        r_position = T_planned_actual.transformFrom(self.p_actual_tip) - self.p_planned_grid
        if not self.has_orientation:
            return r_position
        return np.concatenate([r_position, self._orientation_error(T_planned_actual)])

    def jacobian(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        # T Exp(xi) p = T p + R (omega x p + v): d/domega = -R [p]x, d/dv = R.
        R = T_planned_actual.rotation().matrix()
        J = np.zeros((self.dim, 6))
        J[:3, :3] = -R @ skew(self.p_actual_tip)
        J[:3, 3:] = R
        if self.has_orientation:
            # R Exp(w) R_at = R R_at Exp(R_at^T w); Log(E Exp(d)) ~ Log E + Jr^-1(Log E) d.
            r_o = self._orientation_error(T_planned_actual)
            J[3:, :3] = gtsam.Rot3.LogmapDerivative(r_o) @ self.R_actual_tip.matrix().T
        return J

    def covariance(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        if not self.has_orientation:
            # The actual-frame point covariance, turned into the planned frame.
            R = T_planned_actual.rotation().matrix()
            return R @ self.point_pair().covariance_actual @ R.T
        G = self._joint_sensitivity(T_planned_actual)
        Sigma = G @ self._Sigma_q @ G.T
        Sigma[:3, :3] += self._position_floor**2 * np.eye(3)
        Sigma[3:, 3:] += ORIENTATION_NOISE_FLOOR**2 * np.eye(3)
        return Sigma

    @property
    def _position_floor(self) -> float:
        """The survey sigma, at least :data:`POSITION_NOISE_FLOOR` (module docstring)."""
        return max(self.survey_sigma, POSITION_NOISE_FLOOR)

    def singularity(self) -> float:
        """The reading's Jacobian's smallest over largest singular value, over the
        directions it measures (position, and orientation when constrained): 0 when the
        joints cannot move the tip in some direction (too few, or a singular pose)."""
        J = self._J_position_actual
        if self.has_orientation:
            J = np.vstack([J, self._J_omega_tip])
        s = np.linalg.svd(J, compute_uv=False)
        return float(s[-1] / s[0]) if len(s) >= J.shape[0] and s[0] > 0 else 0.0

    def _joint_sensitivity(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """d residual / d q: how encoder noise enters the residual."""
        R = T_planned_actual.rotation().matrix()
        rows = [R @ self._J_position_actual]
        if self.has_orientation:
            r_o = self._orientation_error(T_planned_actual)
            # R_at(q + dq) = R_at Exp(J_omega_tip dq): the tip-frame angular Jacobian.
            rows.append(gtsam.Rot3.LogmapDerivative(r_o) @ self._J_omega_tip)
        return np.vstack(rows)

    def unit_residual(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """The position residual [m] (the orientation part is in rad)."""
        return self.residual(T_planned_actual)[:3]

    @classmethod
    def squared_unit_residuals(
        cls, models: Sequence[MeasurementModel], T_planned_actual: gtsam.Pose3
    ) -> np.ndarray:
        # The position residual is the point pair's, eq. (4): one call for all readings.
        return np.square(point_pair_residuals(models, T_planned_actual)).ravel()

    @classmethod
    def chi_square(cls, models: Sequence[MeasurementModel], T_planned_actual: gtsam.Pose3) -> float:
        # Position only: r = T p_actual - p_planned with covariance R Sigma_actual R^T, so
        # r^T Sigma^-1 r = |W R^T r|^2 with W = chol(Sigma_actual)^-1, for all at once.
        points = [m for m in models if not m.has_orientation]
        posed = [m for m in models if m.has_orientation]
        total = super().chi_square(posed, T_planned_actual)
        if points:
            covariance_actual = np.array([m.point_pair().covariance_actual for m in points])
            R = T_planned_actual.rotation().matrix()
            in_actual = point_pair_residuals(points, T_planned_actual) @ R  # rows R^T r
            whitened = np.einsum("nij,nj->ni", inverse_cholesky(covariance_actual), in_actual)
            total += float(np.sum(whitened * whitened))
        return total

    def label(self) -> str:
        return self.point_id or super().label()

    def _compute_point_pair(self) -> PointPair:
        J = self._J_position_actual
        cov = J @ self._Sigma_q @ J.T + self._position_floor**2 * np.eye(3)
        return PointPair(self.p_planned_grid, self.p_actual_tip, cov)


def kinematic_warnings(models: Sequence[MeasurementModel]) -> list[str]:
    """What the summary says about encoder readings whose noise the floor holds: a chain
    with fewer joints than the readings' dimension, and readings near a singularity."""
    encoders = [m for m in models if isinstance(m, EncoderMeasurement)]
    if not encoders:
        return []
    dim, dof = max(m.dim for m in encoders), len(encoders[0].joints)
    if dof < dim:
        return [
            f"{encoders[0].sensor}: {dof} joints move the tip in fewer than the {dim} "
            f"directions each reading measures; the survey sigma (at least "
            f"{POSITION_NOISE_FLOOR * 1e6:g} um) holds the others"
        ]
    near = [m for m in encoders if m.singularity() < SINGULARITY_RATIO]
    if not near:
        return []
    names = ", ".join(f"measurements[{m.index}]" for m in near[:6])
    more = f" and {len(near) - 6} more" if len(near) > 6 else ""
    return [
        f"{len(near)} encoder reading(s) near a singularity ({names}{more}): the arm "
        "cannot move the tip in some direction there; the survey sigma holds it"
    ]
