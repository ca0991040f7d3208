"""Errors the library raises for bad input.

Every error a user can cause is a :class:`FusionError`. Its message names the
file, the field (a JSON path such as ``measurements[12].joints``), the value
found and what was expected, so one line is enough to fix the input. The CLI
(:mod:`fusion.cli`) is the single place that turns these into exit code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

_MAX_VALUE_CHARS = 80


def _short(value: Any) -> str:
    text = repr(value)
    if len(text) > _MAX_VALUE_CHARS:
        # Cut the middle: the end of a long path (the file name) is what the user needs.
        half = (_MAX_VALUE_CHARS - 3) // 2
        text = text[:half] + "..." + text[-half:]
    return text


class FusionError(Exception):
    """Base class of every error caused by the user's input.

    Attributes are kept structured (``file``, ``path``, ``value``, ``expected``)
    so callers can act on them without parsing the message.
    """

    def __init__(
        self,
        problem: str,
        *,
        file: str | Path | None = None,
        path: str | None = None,
        value: Any = None,
        expected: str | None = None,
        show_value: bool = True,
    ) -> None:
        self.problem = problem
        self.file = str(file) if file is not None else None
        self.path = path
        self.value = value
        self.expected = expected
        parts = [p for p in (self.file, path) if p]
        where = ": ".join(parts)
        text = f"{where}: {problem}" if where else problem
        if show_value:
            text += f"; got {_short(value)}"
        if expected:
            text += f"; expected {expected}"
        super().__init__(text)

    def __reduce__(self):
        # As it is, not rebuilt from its message: errors cross to and from Dask workers.
        return (_restore, (type(self), str(self), dict(self.__dict__)))


def _restore(cls: type, text: str, state: dict) -> FusionError:
    error = cls.__new__(cls)
    Exception.__init__(error, text)
    error.__dict__.update(state)
    return error


class SetFormatError(FusionError):
    """A calibration set or result does not follow the file format (version 1)."""


class JointReadingError(SetFormatError):
    """A recorded joint value lies outside its joint's URDF limits, beyond the tolerance
    (:meth:`fusion.robot.Robot.limit_violation`): degrees where radians are due, another
    joint order, a reading the arm cannot give.

    Attributes (besides FusionError's): ``joint`` (its name), ``joint_value``, ``lower`` and
    ``upper`` (the range the value was held to, in ``unit``), ``tolerance`` (the margin
    allowed beyond it, in ``unit``), ``limited`` (False: the URDF gives the joint no limits
    and the range is a number of turns) and ``degrees`` (True when the readings look like
    degrees).
    """

    def __init__(
        self,
        *,
        joint: str,
        value: float,
        lower: float,
        upper: float,
        tolerance: float,
        unit: str,
        limited: bool = True,
        degrees: bool = False,
        note: str | None = None,
        file: str | Path | None = None,
        path: str | None = None,
        turns: float | None = None,
    ) -> None:
        self.joint = joint
        self.joint_value = float(value)
        self.lower, self.upper, self.tolerance = float(lower), float(upper), float(tolerance)
        self.unit = unit
        self.limited = limited
        self.degrees = degrees
        where = f"[{self.lower:.6g}, {self.upper:.6g}] {unit}"
        if limited:
            problem = f"joint {joint!r} outside its URDF limits"
            expected = f"a value within {where} (its URDF limits, to {tolerance:.3g} {unit})"
        else:
            problem = f"joint {joint!r} beyond {turns:g} turns"
            expected = (
                f"a value within {where} (the URDF gives no limits: at most {turns:g} turns "
                f"either way, to {tolerance:.3g} {unit}; a reading a whole turn on is the "
                "same pose, wrap it)"
            )
        if note:
            expected += f"; {note}"
        super().__init__(
            problem, file=file, path=path, value=round(self.joint_value, 9), expected=expected
        )


class ModelError(FusionError):
    """A robot model (URDF, tip frame, joint names) cannot be used as given."""


class ImageError(FusionError):
    """A camera image cannot be read, or holds no usable target."""


class FileRefused(FusionError):
    """A file an input refers to is refused: outside the set's folder, not a regular
    file, or larger than its size limit (:class:`fusion.files.FilePolicy`)."""


class CheiralityError(FusionError):
    """A point that a camera should see lies behind it (depth <= 0)."""


class OutputError(FusionError):
    """An output cannot be written where asked (e.g. it would overwrite the input)."""


class DegenerateGrid(FusionError):
    """The calibration points cannot determine the base error (too few, or collinear)."""


class UsageError(FusionError):
    """A command was called with options that do not fit together."""


class JointLimitError(FusionError):
    """A joint would leave its limits along a motion.

    Attributes (besides FusionError's): ``time`` [s] along the motion, ``joint`` (its name),
    ``joint_value`` [rad or m] and ``limit`` (the bound crossed), ``before_motion`` (True when
    found by a check before the robot moves).
    """

    def __init__(
        self,
        *,
        time: float,
        joint: str,
        value: float,
        lower: float,
        upper: float,
        before_motion: bool = False,
    ) -> None:
        self.time = float(time)
        self.joint = joint
        self.joint_value = float(value)
        self.limit = float(upper if value > upper else lower)
        self.before_motion = before_motion
        side = "upper" if value > upper else "lower"
        when = "would leave" if before_motion else "leaves"
        super().__init__(
            f"{when} its limits at t = {self.time:.4f} s ({side} limit {self.limit:.6g})",
            path=f"joint {joint}",
            value=round(self.joint_value, 6),
            expected=f"a value within [{lower:.6g}, {upper:.6g}]",
        )
