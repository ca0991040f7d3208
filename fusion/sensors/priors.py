"""What is known of every unknown before calibration: the priors, and their defaults.

Each unknown beyond the base (:class:`~fusion.sensors.base.Unknown`) starts at the value the
set states, with a prior 1-sigma per tangent axis: the set's own where it states one
(format version 2: ``robot.joint_offsets``, ``robot.joint_origins``, a sensor's
``registration``, a tracker's ``target`` sigmas), else the defaults here. The factor graph
puts each as a prior factor; the Monte Carlo draws a truth from them
(:func:`draw_truth`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gtsam
import numpy as np

from fusion.format.records import (
    PointTrackerSpec,
    PoseTrackerSpec,
    RobotSpec,
    SensorSpec,
)
from fusion.format.sensor_types import REGISTRATION_FIELDS
from fusion.robot import Robot
from fusion.sensors.base import MeasurementModel, Unknown

#: Prior 1-sigma of a sensor's registration when the set states none [m, rad]: a sensor
#: placed on site by hand and not surveyed; a surveyed one states its own.
DEFAULT_REGISTRATION_SIGMA_POSITION = 0.05
DEFAULT_REGISTRATION_SIGMA_ROTATION = 0.05


def registration_unknown(
    sensor: str,
    T_sensor: gtsam.Pose3,
    sigma_position: float | None = None,
    sigma_rotation: float | None = None,
    *,
    frame: str = "planned",
) -> Unknown:
    """The unknown ``registration:<sensor>``: the sensor's pose in ``frame`` (``planned``,
    or ``actual`` for a camera on the base) as stated, and its prior."""
    sigma_p = sigma_position or DEFAULT_REGISTRATION_SIGMA_POSITION
    sigma_r = sigma_rotation or DEFAULT_REGISTRATION_SIGMA_ROTATION
    sigma = np.array([sigma_r] * 3 + [sigma_p] * 3)
    return Unknown(f"registration:{sensor}", "pose", T_sensor, sigma, frame=frame)


#: Prior 1-sigma of a tracker's target when the set states none: a weak prior, there only
#: to keep the problem proper; the readings determine the target [m, rad].
DEFAULT_TARGET_SIGMA_POSITION = 1.0
DEFAULT_TARGET_SIGMA_ROTATION = np.pi
#: Prior 1-sigma of each encoder's zero offset [rad] when estimated (--unknowns
#: joint-offsets): loose enough for any mounted encoder, tight enough to hold an offset
#: the readings cannot tell from the base (it then stays near zero and is reported).
DEFAULT_JOINT_OFFSET_SIGMA = 0.1
#: Prior 1-sigma of each joint origin's correction when estimated (--unknowns
#: joint-origins) [rad, m]: a machined origin is off by millimetres, not centimetres.
DEFAULT_ORIGIN_SIGMA_ROTATION = 0.005
DEFAULT_ORIGIN_SIGMA_POSITION = 0.005


def target_of(name: str, spec: PointTrackerSpec | PoseTrackerSpec) -> Unknown:
    """The unknown ``target:<name>`` of a tracker: its nominal value and prior sigma."""
    if isinstance(spec, PointTrackerSpec):
        sigma = spec.target_sigma or DEFAULT_TARGET_SIGMA_POSITION
        target = np.array(spec.target)
        return Unknown(f"target:{name}", "point", target, np.full(3, sigma), frame="tip")
    sigma_p = spec.target_sigma_position or DEFAULT_TARGET_SIGMA_POSITION
    sigma_r = spec.target_sigma_rotation or DEFAULT_TARGET_SIGMA_ROTATION
    sigma = np.array([sigma_r] * 3 + [sigma_p] * 3)
    return Unknown(f"target:{name}", "pose", spec.T_tip_target.pose3(), sigma, frame="tip")


def joint_origins_of(robot: Robot, spec: RobotSpec | None = None) -> Unknown:
    """The unknown ``joint-origins``: per joint, a correction ``[omega, v]`` of its URDF
    origin (``origin Exp(delta)``), nominal zero (:meth:`Robot.tip_with_corrections`),
    with the prior the set's ``robot.joint_origins`` states (else the defaults)."""
    sigma_p = (spec and spec.origin_sigma_position) or DEFAULT_ORIGIN_SIGMA_POSITION
    sigma_r = (spec and spec.origin_sigma_rotation) or DEFAULT_ORIGIN_SIGMA_ROTATION
    per_joint = [sigma_r] * 3 + [sigma_p] * 3
    axes = tuple(
        f"{joint}.{axis}"
        for joint in robot.joint_names
        for axis in ("omega_x", "omega_y", "omega_z", "v_x", "v_y", "v_z")
    )
    return Unknown(
        "joint-origins",
        "vector",
        np.zeros(6 * robot.dof),
        np.tile(per_joint, robot.dof),
        axes=axes,
    )


def joint_offsets_of(robot: Robot, spec: RobotSpec | None = None) -> Unknown:
    """The unknown ``joint-offsets``: each encoder's zero offset [rad], nominal zero, with
    the prior the set's ``robot.joint_offsets`` states (else the default)."""
    sigma = spec.joint_offset_sigma if spec is not None else None
    return Unknown(
        "joint-offsets",
        "vector",
        np.zeros(robot.dof),
        np.broadcast_to(
            np.asarray(DEFAULT_JOINT_OFFSET_SIGMA if sigma is None else sigma, float), robot.dof
        ).copy(),
        axes=tuple(robot.joint_names),
    )


def registration_of(name: str, spec: SensorSpec) -> Unknown:
    """The unknown ``registration:<name>``: the sensor's pose as the set states it
    (:data:`~fusion.format.sensor_types.REGISTRATION_FIELDS`) and its prior."""
    return registration_unknown(
        name,
        getattr(spec, REGISTRATION_FIELDS[spec.type]).pose3(),
        spec.registration_sigma_position,
        spec.registration_sigma_rotation,
        frame="actual" if spec.type == "camera" else "planned",
    )


def unknowns_of(models: Sequence[MeasurementModel]) -> dict[str, Unknown]:
    """Every unknown the readings depend on, by name, as the set states it."""
    return {u.name: u for m in models for u in m.unknowns}


def draw_truth(unknowns: Mapping[str, Unknown], rng: np.random.Generator) -> dict[str, Any]:
    """A value of each unknown drawn from its prior: ``nominal Exp(sigma n)`` for a pose,
    ``nominal + sigma n`` for a point or vector (``n`` standard normal)."""
    truth: dict[str, Any] = {}
    for name, unknown in unknowns.items():
        step = unknown.prior_sigma * rng.normal(size=unknown.dim)
        if unknown.kind == "pose":
            truth[name] = unknown.nominal.compose(gtsam.Pose3.Expmap(step))
        else:
            truth[name] = np.asarray(unknown.nominal, dtype=float) + step
    return truth
