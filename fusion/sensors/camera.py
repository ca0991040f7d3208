"""A pinhole camera on the actual base with depth from the target's area (paper §3.2).

The camera is mounted on the robot base (``T_actual_camera``) and sees a target
on the tool tip while the tip touches a grid point. It measures the target's
pixel position and its projected area. The projection is OpenCV's pinhole model
with distortion (the paper's eq. 7-11 are its special case, see
:meth:`Camera.from_paper`); depth comes from the area (paper eq. 16-17):

    z = depth_ref * sqrt(area_ref / area)                                 (paper eq. 17)

The residual is ``[u, v, z]`` predicted minus measured, in [px, px, m], with
covariance ``diag(sigma_pixel^2, sigma_pixel^2, sigma_z^2)`` where
``sigma_z = z / (2 area) * sigma_area`` (eq. 16 linearised: dz = -z/(2A) dA).

The mount ``T_actual_camera`` is an unknown of its own, ``registration:<sensor>``
(``--unknowns sensors``): under ``T_actual_camera Exp(eta)`` the point in the optical frame
moves by ``Exp(-eta) p_camera ~ p_camera + [p_camera]x omega - v``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any, NamedTuple

import cv2
import gtsam
import numpy as np

from fusion.errors import CheiralityError
from fusion.format.records import CameraReading, CameraSpec, PoseRecord
from fusion.geometry import inverse_cholesky, pose, skew_rows
from fusion.sensors.base import MeasurementModel, PointPair, Unknown
from fusion.sensors.noise import camera_noise
from fusion.sensors.priors import registration_unknown

_BACK_PROJECTION_NEWTON_STEPS = 5


@dataclass(frozen=True)
class Camera:
    """Intrinsics, distortion, mount and target of one camera, in SI units and pixels.

    ``K`` is the 3x3 intrinsic matrix [px]; ``distortion`` OpenCV's ``(k1, k2, p1, p2, k3)``;
    ``T_actual_camera`` maps the camera's optical frame (x right, y down, z forward)
    into the actual base frame. The target shows ``area_ref`` [px^2] at ``depth_ref`` [m].
    """

    K: np.ndarray
    distortion: np.ndarray
    T_actual_camera: gtsam.Pose3
    image_size: tuple[int, int]
    area_ref: float
    depth_ref: float
    sigma_pixel: float
    sigma_area: float

    @classmethod
    def from_spec(cls, spec: CameraSpec) -> Camera:
        """The camera a calibration set's ``sensors.<name>`` describes."""
        K = np.array([[spec.fx, 0.0, spec.cx], [0.0, spec.fy, spec.cy], [0.0, 0.0, 1.0]])
        return cls(
            K=K,
            distortion=np.asarray(spec.distortion, dtype=float),
            T_actual_camera=spec.T_actual_camera.pose3(),
            image_size=tuple(spec.image_size),
            area_ref=spec.area_ref,
            depth_ref=spec.depth_ref,
            sigma_pixel=spec.sigma_pixel,
            sigma_area=spec.sigma_area,
        )

    def to_spec(self) -> CameraSpec:
        """The same camera as a set's sensor record."""
        return CameraSpec(
            T_actual_camera=PoseRecord.from_pose3(self.T_actual_camera),
            fx=float(self.K[0, 0]),
            fy=float(self.K[1, 1]),
            cx=float(self.K[0, 2]),
            cy=float(self.K[1, 2]),
            image_size=(int(self.image_size[0]), int(self.image_size[1])),
            area_ref=float(self.area_ref),
            depth_ref=float(self.depth_ref),
            sigma_pixel=float(self.sigma_pixel),
            sigma_area=float(self.sigma_area),
            distortion=tuple(float(c) for c in self.distortion),
        )

    @classmethod
    def from_paper(
        cls,
        f_c: float,
        alpha1: float,
        alpha2: float,
        phi_c: float,
        z0: float,
        *,
        z_planned_plane: float,
        image_size: tuple[int, int] = (640, 480),
        principal_point: tuple[float, float] | None = None,
        area_ref: float = 1200.0,
        sigma_pixel: float = 0.5,
        sigma_area: float = 4.0,
    ) -> Camera:
        """The paper's camera (eq. 9-13) as a general pinhole camera.

        Args:
            f_c: focal length [m] (the paper gives mm).
            alpha1, alpha2: scale factors [px/m] (the paper gives px/mm).
            phi_c: misalignment angle [rad] between camera and base about z.
            z0: depth [m] of the grid plane from the image plane; the optical centre is
                ``f_c + z0`` from the plane (eq. 12).
            z_planned_plane: base-frame height [m] of the grid plane.
            principal_point: ``(cx, cy)`` [px]; the paper measures pixels from the image
                centre, the default.

        Assumptions (A1) and (A2): the optical axis is the base z axis, perpendicular to
        the grid plane, and the camera's origin is above the base origin (p_bc = 0 in xy,
        eq. 13). Eq. (9) maps camera (x_c, y_c) to image ``(-alpha1 y_c, alpha2 x_c) f/z``,
        so OpenCV's image axes are ``x_cv = -y_c``, ``y_cv = x_c`` and ``z_cv = z_c``;
        eq. (11) gives ``[x_c, y_c] = Rot(phi_c) [x_b, y_b]``, i.e. ``R_b_c = Rz(-phi_c)``.
        """
        width, height = image_size
        cx, cy = principal_point if principal_point else ((width - 1) / 2, (height - 1) / 2)
        fx, fy = f_c * alpha1, f_c * alpha2
        R_paper_opencv = gtsam.Rot3(np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
        R_actual_camera = gtsam.Rot3.Rz(-phi_c).compose(R_paper_opencv)
        depth = f_c + z0  # eq. (12): z_c is constant over the grid plane
        T_actual_camera = pose([0.0, 0.0, z_planned_plane - depth], R_actual_camera)
        return cls(
            K=np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
            distortion=np.zeros(5),
            T_actual_camera=T_actual_camera,
            image_size=(int(width), int(height)),
            area_ref=area_ref,
            depth_ref=depth,
            sigma_pixel=sigma_pixel,
            sigma_area=sigma_area,
        )

    # -- projection ------------------------------------------------------------------

    def project(self, p_camera: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """Pixel ``[u, v]`` of a point in the optical frame, and d pixel / d p_camera (2x3).

        Raises:
            CheiralityError: the point is not in front of the camera (z <= 0).
        """
        p_camera = np.asarray(p_camera, dtype=float)
        if not p_camera[2] > 0:
            raise CheiralityError(
                "point behind the camera",
                value=[float(c) for c in p_camera],
                expected="a point with positive depth z in the camera frame",
            )
        # A point at the origin moved by tvec = p_camera: OpenCV's tvec Jacobian is then
        # exactly d pixel / d p_camera, distortion included.
        image, J = cv2.projectPoints(
            np.zeros((1, 3)), np.zeros(3), p_camera, self.K, self.distortion
        )
        return image.reshape(2), J[:, 3:6]

    def depth_from_area(self, area: float) -> float:
        """Depth z [m] of the target from its projected area [px^2] (paper eq. 17)."""
        return self.depth_ref * float(np.sqrt(self.area_ref / area))

    def area_at_depth(self, depth: float) -> float:
        """Projected area [px^2] of the target at depth z [m] (eq. 17 inverted)."""
        return self.area_ref * (self.depth_ref / depth) ** 2

    def depth_sigma(self, area: float) -> float:
        """1-sigma [m] of the area-derived depth (eq. 16: dz = -z/(2A) dA)."""
        return self.depth_from_area(area) / (2.0 * area) * self.sigma_area

    def back_project(self, pixel: Sequence[float], depth: float) -> np.ndarray:
        """The point [m] in the optical frame seen at ``pixel`` with depth z (paper eq. 15).

        Starts from OpenCV's undistortion and polishes it with Newton steps on the
        forward projection, so strong distortion is inverted to machine precision.
        """
        pixel = np.asarray(pixel, dtype=float)
        normalised = cv2.undistortPoints(pixel.reshape(1, 1, 2), self.K, self.distortion)
        p_camera = depth * np.array([*normalised.reshape(2), 1.0])
        for _ in range(_BACK_PROJECTION_NEWTON_STEPS):
            predicted, J = self.project(p_camera)
            # Move in x, y at fixed depth: J[:, :2] is d pixel / d (x, y).
            p_camera[:2] -= np.linalg.solve(J[:, :2], predicted - pixel)
        return p_camera

    # -- the paper's own parameterisation ----------------------------------------------

    def paper_eq13_pixels(
        self, f_c: float, alpha1: float, alpha2: float, phi_c: float, z0: float, p_xy_base
    ) -> np.ndarray:
        """Pixels of eq. (13), ``K_v p_bar`` with K_v of eq. (11), relative to (cx, cy)."""
        K_v = (
            f_c
            / (f_c + z0)
            * np.array([[0.0, -alpha1], [alpha2, 0.0]])
            @ np.array([[np.cos(phi_c), -np.sin(phi_c)], [np.sin(phi_c), np.cos(phi_c)]])
        )
        return (K_v @ np.asarray(p_xy_base, float).T).T + self.K[:2, 2]


class CameraMeasurement(MeasurementModel):
    """The target seen at a grid point: ``pixel`` [px] and ``area`` [px^2].

    The predicted measurement is the projection of the grid point,
    ``p_camera = T_actual_camera^-1 T_planned_actual^-1 p_planned_grid`` (paper eq. 7), and
    its depth; the measured depth comes from the area (eq. 17).
    """

    unit = "px"

    def __init__(
        self,
        camera: Camera,
        pixel: Sequence[float],
        area: float,
        p_planned_grid: Sequence[float],
        survey_sigma: float = 0.0,
        *,
        sensor: str = "camera",
        index: int = -1,
        point_id: str = "",
        registration: Unknown | None = None,
    ) -> None:
        self.sensor = sensor
        self.unknowns = (
            registration or registration_unknown(sensor, camera.T_actual_camera, frame="actual"),
        )
        self.index = index
        self.point_id = point_id
        self.camera = camera
        self.pixel = np.asarray(pixel, dtype=float)
        self.area = float(area)
        self.depth = camera.depth_from_area(area)
        self._measured = np.array([*self.pixel, self.depth])
        self.p_planned_grid = np.asarray(p_planned_grid, dtype=float)
        self.survey_sigma = float(survey_sigma)

    block_graph = "base"

    @classmethod
    def from_reading(cls, reading: CameraReading, index: int, prepared) -> CameraMeasurement:
        """A camera reading at its grid point; one recorded as an image is reduced to pixel
        + area by the target detector (:func:`~fusion.sensors.images.measure_target`)."""
        cs = prepared.cs
        point = cs.grid_point(reading.point)
        camera = prepared.cameras[reading.sensor]
        pixel, area = reading.pixel, reading.area
        if reading.image is not None:
            from fusion.sensors.images import measure_target, read_target_image

            path = cs.image_path(reading)
            detection = measure_target(read_target_image(path), camera, source=path)
            pixel, area = detection.pixel, detection.area
        return cls(
            camera,
            pixel,
            area,
            point.position,
            point.sigma,
            sensor=reading.sensor,
            index=index,
            point_id=point.id,
            registration=prepared.registration(reading.sensor),
        )

    @property
    def block_key(self) -> Any:
        """One block per camera (:class:`CameraBatch`)."""
        return ("camera", id(self.camera))

    @classmethod
    def block(cls, models: Sequence[MeasurementModel]) -> CameraBatch:
        return CameraBatch(models)

    def noise_free(self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]) -> CameraReading:
        """The exact pixel and the area at the exact depth (a reading recorded as an image
        becomes a pixel + area reading), the camera at its registration in ``values``."""
        u, v, depth = self.at(values).predict(T_planned_actual)
        area = self.camera.area_at_depth(depth)
        return CameraReading(self.sensor, self.point_id, pixel=(float(u), float(v)), area=area)

    def redraw(self, rng: np.random.Generator, outliers) -> tuple[CameraReading, bool]:
        """``N(0, sigma_pixel)`` per pixel axis and ``N(0, sigma_area)`` on the area, and a
        gross pixel error for a share of readings (:func:`~fusion.sensors.noise.camera_noise`)."""
        pixel, area, gross = camera_noise(
            self.reading.pixel,
            self.reading.area,
            self.camera.sigma_pixel,
            self.camera.sigma_area,
            rng,
            outliers=outliers,
        )
        return replace(self.reading, pixel=(float(pixel[0]), float(pixel[1])), area=area), gross

    @property
    def dim(self) -> int:
        return 3

    @property
    def measured(self) -> np.ndarray:
        """``[u, v, z]`` as measured [px, px, m]."""
        return self._measured

    @cached_property
    def _batch(self) -> CameraBatch:
        return CameraBatch([self])

    def predict(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """``[u, v, z]`` the camera would measure if the base error were T_planned_actual."""
        return self.residual(T_planned_actual) + self.measured

    def residual(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        return self._batch.residuals(T_planned_actual)[0]

    def jacobian(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        return self._batch.residuals_and_jacobians(T_planned_actual)[1][0]

    def residual_and_jacobian(self, T_planned_actual: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray]:
        residuals, jacobians = self._batch.residuals_and_jacobians(T_planned_actual)
        return residuals[0], jacobians[0]

    def covariance(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        if self.survey_sigma == 0:  # then it does not depend on the pose: computed once
            return self._fixed_covariance
        return self._batch.covariances(T_planned_actual)[0]

    @cached_property
    def _fixed_covariance(self) -> np.ndarray:
        covariance = self._batch.covariances(gtsam.Pose3())[0]
        covariance.setflags(write=False)
        return covariance

    def residual_and_jacobians(
        self, T_planned_actual: gtsam.Pose3, values: Mapping[str, Any]
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        name = self.unknowns[0].name
        if name not in values:
            return *self.residual_and_jacobian(T_planned_actual), {}
        batch = self.at(values)._batch
        residuals, jacobians, registration = batch.residuals_and_all_jacobians(T_planned_actual)
        return residuals[0], jacobians[0], {name: registration[0]}

    def at(self, values: Mapping[str, Any]) -> CameraMeasurement:
        if self.unknowns[0].name not in values:
            return self
        moved = self._copy_at(values)
        moved.camera = replace(self.camera, T_actual_camera=moved.unknowns[0].nominal)
        return moved

    def unit_residual(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """The pixel residual [px] (the depth part is in m)."""
        return self.residual(T_planned_actual)[:2]

    @classmethod
    def squared_unit_residuals(
        cls, models: Sequence[MeasurementModel], T_planned_actual: gtsam.Pose3
    ) -> np.ndarray:
        return np.concatenate(
            [batch.squared_unit_residuals(T_planned_actual) for batch in _batches(models)]
        )

    @classmethod
    def chi_square(cls, models: Sequence[MeasurementModel], T_planned_actual: gtsam.Pose3) -> float:
        total = 0.0
        for batch in _batches(models):
            whitened = np.einsum(
                "nij,nj->ni", batch.whitening(T_planned_actual), batch.residuals(T_planned_actual)
            )
            total += float(np.sum(whitened * whitened))
        return total

    def label(self) -> str:
        return self.point_id or super().label()

    def _compute_point_pair(self) -> PointPair:
        """The grid point and its back-projection into the actual frame (eq. 15, 17)."""
        p_camera = self.camera.back_project(self.pixel, self.depth)
        _, d_pixel = self.camera.project(p_camera)
        # Covariance of p_camera: invert the map p_camera -> (u, v, z) to first order.
        forward = np.vstack([d_pixel, [0.0, 0.0, 1.0]])
        inverse = np.linalg.inv(forward)
        sigma_z = self.camera.depth_sigma(self.area)
        Sigma_camera = (
            inverse @ np.diag([self.camera.sigma_pixel**2] * 2 + [sigma_z**2]) @ inverse.T
        )
        R = self.camera.T_actual_camera.rotation().matrix()
        cov = R @ Sigma_camera @ R.T + self.survey_sigma**2 * np.eye(3)
        return PointPair(
            self.p_planned_grid, self.camera.T_actual_camera.transformFrom(p_camera), cov
        )


def _batches(models: Sequence[CameraMeasurement]) -> list[CameraBatch]:
    """The readings as one batch per camera."""
    by_camera: dict[int, list[CameraMeasurement]] = {}
    for m in models:
        by_camera.setdefault(id(m.camera), []).append(m)
    return [CameraBatch(ms) for ms in by_camera.values()]


def _measurement_rows(d_pixel: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
    """``[d pixel; e_z] R`` (n, 3, 3): how ``[u, v, z]`` moves with the point in the camera
    (``R`` maps the point's frame into the camera; the identity when None)."""
    rows = np.empty((len(d_pixel), 3, 3))
    if R is None:
        rows[:, :2] = d_pixel
        rows[:, 2] = (0.0, 0.0, 1.0)
    else:
        np.matmul(d_pixel, R, out=rows[:, :2])
        rows[:, 2] = R[2]
    return rows


def _inverse_action(B: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``B [[p]x, -I]`` (n, 3, 6), the Jacobian of ``B Exp(xi)^-1 p`` at xi = 0."""
    jacobians = np.empty((len(B), 3, 6))
    np.matmul(B, skew_rows(points), out=jacobians[:, :, :3])
    np.negative(B, out=jacobians[:, :, 3:])
    return jacobians


class _View(NamedTuple):
    """The grid seen from one base pose: points in the actual and camera frames (n, 3),
    d pixel / d p_camera (n, 2, 3) and the residuals ``[u, v, z]`` (n, 3). Shared by
    every caller at that pose: read, never written."""

    p_actual: np.ndarray
    p_camera: np.ndarray
    d_pixel: np.ndarray
    residuals: np.ndarray


class CameraBatch:
    """The readings of one camera evaluated together: the camera physics, vectorised.

    :class:`CameraMeasurement` is a batch of one, so the model is written once; estimators
    that evaluate many readings at a time (the factor graph, least-squares baselines) use
    a batch directly. Shapes: n readings, residual ``[u, v, z]`` per reading.
    """

    def __init__(self, models: Sequence[CameraMeasurement]) -> None:
        cameras = {id(m.camera) for m in models}
        if len(cameras) != 1:
            raise ValueError("a CameraBatch holds the readings of one camera")
        self.models = list(models)
        self.camera = models[0].camera
        self.p_planned_grid = np.array([m.p_planned_grid for m in models])
        self.measured = np.array([m.measured for m in models])
        self.survey_sigma = np.array([m.survey_sigma for m in models])
        self._surveyed = bool(np.any(self.survey_sigma > 0))  # else the noise is pose-free
        areas = np.array([m.area for m in models])
        sigma_z = self.measured[:, 2] / (2.0 * areas) * self.camera.sigma_area  # eq. (16)
        self._base_covariance = np.zeros((len(models), 3, 3))
        self._base_covariance[:, 0, 0] = self._base_covariance[:, 1, 1] = self.camera.sigma_pixel**2
        self._base_covariance[:, 2, 2] = sigma_z**2
        self._R_camera_actual = self.camera.T_actual_camera.rotation().matrix().T
        self._t_actual_camera = np.asarray(self.camera.T_actual_camera.translation())
        self._last_view: tuple[bytes, _View] | None = None

    def __len__(self) -> int:
        return len(self.models)

    def _view(self, T_planned_actual: gtsam.Pose3) -> _View:
        """The grid as this camera sees it from ``T_planned_actual``, remembered for the
        last pose asked: an optimiser asks for the residuals, then the Jacobians, then
        the covariances and statistics at the same pose, and each asks for this."""
        key = T_planned_actual.matrix().tobytes()
        last = self._last_view  # one read: a view is replaced whole, never changed
        if last is not None and last[0] == key:
            return last[1]
        p_actual, p_camera = self._points(T_planned_actual)
        pixels, d_pixel = self._project(p_camera)
        view = _View(p_actual, p_camera, d_pixel, self._residuals(p_camera, pixels))
        for array in view:
            array.setflags(write=False)
        self._last_view = (key, view)
        return view

    def _points(self, T_planned_actual: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray]:
        """Grid points in the actual frame and in the camera frame (paper eq. 7), (n, 3)."""
        R = T_planned_actual.rotation().matrix()
        p_actual = (self.p_planned_grid - T_planned_actual.translation()) @ R
        p_camera = (p_actual - self._t_actual_camera) @ self._R_camera_actual.T
        if not p_camera[:, 2].min() > 0:  # NaN fails too
            bad = np.flatnonzero(~(p_camera[:, 2] > 0))
            model = self.models[bad[0]]
            raise CheiralityError(
                f"grid point {model.label()} is behind camera '{model.sensor}' "
                f"(measurements[{model.index}])",
                value=[float(c) for c in p_camera[bad[0]]],
                expected="a point with positive depth z in the camera frame",
            )
        return p_actual, p_camera

    def _project(self, p_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (n, 2) and d pixel / d p_camera (n, 2, 3), distortion included."""
        # rvec = tvec = 0: the tvec Jacobian of each point is d pixel / d p_camera.
        image, J = cv2.projectPoints(
            p_camera, np.zeros(3), np.zeros(3), self.camera.K, self.camera.distortion
        )
        return image.reshape(-1, 2), J[:, 3:6].reshape(-1, 2, 3)

    def squared_unit_residuals(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """Squared pixel residuals [px^2] of every reading, flat (residual statistics)."""
        return np.square(self._view(T_planned_actual).residuals[:, :2]).ravel()

    def residuals(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """Predicted minus measured ``[u, v, z]``, shape (n, 3)."""
        return self._view(T_planned_actual).residuals.copy()

    def _residuals(self, p_camera: np.ndarray, pixels: np.ndarray) -> np.ndarray:
        residuals = np.empty((len(p_camera), 3))
        residuals[:, :2] = pixels
        residuals[:, 2] = p_camera[:, 2]
        return residuals - self.measured

    def residuals_and_jacobians(
        self, T_planned_actual: gtsam.Pose3
    ) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (n, 3) and their Jacobians (n, 3, 6) over ``[omega, v]``."""
        view = self._view(T_planned_actual)
        residuals = view.residuals.copy()
        # (T Exp(xi))^-1 p = p - (omega x p + v): d p_actual / d xi = [[p]x, -I], then
        # into the camera (R_camera_actual) and through [u, v, z] (A = [d pixel; e_z]).
        B = _measurement_rows(view.d_pixel, self._R_camera_actual)
        return residuals, _inverse_action(B, view.p_actual)

    def residuals_and_all_jacobians(
        self, T_planned_actual: gtsam.Pose3
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Residuals (n, 3), their Jacobians in the base (n, 3, 6) and in the camera's
        mount ``T_actual_camera`` (n, 3, 6), both over ``[omega, v]``, right perturbations."""
        residuals, jacobians = self.residuals_and_jacobians(T_planned_actual)
        view = self._view(T_planned_actual)
        return residuals, jacobians, _inverse_action(_measurement_rows(view.d_pixel), view.p_camera)

    def covariances(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """Residual covariances (n, 3, 3): pixel and eq. (16) depth noise, plus survey."""
        if not self._surveyed:
            return self._base_covariance.copy()
        d_pixel = self._view(T_planned_actual).d_pixel
        # The grid point's survey error moves the prediction: J_point Sigma J_point^T.
        R_camera_planned = self._R_camera_actual @ T_planned_actual.rotation().matrix().T
        depth_row = np.broadcast_to(np.eye(3)[2:3], (len(self), 1, 3))
        J_point = np.concatenate([d_pixel, depth_row], axis=1) @ R_camera_planned
        survey = self.survey_sigma[:, None, None] ** 2 * (J_point @ J_point.transpose(0, 2, 1))
        return self._base_covariance + survey

    def whitening(self, T_planned_actual: gtsam.Pose3) -> np.ndarray:
        """``chol(covariances)^-1`` (n, 3, 3): whitened residual = ``W r``. Without survey
        error the covariances do not depend on the pose, and this is computed once."""
        if not self._surveyed:
            return self._pose_free_whitening
        return inverse_cholesky(self.covariances(T_planned_actual))

    @cached_property
    def _pose_free_whitening(self) -> np.ndarray:
        whitening = inverse_cholesky(self._base_covariance)
        whitening.setflags(write=False)
        return whitening
