"""Tests of fusion.sensors.images: rendered target images, detected and measured.

The truth is independent of the module under test: the target centre's pixel is
``cv2.projectPoints`` of ``p_camera_target`` (with the camera's distortion), and the
area is paper eq. 17 solved for the area, ``area_ref * (depth_ref / z)^2``.

Measured (supersample 8; 640x480, fx = 800): without noise, centroid <= 0.005 px and
area <= 0.07 % (with or without distortion k1 = -0.2, k2 = 0.05, p1 = 1e-3, after
measure_target's correction); with noise sigma 200 + blur 1 px, centroid <= 0.012 px,
area <= 0.16 % per image and <= 0.07 % on average. The tolerances below keep a margin
of about 4x over those numbers.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from fusion.errors import CheiralityError, ImageError
from fusion.format.records import CameraSpec, PoseRecord
from fusion.sensors.camera import Camera
from fusion.sensors.images import (
    BACKGROUND_LEVEL,
    TARGET_LEVEL,
    detect_target,
    distortion_area_scale,
    encode_png,
    measure_target,
    read_target_image,
    render_target_image,
    target_radius,
)

NO_DISTORTION = (0.0, 0.0, 0.0, 0.0, 0.0)
DISTORTION = (-0.2, 0.05, 1e-3, 0.0, 0.0)
DIAMETERS = (20, 30, 45, 60)  # [px] along u
# Sub-pixel positions [px] across the image, corners included (kept >= 4 px + a
# radius of the largest target from the border).
POSITIONS = (
    (320.3, 240.7),
    (100.25, 80.6),
    (540.9, 400.1),
    (50.5, 430.45),
    (600.1, 40.33),
    (330.0, 120.5),
)
CORNERS = ((50.5, 430.45), (600.1, 40.33), (60.75, 50.2))

CENTROID_TOL = 0.05  # [px], no noise (brief: 0.05; measured <= 0.005)
AREA_TOL = 0.005  # relative, no noise (brief: 0.5 %; measured <= 0.07 %)
DIST_CENTROID_TOL = 0.02  # [px], with distortion (brief: 0.2; measured <= 0.005)
DIST_AREA_TOL = 0.003  # relative, with distortion (brief: 1 %; measured <= 0.07 %)
NOISY_CENTROID_TOL = 0.05  # [px] (brief: 0.2; measured <= 0.012)
NOISY_AREA_TOL = 0.006  # relative, per image (measured <= 0.16 %)
NOISY_MEAN_AREA_TOL = 0.003  # relative, mean of 5 seeds (brief: 2 %; measured <= 0.07 %)


def _camera(
    fx: float = 800.0, fy: float = 800.0, distortion: tuple[float, ...] = NO_DISTORTION
) -> CameraSpec:
    return CameraSpec(
        T_actual_camera=PoseRecord((0.0, 0.0, 0.9)),
        fx=fx,
        fy=fy,
        cx=320.0,
        cy=240.0,
        image_size=(640, 480),
        area_ref=1200.0,
        depth_ref=0.85,
        sigma_pixel=0.5,
        sigma_area=4.0,
        distortion=distortion,
    )


def _K(camera: CameraSpec) -> np.ndarray:
    return np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1.0]])


def _truth(camera: CameraSpec, p: np.ndarray) -> tuple[np.ndarray, float]:
    """Projected centre [px] (OpenCV, with distortion) and eq. 17's area [px^2]."""
    uv, _ = cv2.projectPoints(
        np.array([p], dtype=float),
        np.zeros(3),
        np.zeros(3),
        _K(camera),
        np.array(camera.distortion),
    )
    return uv.reshape(2), camera.area_ref * (camera.depth_ref / p[2]) ** 2


def _place(camera: CameraSpec, pixel: tuple[float, float], diameter: float) -> np.ndarray:
    """A target position [m] whose centre shows near ``pixel`` with ``diameter`` px along u."""
    z = 2.0 * camera.fx * target_radius(camera) / diameter
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    xy = cv2.undistortPoints(
        np.array([[pixel]], dtype=float), _K(camera), np.array(camera.distortion), criteria=criteria
    ).reshape(2)
    return np.array([xy[0] * z, xy[1] * z, z])


def _errors(camera: CameraSpec, p: np.ndarray, detection) -> tuple[float, float]:
    """Centroid error [px] and relative area error of a detection."""
    pixel, area = _truth(camera, p)
    return float(np.hypot(*(np.array(detection.pixel) - pixel))), detection.area / area - 1.0


def test_target_radius_shows_area_ref_at_depth_ref() -> None:
    camera = _camera(fx=810.0, fy=790.0)
    r = target_radius(camera)
    area = math.pi * camera.fx * camera.fy * r**2 / camera.depth_ref**2
    assert area == pytest.approx(camera.area_ref, rel=1e-12)


def test_pixel_origin_is_the_centre_of_the_top_left_pixel() -> None:
    """A target centred on pixel (u, v) = (100, 60) is symmetric about image[60, 100]."""
    camera = _camera()
    p = _place(camera, (100.0, 60.0), 31.3)
    image = render_target_image(camera, p).astype(np.int64)
    crop = image[60 - 25 : 60 + 26, 100 - 25 : 100 + 26]
    assert crop[25, 25] == TARGET_LEVEL
    assert crop[0, 0] == BACKGROUND_LEVEL
    np.testing.assert_array_equal(crop, crop[::-1, :])
    np.testing.assert_array_equal(crop, crop[:, ::-1])


def test_rendered_intensity_integrates_to_the_projected_area() -> None:
    camera = _camera()
    p = _place(camera, (200.4, 300.7), 40.0)
    image = render_target_image(camera, p).astype(float)
    area = (image - BACKGROUND_LEVEL).sum() / (TARGET_LEVEL - BACKGROUND_LEVEL)
    assert area == pytest.approx(_truth(camera, p)[1], rel=1e-3)


@pytest.mark.parametrize("pixel", POSITIONS)
@pytest.mark.parametrize("diameter", DIAMETERS)
def test_centroid_and_area_without_distortion(diameter: float, pixel: tuple) -> None:
    camera = _camera()
    p = _place(camera, pixel, diameter)
    image = render_target_image(camera, p)
    detection = detect_target(image)
    centroid_error, area_error = _errors(camera, p, detection)
    assert centroid_error <= CENTROID_TOL
    assert abs(area_error) <= AREA_TOL
    assert measure_target(image, camera) == detection


@pytest.mark.parametrize("pixel", POSITIONS[:4])
@pytest.mark.parametrize("diameter", DIAMETERS)
def test_elliptical_image_when_fx_differs_from_fy(diameter: float, pixel: tuple) -> None:
    camera = _camera(fx=800.0, fy=600.0)
    p = _place(camera, pixel, diameter)
    detection = detect_target(render_target_image(camera, p))
    centroid_error, area_error = _errors(camera, p, detection)
    assert centroid_error <= CENTROID_TOL
    assert abs(area_error) <= AREA_TOL


def test_ellipse_has_the_pinhole_semi_axes() -> None:
    """Second moments of the image: a^2/4 along u, b^2/4 along v (a = fx r/z, b = fy r/z)."""
    camera = _camera(fx=800.0, fy=600.0)
    p = _place(camera, (300.2, 200.6), 50.0)
    image = render_target_image(camera, p).astype(float) - BACKGROUND_LEVEL
    moments = cv2.moments(image)
    a, b = (f * target_radius(camera) / p[2] for f in (camera.fx, camera.fy))
    assert moments["mu20"] / moments["m00"] == pytest.approx(a**2 / 4, rel=0.01)
    assert moments["mu02"] / moments["m00"] == pytest.approx(b**2 / 4, rel=0.01)
    assert abs(moments["mu11"] / moments["m00"]) < 0.01


@pytest.mark.parametrize("pixel", POSITIONS)
@pytest.mark.parametrize("diameter", DIAMETERS)
def test_measure_target_corrects_for_distortion(diameter: float, pixel: tuple) -> None:
    camera = _camera(distortion=DISTORTION)
    p = _place(camera, pixel, diameter)
    detection = measure_target(render_target_image(camera, p), camera)
    centroid_error, area_error = _errors(camera, p, detection)
    assert centroid_error <= DIST_CENTROID_TOL
    assert abs(area_error) <= DIST_AREA_TOL


def test_sensor_model_camera_is_accepted() -> None:
    """fusion.sensors passes its ``Camera``; it must act as the ``CameraSpec`` it came from."""
    spec = _camera(distortion=DISTORTION)
    camera = Camera.from_spec(spec)
    p = _place(spec, (500.2, 90.7), 40.0)
    image = render_target_image(camera, p)
    np.testing.assert_array_equal(image, render_target_image(spec, p))
    assert measure_target(image, camera) == measure_target(image, spec)
    assert target_radius(camera) == target_radius(spec)


@pytest.mark.parametrize("pixel", CORNERS)
def test_distortion_matters_at_the_corners(pixel: tuple) -> None:
    """Uncorrected, the corner area is far off; the local area scale explains it."""
    camera = _camera(distortion=DISTORTION)
    p = _place(camera, pixel, 45.0)
    raw = detect_target(render_target_image(camera, p))
    truth_pixel, truth_area = _truth(camera, p)
    assert abs(raw.area / truth_area - 1.0) > 0.05
    scale = distortion_area_scale(camera, tuple(truth_pixel))
    assert raw.area / truth_area == pytest.approx(scale, rel=0.003)


@pytest.mark.parametrize("distortion", [NO_DISTORTION, DISTORTION])
@pytest.mark.parametrize("diameter", [20, 45])
def test_noise_and_blur(diameter: float, distortion: tuple) -> None:
    camera = _camera(distortion=distortion)
    area_errors = []
    for seed, pixel in enumerate(POSITIONS[:5]):
        p = _place(camera, pixel, diameter)
        rng = np.random.default_rng(seed)
        image = render_target_image(camera, p, noise_sigma=200.0, blur_sigma=1.0, rng=rng)
        centroid_error, area_error = _errors(camera, p, measure_target(image, camera))
        assert centroid_error <= NOISY_CENTROID_TOL
        assert abs(area_error) <= NOISY_AREA_TOL
        area_errors.append(area_error)
    assert abs(np.mean(area_errors)) <= NOISY_MEAN_AREA_TOL


def test_noise_is_deterministic_for_a_seed() -> None:
    camera = _camera()
    p = _place(camera, (123.4, 321.0), 30.0)

    def render(seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        return render_target_image(camera, p, noise_sigma=200.0, blur_sigma=1.0, rng=rng)

    np.testing.assert_array_equal(render(7), render(7))
    assert not np.array_equal(render(7), render(8))
    assert detect_target(render(7)) == detect_target(render(7))


def test_brightest_blob_is_chosen_and_others_ignored() -> None:
    camera = _camera()
    p_big = _place(camera, (200.3, 200.8), 45.0)
    p_small = _place(camera, (450.0, 300.0), 20.0)
    image = np.maximum(render_target_image(camera, p_big), render_target_image(camera, p_small))
    centroid_error, area_error = _errors(camera, p_big, detect_target(image))
    assert centroid_error <= CENTROID_TOL
    assert abs(area_error) <= AREA_TOL


def test_png_round_trip(tmp_path) -> None:
    camera = _camera(distortion=DISTORTION)
    p = _place(camera, (410.6, 150.2), 35.0)
    rng = np.random.default_rng(3)
    image = render_target_image(camera, p, noise_sigma=200.0, blur_sigma=1.0, rng=rng)
    data = encode_png(image)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    path = tmp_path / "g01.png"
    path.write_bytes(data)
    read = read_target_image(path)
    assert read.dtype == np.uint16
    np.testing.assert_array_equal(read, image)
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(decoded, image)
    assert measure_target(read, camera, source=path) == measure_target(image, camera)


def test_colour_image_is_read_as_gray(tmp_path) -> None:
    gray = np.zeros((40, 50), dtype=np.uint8)
    gray[10:20, 15:30] = 200
    ok, buffer = cv2.imencode(".png", cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR))
    assert ok
    path = tmp_path / "colour.png"
    path.write_bytes(buffer.tobytes())
    np.testing.assert_array_equal(read_target_image(path), gray)


@pytest.mark.parametrize("noise", [0.0, 200.0])
def test_blank_image_names_the_file(tmp_path, noise: float) -> None:
    rng = np.random.default_rng(0)
    blank = np.clip(rng.normal(BACKGROUND_LEVEL, noise, (480, 640)), 0, None).astype(np.uint16)
    path = tmp_path / "blank_g07.png"
    path.write_bytes(encode_png(blank))
    with pytest.raises(ImageError, match=r"blank_g07\.png") as info:
        detect_target(read_target_image(path), source=path)
    assert "no target" in str(info.value)


def test_unreadable_or_missing_file_names_the_file(tmp_path) -> None:
    garbage = tmp_path / "broken_g03.png"
    garbage.write_bytes(b"not an image at all")
    with pytest.raises(ImageError, match=r"broken_g03\.png"):
        read_target_image(garbage)
    with pytest.raises(ImageError, match=r"missing_g04\.png"):
        read_target_image(tmp_path / "missing_g04.png")


@pytest.mark.parametrize("pixel", [(5.0, 240.0), (320.0, 470.0), (-8.0, -3.0)])
def test_target_crossing_the_border_is_rejected(pixel: tuple) -> None:
    camera = _camera()
    image = render_target_image(camera, _place(camera, pixel, 30.0))
    assert image.max() == TARGET_LEVEL  # rendered, truncated
    with pytest.raises(ImageError, match=r"g09\.png.*border"):
        detect_target(image, source="images/g09.png")


@pytest.mark.parametrize("z", [-0.5, 0.0])
def test_target_behind_the_camera_is_an_error(z: float) -> None:
    with pytest.raises(CheiralityError):
        render_target_image(_camera(), (0.0, 0.0, z))


def test_target_outside_the_image_is_an_error() -> None:
    with pytest.raises(ImageError, match="outside the image"):
        render_target_image(_camera(), (5.0, 0.0, 1.0))


def test_bad_arrays_are_rejected() -> None:
    with pytest.raises(ImageError, match="grayscale"):
        detect_target(np.zeros((10, 10, 3), dtype=np.uint16), source="rgb.png")
    with pytest.raises(ImageError, match="PNG"):
        encode_png(np.zeros((10, 10), dtype=np.float32))
