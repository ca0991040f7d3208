"""The options of the ``fusion`` commands, each declared once.

A command's options are the fields of a frozen dataclass here, each made by
:func:`option`: its default, help text, bounds and flags. :mod:`fusion.cli` turns every
field into an option of the command and hands the command's tool one object
(:func:`fusion.tools.simulate.simulate_set` takes a :class:`SimulateOptions`); a caller
from Python builds the same object, with the same defaults. The values are as the
command line gives them (a pose is ``"x,y,z,phi,theta,psi"``, a list is comma-separated
text); the tools parse them.

They are kept apart from the tools because the command line reads every command's
options when it starts: this module loads nothing slow (the report's matplotlib, the
online filter's SciPy, YAML), so neither ``fusion --help`` nor ``fusion stream`` waits
for a tool it does not run.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from fusion.data import ROBOTS
from fusion.estimators.registry import EstimatorName, RobustLoss, help_text
from fusion.evaluation.synthesis import PRESETS
from fusion.recordings.pairing import PairingRules
from fusion.recordings.tables import ANGLE_UNITS, LENGTH_UNITS


def option(
    default: Any = MISSING,
    *,
    help: str,
    flags: tuple[str, ...] = (),
    min: float | None = None,
    max: float | None = None,
    metavar: str | None = None,
) -> Any:
    """A dataclass field that is a command-line option.

    Args:
        default: the value when the option is not given; none makes the option required.
        help: the option's help text.
        flags: its names on the command line (default: ``--`` and the field's name, with
            ``-`` for ``_``).
        min, max: bounds of a number, checked by the command line.
        metavar: how the help shows its value.
    """
    metadata = {"help": help, "flags": flags, "min": min, "max": max, "metavar": metavar}
    return field(default=default, metadata=metadata)


def comma_list(text: str) -> list[str]:
    """A comma-separated option value (``"base,target"``) as its items, blanks dropped."""
    return [item.strip() for item in text.split(",") if item.strip()]


# -- options several commands share ---------------------------------------------------------

ROBOT_HELP = (
    f"A packaged robot instead of a URDF: one of {', '.join(sorted(ROBOTS))} "
    "(the example-robot-data package: pip install 'fusion[robots]')."
)


def robot_option() -> Any:
    """``--robot NAME``: a packaged robot (:data:`fusion.data.ROBOTS`) instead of a URDF."""
    return option(None, help=ROBOT_HELP)


def expected_noise_option() -> Any:
    """``--expected-noise`` of calibrate and compare (:mod:`fusion.sensors.plausible`)."""
    return option(
        None,
        metavar="SENSOR=VALUE",
        help="The noise a sensor should show, for the verdict: SENSOR=VALUE (SI: m, rad, "
        "px; admits VALUE/3..3 VALUE), SENSOR.QUANTITY=VALUE (sigma, sigma_position, "
        "sigma_rotation, sigma_pixel) or SENSOR=LOW:HIGH. Repeatable; overrides the "
        "set's sensors.<name>.expected_noise. Default: that, else the sensor kind's "
        "plausible range (docs/calibration-set-format.md, Verdicts).",
    )


@dataclass(frozen=True)
class PairingOptions:
    """The pairing rules of a recording (``fusion import rosbag``, ``fusion stream
    --bag``), with :class:`~fusion.recordings.pairing.PairingRules`' defaults."""

    static_window: float = option(
        PairingRules.static_window,
        min=0.0,
        help="Window around a reading the robot must stand still [s].",
    )
    max_joint_speed: float = option(
        PairingRules.max_joint_speed,
        min=0.0,
        help="Fastest joint speed still counted as still [rad/s].",
    )
    sync_tolerance: float = option(
        PairingRules.sync_tolerance,
        min=0.0,
        help="Largest gap between a stamp and the nearest joint state [s].",
    )

    def rules(self) -> PairingRules:
        """The rules the pairing applies."""
        return PairingRules(self.static_window, self.max_joint_speed, self.sync_tolerance)


# -- fusion calibrate --------------------------------------------------------------------------

#: What to do with directions the readings do not determine.
Unobservable = StrEnum("Unobservable", {name: name for name in ("prior", "fix", "error")})


@dataclass(frozen=True)
class CalibrateOptions:
    """The options of ``fusion calibrate`` (:func:`fusion.tools.calibrate.calibrate_command`)."""

    estimator: EstimatorName = option(EstimatorName.graph, help=f"The estimator: {help_text()}.")
    sensors: str | None = option(
        None, help="Comma-separated sensor names or types to use (default: all in the set)."
    )
    robust: RobustLoss = option(
        RobustLoss.none, help="Robust loss of the graph (GNC: truncated least squares)."
    )
    unknowns: str = option(
        "base",
        help="Comma-separated unknowns to estimate: base (always), target (each tool "
        "tracker's target on the tool), joint-offsets (the encoders' zero offsets), "
        "joint-origins (each joint's URDF origin, 6 parameters), both from the readings "
        "at recorded joints; sensors (where each camera, laser and tracker stands); "
        "beyond base, the graph only.",
    )
    unobservable: Unobservable = option(
        Unobservable.prior,
        help="Directions the readings do not determine: held by the priors and reported "
        "(prior), the unknowns carrying them held at their priors (fix), or refused (error).",
    )
    cross_validate: int = option(
        0,
        min=0,
        help="K-fold cross-validation (K >= 2): each fold's pose-tracker readings "
        "predicted by the fit to the others; in the summary and the result's "
        "fit.cross_validation. 0: none.",
    )
    seed: int = option(0, min=0, help="Seed of the cross-validation folds.")
    workers: int | None = option(
        None,
        min=1,
        help="Several sets: calibrate them on a local Dask cluster of this many processes "
        "(default: one per core, at most one per set; 1: one after the other here), a "
        "few sets a task (about 8 tasks a process, at most 25 sets), each task's results "
        "written as it finishes.",
    )
    scheduler: str | None = option(
        None, help="Several sets: a running Dask scheduler (tcp://host:port) to use."
    )
    expected_noise: list[str] | None = expected_noise_option()


# -- fusion stream -----------------------------------------------------------------------------


@dataclass(frozen=True)
class StreamOptions:
    """The options of ``fusion stream`` (:func:`fusion.tools.stream.stream_command`),
    besides the pairing rules of ``--bag``."""

    set_path: Path = option(flags=("--set",), help="The calibration set describing the site.")
    state: Path | None = option(
        None,
        help="Filter state file: restored at start if it exists, saved after every line "
        "(atomically, with a checksum), locked while the stream runs. After a kill, feed "
        "the same stream again (lines already applied are checked and skipped) or only "
        "the lines after lines_done.",
    )
    gate: float = option(0.999, min=0.0, max=1.0, help="Chi-square gate probability per update.")
    output: Path | None = option(
        None, flags=("-o", "--output"), help="Calibration result written at end of input."
    )
    bag: list[Path] | None = option(
        None,
        help="Replay a ROS recording instead of stdin (ROS 1 .bag files, or a ROS 2 bag "
        "folder): its tracker readings paired as by 'fusion import rosbag'.",
    )
    joint_topic: str = option("/joint_states", help="With --bag: the JointState topic.")
    point_tracker: str | None = option(None, help="With --bag: a PointStamped tracker topic.")
    pose_tracker: str | None = option(None, help="With --bag: a PoseStamped tracker topic.")


# -- fusion simulate ---------------------------------------------------------------------------

#: The simulator's presets, the choices of ``--preset``.
Preset = StrEnum("Preset", {name: name for name in PRESETS})


@dataclass(frozen=True)
class SimulateOptions:
    """The options of ``fusion simulate`` (:func:`fusion.tools.simulate.simulate_set`);
    None leaves the preset's value."""

    preset: Preset | None = option(
        None, help="Start from a preset (the paper's, or a real robot's)."
    )
    seed: int | None = option(None, help="Seed of the noise and misplacement.")
    robot: str | None = robot_option()
    urdf: str | None = option(None, help="Robot URDF (next to -o, or in models/).")
    tip_frame: str | None = option(None, help="Tip frame of the URDF.")
    rows: int | None = option(None, min=1, help="Grid rows (along x).")
    cols: int | None = option(None, min=1, help="Grid columns (along y).")
    spacing: float | None = option(None, min=0.0, help="Grid spacing [m].")
    centre: str | None = option(None, help="Grid centre 'x,y,z' [m].")
    levels: str | None = option(
        None, help="Comma-separated level heights [m]; two for a two-level grid."
    )
    grid_in_actual: bool = option(
        False, help="Lay the grid out in the actual frame (where the base reaches)."
    )
    orientations: bool | None = option(None, help="Give grid points a touch orientation.")
    misplacement: str | None = option(
        None, help="True T_planned_actual 'x,y,z,phi,theta,psi' [m, rad]; random if omitted."
    )
    max_angle: float | None = option(None, help="Random misplacement: max angle [rad].")
    max_translation: float | None = option(
        None, help="Random misplacement: max translation per axis [m]."
    )
    sensors: str | None = option(None, help="Comma-separated sensors: encoders,camera,laser.")
    images: bool | None = option(None, help="Camera readings as rendered images.")
    survey_sigma: float | None = option(None, min=0.0, help="Grid survey sigma [m].")
    outliers: float | None = option(None, min=0.0, max=1.0, help="Fraction of gross outliers.")
    noise_scale: float | None = option(
        None, min=0.0, help="Multiplies every noise draw (0: noise-free)."
    )


# -- fusion compare ----------------------------------------------------------------------------


@dataclass(frozen=True)
class CompareOptions:
    """The options of ``fusion compare`` (:func:`fusion.tools.compare.compare_command`)."""

    estimators: str = option(
        "newton,closed-form,graph,ekf",
        help="Comma-separated estimators (graph:huber, graph:cauchy or graph:gnc for a "
        f"robust graph); {help_text()}.",
    )
    sensors: list[str] | None = option(
        None,
        help="Sensor subsets to compare: subsets separated by ';', the sensors of a "
        "subset (names or types) by ','; 'all' is every sensor of the set. Repeatable. "
        "E.g. --sensors 'encoders;camera;laser;all' compares each sensor alone and "
        "fused. Default: all.",
    )
    trials: int = option(
        0, help="Monte Carlo trials per set with a truth (noise re-drawn); 0: none."
    )
    seed: int = option(0, help="Seed of the Monte Carlo noise (>= 0).")
    scheduler: str | None = option(
        None,
        help="dask scheduler address (tcp://host:port) to run the Monte Carlo on; "
        "default: a local cluster of one process per core.",
    )
    serial: bool = option(False, help="Run the Monte Carlo in this process (also below 8 trials).")
    outliers: float | None = option(
        None, help="Inject gross errors into this fraction of the Monte Carlo readings."
    )
    unknowns: str = option(
        "base",
        help="Comma-separated unknowns every estimate estimates, as for calibrate (base, "
        "target, joint-offsets, joint-origins, sensors); estimators that estimate the "
        "base only are then reported unavailable. The Monte Carlo estimates the same "
        "unknowns, each trial drawing their truth from their priors, and reports RMSE, "
        "Cramér-Rao bound and efficiency of each parameter and the NEES of them all.",
    )
    cross_validate: int = option(
        0,
        help="K >= 2: cross-validate every estimate of a set with pose-tracker readings "
        "over K folds (seeded by --seed); 0: none.",
    )
    expected_noise: list[str] | None = expected_noise_option()
    progress: bool | None = option(
        None, help="Progress bar on stderr (default: when stderr is a terminal)."
    )


# -- fusion import -----------------------------------------------------------------------------


@dataclass(frozen=True)
class IndustrialCalibrationOptions:
    """The options of ``fusion import industrial-calibration``
    (:func:`fusion.tools.imports.industrial_calibration_command`)."""

    urdf: str = option(
        "two_axis_positioner.urdf", help="The robot's URDF (next to -o, or in models/)."
    )
    robot: str | None = robot_option()
    tip_frame: str = option("tool0", help="The frame the target is mounted on.")
    joints: str = option("j1,j2", help="Comma-separated joint names, in target_joints order.")


@dataclass(frozen=True)
class RosbagOptions:
    """The options of ``fusion import rosbag`` (:func:`fusion.tools.imports.rosbag_command`),
    besides the pairing rules."""

    tip: str = option(help="The frame the tracker's target is mounted on.")
    joint_topic: str = option("/joint_states", help="sensor_msgs/msg/JointState topic.")
    point_tracker: str | None = option(
        None, help="geometry_msgs/msg/PointStamped topic of a point tracker."
    )
    pose_tracker: str | None = option(
        None,
        help="geometry_msgs/msg/PoseStamped or PoseWithCovarianceStamped topic of a pose "
        "tracker (the covariance becomes the reading's).",
    )
    urdf: Path | None = option(
        None, help="The robot's URDF (default: the bag's /robot_description)."
    )
    robot: str | None = robot_option()
    tracker_frame_pose: str | None = option(
        None,
        help="The tracker's pose in the planned frame, 'x,y,z,phi,theta,psi' [m, rad, "
        "R = Rz(phi) Ry(theta) Rx(psi)]; default: the planned frame is the tracker's.",
    )
    laser: str | None = option(
        None,
        help="geometry_msgs/msg/PointStamped topic of a laser tracker on base reflectors "
        "(needs --reflectors and --laser-sigma).",
    )
    reflectors: Path | None = option(
        None, help="YAML: reflector name -> [x, y, z] [m] on the robot's base (actual frame)."
    )
    laser_sigma: float | None = option(None, min=0.0, help="The laser's 1-sigma per axis [m].")
    laser_pose: str | None = option(
        None,
        help="The laser's pose in the planned frame, 'x,y,z,phi,theta,psi' [m, rad] "
        "(needed with a tracker; without one the planned frame is the laser's).",
    )


#: The choices of ``fusion import csv``'s ``--format`` and units.
CsvFormat = StrEnum("CsvFormat", {"tracker_joints": "tracker-joints"})
LengthUnit = StrEnum("LengthUnit", {unit: unit for unit in LENGTH_UNITS})
AngleUnit = StrEnum("AngleUnit", {unit: unit for unit in ANGLE_UNITS})


@dataclass(frozen=True)
class CsvOptions:
    """The options of ``fusion import csv`` (:func:`fusion.tools.imports.csv_command`)."""

    tip: str = option(help="The frame the tracker's target is mounted on.")
    length_unit: LengthUnit = option(help="Unit of x, y, z, sigmas and prismatic joints.")
    angle_unit: AngleUnit = option(help="Unit of the joints and sigma_rotation.")
    format: CsvFormat = option(
        CsvFormat.tracker_joints,
        help="tracker-joints: columns time, one per joint (the URDF's names), x y z, "
        "optional qw qx qy qz (a pose tracker), optional sigma or sigma_position and "
        "sigma_rotation.",
    )
    urdf: Path | None = option(None, help="The robot's URDF.")
    robot: str | None = robot_option()
    tracker_frame_pose: str | None = option(
        None,
        help="The tracker's pose in the planned frame, 'x,y,z,phi,theta,psi' [m, rad]; "
        "default: the planned frame is the tracker's.",
    )


# -- fusion export -----------------------------------------------------------------------------

#: The choices of ``fusion export --format``.
ExportFormat = StrEnum("ExportFormat", {"urdf": "urdf", "tf_yaml": "tf-yaml"})


@dataclass(frozen=True)
class ExportOptions:
    """The options of ``fusion export`` (:func:`fusion.tools.export.export_command`)."""

    urdf: Path | None = option(
        None, help="The robot's URDF to rewrite (default: the one the result names)."
    )
    robot: str | None = robot_option()
    format: ExportFormat = option(
        ExportFormat.urdf,
        help="urdf: the URDF with the base, joint corrections, targets and sensor poses "
        "folded in; tf-yaml: the base, targets and sensors as static transforms (a result "
        "with joint offsets or origin corrections is refused: use urdf).",
    )
