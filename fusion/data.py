"""Where the shipped robot models and datasets live, in a checkout and when installed.

A wheel carries ``models/`` and ``datasets/`` inside the package (``fusion/_data``);
a checkout (or an editable install) has them at the repository root.
"""

from __future__ import annotations

from pathlib import Path

from fusion.errors import UsageError

_PACKAGE_DIR = Path(__file__).resolve().parent


def _shipped(name: str) -> Path:
    installed = _PACKAGE_DIR / "_data" / name
    if installed.is_dir():
        return installed
    return _PACKAGE_DIR.parent / name


def models_dir() -> Path:
    """Folder of the shipped URDF models (``models/``)."""
    return _shipped("models")


def datasets_dir() -> Path:
    """Folder of the shipped calibration sets (``datasets/``)."""
    return _shipped("datasets")


#: Robots of the ``example-robot-data`` package (the optional extra ``robots``) by the
#: name ``--robot`` and a set's ``"urdf": "robot:<name>"`` take: the URDF in the package's
#: ``robots/`` folder and the tool frame a tracker target is mounted on by default.
ROBOTS = {
    "ur3": ("ur_description/urdf/ur3_robot.urdf", "tool0"),
    "ur5": ("ur_description/urdf/ur5_robot.urdf", "tool0"),
    "ur10": ("ur_description/urdf/ur10_robot.urdf", "tool0"),
    "panda": ("panda_description/urdf/panda.urdf", "panda_hand_tcp"),
}
#: How a set names a packaged robot instead of a URDF file.
ROBOT_SCHEME = "robot:"


class RobotNotFound(UsageError):
    """A robot name that is not known, or whose package is not installed (``--robot``)."""


def robot_urdf(name: str) -> tuple[Path, str]:
    """The URDF of a packaged robot and its default tip frame.

    Raises:
        RobotNotFound: the name is not one of :data:`ROBOTS`, or ``example-robot-data`` is
            not installed (``pip install 'fusion[robots]'``).
    """
    if name not in ROBOTS:
        raise RobotNotFound(
            "unknown robot", path="--robot", value=name, expected=f"one of {sorted(ROBOTS)}"
        )
    from importlib.metadata import PackageNotFoundError, distribution

    try:
        robots = distribution("example-robot-data").locate_file(
            "cmeel.prefix/share/example-robot-data/robots"
        )
    except PackageNotFoundError:
        raise RobotNotFound(
            "the robot needs the example-robot-data package",
            path="--robot",
            value=name,
            expected="pip install 'fusion[robots]'",
        ) from None
    relative, tip = ROBOTS[name]
    path = Path(str(robots)) / relative
    if not path.is_file():
        raise RobotNotFound(
            f"{path} is missing from example-robot-data",
            path="--robot",
            value=name,
            expected="a complete example-robot-data install",
        )
    return path, tip
