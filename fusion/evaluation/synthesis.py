"""Synthetic calibration sets for any serial-chain URDF, and the paper's two presets.

The simulator places a calibration grid, misplaces the base by a known
``T_planned_actual``, solves the inverse kinematics that touches each grid point
from the actual base, and records what each sensor would read, with noise drawn
from the sensors' own sigmas. Everything is drawn from one seeded generator in a
fixed order, so a seed gives the same set on every run.

Presets (paper §6):
- ``paper-experiment``: the N = 50 experimental grid; the truth is the paper's
  estimate p = [-11.8, -57.7, 2.6] mm, Phi = [0.38, 0, 0] rad; encoders + camera + laser.
- ``paper-experiment-images``: the same with the camera readings as rendered images.
- ``paper-simulation``: the N = 18 virtual grid of §6.2 (two levels of 3 x 3), same
  truth, grid orientations included (§5.2 needs poses), noise-free as in the paper.

Real robots (the ``example-robot-data`` package, ``pip install 'fusion[robots]'``):
- ``ur5-tracker``, ``panda-tracker``: no grid; a point tracker (a laser tracker on a tool
  reflector) reads the arm at 40 configurations around a home pose; the reflector's stated
  position is 5 mm off the truth (``--unknowns base,target`` estimates it).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import gtsam
import numpy as np

from fusion.data import ROBOT_SCHEME, ROBOTS
from fusion.errors import UsageError
from fusion.format.records import (
    CalibrationSet,
    CameraReading,
    CameraSpec,
    EncoderReading,
    EncoderSpec,
    GridPoint,
    LaserReading,
    LaserSpec,
    PointTrackerReading,
    PointTrackerSpec,
    PoseRecord,
    Reading,
    RobotSpec,
    resolve_urdf,
)
from fusion.geometry import R_TOOL_DOWN, pose, pose_from_rpy_zyx, quaternion_wxyz_from_rot
from fusion.robot import Robot
from fusion.sensors.camera import Camera
from fusion.sensors.noise import (
    Outliers,
    camera_noise,
    encoder_noise,
    laser_noise,
    readable,
    survey_noise,
)

#: The paper's estimated base error (§6.1), the truth of both presets.
PAPER_T_PLANNED_ACTUAL = PoseRecord.from_pose3(
    pose_from_rpy_zyx([-0.0118, -0.0577, 0.0026], [0.38, 0.0, 0.0])
)


@dataclass(frozen=True)
class GridLayout:
    """Where the calibration points are: a rectangular grid on one or more levels.

    ``centre`` [m] and ``spacing`` [m] in the layout frame (``relative_to``: ``planned``,
    or ``actual`` to place the grid where the misplaced base reaches it); ``levels`` are
    heights [m] added to ``centre[2]``. With ``orientations``, each point carries the
    tool orientation it is touched with: tool down, turned about the vertical by
    ``yaw_spread`` [rad] across the grid, tilted by ``tilt`` [rad] alternately.
    """

    rows: int = 5
    cols: int = 10
    spacing: tuple[float, float] = (0.02, 0.02)
    centre: tuple[float, float, float] = (0.39, 0.0, 0.05)
    levels: tuple[float, ...] = (0.0,)
    relative_to: str = "planned"
    orientations: bool = False
    yaw_spread: float = 0.6
    tilt: float = 0.15

    def points_layout(self) -> list[np.ndarray]:
        """Point positions [m] in the layout frame, row-major, level by level."""
        xs = (np.arange(self.rows) - (self.rows - 1) / 2) * self.spacing[0]
        ys = (np.arange(self.cols) - (self.cols - 1) / 2) * self.spacing[1]
        centre = np.asarray(self.centre, dtype=float)
        return [centre + np.array([x, y, level]) for level in self.levels for x in xs for y in ys]

    def orientations_layout(self) -> list[gtsam.Rot3]:
        """Tool orientations (layout frame) of each point, same order as the points."""
        n = len(self.points_layout())
        yaws = np.linspace(-self.yaw_spread / 2, self.yaw_spread / 2, n)
        tilts = [self.tilt * (1 if i % 2 else -1) for i in range(n)]
        return [
            gtsam.Rot3.Rz(yaw).compose(gtsam.Rot3.Ry(tilt)).compose(R_TOOL_DOWN)
            for yaw, tilt in zip(yaws, tilts, strict=True)
        ]


@dataclass(frozen=True)
class PointTrackerSetup:
    """A point tracker (sensor ``tracker``) at ``T_planned_tracker`` reading a reflector at
    ``target`` [m, tip frame] at ``configurations`` random joint vectors, each joint uniform
    within ``spread`` [rad] of the home configuration (and its limits). The set states the
    reflector ``stated_error`` [m] off, with prior 1-sigma ``target_sigma`` [m]."""

    T_planned_tracker: PoseRecord = field(
        default_factory=lambda: PoseRecord.from_pose3(
            gtsam.Pose3(gtsam.Rot3.Rz(np.pi), np.array([2.0, 0.3, 0.6]))
        )
    )
    target: tuple[float, float, float] = (0.01, -0.02, 0.05)
    stated_error: tuple[float, float, float] = (0.003, -0.003, 0.003)
    target_sigma: float = 0.01
    sigma: float = 5e-5
    configurations: int = 40
    spread: float = 0.6


@dataclass(frozen=True)
class LaserSetup:
    """A laser tracker at ``T_planned_laser`` seeing ``reflectors`` (actual frame, [m])."""

    T_planned_laser: PoseRecord = field(default_factory=lambda: PoseRecord((1.5, 0.0, 0.2)))
    sigma: float = 5e-5
    reflectors: tuple[tuple[float, float, float], ...] = (
        (0.12, 0.12, 0.02),
        (0.12, -0.12, 0.02),
        (-0.12, 0.12, 0.06),
        (-0.12, -0.12, 0.10),
    )
    repeats: int = 3


def default_camera_spec() -> CameraSpec:
    """A 640 x 480 camera on a mast of the base, 0.9 m above the grid, looking down."""
    return CameraSpec(
        T_actual_camera=PoseRecord.from_pose3(
            pose([0.39, 0.0, 0.9], gtsam.Rot3.Rz(np.pi / 2).compose(gtsam.Rot3.Rx(np.pi)))
        ),
        fx=800.0,
        fy=800.0,
        cx=319.5,
        cy=239.5,
        image_size=(640, 480),
        area_ref=1200.0,
        depth_ref=0.85,
        sigma_pixel=0.5,
        sigma_area=4.0,
    )


@dataclass(frozen=True)
class SimulationConfig:
    """Everything a synthetic calibration set is made from.

    ``T_planned_actual`` is the true base error; when None a random one is drawn, with a
    rotation of uniform axis and angle up to ``max_angle`` [rad] and a translation
    uniform in the cube of half-width ``max_translation`` [m]. ``noise_scale`` multiplies
    every noise draw (0 gives a noise-free set whose sigmas still say what the sensors are).
    ``joint_offsets`` [rad], per joint: the encoders' true zero offsets (``q_true = q_read +
    offset``), so the recorded joints are the true ones less them; None: exact encoders.
    """

    name: str = "simulated"
    description: str = ""
    urdf: str = "zebra_zero.urdf"
    tip_frame: str = "tool_tip"
    joint_names: tuple[str, ...] | None = None
    q_home: tuple[float, ...] | None = None
    grid: GridLayout | None = field(default_factory=GridLayout)
    T_planned_actual: PoseRecord | None = None
    max_angle: float = np.pi
    max_translation: float = 0.5
    encoder_sigma: float | None = 5e-4
    camera: CameraSpec | None = field(default_factory=default_camera_spec)
    camera_images: bool = False
    image_noise: float = 0.0
    image_blur: float = 0.8
    laser: LaserSetup | None = field(default_factory=LaserSetup)
    survey_sigma: float = 0.0
    outliers: Outliers = field(default_factory=Outliers)
    noise_scale: float = 1.0
    seed: int = 0
    joint_offsets: tuple[float, ...] | None = None
    point_tracker: PointTrackerSetup | None = None


#: A home configuration of the Zebra ZERO with the tool pointing down over the grid.
ZEBRA_ZERO_HOME = (0.0, 0.6, 1.3, 0.0, 0.8707963267948966, 0.0)


def preset(name: str) -> SimulationConfig:
    """The simulation config of a named preset (see the module docstring)."""
    base = SimulationConfig(T_planned_actual=PAPER_T_PLANNED_ACTUAL, q_home=ZEBRA_ZERO_HOME)
    presets = {
        "paper-experiment": replace(
            base,
            name="paper-experiment-n50",
            description="Paper §6.1: N = 50 grid, truth = the paper's estimate; "
            "encoders + camera (pixel + area) + laser.",
            seed=2024,
        ),
        "paper-experiment-images": replace(
            base,
            name="paper-experiment-n50-images",
            description="Paper §6.1 grid with the camera readings as rendered target images.",
            camera_images=True,
            seed=2024,
        ),
        "paper-experiment-kinematic": replace(
            base,
            name="paper-experiment-kinematic",
            description="Paper §6.1 grid with the yaw measured on site (pi/9) and a waist "
            "encoder offset of 0.031 rad (small ones on the other joints): a base-only "
            "estimate finds the paper's 0.38 rad; encoders + laser separate the two.",
            T_planned_actual=PoseRecord.from_pose3(
                pose_from_rpy_zyx([-0.010, -0.060, 0.0], [np.pi / 9, 0.0, 0.0])
            ),
            joint_offsets=(0.031, 0.002, -0.0015, 0.001, -0.002, 0.0),
            camera=None,
            seed=2025,
        ),
        "ur5-tracker": _tracker_preset(
            "ur5-tracker", "ur5", (0.0, -1.4, 1.6, -1.8, -1.57, 0.0), seed=5
        ),
        "panda-tracker": _tracker_preset(
            "panda-tracker", "panda", (0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8), seed=7
        ),
        "paper-simulation": replace(
            base,
            name="paper-simulation-n18",
            description="Paper §6.2: N = 18 virtual grid (two levels of 3 x 3) with grid "
            "orientations, noise-free.",
            grid=GridLayout(
                rows=3, cols=3, spacing=(0.05, 0.06), levels=(0.0, 0.08), orientations=True
            ),
            noise_scale=0.0,
            seed=18,
        ),
    }
    if name not in presets:
        raise UsageError(
            "unknown preset", path="--preset", value=name, expected=f"one of {sorted(presets)}"
        )
    return presets[name]


PRESETS = (
    "paper-experiment",
    "paper-experiment-images",
    "paper-experiment-kinematic",
    "paper-simulation",
    "ur5-tracker",
    "panda-tracker",
)


def _tracker_preset(name: str, robot: str, q_home: tuple[float, ...], seed: int):
    """A packaged robot read by a point tracker only (module docstring)."""
    return SimulationConfig(
        name=name,
        description=f"The {robot} of example-robot-data, read by a point tracker on a tool "
        "reflector at 40 configurations; the reflector stated 5 mm off.",
        urdf=f"{ROBOT_SCHEME}{robot}",
        tip_frame=ROBOTS[robot][1],
        q_home=q_home,
        grid=None,
        T_planned_actual=PoseRecord.from_pose3(
            pose_from_rpy_zyx([0.04, -0.03, 0.01], [0.2, 0.01, -0.02])
        ),
        encoder_sigma=None,
        camera=None,
        laser=None,
        point_tracker=PointTrackerSetup(),
        seed=seed,
    )


@dataclass(frozen=True)
class SimulatedSet:
    """A synthetic set, its camera images (relative path -> uint16 array) and the truth."""

    calibration_set: CalibrationSet
    images: dict[str, np.ndarray]
    joints_true: dict[str, np.ndarray]
    outliers: tuple[int, ...] = ()


def simulate(config: SimulationConfig, *, base_dir: Path = Path(".")) -> SimulatedSet:
    """Draw a calibration set from a config; deterministic for ``config.seed``."""
    rng = np.random.default_rng(config.seed)
    urdf_path = resolve_urdf(config.urdf, base_dir, trusted=True)  # named by the user
    robot = Robot(urdf_path, config.tip_frame, config.joint_names)
    T_planned_actual = _true_pose(config, rng)
    grid, T_planned_targets = _grid(config, T_planned_actual, rng) if config.grid else ([], [])
    if config.camera is not None:
        p_actual = [T_planned_actual.transformTo(T.translation()) for T in T_planned_targets]
        config = replace(
            config, camera=camera_seeing(config.camera, p_actual, [g.id for g in grid])
        )
    readings, images, joints_true, outliers = _readings(
        config, robot, T_planned_actual, grid, T_planned_targets, rng
    )
    if config.point_tracker is not None:
        readings += _point_tracker_readings(config, robot, T_planned_actual, rng)
    sensors = _sensor_specs(config)
    cs = CalibrationSet(
        name=config.name,
        description=config.description,
        robot=RobotSpec(config.urdf, config.tip_frame, robot.joint_names),
        grid=tuple(grid),
        sensors=sensors,
        measurements=tuple(readings),
        truth=PoseRecord.from_pose3(T_planned_actual),
        base_dir=base_dir,
    )
    return SimulatedSet(cs, images, joints_true, tuple(outliers))


#: A placed camera keeps this share of the image around the grid as margin on each side.
CAMERA_MARGIN = 0.15


def camera_seeing(spec: CameraSpec, p_actual: list[np.ndarray], ids: list[str]) -> CameraSpec:
    """The camera as given when it sees every grid point (in front of it, inside the image
    with a margin); else the same camera moved above the grid's centre, looking down from
    the height at which the grid fills the image less the margins, its area reference
    taken at that depth. A robot whose grid the default camera misses (any arm but the
    Zebra ZERO's) gets a camera that sees it.

    Raises:
        UsageError: the points cannot all be seen from above (naming them and where to
            move them).
    """
    if not p_actual or _unseen(spec, p_actual, ids) == []:
        return spec
    points = np.array(p_actual)
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    R = spec.T_actual_camera.pose3().rotation()
    if R.matrix()[2, 2] > -0.99:  # not looking down: look down, image x along base y
        R = gtsam.Rot3.Rz(np.pi / 2).compose(gtsam.Rot3.Rx(np.pi))
    # in the camera's image plane, the half-extent the grid needs, per image axis
    offsets = (points - centre) @ R.matrix()
    half_u = np.abs(offsets[:, 0]).max() / (spec.cx / spec.fx * (1 - 2 * CAMERA_MARGIN))
    half_v = np.abs(offsets[:, 1]).max() / (spec.cy / spec.fy * (1 - 2 * CAMERA_MARGIN))
    depth = max(half_u, half_v, 0.3) + float(np.abs(offsets[:, 2]).max())
    position = centre - depth * R.matrix()[:, 2]
    placed = replace(
        spec,
        T_actual_camera=PoseRecord.from_pose3(gtsam.Pose3(R, position)),
        depth_ref=float(depth),
    )
    unseen = _unseen(placed, p_actual, ids)
    if unseen:
        raise UsageError(
            "the camera cannot see every grid point",
            path="grid",
            value=unseen[:10],
            expected=f"grid points under the camera at {np.round(position, 3).tolist()} m "
            "(actual frame): move them closer to the grid's centre or drop the camera",
        )
    return placed


def _unseen(spec: CameraSpec, p_actual: list[np.ndarray], ids: list[str]) -> list[str]:
    """The grid points outside the image (or behind the camera), with a margin."""
    camera = Camera.from_spec(spec)
    width, height = spec.image_size
    unseen = []
    for point_id, p in zip(ids, p_actual, strict=True):
        p_camera = camera.T_actual_camera.transformTo(p)
        if p_camera[2] <= 0:
            unseen.append(point_id)
            continue
        u, v = camera.project(p_camera)[0]
        margin_u, margin_v = 0.05 * width, 0.05 * height
        if not (margin_u <= u <= width - margin_u and margin_v <= v <= height - margin_v):
            unseen.append(point_id)
    return unseen


def _point_tracker_readings(config, robot: Robot, T_planned_actual, rng) -> list[Reading]:
    setup = config.point_tracker
    T_tracker = setup.T_planned_tracker.pose3()
    home = np.asarray(config.q_home if config.q_home is not None else np.zeros(robot.dof))
    readings = []
    for _ in range(setup.configurations):
        q = np.clip(
            home + rng.uniform(-setup.spread, setup.spread, robot.dof), robot.lower, robot.upper
        )
        p_actual = robot.T_actual_tip(q).transformFrom(np.asarray(setup.target))
        seen = T_tracker.transformTo(T_planned_actual.transformFrom(p_actual))
        noisy = seen + setup.sigma * config.noise_scale * rng.normal(size=3)
        readings.append(
            PointTrackerReading("tracker", tuple(map(float, q)), tuple(map(float, noisy)))
        )
    return readings


def _true_pose(config: SimulationConfig, rng: np.random.Generator) -> gtsam.Pose3:
    if config.T_planned_actual is not None:
        return config.T_planned_actual.pose3()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0.0, config.max_angle)
    translation = rng.uniform(-config.max_translation, config.max_translation, size=3)
    return gtsam.Pose3(gtsam.Rot3.AxisAngle(axis, angle), translation)


def _grid(config: SimulationConfig, T_planned_actual: gtsam.Pose3, rng: np.random.Generator):
    """Grid points as recorded (survey noise) and the true touch poses, planned frame."""
    layout = config.grid
    T_planned_layout = T_planned_actual if layout.relative_to == "actual" else gtsam.Pose3()
    orientations = layout.orientations_layout()
    grid, targets = [], []
    for i, p_layout in enumerate(layout.points_layout()):
        R_planned_tip = T_planned_layout.rotation().compose(orientations[i])
        p_planned = T_planned_layout.transformFrom(p_layout)
        targets.append(gtsam.Pose3(R_planned_tip, p_planned))
        survey_error = survey_noise(config.survey_sigma, rng, scale=config.noise_scale)
        grid.append(
            GridPoint(
                id=f"g{i:02d}",
                position=tuple(float(c) for c in p_planned + survey_error),
                orientation_wxyz=(
                    tuple(float(c) for c in quaternion_wxyz_from_rot(R_planned_tip))
                    if layout.orientations
                    else None
                ),
                sigma=config.survey_sigma,
            )
        )
    return grid, targets


def _sensor_specs(config: SimulationConfig) -> dict:
    sensors = {}
    if config.encoder_sigma is not None:
        sensors["encoders"] = EncoderSpec(config.encoder_sigma)
    if config.camera is not None:
        sensors["camera"] = config.camera
    if config.laser is not None:
        sensors["laser"] = LaserSpec(config.laser.T_planned_laser, config.laser.sigma)
    if config.point_tracker is not None:
        setup = config.point_tracker
        stated = np.asarray(setup.target) + np.asarray(setup.stated_error)
        sensors["tracker"] = PointTrackerSpec(
            setup.T_planned_tracker,
            sigma=setup.sigma,
            target=tuple(map(float, stated)),
            target_sigma=setup.target_sigma,
        )
    return sensors


def _readings(config, robot, T_planned_actual, grid, targets, rng):
    camera = Camera.from_spec(config.camera) if config.camera is not None else None
    readings: list[Reading] = []
    images: dict[str, np.ndarray] = {}
    joints_true: dict[str, np.ndarray] = {}
    outliers: list[int] = []
    q_start = np.asarray(config.q_home, float) if config.q_home is not None else None
    for point, T_planned_target in zip(grid, targets, strict=True):
        T_actual_target = T_planned_actual.between(T_planned_target)
        q_true = robot.ik(T_actual_target, _toward(q_start, T_actual_target, robot))
        q_start = q_true
        joints_true[point.id] = q_true
        if config.encoder_sigma is not None:
            reading, gross = _encoder_reading(config, robot, point.id, q_true, rng)
            outliers += [len(readings)] if gross else []
            readings.append(reading)
        if camera is not None:
            p_camera = camera.T_actual_camera.transformTo(T_actual_target.translation())
            reading, gross = _camera_reading(config, camera, point.id, p_camera, rng, images)
            outliers += [len(readings)] if gross else []
            readings.append(reading)
    if config.laser is not None:
        readings.extend(_laser_readings(config, T_planned_actual, rng))
    return readings, images, joints_true, outliers


def _toward(q_start, T_actual_target: gtsam.Pose3, robot: Robot):
    """An IK start: the previous solution, with the waist turned toward the target."""
    if q_start is None:
        return None
    q = np.array(q_start, float)
    if robot.joint_names and robot.joint_names[0] == "waist":
        x, y, _ = T_actual_target.translation()
        q[0] = np.arctan2(y, x)
    return q


def _encoder_reading(config, robot, point_id, q_true, rng) -> tuple[EncoderReading, bool]:
    sigmas = np.broadcast_to(config.encoder_sigma, (robot.dof,))
    q, gross = encoder_noise(
        q_true, sigmas, rng, outliers=config.outliers, robot=robot, scale=config.noise_scale
    )
    if config.joint_offsets is not None:  # the encoders read the true joints less their offset
        q = readable(q - np.asarray(config.joint_offsets, dtype=float), robot)
    return EncoderReading("encoders", point_id, tuple(float(c) for c in q)), gross


def _camera_reading(
    config, camera: Camera, point_id, p_camera, rng, images
) -> tuple[CameraReading, bool]:
    pixel, _ = camera.project(p_camera)
    pixel, area, gross = camera_noise(
        pixel,
        camera.area_at_depth(p_camera[2]),
        camera.sigma_pixel,
        camera.sigma_area,
        rng,
        outliers=config.outliers,
        scale=config.noise_scale,
    )
    if not config.camera_images:
        pixel_xy = (float(pixel[0]), float(pixel[1]))
        return CameraReading("camera", point_id, pixel=pixel_xy, area=float(area)), gross
    return _image_reading(config, camera, point_id, pixel, area, rng, images), gross


def _image_reading(config, camera: Camera, point_id, pixel, area, rng, images) -> CameraReading:
    """Render the target where the noisy reading says it is.

    The sensor noise (and any outlier) is put into the target's position and size, so the
    detected pixel and area carry the set's sigma_pixel and sigma_area; ``image_noise``
    adds sensor read noise on top (grey levels), which costs PNG size.
    """
    from fusion.sensors.images import render_target_image

    p_camera_seen = camera.back_project(pixel, camera.depth_from_area(area))
    image = render_target_image(
        config.camera,
        p_camera_seen,
        noise_sigma=config.noise_scale * config.image_noise,
        blur_sigma=config.image_blur,
        rng=rng,
    )
    relative = f"images/{point_id}.png"
    images[relative] = image
    return CameraReading("camera", point_id, image=relative)


def _laser_readings(config, T_planned_actual, rng) -> list[LaserReading]:
    setup = config.laser
    T_planned_laser = setup.T_planned_laser.pose3()
    readings = []
    for _ in range(setup.repeats):
        for reflector in setup.reflectors:
            p_laser = T_planned_laser.transformTo(
                T_planned_actual.transformFrom(np.asarray(reflector))
            )
            p_laser = p_laser + laser_noise(setup.sigma, rng, scale=config.noise_scale)
            readings.append(
                LaserReading("laser", tuple(reflector), tuple(float(c) for c in p_laser))
            )
    return readings


def write_simulated_set(simulated: SimulatedSet, path: str | Path) -> Path:
    """Write the set (JSON) and its images (PNG, next to it) atomically; returns the path."""
    from fusion.files import write_bytes_atomic
    from fusion.format import write_calibration_set
    from fusion.sensors.images import encode_png

    path = Path(path)
    for relative, image in simulated.images.items():
        write_bytes_atomic(encode_png(image), path.parent / relative)
    cs = replace(simulated.calibration_set, base_dir=path.parent)
    write_calibration_set(cs, path)
    return path


def random_misplacements(
    n: int, seed: int, max_angle: float = np.pi, max_translation: float = 0.5
) -> list[gtsam.Pose3]:
    """n random base errors (uniform axis, angle up to max_angle, cube translation)."""
    rng = np.random.default_rng(seed)
    cfg = SimulationConfig(max_angle=max_angle, max_translation=max_translation)
    return [_true_pose(cfg, rng) for _ in range(n)]


def describe_config(config: SimulationConfig) -> str:
    """One line saying what a config simulates."""
    sensors = [
        s
        for s, on in (
            ("encoders", config.encoder_sigma),
            ("camera", config.camera),
            ("laser", config.laser),
        )
        if on is not None
    ]
    n = len(config.grid.points_layout())
    return f"{config.name}: {n} grid points, sensors {', '.join(sensors)}, seed {config.seed}"


def relocate(cs: CalibrationSet, T_planned_actual: gtsam.Pose3) -> CalibrationSet:
    """The same site seen from another base error: a set re-expressed under a new truth.

    For a set whose grid was laid out in the actual frame (``GridLayout.relative_to =
    "actual"``), moving the base moves the grid with it: encoder and camera readings stay
    as they are, the grid's planned coordinates become ``T_new T_old^-1`` of the old ones
    and the laser (fixed in the world) sees the reflectors where the new base puts them,
    with the same measurement noise. Equivalent to simulating again with the new truth and
    the same noise, at none of the inverse-kinematics cost.
    """
    T_old = cs.truth.pose3()
    T_move = T_planned_actual.compose(T_old.inverse())
    grid = tuple(_moved_point(point, T_move) for point in cs.grid)
    readings = tuple(_moved_reading(cs, r, T_old, T_planned_actual) for r in cs.measurements)
    return replace(
        cs, grid=grid, measurements=readings, truth=PoseRecord.from_pose3(T_planned_actual)
    )


def _moved_point(point: GridPoint, T_move: gtsam.Pose3) -> GridPoint:
    orientation = point.orientation_wxyz
    if orientation is not None:
        R = T_move.rotation().compose(PoseRecord((0, 0, 0), orientation).pose3().rotation())
        orientation = tuple(float(c) for c in quaternion_wxyz_from_rot(R))
    position = tuple(float(c) for c in T_move.transformFrom(np.asarray(point.position)))
    return replace(point, position=position, orientation_wxyz=orientation)


def _moved_reading(cs, reading: Reading, T_old, T_new) -> Reading:
    if not isinstance(reading, LaserReading):
        return reading
    T_planned_laser = cs.sensors[reading.sensor].T_planned_laser.pose3()
    reflector = np.asarray(reading.reflector)
    noise = np.asarray(reading.position) - T_planned_laser.transformTo(
        T_old.transformFrom(reflector)
    )
    moved = T_planned_laser.transformTo(T_new.transformFrom(reflector)) + noise
    return replace(reading, position=tuple(float(c) for c in moved))
