"""Camera images of the tool-tip target: render (simulator), detect and measure.

The target is a bright disc of radius :func:`target_radius` [m] on the tool tip, kept
parallel to the image plane (paper assumption A2), so an ideal pinhole camera sees it
as an ellipse of area ``pi fx fy r^2 / z^2`` [px^2] centred on the projection of its
centre; depth then follows from the area (paper eq. 17,
``z = depth_ref * sqrt(area_ref / area)``).

Conventions: the camera frame is OpenCV's optical frame (x right, y down, z forward,
metres). Pixels are ``(u, v)`` with the origin at the *centre* of the top-left pixel,
so an image is indexed ``image[v, u]`` and pixel ``(j, i)`` covers
``[j - 0.5, j + 0.5] x [i - 0.5, i + 0.5]``. Grey levels are counts (uint16 images).
``distortion`` is OpenCV's ``(k1, k2, p1, p2, k3)``; "normalised" coordinates are
the undistorted ``(X / Z, Y / Z)``.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import ArrayLike

from fusion.errors import CheiralityError, FileRefused, ImageError
from fusion.files import check_size, file_policy
from fusion.format.records import CameraSpec
from fusion.native import captured_stderr

if TYPE_CHECKING:
    from fusion.sensors.camera import Camera

TARGET_LEVEL = 40000.0
"""Grey level of the rendered target [counts]."""
BACKGROUND_LEVEL = 2000.0
"""Grey level of the rendered background [counts]."""

# Iterate undistortion to convergence (OpenCV's default is a fixed 5 iterations);
# OpenCV measures EPS as the reprojection error in pixels.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
_RING_POINTS = 180  # samples of the disc's rim used for its bounding box
_BOX_PAD_PX = 2  # pixels added around the rim's bounding box
_EDGE_BAND = 1.5  # half-width of the supersampled band, in local pixel spacings
_ROI_PAD_PX = 4  # blob mask dilation [px] (keeps blur tails and edge pixels)
_INTERIOR_ERODE_PX = 3  # blob mask erosion [px] for the plateau estimate
_MIN_BLOB_PIXELS = 4  # smaller components above threshold are ignored
_MIN_INTERIOR_PIXELS = 5
_MIN_CONTRAST_SIGMAS = 8.0  # peak over background, in robust noise sigmas
_JACOBIAN_STEP = 1e-5  # normalised step for the distortion Jacobian


@dataclass(frozen=True)
class TargetDetection:
    """The target found in an image.

    ``pixel``: sub-pixel centroid ``(u, v)`` [px] (intensity-weighted, in the image as
    given, i.e. distorted). ``area``: projected area [px^2]. ``peak``: the target's
    plateau level above the background [counts]. ``background`` [counts].
    """

    pixel: tuple[float, float]
    area: float
    peak: float
    background: float


# --------------------------------------------------------------------------- camera


def _spec(camera: CameraSpec | Camera) -> CameraSpec:
    """A :class:`CameraSpec` from either camera record (sensor models pass ``Camera``)."""
    return camera if isinstance(camera, CameraSpec) else camera.to_spec()


def target_radius(camera: CameraSpec | Camera) -> float:
    """Radius [m] of the disc that shows ``area_ref`` [px^2] at ``depth_ref`` [m]."""
    camera = _spec(camera)
    return camera.depth_ref * math.sqrt(camera.area_ref / (math.pi * camera.fx * camera.fy))


def _camera_matrix(camera: CameraSpec) -> np.ndarray:
    return np.array(
        [[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy], [0.0, 0.0, 1.0]],
        dtype=np.float64,
    )


def _distortion(camera: CameraSpec) -> np.ndarray:
    return np.asarray(camera.distortion, dtype=np.float64)


def _has_distortion(camera: CameraSpec) -> bool:
    return bool(np.any(_distortion(camera) != 0.0))


def _normalise(camera: CameraSpec, uv: np.ndarray) -> np.ndarray:
    """Distorted pixels ``(N, 2)`` [px] -> undistorted normalised coordinates ``(N, 2)``."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if not _has_distortion(camera):
        return (uv - (camera.cx, camera.cy)) / (camera.fx, camera.fy)
    xy = cv2.undistortPoints(
        uv.reshape(-1, 1, 2),
        _camera_matrix(camera),
        _distortion(camera),
        criteria=_UNDISTORT_CRITERIA,
    )
    return xy.reshape(-1, 2)


def _project(camera: CameraSpec, xy: np.ndarray) -> np.ndarray:
    """Normalised coordinates ``(N, 2)`` -> distorted pixels ``(N, 2)`` [px]."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    points = np.column_stack([xy, np.ones(len(xy))])
    zero = np.zeros(3)
    uv, _ = cv2.projectPoints(points, zero, zero, _camera_matrix(camera), _distortion(camera))
    return uv.reshape(-1, 2)


def distortion_area_scale(camera: CameraSpec | Camera, pixel: tuple[float, float]) -> float:
    """Local area scale ``det(d distorted_pixel / d ideal_pixel)`` at a distorted pixel.

    A small patch of ideal (undistorted) area ``A`` [px^2] around the point shows
    ``A * scale`` [px^2] in the distorted image. 1 without distortion.
    """
    camera = _spec(camera)
    xy = _normalise(camera, np.array([pixel], dtype=np.float64))[0]
    h = _JACOBIAN_STEP
    steps = np.array([[h, 0.0], [-h, 0.0], [0.0, h], [0.0, -h]])
    uv = _project(camera, xy + steps)
    jacobian = np.column_stack([uv[0] - uv[1], uv[2] - uv[3]]) / (2.0 * h)
    return float(np.linalg.det(jacobian)) / (camera.fx * camera.fy)


# --------------------------------------------------------------------------- render


def render_target_image(
    camera: CameraSpec | Camera,
    p_camera_target: ArrayLike,
    *,
    noise_sigma: float = 0.0,
    blur_sigma: float = 0.0,
    rng: np.random.Generator | None = None,
    supersample: int = 8,
    level: float = TARGET_LEVEL,
    background: float = BACKGROUND_LEVEL,
) -> np.ndarray:
    """A uint16 image (height x width) of the target disc centred at ``p_camera_target``.

    ``p_camera_target`` [m] is in the camera optical frame. Each pixel's coverage by
    the disc is computed by ``supersample`` x ``supersample`` point sampling; lens
    distortion is exact (every sample is undistorted and tested against the disc in
    the normalised plane). Then optional Gaussian blur (``blur_sigma`` [px]) and
    Gaussian noise (``noise_sigma`` [counts], drawn from ``rng``). A target partly
    outside the image is rendered truncated. The distortion model must be invertible
    over the target (true of any real lens within its field). Raises
    :class:`CheiralityError` if the target is behind the camera, :class:`ImageError`
    if it misses the image.
    """
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    camera = _spec(camera)
    centre, radius = _disc_in_normalised_plane(camera, p_camera_target)
    rows, cols = _pixel_box(camera, centre, radius)
    coverage = _coverage(camera, centre, radius, rows, cols, supersample)
    width, height = camera.image_size
    if not np.any(coverage > 0.0):
        raise ImageError(
            "target is outside the image",
            value=tuple(float(c) for c in np.ravel(p_camera_target)),
            expected=f"a target seen inside the {width}x{height} image",
        )
    image = np.full((height, width), float(background), dtype=np.float64)
    image[rows, cols] += (float(level) - float(background)) * coverage
    return _finish(image, noise_sigma, blur_sigma, rng)


def _disc_in_normalised_plane(
    camera: CameraSpec, p_camera_target: ArrayLike
) -> tuple[np.ndarray, float]:
    """The disc in the normalised plane: centre ``(X/Z, Y/Z)`` and radius ``r/Z``."""
    p = np.asarray(p_camera_target, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"p_camera_target must be a finite 3-vector [m], got {p_camera_target!r}")
    if p[2] <= 0.0:
        raise CheiralityError(
            "target is behind the camera",
            value=tuple(float(c) for c in p),
            expected="depth z > 0 in the camera frame",
        )
    return p[:2] / p[2], target_radius(camera) / p[2]


def _pixel_box(camera: CameraSpec, centre: np.ndarray, radius: float) -> tuple[slice, slice]:
    """Row and column slices of the pixels the disc may touch, clipped to the image."""
    theta = np.linspace(0.0, 2.0 * np.pi, _RING_POINTS, endpoint=False)
    rim = _project(camera, centre + radius * np.column_stack([np.cos(theta), np.sin(theta)]))
    width, height = camera.image_size
    lo = np.floor(rim.min(axis=0) + 0.5) - _BOX_PAD_PX
    hi = np.floor(rim.max(axis=0) + 0.5) + _BOX_PAD_PX
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ImageError("target does not project into the image", value=centre.tolist())
    u0, v0 = (int(max(c, 0)) for c in lo)
    u1, v1 = int(min(hi[0], width - 1)), int(min(hi[1], height - 1))
    if u0 > u1 or v0 > v1:
        raise ImageError(
            "target is outside the image",
            value=[float(c) for c in rim.mean(axis=0)],
            expected=f"a target seen inside the {width}x{height} image",
        )
    return slice(v0, v1 + 1), slice(u0, u1 + 1)


def _coverage(
    camera: CameraSpec,
    centre: np.ndarray,
    radius: float,
    rows: slice,
    cols: slice,
    supersample: int,
) -> np.ndarray:
    """Fraction [0, 1] of each pixel in the box covered by the disc.

    Pixels whose centre lies farther than ``_EDGE_BAND`` local pixel spacings from the
    rim (in the normalised plane) are wholly in or out; only the band is supersampled.
    """
    vv, uu = np.mgrid[rows, cols].astype(np.float64)
    xy = _normalise(camera, np.column_stack([uu.ravel(), vv.ravel()])).reshape(*uu.shape, 2)
    distance = np.hypot(xy[..., 0] - centre[0], xy[..., 1] - centre[1]) - radius
    coverage = (distance < 0.0).astype(np.float64)
    edge = np.abs(distance) <= _EDGE_BAND * _grid_spacing(camera, xy)
    coverage[edge] = _subsample(camera, uu[edge], vv[edge], centre, radius, supersample)
    return coverage


def _grid_spacing(camera: CameraSpec, xy: np.ndarray) -> float:
    """Largest distance between neighbouring pixel centres in the normalised plane."""
    steps = [np.hypot(*np.moveaxis(np.diff(xy, axis=a), -1, 0)) for a in (0, 1)]
    steps = [s.max() for s in steps if s.size]
    return max(steps) if steps else 2.0 / min(camera.fx, camera.fy)


def _subsample(
    camera: CameraSpec,
    u: np.ndarray,
    v: np.ndarray,
    centre: np.ndarray,
    radius: float,
    supersample: int,
) -> np.ndarray:
    """Coverage of pixels centred at ``(u, v)`` [px] by ``n x n`` point sampling."""
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    du, dv = (o.ravel() for o in np.meshgrid(offsets, offsets))
    su = u[:, None] + du[None, :]
    sv = v[:, None] + dv[None, :]
    xy = _normalise(camera, np.column_stack([su.ravel(), sv.ravel()]))
    inside = np.sum((xy - centre) ** 2, axis=1) <= radius**2
    return inside.reshape(len(u), -1).mean(axis=1)


def _finish(
    image: np.ndarray,
    noise_sigma: float,
    blur_sigma: float,
    rng: np.random.Generator | None,
) -> np.ndarray:
    """Blur, add noise, round and clip to uint16."""
    if blur_sigma > 0.0:
        image = cv2.GaussianBlur(image, (0, 0), sigmaX=blur_sigma, sigmaY=blur_sigma)
    if noise_sigma > 0.0:
        rng = np.random.default_rng() if rng is None else rng
        image = image + rng.normal(0.0, noise_sigma, image.shape)
    return np.clip(np.rint(image), 0, np.iinfo(np.uint16).max).astype(np.uint16)


# --------------------------------------------------------------------------- detect


@dataclass(frozen=True)
class _Blob:
    """The chosen blob: background-subtracted weights [counts] on a padded ROI."""

    weights: np.ndarray
    rows: slice
    cols: slice
    peak: float
    background: float


def detect_target(image: np.ndarray, *, source: str | Path | None = None) -> TargetDetection:
    """Find the brightest blob: sub-pixel centroid [px] and projected area [px^2].

    Background = median of the image away from bright blobs; the blob is the
    connected component above half the peak contrast with the largest integrated
    intensity. Centroid = intensity-weighted centroid of the background-subtracted
    blob (mask dilated by a few px to keep edge pixels and blur tails); area =
    integrated intensity / plateau level (median of the blob's interior). No
    distortion correction: see :func:`measure_target`. ``source`` (the image file)
    is named in errors. Raises :class:`ImageError` when there is no blob or it comes
    within a few px of the image border (a truncated target biases the centroid).
    """
    blob = _find_blob(image, source)
    moments = cv2.moments(blob.weights)
    pixel = (
        moments["m10"] / moments["m00"] + blob.cols.start,
        moments["m01"] / moments["m00"] + blob.rows.start,
    )
    return TargetDetection(pixel, moments["m00"] / blob.peak, blob.peak, blob.background)


def _find_blob(image: np.ndarray, source: str | Path | None) -> _Blob:
    """The brightest blob, background-subtracted, with its plateau level."""
    img = _as_gray(image, source)
    labels, label, box = _brightest_component(img, source)
    background = _background(img, labels)
    rows, cols = _roi(img, box, source)
    roi, roi_labels = img[rows, cols], labels[rows, cols]
    mask = (roi_labels == label).astype(np.uint8)
    peak = _plateau(roi, mask) - background
    weights = _weights(roi, roi_labels, mask, background)
    if peak <= 0.0 or weights.sum() <= 0.0:
        raise ImageError("target blob has no contrast above the background", file=source)
    return _Blob(weights, rows, cols, peak, background)


def _as_gray(image: np.ndarray, source: str | Path | None) -> np.ndarray:
    """The image as a float64 2-D array; ImageError if it is not a finite gray image."""
    array = np.asarray(image)
    if array.ndim != 2 or array.size == 0 or not np.issubdtype(array.dtype, np.number):
        raise ImageError(
            "not a grayscale image",
            file=source,
            value=(array.shape, str(array.dtype)),
            expected="a non-empty 2-D numeric array",
        )
    img = array.astype(np.float64)
    if not np.all(np.isfinite(img)):
        raise ImageError("image holds non-finite values", file=source, show_value=False)
    return img


def _brightest_component(
    img: np.ndarray, source: str | Path | None
) -> tuple[np.ndarray, int, tuple[int, int, int, int]]:
    """Labels of the pixels above half the peak contrast, the chosen label, its box."""
    median = float(np.median(img))
    noise = 1.4826 * float(np.median(np.abs(img - median)))
    contrast = float(img.max()) - median
    if contrast <= 0.0 or contrast <= _MIN_CONTRAST_SIGMAS * noise:
        raise ImageError(
            "no target: no blob brighter than the background",
            file=source,
            value=f"peak {contrast:.1f} counts over a background noise of {noise:.1f}",
            expected=f"a bright target, over {_MIN_CONTRAST_SIGMAS:g} noise sigmas",
        )
    mask = (img > median + 0.5 * contrast).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    score = np.bincount(labels.ravel(), weights=(img - median).ravel(), minlength=n)
    score[stats[:, cv2.CC_STAT_AREA] < _MIN_BLOB_PIXELS] = -np.inf
    score[0] = -np.inf
    label = int(np.argmax(score))
    if not np.isfinite(score[label]):
        raise ImageError(
            "no target: only specks brighter than the background",
            file=source,
            value=f"largest bright component of {int(stats[1:, cv2.CC_STAT_AREA].max())} px",
            expected=f"a blob of at least {_MIN_BLOB_PIXELS} px",
        )
    x, y, w, h = (int(c) for c in stats[label, :4])
    return labels, label, (x, y, w, h)


def _background(img: np.ndarray, labels: np.ndarray) -> float:
    """Median of the pixels farther than the ROI padding from any bright component."""
    size = 2 * _ROI_PAD_PX + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (size, size))
    near = cv2.dilate((labels > 0).astype(np.uint8), kernel)
    far = img[near == 0]
    return float(np.median(far if far.size else img))


def _roi(
    img: np.ndarray, box: tuple[int, int, int, int], source: str | Path | None
) -> tuple[slice, slice]:
    """The blob's box padded by ``_ROI_PAD_PX``; ImageError if it leaves the image."""
    x, y, w, h = box
    p = _ROI_PAD_PX
    height, width = img.shape
    if x - p < 0 or y - p < 0 or x + w + p > width or y + h + p > height:
        raise ImageError(
            "target touches the image border (a truncated target biases the centroid)",
            file=source,
            value=f"blob at u {x}..{x + w - 1}, v {y}..{y + h - 1} px in a {width}x{height} image",
            expected=f"the blob at least {p} px inside the border",
        )
    return slice(y - p, y + h + p), slice(x - p, x + w + p)


def _weights(
    roi: np.ndarray, roi_labels: np.ndarray, blob: np.ndarray, background: float
) -> np.ndarray:
    """Background-subtracted intensities in the dilated blob mask, minus other blobs."""
    size = 2 * _ROI_PAD_PX + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
    keep = cv2.dilate(blob, kernel).astype(bool) & ~((roi_labels > 0) & (blob == 0))
    return np.where(keep, roi - background, 0.0)


def _plateau(roi: np.ndarray, blob: np.ndarray) -> float:
    """The target's plateau level [counts]: median of the eroded blob (or its maximum)."""
    size = 2 * _INTERIOR_ERODE_PX + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
    interior = roi[cv2.erode(blob, kernel).astype(bool)]
    if interior.size >= _MIN_INTERIOR_PIXELS:
        return float(np.median(interior))
    return float(roi[blob.astype(bool)].max())


def measure_target(
    image: np.ndarray, camera: CameraSpec | Camera, *, source: str | Path | None = None
) -> TargetDetection:
    """:func:`detect_target`, corrected for lens distortion.

    The blob is mapped back to ideal (undistorted pinhole) pixels: each pixel's
    weight is multiplied by the local area scale ``det(d ideal / d distorted)`` and
    placed at its undistorted position. ``area`` [px^2] is then the ideal area (so it
    obeys paper eq. 17); ``pixel`` [px] is the ideal centroid (= the ideal projection
    of the disc's centre, by A2) distorted again, i.e. the distorted projection of the
    target's centre, free of the bias of a centroid taken in the distorted image.
    Without distortion it equals :func:`detect_target`.
    """
    camera = _spec(camera)
    if not _has_distortion(camera):
        return detect_target(image, source=source)
    blob = _find_blob(image, source)
    ideal, scale = _ideal_pixel_grid(camera, blob.rows, blob.cols)
    weights = blob.weights * scale
    total = float(weights.sum())
    centre = np.tensordot(weights, ideal, axes=([0, 1], [0, 1])) / total
    xy = (centre - (camera.cx, camera.cy)) / (camera.fx, camera.fy)
    u, v = _project(camera, xy)[0]
    return TargetDetection((float(u), float(v)), total / blob.peak, blob.peak, blob.background)


def _ideal_pixel_grid(
    camera: CameraSpec, rows: slice, cols: slice
) -> tuple[np.ndarray, np.ndarray]:
    """Ideal pixel position ``(h, w, 2)`` [px] of each distorted pixel, and the local
    area scale ``det(d ideal / d distorted)`` ``(h, w)`` (central differences)."""
    vv, uu = np.mgrid[rows, cols].astype(np.float64)
    xy = _normalise(camera, np.column_stack([uu.ravel(), vv.ravel()])).reshape(*uu.shape, 2)
    ideal = xy * (camera.fx, camera.fy) + (camera.cx, camera.cy)
    d_dv, d_du = np.gradient(ideal, axis=(0, 1))
    scale = d_du[..., 0] * d_dv[..., 1] - d_du[..., 1] * d_dv[..., 0]
    return ideal, scale


# --------------------------------------------------------------------------- files


def read_target_image(path: str | Path) -> np.ndarray:
    """Read an image file as is (8 or 16 bit), colour converted to gray.

    Raises :class:`ImageError` naming the file when it cannot be read or decoded.
    """
    path = Path(path)
    if path.exists():  # a missing one is "cannot read", below
        check_size(path, "image")
    try:
        content = path.read_bytes()
    except OSError as exc:
        raise ImageError(
            f"cannot read image file ({exc.strerror or exc})", file=path, show_value=False
        ) from exc
    _check_dimensions(content, path)
    data = np.frombuffer(content, dtype=np.uint8)
    with captured_stderr() as noise:
        image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise ImageError(
            f"cannot decode image file{noise.said()}",
            file=path,
            show_value=False,
            expected="a PNG or TIFF",
        )
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        return cv2.cvtColor(image, code)
    return image


def image_dimensions(content: bytes) -> tuple[int, int] | None:
    """Width and height [px] from a PNG's or TIFF's header (None for other content), read
    before decoding: a small file can claim a huge image."""
    if content[:8] == b"\x89PNG\r\n\x1a\n" and len(content) >= 24:
        return struct.unpack(">II", content[16:24])
    if content[:4] in (b"II*\x00", b"MM\x00*"):
        return _tiff_dimensions(content)
    return None


def _tiff_dimensions(content: bytes) -> tuple[int, int] | None:
    """ImageWidth (tag 256) and ImageLength (257) of a TIFF's first directory."""
    order = "<" if content[:2] == b"II" else ">"
    try:
        (offset,) = struct.unpack_from(order + "I", content, 4)
        (count,) = struct.unpack_from(order + "H", content, offset)
        found = {}
        for i in range(count):
            tag, kind, _, value = struct.unpack_from(order + "HHI4s", content, offset + 2 + 12 * i)
            if tag in (256, 257):
                short = kind == 3  # SHORT, else LONG
                (found[tag],) = struct.unpack_from(order + ("H" if short else "I"), value)
    except struct.error:
        return None
    return (found[256], found[257]) if len(found) == 2 else None


def _check_dimensions(content: bytes, path: Path) -> None:
    size = image_dimensions(content)
    limit = file_policy().limits["pixels"]
    if size is not None and size[0] * size[1] > limit:
        raise FileRefused(
            f"image too large ({size[0]} x {size[1]} px)",
            file=path,
            show_value=False,
            expected=f"at most {limit / 1e6:g} megapixels (raise it with --size-limit "
            "pixels=MEGAPIXELS)",
        )


def encode_png(image: np.ndarray) -> bytes:
    """The image as PNG file content (lossless; 2-D uint8 or uint16)."""
    array = np.asarray(image)
    if array.ndim != 2 or array.dtype not in (np.uint8, np.uint16):
        raise ImageError(
            "cannot encode as PNG",
            value=(array.shape, str(array.dtype)),
            expected="a 2-D uint8 or uint16 image",
        )
    ok, buffer = cv2.imencode(".png", array)
    if not ok:
        raise ImageError("PNG encoding failed", value=array.shape)
    return buffer.tobytes()
