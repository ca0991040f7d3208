"""The options of the ``fusion`` commands, each declared once.

A command's options are the fields of a frozen dataclass in its tool module (e.g.
:class:`fusion.tools.simulate.SimulateOptions`), each made by :func:`option`: its
default, help text, limits and flags. :mod:`fusion.cli` turns every field into an option
of the command and hands the tool one object; a caller from Python builds the same
object, with the same defaults. The command line reads every command's options when it
starts, so a tool module that holds options imports its slow dependencies (the report,
the online filter) inside the functions that use them.

Options two commands share are declared here: ``--robot`` (:func:`robot_option`),
``--expected-noise`` (:func:`expected_noise_option`) and a recording's pairing rules
(:class:`PairingOptions`).
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field
from typing import Any

from fusion.data import ROBOTS
from fusion.recordings.pairing import PairingRules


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
