"""Calibration sets and results: reading, validation, writing (fusion.format, fusion.files).

The reference set below is written by hand from shared/docs/calibration-set-format.md,
not produced by our writer, so the reader is checked against the document itself.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import jsonschema
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fusion.files as files
import fusion.format as fio
import fusion.robot
from fusion.cli import main
from fusion.data import models_dir
from fusion.errors import (
    CheiralityError,
    FileRefused,
    FusionError,
    JointReadingError,
    ModelError,
    OutputError,
    SetFormatError,
)
from fusion.format.records import (
    CalibrationResult,
    CalibrationSet,
    CameraReading,
    CameraSpec,
    EncoderReading,
    EncoderSpec,
    GridPoint,
    HistoryEntry,
    LaserReading,
    LaserSpec,
    PointTrackerSpec,
    PoseRecord,
    PoseTrackerSpec,
    RobotSpec,
    SensorResiduals,
)
from fusion.format.sensor_types import NOISE_QUANTITIES
from fusion.geometry import quaternion_wxyz_from_rot, rot_from_quaternion_wxyz, rot_from_rpy_zyx
from fusion.sensors import build_models, check_joints, load_robot

JOINTS = ("waist", "shoulder", "elbow", "wrist_roll", "wrist_pitch", "tool_roll")

HAND_WRITTEN_SET = """
{
  "format": "calibration-set",
  "version": 1,
  "name": "hand-written",
  "description": "written by hand from the format document",
  "robot": {
    "urdf": "zebra_zero.urdf",
    "tip_frame": "tool_tip",
    "joint_names": ["waist", "shoulder", "elbow", "wrist_roll", "wrist_pitch", "tool_roll"]
  },
  "grid": [
    {"id": "g00", "position": [0.30, -0.10, 0.05]},
    {"id": "g01", "position": [0.3, 0.0, 0.05], "orientation_wxyz": [0, 1, 0, 0], "sigma": 0.0001},
    {"id": "g02", "position": [0.35, 0.10, 0.04], "rpy_zyx": [0.5, -0.25, 3.0]}
  ],
  "sensors": {
    "encoders": {"type": "encoders", "sigma": [0.0005, 0.0005, 0.0005, 0.001, 0.001, 0.002]},
    "camera": {
      "type": "camera",
      "T_actual_camera": {"position": [0, 0, 0.9], "rpy_zyx": [1.5708, 0, 3.1416]},
      "intrinsics": {"fx": 800, "fy": 810.5, "cx": 320, "cy": 240.25},
      "distortion": [0.01, -0.002, 0.0001, 0.0002, 0.0003],
      "image_size": [640, 480],
      "target": {"area_ref": 1200.0, "depth_ref": 0.85},
      "sigma_pixel": 0.5,
      "sigma_area": 4.0
    },
    "laser": {
      "type": "laser",
      "T_planned_laser": {"position": [1.5, 0, 0.2], "orientation_wxyz": [0, 0, 0, 1.0000004]},
      "sigma": 0.00005
    }
  },
  "measurements": [
    {"sensor": "encoders", "point": "g00", "joints": [0.1, 0.4, 0.9, 0.0, 0.5, 0.0]},
    {"sensor": "camera", "point": "g00", "pixel": [301.2, 255.7], "area": 1187.0},
    {"sensor": "camera", "point": "g01", "image": "images/g01.png"},
    {"sensor": "laser", "reflector": [0.05, 0.05, 0.02], "position": [-1.43, -0.11, -0.17]}
  ],
  "truth": {
    "T_planned_actual": {"position": [-0.0118, -0.0577, 0.0026], "rpy_zyx": [0.38, 0.02, -0.01]}
  }
}
"""


def R_zyx(phi: float, theta: float, psi: float) -> np.ndarray:
    """Rz(phi) Ry(theta) Rx(psi), written out independently of fusion.geometry."""
    c, s = np.cos, np.sin
    Rz = np.array([[c(phi), -s(phi), 0], [s(phi), c(phi), 0], [0, 0, 1]])
    Ry = np.array([[c(theta), 0, s(theta)], [0, 1, 0], [-s(theta), 0, c(theta)]])
    Rx = np.array([[1, 0, 0], [0, c(psi), -s(psi)], [0, s(psi), c(psi)]])
    return Rz @ Ry @ Rx


def R_of(q_wxyz) -> np.ndarray:
    return rot_from_quaternion_wxyz(q_wxyz).matrix()


def write_png(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    image = np.zeros((6, 8), np.uint8)
    image[2:4, 3:5] = 255
    assert cv2.imwrite(str(path), image)


@pytest.fixture
def set_dir(tmp_path: Path) -> Path:
    """A folder with the hand-written set (set.json) and its image."""
    folder = tmp_path / "site"
    write_png(folder / "images" / "g01.png")
    (folder / "set.json").write_text(HAND_WRITTEN_SET, encoding="utf-8")
    return folder


@pytest.fixture
def set_path(set_dir: Path) -> Path:
    return set_dir / "set.json"


# -- 1. the hand-written set, every value ------------------------------------------


def test_hand_written_set_reads_every_value(set_path):
    cs = fio.read_calibration_set(set_path)

    assert cs.source == set_path and cs.base_dir == set_path.parent
    assert cs.name == "hand-written"
    assert cs.description == "written by hand from the format document"
    assert cs.robot == RobotSpec("zebra_zero.urdf", "tool_tip", JOINTS)
    assert cs.urdf_path() == models_dir() / "zebra_zero.urdf"

    g00, g01, g02 = cs.grid
    assert g00 == GridPoint("g00", (0.30, -0.10, 0.05), None, 0.0)
    assert g01 == GridPoint("g01", (0.30, 0.0, 0.05), (0.0, 1.0, 0.0, 0.0), 0.0001)
    # Parsed from the file's decimal text: the same doubles on every CPU, so exact.
    assert g02.id == "g02" and g02.position == (0.35, 0.10, 0.04) and g02.sigma == 0.0
    np.testing.assert_allclose(R_of(g02.orientation_wxyz), R_zyx(0.5, -0.25, 3.0), atol=1e-14)
    assert all(isinstance(c, float) for c in g00.position)

    assert list(cs.sensors) == ["encoders", "camera", "laser"]
    encoders = cs.sensors["encoders"]
    assert encoders == EncoderSpec((0.0005, 0.0005, 0.0005, 0.001, 0.001, 0.002))
    assert encoders.sigmas(6)[5] == 0.002

    camera = cs.sensors["camera"]
    assert isinstance(camera, CameraSpec) and camera.type == "camera"
    assert camera.T_actual_camera.position == (0.0, 0.0, 0.9)
    R_cam = R_of(camera.T_actual_camera.orientation_wxyz)
    np.testing.assert_allclose(R_cam, R_zyx(1.5708, 0.0, 3.1416), atol=1e-14)
    assert (camera.fx, camera.fy, camera.cx, camera.cy) == (800.0, 810.5, 320.0, 240.25)
    assert isinstance(camera.fx, float)
    assert camera.distortion == (0.01, -0.002, 0.0001, 0.0002, 0.0003)
    assert camera.image_size == (640, 480) and all(type(n) is int for n in camera.image_size)
    assert (camera.area_ref, camera.depth_ref) == (1200.0, 0.85)
    assert (camera.sigma_pixel, camera.sigma_area) == (0.5, 4.0)

    laser = cs.sensors["laser"]
    # norm 1.0000004 is within 1e-6: normalised, not refused
    assert laser == LaserSpec(PoseRecord((1.5, 0.0, 0.2), (0.0, 0.0, 0.0, 1.0)), 0.00005)

    assert cs.measurements == (
        EncoderReading("encoders", "g00", (0.1, 0.4, 0.9, 0.0, 0.5, 0.0)),
        CameraReading("camera", "g00", pixel=(301.2, 255.7), area=1187.0),
        CameraReading("camera", "g01", image="images/g01.png"),
        LaserReading("laser", (0.05, 0.05, 0.02), (-1.43, -0.11, -0.17)),
    )
    assert cs.image_path(cs.measurements[2]) == set_path.parent / "images" / "g01.png"

    assert cs.truth.position == (-0.0118, -0.0577, 0.0026)
    np.testing.assert_allclose(
        R_of(cs.truth.orientation_wxyz), R_zyx(0.38, 0.02, -0.01), atol=1e-14
    )
    for q in (g02.orientation_wxyz, camera.T_actual_camera.orientation_wxyz):
        assert abs(math.hypot(*q) - 1.0) <= 1e-15


def test_rpy_zyx_means_rz_ry_rx_not_another_order(set_dir):
    doc = json.loads(HAND_WRITTEN_SET)
    doc["truth"]["T_planned_actual"]["rpy_zyx"] = [0.3, 0.2, 0.1]
    q = fio.calibration_set_from_dict(doc, base_dir=set_dir).truth.orientation_wxyz
    np.testing.assert_allclose(R_of(q), R_zyx(0.3, 0.2, 0.1), atol=1e-15)
    x_first = R_zyx(0, 0, 0.1) @ R_zyx(0, 0.2, 0) @ R_zyx(0.3, 0, 0)  # Rx Ry Rz
    assert np.abs(R_of(q) - x_first).max() > 1e-2


def test_optional_fields_take_their_defaults(set_dir):
    doc = json.loads(HAND_WRITTEN_SET)
    del doc["description"], doc["truth"], doc["sensors"]["camera"]["distortion"]
    doc["sensors"]["encoders"]["sigma"] = 0.0005
    cs = fio.calibration_set_from_dict(doc, base_dir=set_dir)
    assert cs.description == "" and cs.truth is None and cs.source is None
    assert cs.sensors["camera"].distortion == (0.0,) * 5
    assert cs.sensors["encoders"].sigma == 0.0005
    assert cs.sensors["encoders"].sigmas(6) == (0.0005,) * 6


def test_pixel_on_the_image_border_is_inside(set_dir):
    doc = json.loads(HAND_WRITTEN_SET)
    for pixel in ([-0.5, -0.5], [639.5, 479.5]):
        doc["measurements"][1]["pixel"] = pixel
        cs = fio.calibration_set_from_dict(doc, base_dir=set_dir)
        assert cs.measurements[1].pixel == tuple(pixel)


def test_the_published_schema_accepts_the_hand_written_set():
    for name in ("calibration-set", "calibration-result"):
        jsonschema.Draft202012Validator.check_schema(fio.json_schema(name))
    jsonschema.validate(json.loads(HAND_WRITTEN_SET), fio.json_schema("calibration-set"))


def test_json_schema_returns_a_copy():
    fio.json_schema("calibration-set")["required"].clear()
    assert "grid" in fio.json_schema("calibration-set")["required"]


def test_json_paths_are_formatted_like_the_messages_say():
    assert fio.json_path(["measurements", 12, "joints"]) == "measurements[12].joints"
    assert (
        fio.json_path(["sensors", "camera", "intrinsics", "fx"]) == "sensors.camera.intrinsics.fx"
    )
    assert fio.json_path(["sensors", "my camera", "type"]) == 'sensors["my camera"].type'
    assert fio.json_path([]) == ""


# -- 2. bad sets: one mutation each -------------------------------------------------


def put(*path: str | int, value: Any) -> Callable[[dict], None]:
    def mutate(doc: dict) -> None:
        node = doc
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value

    return mutate


def drop(*path: str | int) -> Callable[[dict], None]:
    def mutate(doc: dict) -> None:
        node = doc
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]

    return mutate


def rename(*path: str | int, to: str) -> Callable[[dict], None]:
    def mutate(doc: dict) -> None:
        node = doc
        for key in path[:-1]:
            node = node[key]
        node[to] = node.pop(path[-1])

    return mutate


def replace_doc(value: Any) -> Callable[[dict], Any]:
    return lambda doc: value


def expecting(sensor: str, value: Any, *, version: int = 2) -> Callable[[dict], None]:
    """The set at ``version`` with ``sensors.<sensor>.expected_noise = value``."""

    def mutate(doc: dict) -> None:
        doc["version"] = version
        doc["sensors"][sensor]["expected_noise"] = value

    return mutate


class Bad(NamedTuple):
    """One bad set: a mutation of the hand-written set and the error it must raise."""

    id: str
    mutate: Callable[[dict], Any]
    path: str | None  # the JSON path in the message (None: the file as a whole)
    value: str | None  # text of the offending value in the message (None: nothing to show)
    error: type[FusionError] = SetFormatError


CAM = ("sensors", "camera")
LASER = ("sensors", "laser")
ENC = ("sensors", "encoders")
PIX = ("measurements", 1)  # the pixel + area camera reading
IMG = ("measurements", 2)  # the image camera reading
BOTH = {"position": [0, 0, 0.9], "rpy_zyx": [0, 0, 0], "orientation_wxyz": [1, 0, 0, 0]}
FIVE_JOINTS = [0.1, 0.4, 0.9, 0.0, 0.5]

BAD_SETS = [
    # header
    Bad("top-level-not-object", replace_doc([1, 2]), None, "[1, 2]"),
    Bad("format", put("format", value="calibration-result"), "format", "'calibration-result'"),
    Bad("format-missing", drop("format"), "format", None),
    Bad("version", put("version", value=3), "version", "3"),
    Bad("version-bool", put("version", value=True), "version", "True"),
    Bad("version-float", put("version", value=1.0), "version", "1.0"),
    # unknown and missing keys
    Bad("unknown-top-key", put("colour", value="red"), "colour", "'colour'"),
    Bad("unknown-grid-key", put("grid", 1, "sigm", value=0.1), "grid[1].sigm", "'sigm'"),
    Bad(
        "unknown-intrinsic",
        put(*CAM, "intrinsics", "fz", value=8),
        "sensors.camera.intrinsics.fz",
        "'fz'",
    ),
    Bad("unknown-truth-key", put("truth", "T_actual", value={}), "truth.T_actual", "'T_actual'"),
    Bad(
        "misspelt-key", rename("grid", 0, "position", to="positon"), "grid[0].positon", "'positon'"
    ),
    Bad("missing-tip-frame", drop("robot", "tip_frame"), "robot.tip_frame", None),
    Bad("missing-fx", drop(*CAM, "intrinsics", "fx"), "sensors.camera.intrinsics.fx", None),
    Bad("missing-measurements", drop("measurements"), "measurements", None),
    Bad(
        "missing-reflector", drop("measurements", 3, "reflector"), "measurements[3].reflector", None
    ),
    Bad("sensor-type-missing", drop(*LASER, "type"), "sensors.laser.type", None),
    # types
    Bad(
        "bool-fx", put(*CAM, "intrinsics", "fx", value=True), "sensors.camera.intrinsics.fx", "True"
    ),
    Bad(
        "bool-joint",
        put("measurements", 0, "joints", 0, value=False),
        "measurements[0].joints[0]",
        "False",
    ),
    Bad(
        "string-number",
        put("grid", 0, "position", 2, value="0.05"),
        "grid[0].position[2]",
        "'0.05'",
    ),
    Bad("name-not-string", put("name", value=5), "name", "5"),
    Bad("measurements-not-list", put("measurements", value={"a": 1}), "measurements", "{'a': 1}"),
    Bad("sensors-not-object", put("sensors", value=[]), "sensors", "[]"),
    Bad(
        "encoder-sigma-string",
        put(*ENC, "sigma", value="0.001"),
        "sensors.encoders.sigma",
        "'0.001'",
    ),
    Bad("empty-joint-names", put("robot", "joint_names", value=[]), "robot.joint_names", "[]"),
    Bad("empty-grid-id", put("grid", 0, "id", value=""), "grid[0].id", "''"),
    # non-finite numbers
    Bad("nan", put("grid", 0, "position", 1, value=math.nan), "grid[0].position[1]", "nan"),
    Bad("infinity", put(*LASER, "sigma", value=math.inf), "sensors.laser.sigma", "inf"),
    Bad(
        "huge-int",
        put("measurements", 0, "joints", 2, value=10**400),
        "measurements[0].joints[2]",
        "1000",
    ),
    # vector lengths
    Bad(
        "position-length",
        put("grid", 0, "position", value=[0.3, -0.1]),
        "grid[0].position",
        "[0.3, -0.1]",
    ),
    Bad(
        "quat-length",
        put("grid", 1, "orientation_wxyz", value=[0, 1, 0]),
        "grid[1].orientation_wxyz",
        "[0, 1, 0]",
    ),
    Bad(
        "rpy-length",
        put(*CAM, "T_actual_camera", "rpy_zyx", value=[1.5, 0]),
        "sensors.camera.T_actual_camera.rpy_zyx",
        "[1.5, 0]",
    ),
    Bad("pixel-length", put(*PIX, "pixel", value=[1, 2, 3]), "measurements[1].pixel", "[1, 2, 3]"),
    Bad(
        "distortion-length",
        put(*CAM, "distortion", value=[0, 0, 0, 0]),
        "sensors.camera.distortion",
        "[0, 0, 0, 0]",
    ),
    Bad(
        "image-size-float",
        put(*CAM, "image_size", value=[640.0, 480]),
        "sensors.camera.image_size[0]",
        "640.0",
    ),
    Bad(
        "image-size-zero",
        put(*CAM, "image_size", value=[640, 0]),
        "sensors.camera.image_size[1]",
        "0",
    ),
    Bad(
        "image-size-length",
        put(*CAM, "image_size", value=[640]),
        "sensors.camera.image_size",
        "[640]",
    ),
    # grid
    Bad("empty-grid", put("grid", value=[]), "grid", "[]"),
    Bad("duplicate-grid-id", put("grid", 1, "id", value="g00"), "grid[1].id", "'g00'"),
    Bad("grid-sigma-negative", put("grid", 1, "sigma", value=-1e-4), "grid[1].sigma", "-0.0001"),
    # orientations
    Bad(
        "non-unit-quat",
        put("grid", 1, "orientation_wxyz", value=[0, 1, 0, 0.01]),
        "grid[1].orientation_wxyz",
        "[0, 1, 0, 0.01]",
    ),
    Bad(
        "zero-quat",
        put(*LASER, "T_planned_laser", "orientation_wxyz", value=[0, 0, 0, 0]),
        "sensors.laser.T_planned_laser.orientation_wxyz",
        "[0, 0, 0, 0]",
    ),
    Bad(
        "both-orientations",
        put(*CAM, "T_actual_camera", value=BOTH),
        "sensors.camera.T_actual_camera",
        "'rpy_zyx'",
    ),
    Bad(
        "no-orientation",
        drop(*LASER, "T_planned_laser", "orientation_wxyz"),
        "sensors.laser.T_planned_laser",
        "['position']",
    ),
    Bad(
        "grid-both-orientations",
        put("grid", 2, "orientation_wxyz", value=[1, 0, 0, 0]),
        "grid[2]",
        "'orientation_wxyz'",
    ),
    # sensors
    Bad("unknown-sensor-type", put(*LASER, "type", value="lidar"), "sensors.laser.type", "'lidar'"),
    Bad("laser-sigma-zero", put(*LASER, "sigma", value=0), "sensors.laser.sigma", "0"),
    Bad(
        "encoder-sigma-negative",
        put(*ENC, "sigma", value=-0.001),
        "sensors.encoders.sigma",
        "-0.001",
    ),
    Bad(
        "encoder-sigma-count",
        put(*ENC, "sigma", value=[0.001] * 5),
        "sensors.encoders.sigma",
        "[0.001, 0.001",
    ),
    Bad(
        "encoder-sigma-item-zero",
        put(*ENC, "sigma", 2, value=0.0),
        "sensors.encoders.sigma[2]",
        "0.0",
    ),
    Bad("fx-zero", put(*CAM, "intrinsics", "fx", value=0), "sensors.camera.intrinsics.fx", "0"),
    Bad(
        "fy-negative",
        put(*CAM, "intrinsics", "fy", value=-810.5),
        "sensors.camera.intrinsics.fy",
        "-810.5",
    ),
    Bad(
        "area-ref-zero",
        put(*CAM, "target", "area_ref", value=0.0),
        "sensors.camera.target.area_ref",
        "0.0",
    ),
    Bad(
        "depth-ref-negative",
        put(*CAM, "target", "depth_ref", value=-0.85),
        "sensors.camera.target.depth_ref",
        "-0.85",
    ),
    Bad(
        "sigma-pixel-zero", put(*CAM, "sigma_pixel", value=0.0), "sensors.camera.sigma_pixel", "0.0"
    ),
    Bad(
        "sigma-area-negative",
        put(*CAM, "sigma_area", value=-4.0),
        "sensors.camera.sigma_area",
        "-4.0",
    ),
    # measurements
    Bad(
        "unknown-sensor",
        put(*PIX, "sensor", value="camera2"),
        "measurements[1].sensor",
        "'camera2'",
    ),
    Bad(
        "joints-on-camera",
        put(*PIX, "joints", value=[0.0] * 6),
        "measurements[1].joints",
        "'joints'",
    ),
    Bad(
        "pixel-on-encoders",
        put("measurements", 0, "pixel", value=[1, 2]),
        "measurements[0].pixel",
        "'pixel'",
    ),
    Bad(
        "unknown-grid-point",
        put("measurements", 0, "point", value="g99"),
        "measurements[0].point",
        "'g99'",
    ),
    Bad(
        "joint-count",
        put("measurements", 0, "joints", value=FIVE_JOINTS),
        "measurements[0].joints",
        str(FIVE_JOINTS),
    ),
    Bad(
        "pixel-and-image", put(*PIX, "image", value="images/g01.png"), "measurements[1]", "'image'"
    ),
    Bad(
        "no-observation",
        put(*PIX, value={"sensor": "camera", "point": "g00"}),
        "measurements[1]",
        "['sensor', 'point']",
    ),
    Bad("pixel-without-area", drop(*PIX, "area"), "measurements[1].area", None),
    Bad("area-zero", put(*PIX, "area", value=0.0), "measurements[1].area", "0.0"),
    Bad(
        "image-missing",
        put(*IMG, "image", value="images/no.png"),
        "measurements[2].image",
        "'images/no.png'",
    ),
    Bad(
        "pixel-right-of-image",
        put(*PIX, "pixel", value=[639.6, 10.0]),
        "measurements[1].pixel",
        "[639.6, 10.0]",
    ),
    Bad(
        "pixel-above-image",
        put(*PIX, "pixel", value=[10.0, -0.51]),
        "measurements[1].pixel",
        "[10.0, -0.51]",
    ),
    # truth and robot
    Bad(
        "behind-camera",
        put("grid", 0, "position", value=[0.3, -0.1, 1.2]),
        "measurements[1].point",
        "'g00'",
        CheiralityError,
    ),
    Bad(
        "urdf-missing",
        put("robot", "urdf", value="nope.urdf"),
        "robot.urdf",
        "nope.urdf",
        ModelError,
    ),
    Bad(
        "tip-frame-unknown",
        put("robot", "tip_frame", value="gripper"),
        "robot.tip_frame",
        "'gripper'",
        ModelError,
    ),
    Bad(
        "joint-name-unknown",
        put("robot", "joint_names", 0, value="hip"),
        "robot.joint_names",
        "'hip'",
        ModelError,
    ),
    # joints within the URDF's limits (the elbow stops at 100 deg = 1.745 rad)
    Bad(
        "joint-beyond-limit",
        put("measurements", 0, "joints", 2, value=1.8),
        "measurements[0].joints[2]",
        "got 1.8;",
        JointReadingError,
    ),
    Bad(
        "joints-in-degrees",
        put("measurements", 0, "joints", value=[10.0, 23.0, 52.0, 0.0, 29.0, 0.0]),
        "measurements[0].joints[0]",
        "got 10.0;",
        JointReadingError,
    ),
    # expected_noise (version 2): the quantities of the sensor's type, v > 0 or [low, high]
    Bad(
        "expected-noise-in-v1",
        expecting("laser", {"sigma": 1e-4}, version=1),
        "sensors.laser.expected_noise",
        None,
    ),
    Bad(
        "expected-noise-key",
        expecting("camera", {"sigma": 0.5}),
        "sensors.camera.expected_noise.sigma",
        "'sigma'",
    ),
    Bad(
        "expected-noise-negative",
        expecting("laser", {"sigma": -1e-4}),
        "sensors.laser.expected_noise.sigma",
        "-0.0001",
    ),
    Bad(
        "expected-noise-zero",
        expecting("laser", {"sigma": 0}),
        "sensors.laser.expected_noise.sigma",
        "got 0;",
    ),
    Bad(
        "expected-noise-low-above-high",
        expecting("encoders", {"sigma": [2e-3, 1e-3]}),
        "sensors.encoders.expected_noise.sigma",
        "[0.002, 0.001]",
    ),
    Bad(
        "expected-noise-zero-low",
        expecting("laser", {"sigma": [0, 1e-4]}),
        "sensors.laser.expected_noise.sigma[0]",
        "got 0;",
    ),
    Bad(
        "expected-noise-three-numbers",
        expecting("laser", {"sigma": [1e-5, 1e-4, 1e-3]}),
        "sensors.laser.expected_noise.sigma",
        "[1e-05, 0.0001, 0.001]",
    ),
    Bad(
        "expected-noise-string",
        expecting("laser", {"sigma": "1e-4"}),
        "sensors.laser.expected_noise.sigma",
        "'1e-4'",
    ),
    Bad("expected-noise-empty", expecting("laser", {}), "sensors.laser.expected_noise", "{}"),
    Bad(
        "expected-noise-not-an-object",
        expecting("laser", 1e-4),
        "sensors.laser.expected_noise",
        "0.0001",
    ),
]


def bad_doc(mutation: Callable[[dict], Any]) -> Any:
    doc = json.loads(HAND_WRITTEN_SET)
    replaced = mutation(doc)
    return doc if replaced is None else replaced


def case_params():
    return [pytest.param(c.mutate, c.error, c.path, c.value, id=c.id) for c in BAD_SETS]


def test_the_bad_sets_are_many_and_distinct():
    assert len(BAD_SETS) >= 20
    assert len({case.id for case in BAD_SETS}) == len(BAD_SETS)


@pytest.mark.parametrize(("mutation", "error", "path", "value"), case_params())
def test_bad_set_is_refused_with_path_and_value(set_dir, mutation, error, path, value):
    doc = bad_doc(mutation)
    with pytest.raises(error) as info:
        cs = fio.calibration_set_from_dict(doc, file=set_dir / "set.json", base_dir=set_dir)
        load_robot(cs)  # the robot's own checks: URDF, tip frame, joint names
    exc = info.value
    assert type(exc) is error
    assert exc.path == path
    assert exc.file == str(set_dir / "set.json")
    message = str(exc)
    assert message.startswith(str(set_dir / "set.json"))
    if path is not None:
        assert f": {path}: " in message
    if value is not None:
        # FusionError cuts values longer than 80 characters (e.g. a URDF's absolute path)
        assert value in message or (len(repr(exc.value)) > 80 and value in repr(exc.value))
    assert exc.expected and exc.expected in message
    assert "\n" not in message


def test_an_expected_noise_needs_version_2_and_the_quantities_of_its_type(set_dir):
    """The messages say what to do: the version, the allowed keys, low <= high."""
    file = set_dir / "set.json"
    cases = [
        (
            expecting("laser", {"sigma": 1e-4}, version=1),
            "an expected noise needs format version 2",
        ),
        (expecting("camera", {"sigma": 0.5}), "one of the keys ['sigma_pixel']"),
        (expecting("laser", {"sigma_position": 1e-4}), "one of the keys ['sigma']"),
        (expecting("encoders", {"sigma": [2e-3, 1e-3]}), "low above high"),
        (expecting("laser", {"sigma": -1e-4}), "[low, high] with 0 < low <= high"),
    ]
    for mutation, fragment in cases:
        with pytest.raises(SetFormatError) as info:
            fio.calibration_set_from_dict(bad_doc(mutation), file=file, base_dir=set_dir)
        assert fragment in str(info.value) and "\n" not in str(info.value)
    version_1 = bad_doc(expecting("laser", {"sigma": 1e-4}, version=1))
    with pytest.raises(SetFormatError, match='"version": 2, or no expected_noise'):
        fio.calibration_set_from_dict(version_1, file=file, base_dir=set_dir)


def test_an_expected_noise_is_read_as_written(set_dir):
    """Keyed "<sensor>.<quantity>", a number as a number, a pair as (low, high); the
    ranges: v / 3 .. 3 v, or the pair itself. The set is then version 2."""
    doc = bad_doc(expecting("laser", {"sigma": 1e-4}))
    doc["sensors"]["encoders"]["expected_noise"] = {"sigma": [1e-4, 1e-3]}
    doc["sensors"]["camera"]["expected_noise"] = {"sigma_pixel": 1}
    cs = fio.calibration_set_from_dict(doc, base_dir=set_dir)
    assert cs.expected_noise == {
        "encoders.sigma": (1e-4, 1e-3),
        "camera.sigma_pixel": 1.0,
        "laser.sigma": 1e-4,
    }
    ranges = cs.expected_ranges()
    assert ranges["encoders.sigma"] == (1e-4, 1e-3)
    assert ranges["camera.sigma_pixel"] == pytest.approx((1 / 3, 3.0), rel=1e-15)
    assert ranges["laser.sigma"] == pytest.approx((1e-4 / 3, 3e-4), rel=1e-15)
    assert cs.version == 2
    assert dataclasses.replace(cs, expected_noise={}).version == 1  # the rest is version 1


def test_the_compiled_check_agrees_on_expected_noise():
    """The fast path accepts a good expected_noise and refuses what jsonschema refuses."""
    from fusion.format.schema import fast_validator, passes, schema_validator

    fast, full = fast_validator("calibration-set"), schema_validator("calibration-set")
    good = bad_doc(expecting("laser", {"sigma": [1e-5, 1e-4]}))
    assert passes(fast, good) and full.is_valid(good)
    refused = 0
    for case in BAD_SETS:
        if case.id.startswith("expected-noise-"):
            doc = bad_doc(case.mutate)
            assert passes(fast, doc) == full.is_valid(doc), case.id
            refused += not full.is_valid(doc)
    assert refused == 8  # all but version 1 and low > high, which the reader refuses


def test_the_schema_gives_each_type_its_noise_quantities():
    schema = fio.json_schema("calibration-set")["$defs"]
    for kind, quantities in NOISE_QUANTITIES.items():
        sensor = schema[f"{kind}_sensor"]["properties"]
        assert sensor["expected_noise"] == {"$ref": f"#/$defs/{kind}_expected_noise"}
        assert tuple(schema[f"{kind}_expected_noise"]["properties"]) == quantities


def test_the_documented_expected_noise_example_reads_as_the_document_says(set_dir):
    """docs/calibration-set-format.md's example: the tracker expected at 1.7e-5..1.5e-4 m,
    the board's position in 0.1..0.5 mm and its rotation in 6.7e-4..6e-3 rad."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "calibration-set-format.md").read_text()
    blocks = [b.split("```")[0] for b in text.split("```json")[1:]]
    (example,) = [b for b in blocks if '"expected_noise"' in b]
    doc = json.loads(HAND_WRITTEN_SET)
    doc["version"] = 2
    doc["sensors"] |= json.loads("{" + example + "}")
    ranges = fio.calibration_set_from_dict(doc, base_dir=set_dir).expected_ranges()
    assert ranges["tracker.sigma"] == pytest.approx((1.7e-5, 1.5e-4), rel=0.02)
    assert ranges["board.sigma_position"] == (1e-4, 5e-4)
    assert ranges["board.sigma_rotation"] == pytest.approx((6.7e-4, 6e-3), rel=0.01)


def test_reading_a_set_builds_no_robot(set_dir, monkeypatch):
    """The format is checked without Pinocchio: a bad URDF is the robot model's error."""

    def refuse(*args, **kwargs):
        raise AssertionError("the reader built a Robot")

    monkeypatch.setattr(fusion.robot.Robot, "__init__", refuse)
    doc = bad_doc(put("robot", "urdf", value="nope.urdf"))
    cs = fio.calibration_set_from_dict(doc, file=set_dir / "set.json", base_dir=set_dir)
    assert cs.robot.urdf == "nope.urdf"


def test_an_unknown_key_error_lists_the_allowed_keys(set_dir):
    with pytest.raises(SetFormatError) as info:
        fio.calibration_set_from_dict(bad_doc(put("grid", 1, "sigm", value=0.1)), base_dir=set_dir)
    for key in ("id", "position", "orientation_wxyz", "rpy_zyx", "sigma"):
        assert repr(key) in info.value.expected


def test_an_unknown_sensor_error_lists_the_known_sensors(set_dir):
    with pytest.raises(SetFormatError) as info:
        fio.calibration_set_from_dict(
            bad_doc(put("measurements", 1, "sensor", value="cam")), base_dir=set_dir
        )
    assert "['encoders', 'camera', 'laser']" in info.value.expected


def test_a_point_behind_the_camera_is_fine_without_truth(set_dir):
    doc = bad_doc(put("grid", 0, "position", value=[0.3, -0.1, 1.2]))
    del doc["truth"]
    assert fio.calibration_set_from_dict(doc, base_dir=set_dir).grid[0].position[2] == 1.2


def test_cheirality_uses_the_inverse_transforms(set_dir):
    """Depth z of p_camera = T_actual_camera^-1 T_planned_actual^-1 p_planned, in numpy."""
    rng = np.random.default_rng(7)
    outcomes = set()
    for _ in range(40):
        doc = json.loads(HAND_WRITTEN_SET)
        del doc["measurements"][2]  # keep one camera reading, of g00
        t_pa, rpy_pa, t_ac, rpy_ac = rng.uniform(-1, 1, (4, 3)) * [[0.5], [1.5], [0.5], [1.5]]
        p_planned = rng.uniform(-1, 1, 3)
        doc["truth"]["T_planned_actual"] = {"position": list(t_pa), "rpy_zyx": list(rpy_pa)}
        doc["sensors"]["camera"]["T_actual_camera"] = {
            "position": list(t_ac),
            "rpy_zyx": list(rpy_ac),
        }
        doc["grid"][0]["position"] = list(p_planned)
        p_actual = R_zyx(*rpy_pa).T @ (p_planned - t_pa)
        depth = (R_zyx(*rpy_ac).T @ (p_actual - t_ac))[2]
        if depth > 0:
            assert fio.calibration_set_from_dict(doc, base_dir=set_dir).grid[0].id == "g00"
        else:
            with pytest.raises(CheiralityError, match=f"depth {depth:.6g} m"):
                fio.calibration_set_from_dict(doc, base_dir=set_dir)
        outcomes.add(bool(depth > 0))
    assert outcomes == {True, False}


def test_structural_problems_are_reported_before_semantic_ones(set_dir):
    doc = json.loads(HAND_WRITTEN_SET)
    doc["measurements"][0]["point"] = "g99"  # semantic, earlier in the file
    doc["truth"]["T_planned_actual"]["colour"] = 1  # structural, later in the file
    with pytest.raises(SetFormatError) as info:
        fio.calibration_set_from_dict(doc, base_dir=set_dir)
    assert info.value.path == "truth.T_planned_actual.colour"


def test_the_first_problem_in_document_order_is_reported(set_dir):
    doc = json.loads(HAND_WRITTEN_SET)
    doc["measurements"][3]["position"] = [1, 2]
    doc["grid"][2]["position"] = "here"
    with pytest.raises(SetFormatError) as info:
        fio.calibration_set_from_dict(doc, base_dir=set_dir)
    assert info.value.path == "grid[2].position"


@pytest.mark.parametrize(
    ("text", "where"),
    [
        ('{\n  "format": "calibration-set",\n  "version": 1,,\n}', "line 3, column 16"),
        ('{"format": "calibration-set"', "line 1, column 29"),
        ("", "line 1, column 1"),
    ],
)
def test_malformed_json_reports_line_and_column(tmp_path, text, where):
    path = tmp_path / "bad.json"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(SetFormatError, match=where) as info:
        fio.read_calibration_set(path)
    assert str(path) in str(info.value) and "malformed JSON" in str(info.value)


def test_a_key_given_twice_is_refused(set_path):
    text = set_path.read_text().replace('"sigma": 0.00005', '"sigma": 0.00005, "sigma": 5')
    set_path.write_text(text)
    with pytest.raises(SetFormatError) as info:
        fio.read_calibration_set(set_path)
    assert info.value.path == "sensors.laser.sigma" and "more than once" in str(info.value)


def test_nan_tokens_in_the_file_are_refused_with_their_path(set_path):
    set_path.write_text(set_path.read_text().replace('"area": 1187.0', '"area": NaN'))
    with pytest.raises(SetFormatError) as info:
        fio.read_calibration_set(set_path)
    assert info.value.path == "measurements[1].area" and "got nan" in str(info.value)


def test_unreadable_files_are_fusion_errors(tmp_path):
    with pytest.raises(FusionError, match="cannot read"):
        fio.read_calibration_set(tmp_path / "missing.json")
    latin1 = tmp_path / "latin1.json"
    latin1.write_bytes('{"name": "café"}'.encode("latin-1"))
    with pytest.raises(SetFormatError, match="UTF-8"):
        fio.read_calibration_set(latin1)


@pytest.mark.parametrize(("mutation", "error", "path", "value"), case_params())
def test_cli_validate_bad_set_exits_2_with_one_line(set_dir, capsys, mutation, error, path, value):
    bad = set_dir / "bad.json"
    bad.write_text(json.dumps(bad_doc(mutation), indent=2), encoding="utf-8")  # NaN as a token
    with pytest.raises(error) as info:
        load_robot(fio.read_calibration_set(bad))
    assert info.value.path == path
    assert main(["validate", str(bad)]) == 2
    captured = capsys.readouterr()
    assert captured.err == f"fusion: error: {info.value}\n"
    assert len(captured.err.splitlines()) == 1 and captured.out == ""
    assert str(bad) in captured.err and (path is None or f": {path}: " in captured.err)


def test_cli_validate_malformed_json_exits_2_with_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "calibration-set",\n "version": 1\n "name": "x"}')
    assert main(["validate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "line 3, column 2" in err


def test_cli_validate_good_set_exits_0(set_path, capsys):
    assert main(["validate", str(set_path)]) == 0
    assert capsys.readouterr().err == ""


# -- joints within the URDF's limits ---------------------------------------------------------


def urdf_limits(name: str = "zebra_zero.urdf") -> dict[str, tuple[float, float]]:
    """Each moving joint's ``(lower, upper)`` as the URDF's XML writes them (not Pinocchio)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(models_dir() / name).getroot()
    return {
        joint.get("name"): (
            float(joint.find("limit").get("lower")),
            float(joint.find("limit").get("upper")),
        )
        for joint in root.iter("joint")
        if joint.get("type") in ("revolute", "prismatic")
    }


ZEBRA_LIMITS = urdf_limits()
#: A recorded value may pass a limit by 0.01 rad (docs/calibration-set-format.md).
TOLERANCE = 0.01


def paper_set(tmp_path: Path, change: Callable[[dict], None]) -> tuple[Path, list[int]]:
    """The shipped paper experiment with ``change`` applied (given the document and the
    indices of its encoder readings), written to ``tmp_path``; the encoder indices."""
    from fusion.data import datasets_dir

    doc = json.loads((datasets_dir() / "paper-experiment.json").read_text())
    encoders = [i for i, m in enumerate(doc["measurements"]) if "joints" in m]
    change(doc, encoders)
    path = tmp_path / "set.json"
    path.write_text(json.dumps(doc))
    return path, encoders


def limits_text(joint: str) -> str:
    lower, upper = ZEBRA_LIMITS[joint]
    return f"[{lower:.6g}, {upper:.6g}] rad"


@pytest.mark.parametrize("command", ["validate", "calibrate"])
def test_a_joint_beyond_its_limit_is_refused_naming_path_value_and_limits(
    tmp_path, capsys, command
):
    """Issue 20: the 12th encoder reading's elbow at 1.8 rad (its limit is 100 deg): exit 2,
    one line, exactly the reading's JSON path, the value, the joint and its limits; the
    other readings being radians, nothing about degrees."""

    def elbow_out(doc, encoders):
        doc["measurements"][encoders[12]]["joints"][2] = 1.8

    path, encoders = paper_set(tmp_path, elbow_out)
    assert main([command, str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.err == (
        f"fusion: error: {path}: measurements[{encoders[12]}].joints[2]: joint 'elbow' outside "
        f"its URDF limits; got 1.8; expected a value within {limits_text('elbow')} (its URDF "
        "limits, to 0.01 rad)\n"
    )
    assert limits_text("elbow") == "[-0.523599, 1.74533] rad"  # -30 .. 100 deg
    assert captured.out == ""


@pytest.mark.parametrize("command", ["validate", "calibrate"])
def test_a_set_written_in_degrees_is_told_so(tmp_path, capsys, command):
    """Every encoder reading converted to degrees: refused at the first value outside its
    limits (found here from the URDF's own numbers), saying they look like degrees."""

    def to_degrees(doc, encoders):
        for i in encoders:
            doc["measurements"][i]["joints"] = [
                math.degrees(q) for q in doc["measurements"][i]["joints"]
            ]

    path, encoders = paper_set(tmp_path, to_degrees)
    doc = json.loads(path.read_text())
    names = doc["robot"]["joint_names"]
    first = next(
        (i, j)
        for i in encoders
        for j, q in enumerate(doc["measurements"][i]["joints"])
        if not ZEBRA_LIMITS[names[j]][0] - TOLERANCE <= q <= ZEBRA_LIMITS[names[j]][1] + TOLERANCE
    )
    assert main([command, str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    value = doc["measurements"][first[0]]["joints"][first[1]]
    assert f"{path}: measurements[{first[0]}].joints[{first[1]}]: joint '{names[first[1]]}' " in err
    assert f"got {round(value, 9)!r};" in err and limits_text(names[first[1]]) in err
    assert err.endswith("; these look like degrees: the set's joints are in radians\n")


@pytest.mark.parametrize(
    ("joint", "side", "margin", "code"),
    [
        ("elbow", "upper", 0.009, 0),
        ("shoulder", "lower", 0.009, 0),
        ("elbow", "upper", 0.011, 2),
        ("shoulder", "lower", 0.011, 2),
    ],
)
def test_encoder_noise_at_a_limit_within_the_tolerance_is_accepted(
    tmp_path, capsys, joint, side, margin, code
):
    """A reading at a joint's stop plus noise up to 0.01 rad is a real recording: accepted;
    0.011 rad beyond is not."""
    lower, upper = ZEBRA_LIMITS[joint]
    value = upper + margin if side == "upper" else lower - margin

    def at_the_stop(doc, encoders):
        j = doc["robot"]["joint_names"].index(joint)
        doc["measurements"][encoders[5]]["joints"][j] = value

    path, encoders = paper_set(tmp_path, at_the_stop)
    assert main(["validate", str(path)]) == code
    captured = capsys.readouterr()
    if code == 0:
        assert captured.out.startswith(f"{path}: ok") and captured.err == ""
        build_models(fio.read_calibration_set(path))  # and the estimators take it
    else:
        assert f"measurements[{encoders[5]}].joints[" in captured.err
        assert f"got {round(value, 9)!r};" in captured.err


@functools.cache
def zebra() -> fusion.robot.Robot:
    return fusion.robot.Robot(models_dir() / "zebra_zero.urdf", "tool_tip", JOINTS)


def _edges() -> list[float]:
    """Values just inside and just outside each joint's tolerance band."""
    return [
        bound + sign * (TOLERANCE + step)
        for lower, upper in ZEBRA_LIMITS.values()
        for bound, sign in ((lower, -1), (upper, 1))
        for step in (-1e-6, 1e-6)
    ]


JOINT_VALUE = st.one_of(st.floats(-4.0, 4.0), st.sampled_from(_edges()))


@settings(max_examples=150, deadline=None)
@given(readings=st.lists(st.lists(JOINT_VALUE, min_size=6, max_size=6), min_size=1, max_size=4))
def test_a_reading_is_refused_exactly_when_a_joint_leaves_its_urdf_limits(readings):
    """Against the URDF's own numbers: the set is refused if and only if some value lies
    beyond its joint's limit by more than the tolerance, naming the first such (reading by
    reading, joint by joint) with its value."""
    doc = json.loads(HAND_WRITTEN_SET)
    doc["measurements"] = [
        {"sensor": "encoders", "point": "g00", "joints": joints} for joints in readings
    ]
    cs = fio.calibration_set_from_dict(doc, file="set.json", base_dir=Path("."))
    outside = [
        (i, j)
        for i, joints in enumerate(readings)
        for j, q in enumerate(joints)
        if not ZEBRA_LIMITS[JOINTS[j]][0] - TOLERANCE <= q <= ZEBRA_LIMITS[JOINTS[j]][1] + TOLERANCE
    ]
    if not outside:
        check_joints(cs, zebra())
        return
    with pytest.raises(JointReadingError) as info:
        check_joints(cs, zebra())
    i, j = outside[0]
    error = info.value
    assert error.path == f"measurements[{i}].joints[{j}]" and error.joint == JOINTS[j]
    assert error.joint_value == pytest.approx(readings[i][j], abs=1e-9)
    assert (error.lower, error.upper) == ZEBRA_LIMITS[JOINTS[j]]
    assert not error.degrees  # nothing beyond a full turn here
    assert "\n" not in str(error) and str(error).startswith(f"set.json: {error.path}: ")


def test_a_revolute_joint_without_urdf_limits_is_held_to_four_turns(tmp_path):
    """No limits stated (lower = upper = 0) or placeholders of 1e9: +-4 turns (8 pi rad),
    past which a value is another unit or a turn count to wrap, not a pose."""
    urdf = tmp_path / "free.urdf"
    urdf.write_text(
        '<robot name="free"><link name="base"/><link name="l1"/><link name="l2"/>'
        '<joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>'
        '<axis xyz="0 0 1"/><limit effort="1" velocity="1"/></joint>'
        '<joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>'
        '<origin xyz="0.1 0 0"/><axis xyz="0 1 0"/>'
        '<limit lower="-1e9" upper="1e9" effort="1" velocity="1"/></joint></robot>'
    )
    robot = fusion.robot.Robot(urdf, "l2")
    bound = 8 * math.pi
    assert robot.limit_violation([[bound + 0.0099, -bound - 0.0099]]) is None
    for q, j in (([bound + 0.011, 0.0], 0), ([0.0, -bound - 0.011], 1)):
        violation = robot.limit_violation([q])
        assert (violation.joint, violation.lower, violation.upper) == (j, -bound, bound)
        assert not violation.limited
        error = violation.error(file="s.json", path="p", degrees_note="n")
        assert "beyond 4 turns" in str(error) and "wrap it" in str(error)
    # 90 "degrees" on both: a value beyond a turn, and both within the range as degrees
    assert robot.limit_violation([[90.0, 90.0]]).degrees


# -- 3. round trips ------------------------------------------------------------------


def test_read_write_read_is_lossless(set_path, tmp_path):
    cs = fio.read_calibration_set(set_path)
    out = set_path.parent / "copy.json"
    fio.write_calibration_set(cs, out)
    again = fio.read_calibration_set(out)
    assert again == cs
    assert again.robot.urdf == "zebra_zero.urdf"
    assert again.measurements[2].image == "images/g01.png"
    fio.write_calibration_set(again, set_path.parent / "copy2.json")
    assert (set_path.parent / "copy2.json").read_bytes() == out.read_bytes()


def test_written_files_are_plain_json_with_exact_floats(set_dir):
    cs = fio.read_calibration_set(set_dir / "set.json")
    tricky = (0.1 + 0.2, 5e-324, 1.7976931348623157e308, -0.0, 1 / 3, 123456789.12345679)
    cs = dataclasses.replace(cs, measurements=(EncoderReading("encoders", "g00", tricky),))
    out = set_dir / "exact.json"
    fio.write_calibration_set(cs, out)
    text = out.read_text(encoding="utf-8")
    assert text.startswith('{\n  "format": "calibration-set",\n  "version": 1,\n')
    assert "0.30000000000000004" in text and "5e-324" in text and "NaN" not in text
    joints = json.loads(text)["measurements"][0]["joints"]
    assert [x.hex() for x in joints] == [x.hex() for x in tricky]
    assert fio.read_calibration_set(out) == cs


def test_write_into_another_folder_rewrites_relative_paths(set_dir, tmp_path):
    shutil.copy(models_dir() / "zebra_zero.urdf", set_dir / "arm.urdf")
    doc = json.loads(HAND_WRITTEN_SET)
    doc["robot"]["urdf"] = "arm.urdf"
    (set_dir / "local.json").write_text(json.dumps(doc))
    cs = fio.read_calibration_set(set_dir / "local.json")
    assert cs.urdf_path() == set_dir / "arm.urdf"

    out = tmp_path / "elsewhere" / "deeper" / "moved.json"  # folders do not exist yet
    fio.write_calibration_set(cs, out)
    with pytest.raises(
        FileRefused, match=r"moved\.json: measurements\[2\]\.image: refers to a file outside"
    ):
        fio.read_calibration_set(out)  # the paths lead out of its folder: not by default
    with files.using_file_policy(files.FilePolicy(allow_external=True)):
        moved = fio.read_calibration_set(out)
        urdf_path = moved.urdf_path()
        image_path = moved.image_path(moved.measurements[2])
    assert moved.robot.urdf == "../../site/arm.urdf"
    assert moved.measurements[2].image == "../../site/images/g01.png"
    assert os.path.samefile(urdf_path, set_dir / "arm.urdf")
    assert os.path.samefile(image_path, set_dir / "images" / "g01.png")
    expected = dataclasses.replace(
        cs,
        robot=dataclasses.replace(cs.robot, urdf=moved.robot.urdf),
        measurements=tuple(
            dataclasses.replace(m, image=moved.measurements[i].image) if i == 2 else m
            for i, m in enumerate(cs.measurements)
        ),
    )
    assert moved == expected


def test_a_shipped_urdf_stays_a_bare_name_in_another_folder(set_path, tmp_path):
    cs = fio.read_calibration_set(set_path)
    out = tmp_path / "other" / "moved.json"
    fio.write_calibration_set(cs, out)
    with files.using_file_policy(files.FilePolicy(allow_external=True)):  # the images
        moved = fio.read_calibration_set(out)
    assert moved.robot.urdf == "zebra_zero.urdf"
    assert moved.urdf_path() == models_dir() / "zebra_zero.urdf"
    assert moved.measurements[2].image == "../site/images/g01.png"


def test_to_dict_without_base_dir_keeps_paths_and_from_dict_inverts_it(set_path):
    cs = fio.read_calibration_set(set_path)
    doc = fio.calibration_set_to_dict(cs)
    assert doc["measurements"][2] == {"sensor": "camera", "point": "g01", "image": "images/g01.png"}
    assert doc["truth"]["T_planned_actual"]["orientation_wxyz"] == list(cs.truth.orientation_wxyz)
    assert "rpy_zyx" not in json.dumps(doc)
    snapshot = copy.deepcopy(doc)
    assert fio.calibration_set_from_dict(doc, base_dir=set_path.parent) == cs
    assert doc == snapshot  # validation does not modify the document


FINITE = st.floats(allow_nan=False, allow_infinity=False)
POSITIVE = st.floats(min_value=0.0, exclude_min=True, allow_infinity=False)
NONNEGATIVE = st.floats(min_value=0.0, allow_infinity=False)
IMAGES = ("a.png", "img/b.png", "img/deep/c d.png")


def _in_folder_with_images(cs: CalibrationSet, folder: Path) -> CalibrationSet:
    """``cs`` based in ``folder``, with a small image at each of :data:`IMAGES`."""
    for image in IMAGES:
        _, png = cv2.imencode(".png", np.full((4, 4), 200, np.uint8))
        files.write_bytes_atomic(png.tobytes(), folder / image)
    return dataclasses.replace(cs, base_dir=folder)


def small(bound: float):
    return st.floats(-bound, bound, allow_nan=False)


def vec(elements, n: int):
    return st.tuples(*[elements] * n)


def rpy_quaternion(rpy) -> tuple[float, ...]:
    return tuple(float(c) for c in quaternion_wxyz_from_rot(rot_from_rpy_zyx(rpy)))


def normalised(q) -> tuple[float, ...]:
    norm = math.hypot(*q)
    return tuple(c / norm for c in q)


# Unit quaternions of both signs; rpy-derived ones near identity and near gimbal lock too.
QUATERNIONS = st.one_of(
    vec(small(1.0), 4).filter(lambda q: math.hypot(*q) > 1e-3).map(normalised),
    vec(small(1e-7), 3).map(rpy_quaternion),
    st.tuples(small(3.2), st.sampled_from([-1, 1]), small(1e-6), small(3.2)).map(
        lambda a: rpy_quaternion((a[0], a[1] * (math.pi / 2 - abs(a[2])), a[3]))
    ),
)
# Small rotations and offsets keep every grid point (z in [1, 3]) in front of the camera.
NEAR_POSES = st.builds(PoseRecord, vec(small(0.1), 3), vec(small(0.1), 3).map(rpy_quaternion))


def sensor_specs(kind: str):
    if kind == "encoders":
        return st.builds(EncoderSpec, POSITIVE | vec(POSITIVE, len(JOINTS)))
    if kind == "laser":
        return st.builds(LaserSpec, st.builds(PoseRecord, vec(FINITE, 3), QUATERNIONS), POSITIVE)
    return st.builds(
        CameraSpec,
        T_actual_camera=NEAR_POSES,
        fx=POSITIVE,
        fy=POSITIVE,
        cx=FINITE,
        cy=FINITE,
        image_size=vec(st.integers(1, 5000), 2),
        area_ref=POSITIVE,
        depth_ref=POSITIVE,
        sigma_pixel=POSITIVE,
        sigma_area=POSITIVE,
        distortion=vec(FINITE, 5),
    )


def reading(draw, name: str, spec, grid_ids: list[str]):
    point = draw(st.sampled_from(grid_ids))
    if isinstance(spec, EncoderSpec):
        return EncoderReading(name, point, draw(vec(FINITE, len(JOINTS))))
    if isinstance(spec, LaserSpec):
        return LaserReading(name, draw(vec(FINITE, 3)), draw(vec(FINITE, 3)))
    if draw(st.booleans()):
        return CameraReading(name, point, image=draw(st.sampled_from(IMAGES)))
    width, height = spec.image_size
    pixel = (draw(st.floats(-0.5, width - 0.5)), draw(st.floats(-0.5, height - 0.5)))
    return CameraReading(name, point, pixel=pixel, area=draw(POSITIVE))


@st.composite
def calibration_sets(draw) -> CalibrationSet:
    ids = draw(st.lists(st.text(min_size=1, max_size=6), min_size=1, max_size=6, unique=True))
    grid = tuple(
        GridPoint(
            point_id,
            draw(st.tuples(small(0.5), small(0.5), st.floats(1.0, 3.0))),
            draw(st.none() | QUATERNIONS),
            draw(st.just(0.0) | NONNEGATIVE),
        )
        for point_id in ids
    )
    kinds = draw(st.lists(st.sampled_from(["encoders", "camera", "laser"]), min_size=1, max_size=4))
    names = draw(
        st.lists(
            st.text(min_size=1, max_size=8), min_size=len(kinds), max_size=len(kinds), unique=True
        )
    )
    sensors = {name: draw(sensor_specs(kind)) for name, kind in zip(names, kinds, strict=True)}
    readers = draw(st.lists(st.sampled_from(names), max_size=10))
    return CalibrationSet(
        name=draw(st.text(max_size=20)),
        robot=RobotSpec("zebra_zero.urdf", "tool_tip", tuple(draw(st.permutations(JOINTS)))),
        grid=grid,
        sensors=sensors,
        measurements=tuple(reading(draw, name, sensors[name], ids) for name in readers),
        description=draw(st.text(max_size=30)),
        truth=draw(st.none() | NEAR_POSES),
    )


@given(calibration_sets())
def test_generated_sets_round_trip_exactly(cs):
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        cs = _in_folder_with_images(cs, folder)
        fio.write_calibration_set(cs, folder / "set.json")
        again = fio.read_calibration_set(folder / "set.json")
        assert again == cs
        assert again.source == folder / "set.json"

        fio.write_calibration_set(again, folder / "sub" / "set.json")
        with files.using_file_policy(files.FilePolicy(allow_external=True)):  # ../ images
            moved = fio.read_calibration_set(folder / "sub" / "set.json")
            assert moved.grid == cs.grid and moved.sensors == cs.sensors
            assert moved.truth == cs.truth
            for a, b in zip(moved.measurements, cs.measurements, strict=True):
                if isinstance(a, CameraReading) and a.image is not None:
                    assert a.image == f"../{b.image}"
                    assert os.path.samefile(moved.image_path(a), cs.image_path(b))
                else:
                    assert a == b


EXPECTED_VALUES = POSITIVE | st.tuples(POSITIVE, POSITIVE).map(lambda p: (min(p), max(p)))
TRACKER_SPECS = {
    "point-tracker": st.builds(
        PointTrackerSpec, st.builds(PoseRecord, vec(FINITE, 3), QUATERNIONS)
    ),
    "pose-tracker": st.builds(PoseTrackerSpec, st.builds(PoseRecord, vec(FINITE, 3), QUATERNIONS)),
}


@st.composite
def sets_with_expected_noise(draw) -> CalibrationSet:
    """A generated set, maybe with tool trackers, stating an expected noise for some of
    its sensors' quantities: one number, or a pair low <= high."""
    cs = draw(calibration_sets())
    sensors = dict(cs.sensors)
    for kind in draw(st.lists(st.sampled_from(sorted(TRACKER_SPECS)), max_size=2)):
        name = draw(st.text(min_size=1, max_size=8).filter(lambda n: n not in sensors))
        sensors[name] = draw(TRACKER_SPECS[kind])
    keys = [f"{n}.{q}" for n, spec in sensors.items() for q in NOISE_QUANTITIES[spec.type]]
    chosen = draw(st.lists(st.sampled_from(keys), min_size=1, unique=True))
    expected = {key: draw(EXPECTED_VALUES) for key in chosen}
    return dataclasses.replace(cs, sensors=sensors, expected_noise=expected)


@given(sets_with_expected_noise())
def test_generated_expected_noise_round_trips_as_written(cs):
    """Each value comes back as written, in its sensor's object: a number stays a number, a
    pair a pair; the set says version 2."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        cs = _in_folder_with_images(cs, folder)
        fio.write_calibration_set(cs, folder / "set.json")
        again = fio.read_calibration_set(folder / "set.json")
        assert again == cs and again.expected_noise == cs.expected_noise
        doc = json.loads((folder / "set.json").read_text())
        assert doc["version"] == again.version == 2
        written = {
            f"{name}.{quantity}": value
            for name, sensor in doc["sensors"].items()
            for quantity, value in sensor.get("expected_noise", {}).items()
        }
        assert written == {
            k: list(v) if isinstance(v, tuple) else v for k, v in cs.expected_noise.items()
        }
        for key, value in again.expected_noise.items():
            low, high = again.expected_ranges()[key]
            if isinstance(value, tuple):
                assert (low, high) == value
            else:
                assert type(value) is float and (low, high) == (value / 3, value * 3)
        fio.write_calibration_set(again, folder / "again.json")
        assert (folder / "again.json").read_bytes() == (folder / "set.json").read_bytes()


def test_an_expected_noise_the_set_cannot_hold_is_not_written(set_path):
    """In memory: a key of no sensor quantity (it would be lost), a pair low > high."""
    cs = fio.read_calibration_set(set_path)
    out = set_path.parent / "out.json"
    for key in ("lidar.sigma", "camera.sigma", "laser"):
        with pytest.raises(SetFormatError) as info:
            fio.write_calibration_set(dataclasses.replace(cs, expected_noise={key: 1e-4}), out)
        assert info.value.path == "expected_noise" and info.value.value == key
        assert "'camera.sigma_pixel'" in info.value.expected
    with pytest.raises(SetFormatError) as info:
        backwards = dataclasses.replace(cs, expected_noise={"laser.sigma": (2e-4, 1e-4)})
        fio.write_calibration_set(backwards, out)
    assert info.value.path == "sensors.laser.expected_noise.sigma"
    assert not out.exists()


def test_a_quaternion_normalised_on_read_is_stable_afterwards(set_path):
    doc = json.loads(HAND_WRITTEN_SET)
    doc["grid"][1]["orientation_wxyz"] = [0.5, 0.5, 0.5, 0.5000004]
    set_path.write_text(json.dumps(doc))
    cs = fio.read_calibration_set(set_path)
    q = cs.grid[1].orientation_wxyz
    np.testing.assert_allclose(
        q,
        np.array([0.5, 0.5, 0.5, 0.5000004]) / np.linalg.norm([0.5, 0.5, 0.5, 0.5000004]),
        rtol=0,
        atol=1e-16,
    )
    fio.write_calibration_set(cs, set_path.parent / "again.json")
    assert fio.read_calibration_set(set_path.parent / "again.json").grid[1].orientation_wxyz == q


# -- calibration results ------------------------------------------------------------


def symmetric(upper: list[float]) -> tuple[tuple[float, ...], ...]:
    C = np.zeros((6, 6))
    C[np.triu_indices(6)] = upper
    C = np.triu(C) + np.triu(C, 1).T
    return tuple(tuple(float(c) for c in row) for row in C)


@st.composite
def calibration_results(draw) -> CalibrationResult:
    names = draw(st.lists(st.text(min_size=1, max_size=8), max_size=3, unique=True))
    return CalibrationResult(
        set=draw(st.text(max_size=20)),
        estimator=draw(st.sampled_from(["newton", "closed_form", "graph", "ekf"])),
        sensors=tuple(names),
        T_planned_actual=draw(st.builds(PoseRecord, vec(FINITE, 3), QUATERNIONS)),
        covariance=symmetric(draw(st.lists(FINITE, min_size=21, max_size=21))),
        converged=draw(st.booleans()),
        iterations=draw(st.integers(0, 10**6)),
        history=tuple(
            draw(st.lists(st.builds(HistoryEntry, vec(FINITE, 3), vec(FINITE, 3)), max_size=4))
        ),
        residuals={
            n: draw(st.builds(SensorResiduals, st.integers(0, 10**6), NONNEGATIVE)) for n in names
        },
        outliers=tuple(draw(st.lists(st.integers(0, 10**6), max_size=5))),
        elapsed_s=draw(NONNEGATIVE),
        error_vs_truth=draw(st.none() | st.tuples(NONNEGATIVE, NONNEGATIVE)),
        robot=draw(st.none() | st.builds(RobotSpec, st.just("zebra_zero.urdf"), NAME, JOINT_NAMES)),
    )


NAME = st.text(min_size=1, max_size=8)
JOINT_NAMES = st.lists(NAME, min_size=1, max_size=7).map(tuple)


@given(calibration_results())
def test_generated_results_round_trip_exactly(result):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "out" / "result.json"
        fio.write_calibration_result(result, path)
        assert fio.read_calibration_result(path) == result
        doc = json.loads(path.read_text())
        # A result without a robot (read from a version 1 file) stays version 1.
        assert doc["format"] == "calibration-result"
        assert doc["version"] == (1 if result.robot is None else 2)
        assert ("robot" in doc) == (result.robot is not None)
        assert ("error_vs_truth" in doc) == (result.error_vs_truth is not None)
        R_rpy = R_zyx(*doc["T_planned_actual"]["rpy_zyx"])
        np.testing.assert_allclose(
            R_rpy, R_of(result.T_planned_actual.orientation_wxyz), atol=1e-12
        )


def example_result() -> CalibrationResult:
    q = rpy_quaternion((0.38, 0.0, 0.0))
    return CalibrationResult(
        set="paper-experiment-n50",
        estimator="graph",
        sensors=("encoders", "camera", "laser"),
        T_planned_actual=PoseRecord((-0.0118, -0.0577, 0.0026), q),
        covariance=symmetric([1e-6 * (k + 1) for k in range(21)]),
        converged=True,
        iterations=5,
        history=(
            HistoryEntry((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
            HistoryEntry((-0.01, -0.05, 0.0), (0.37, 0.0, 0.0)),
        ),
        residuals={"encoders": SensorResiduals(50, 0.0004), "camera": SensorResiduals(100, 0.5)},
        outliers=(3, 17),
        elapsed_s=0.004,
        error_vs_truth=(0.0003, 0.0008),
    )


def test_result_document_has_every_field_of_the_format(tmp_path):
    path = tmp_path / "result.json"
    fio.write_calibration_result(example_result(), path)
    doc = json.loads(path.read_text())
    assert list(doc) == [
        *("format", "version", "set", "estimator", "sensors", "T_planned_actual", "covariance"),
        *("converged", "iterations", "history", "residuals", "outliers", "elapsed_s"),
        "error_vs_truth",
    ]
    assert doc["T_planned_actual"]["position"] == [-0.0118, -0.0577, 0.0026]
    np.testing.assert_allclose(doc["T_planned_actual"]["rpy_zyx"], [0.38, 0.0, 0.0], atol=1e-15)
    assert doc["residuals"]["encoders"] == {"n": 50, "rms": 0.0004}
    assert doc["error_vs_truth"] == {"position": 0.0003, "rotation": 0.0008}
    assert doc["history"][1] == {"position": [-0.01, -0.05, 0.0], "rpy_zyx": [0.37, 0.0, 0.0]}
    assert fio.read_calibration_result(path) == example_result()


BAD_RESULTS = [
    ("format", put("format", value="calibration-set"), "format", "'calibration-set'"),
    ("version", put("version", value=3), "version", "3"),
    ("version-2-without-robot", put("version", value=2), "robot", None),
    (
        "robot-in-version-1",
        put("robot", value={"urdf": "a.urdf", "tip_frame": "tip", "joint_names": ["j"]}),
        "robot",
        "'robot'",
    ),
    ("unknown-key", put("notes", value=""), "notes", "'notes'"),
    ("missing-covariance", drop("covariance"), "covariance", None),
    (
        "rpy-disagrees",
        put("T_planned_actual", "rpy_zyx", value=[0.38, 0.0, 1e-6]),
        "T_planned_actual.rpy_zyx",
        "1e-06",
    ),
    ("rpy-missing", drop("T_planned_actual", "rpy_zyx"), "T_planned_actual.rpy_zyx", None),
    (
        "non-unit-quaternion",
        put("T_planned_actual", "orientation_wxyz", value=[1, 0, 0, 0.1]),
        "T_planned_actual.orientation_wxyz",
        "[1, 0, 0, 0.1]",
    ),
    ("covariance-5x6", lambda d: d["covariance"].pop(), "covariance", "[["),
    ("covariance-row-short", lambda d: d["covariance"][2].pop(), "covariance[2]", "["),
    ("covariance-asymmetric", put("covariance", 1, 4, value=0.5), "covariance[1][4]", "0.5"),
    ("covariance-nan", put("covariance", 0, 0, value=math.nan), "covariance[0][0]", "nan"),
    ("converged-not-bool", put("converged", value=1), "converged", "1"),
    ("iterations-negative", put("iterations", value=-1), "iterations", "-1"),
    ("iterations-float", put("iterations", value=5.0), "iterations", "5.0"),
    ("iterations-bool", put("iterations", value=True), "iterations", "True"),
    ("n-bool", put("residuals", "camera", "n", value=False), "residuals.camera.n", "False"),
    (
        "residual-unknown-key",
        put("residuals", "camera", "mean", value=1.0),
        "residuals.camera.mean",
        "'mean'",
    ),
    ("outlier-negative", put("outliers", 0, value=-3), "outliers[0]", "-3"),
    (
        "history-entry-key",
        put("history", 0, "orientation_wxyz", value=[1, 0, 0, 0]),
        "history[0].orientation_wxyz",
        "'orientation_wxyz'",
    ),
    (
        "error-vs-truth-missing-rotation",
        drop("error_vs_truth", "rotation"),
        "error_vs_truth.rotation",
        None,
    ),
]


@pytest.mark.parametrize(
    ("mutation", "path", "value"), [pytest.param(*c[1:], id=c[0]) for c in BAD_RESULTS]
)
def test_bad_result_is_refused_with_path_and_value(mutation, path, value):
    doc = fio.calibration_result_to_dict(example_result())
    mutation(doc)
    with pytest.raises(SetFormatError) as info:
        fio.calibration_result_from_dict(doc, file="r.json")
    assert info.value.path == path and str(info.value).startswith(f"r.json: {path}: ")
    if value is not None:
        assert value in str(info.value)


def test_a_set_is_not_a_result_and_a_result_is_not_a_set(set_path, tmp_path):
    with pytest.raises(SetFormatError, match="not a calibration-result file"):
        fio.read_calibration_result(set_path)
    fio.write_calibration_result(example_result(), tmp_path / "r.json")
    with pytest.raises(SetFormatError, match="not a calibration-set file"):
        fio.read_calibration_set(tmp_path / "r.json")


# -- 4. reading never modifies, writing never destroys ------------------------------


def test_reading_never_modifies_the_file(set_path):
    before = (set_path.read_bytes(), set_path.stat().st_mtime_ns)
    cs = fio.read_calibration_set(set_path)
    assert cs.sensors["laser"].T_planned_laser.orientation_wxyz == (
        0.0,
        0.0,
        0.0,
        1.0,
    )  # normalised
    assert (set_path.read_bytes(), set_path.stat().st_mtime_ns) == before
    assert sorted(p.name for p in set_path.parent.iterdir()) == ["images", "set.json"]


def test_reading_a_bad_set_never_modifies_it(set_path):
    set_path.write_text(set_path.read_text().replace('"sigma": 0.00005', '"sigma": 0'))
    before = (set_path.read_bytes(), set_path.stat().st_mtime_ns)
    with pytest.raises(SetFormatError):
        fio.read_calibration_set(set_path)
    assert (set_path.read_bytes(), set_path.stat().st_mtime_ns) == before


def test_writing_over_the_input_set_is_refused_and_leaves_it_intact(set_path):
    cs = fio.read_calibration_set(set_path)
    before = set_path.read_bytes()
    aliases = [
        set_path,
        set_path.parent / "." / "set.json",
        set_path.parent / "images" / ".." / "set.json",
    ]
    (set_path.parent / "link.json").symlink_to(set_path)
    os.link(set_path, set_path.parent / "hard.json")
    aliases += [set_path.parent / "link.json", set_path.parent / "hard.json"]
    for alias in aliases:
        with pytest.raises(OutputError) as info:
            fio.write_calibration_set(cs, alias)
        assert "refusing to overwrite" in str(info.value) and "\n" not in str(info.value)
    assert set_path.read_bytes() == before


def test_writing_a_result_over_an_input_set_is_refused(set_path):
    before = set_path.read_bytes()
    with pytest.raises(OutputError):
        fio.write_calibration_result(example_result(), set_path, input_sets=[set_path])
    assert set_path.read_bytes() == before
    fio.write_calibration_result(
        example_result(), set_path.parent / "r.json", input_sets=[set_path]
    )
    assert (set_path.parent / "r.json").is_file()


def test_an_invalid_in_memory_set_is_not_written(set_path):
    cs = fio.read_calibration_set(set_path)
    bad = dataclasses.replace(cs, grid=(*cs.grid, GridPoint("g03", (0.0, math.nan, 0.0))))
    out = set_path.parent / "bad.json"
    with pytest.raises(SetFormatError) as info:
        fio.write_calibration_set(bad, out)
    assert info.value.path == "grid[3].position[1]" and not out.exists()


def existing_target(folder: Path) -> tuple[Path, bytes]:
    folder.mkdir(exist_ok=True)
    target = folder / "target.json"
    target.write_bytes(b'{"keep": "me"}\n')
    return target, target.read_bytes()


def test_a_json_dump_failing_midway_leaves_the_target_and_no_temp_file(tmp_path, monkeypatch):
    target, before = existing_target(tmp_path)
    real_dump = json.dump

    def dump_then_fail(doc, stream, **kwargs):
        real_dump({"partial": list(range(100))}, stream, **kwargs)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(files.json, "dump", dump_then_fail)
    with pytest.raises(OutputError, match="No space left"):
        files.write_json_atomic({"new": 1}, target)
    assert target.read_bytes() == before
    assert list(tmp_path.iterdir()) == [target]


def test_a_failing_replace_leaves_the_target_and_no_temp_file(set_path, tmp_path, monkeypatch):
    cs = fio.read_calibration_set(set_path)
    target, before = existing_target(tmp_path / "out")

    def refuse(src, dst):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(files.os, "replace", refuse)
    for write in (
        lambda: fio.write_calibration_set(cs, target),
        lambda: fio.write_calibration_result(example_result(), target),
        lambda: files.write_bytes_atomic(b"\x89PNG...", target),
    ):
        with pytest.raises(OutputError, match="Permission denied"):
            write()
        assert target.read_bytes() == before
        assert list(target.parent.iterdir()) == [target]


def test_a_bug_while_writing_propagates_but_still_cleans_up(tmp_path, monkeypatch):
    target, before = existing_target(tmp_path)

    def crash(doc, stream, **kwargs):
        stream.write("{")
        raise RuntimeError("boom")

    monkeypatch.setattr(files.json, "dump", crash)
    with pytest.raises(RuntimeError, match="boom"):
        files.write_json_atomic({"new": 1}, target)
    assert target.read_bytes() == before and list(tmp_path.iterdir()) == [target]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, object()])
def test_non_finite_or_non_json_values_are_never_written(tmp_path, bad):
    target, before = existing_target(tmp_path)
    with pytest.raises(OutputError):
        files.write_json_atomic({"x": [1.0, bad]}, target)
    assert target.read_bytes() == before and list(tmp_path.iterdir()) == [target]


def test_atomic_writes_keep_the_mode_of_a_replaced_file_and_honour_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        files.write_bytes_atomic(b"new", tmp_path / "new.bin")
    finally:
        os.umask(old)
    assert (tmp_path / "new.bin").stat().st_mode & 0o777 == 0o640
    target = tmp_path / "kept.json"
    target.write_text("{}")
    target.chmod(0o604)
    files.write_json_atomic({"a": 1}, target)
    assert target.stat().st_mode & 0o777 == 0o604 and json.loads(target.read_text()) == {"a": 1}


def test_atomic_writers_create_folders_and_replace_files(tmp_path):
    png = tmp_path / "a" / "b" / "img.png"
    files.write_bytes_atomic(b"first", png)
    files.write_bytes_atomic(b"second", png)
    assert png.read_bytes() == b"second"
    files.write_json_atomic({"x": 0.1, "name": "café"}, tmp_path / "c" / "doc.json")
    text = (tmp_path / "c" / "doc.json").read_text(encoding="utf-8")
    assert text == '{\n  "x": 0.1,\n  "name": "café"\n}\n'
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a", "b", "c", "doc.json", "img.png"]


@pytest.mark.parametrize("name", ["calibration-set", "calibration-result"])
def test_the_compiled_schema_check_refuses_a_float_where_an_integer_is_due(name):
    """The fast path's yes is jsonschema's: 5.0 is not an integer here (JSON Schema since
    draft 6 says it is; this format does not), so the compiled check refuses it too."""
    from fusion.format.schema import fast_validator, passes

    check = fast_validator(name)
    if name == "calibration-set":
        from fusion.data import datasets_dir

        doc = json.loads((datasets_dir() / "paper-experiment.json").read_text())
        camera = next(s for s in doc["sensors"].values() if "image_size" in s)
        good, bad = camera["image_size"][0], float(camera["image_size"][0])
        assert passes(check, doc)
        camera["image_size"][0] = bad
    else:
        from tests.fuzzing import seed_of

        doc = json.loads(seed_of("result"))
        good = doc["iterations"]
        assert passes(check, doc)
        doc["iterations"] = float(good)
    assert not passes(check, doc)


@given(seed=st.integers(0, 2**32 - 1))
def test_the_compiled_schema_check_says_yes_only_where_jsonschema_does(seed):
    """Structurally mutated sets and results (tests/fuzzing.py): the compiled check never
    accepts what jsonschema refuses, so the fast path cannot let a bad document in."""
    import random

    from fusion.format.schema import fast_validator, passes, schema_validator
    from tests.fuzzing import seed_of, structural

    rng = random.Random(seed)
    for target, name in (("set", "calibration-set"), ("result", "calibration-result")):
        try:
            doc = json.loads(structural(json.loads(seed_of(target)), rng))
        except (ValueError, RecursionError):
            continue  # not JSON, or too deep to load: refused before the schema
        if passes(fast_validator(name), doc):
            assert schema_validator(name).is_valid(doc), (target, seed)
