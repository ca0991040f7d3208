"""``fusion simulate``: a synthetic calibration set from a preset and the options changed.

The tool layer between the simulator (:mod:`fusion.evaluation.synthesis`) and the command:
the command's options (:class:`~fusion.tools.options.SimulateOptions`), parsed from text
(``"x,y,z"`` vectors, comma-separated sensors), are applied on top of a paper preset or
the default configuration, and the set and its images are written next to each other.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np

from fusion.data import ROBOT_SCHEME, robot_urdf
from fusion.errors import UsageError
from fusion.evaluation import synthesis as sim
from fusion.files import refuse_existing
from fusion.format.calibration_set import portable_urdf
from fusion.format.records import CalibrationSet, PoseRecord, resolve_urdf
from fusion.geometry import pose_from_rpy_zyx
from fusion.sensors import SENSOR_TYPES
from fusion.tools.options import SimulateOptions


def simulation_config(options: SimulateOptions) -> sim.SimulationConfig:
    """The simulator's configuration: the preset (or default) with the options applied.

    Raises:
        UsageError: a malformed vector or an unknown sensor.
    """
    if options.preset:
        config = sim.preset(options.preset)
    else:
        config = sim.SimulationConfig(q_home=sim.ZEBRA_ZERO_HOME)
    grid_options = (options.rows, options.cols, options.spacing, options.centre, options.levels)
    grid = config.grid
    if grid is None and not any(o is not None for o in grid_options):
        return _with_sensors(_changed(config, options, None), options.sensors)
    grid = replace(
        grid or sim.GridLayout(),
        rows=options.rows or grid.rows,
        cols=options.cols or grid.cols,
        spacing=(options.spacing, options.spacing) if options.spacing is not None else grid.spacing,
        centre=_csv_floats(options.centre, 3, "--centre") or grid.centre,
        levels=_csv_floats(options.levels, None, "--levels") or grid.levels,
        relative_to="actual" if options.grid_in_actual else grid.relative_to,
        orientations=grid.orientations if options.orientations is None else options.orientations,
    )
    return _with_sensors(_changed(config, options, grid), options.sensors)


def _changed(
    config: sim.SimulationConfig, options: SimulateOptions, grid: sim.GridLayout | None
) -> sim.SimulationConfig:
    urdf, tip_frame = options.urdf, options.tip_frame
    if options.robot is not None:
        urdf = f"{ROBOT_SCHEME}{options.robot}"
        tip_frame = tip_frame or robot_urdf(options.robot)[1]
    changes = {
        "grid": grid,
        "seed": options.seed,
        "urdf": urdf,
        "tip_frame": tip_frame,
        "max_angle": options.max_angle,
        "max_translation": options.max_translation,
        "camera_images": options.images,
        "survey_sigma": options.survey_sigma,
        "noise_scale": options.noise_scale,
        "outliers": sim.Outliers(options.outliers) if options.outliers is not None else None,
    }

    pose_values = _csv_floats(options.misplacement, 6, "--misplacement")
    if pose_values is not None:
        changes["T_planned_actual"] = PoseRecord.from_pose3(
            pose_from_rpy_zyx(pose_values[:3], pose_values[3:])
        )
    elif options.preset is None:
        changes["T_planned_actual"] = None
    other_arm = urdf is not None and urdf != config.urdf
    config = replace(config, **{k: v for k, v in changes.items() if v is not None})
    if other_arm:  # the preset's home pose and joint order mean nothing to another arm
        config = replace(config, q_home=None, joint_names=None)
    return config


def simulate_set(output: Path, options: SimulateOptions, *, force: bool = False) -> CalibrationSet:
    """Simulate a set with ``options`` and write it (and its images) to ``output``.

    Raises:
        OutputError: ``output`` exists and ``force`` is not given.
        UsageError: a bad option.
    """
    config = simulation_config(options)
    refuse_existing(output, force)
    simulated = sim.simulate(config, base_dir=output.parent)
    if options.urdf is not None:  # the user's file: the set names it, or a copy, inside
        cs = simulated.calibration_set
        urdf = resolve_urdf(options.urdf, output.parent, trusted=True)
        robot = replace(cs.robot, urdf=portable_urdf(urdf, output.parent))
        simulated = replace(simulated, calibration_set=replace(cs, robot=robot))
    sim.write_simulated_set(simulated, output)
    return simulated.calibration_set


def simulate_command(output: Path, options: SimulateOptions, *, force: bool = False) -> str:
    """``fusion simulate``: :func:`simulate_set`; returns the line to print."""
    cs = simulate_set(output, options, force=force)
    return f"wrote {output}: {len(cs.grid)} grid points, {len(cs.measurements)} readings"


def parse_pose(text: str | None, option: str) -> gtsam.Pose3 | None:
    """``"x,y,z,phi,theta,psi"`` [m, rad, R = Rz(phi) Ry(theta) Rx(psi)] as a pose."""
    values = _csv_floats(text, 6, option)
    return None if values is None else pose_from_rpy_zyx(values[:3], values[3:])


def _csv_floats(text: str | None, n: int | None, option: str) -> tuple[float, ...] | None:
    """``"a,b,c"`` as floats (``n`` of them, any count when None), or None for no text."""
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if not values or (n is not None and len(values) != n) or not all(np.isfinite(values)):
        count = "numbers" if n is None else f"{n} numbers"
        raise UsageError(
            "bad option value", path=option, value=text, expected=f"comma-separated {count}"
        )
    return values


def _with_sensors(config: sim.SimulationConfig, sensors: str | None) -> sim.SimulationConfig:
    if sensors is None:
        return config
    wanted = {s.strip() for s in sensors.split(",") if s.strip()}
    unknown = wanted - set(SENSOR_TYPES)
    if unknown or not wanted:
        raise UsageError(
            "unknown sensor",
            path="--sensors",
            value=sensors,
            expected=f"some of {','.join(SENSOR_TYPES)}",
        )
    return replace(
        config,
        encoder_sigma=(config.encoder_sigma or 5e-4) if "encoders" in wanted else None,
        camera=(config.camera or sim.default_camera_spec()) if "camera" in wanted else None,
        laser=(config.laser or sim.LaserSetup()) if "laser" in wanted else None,
    )
