"""Where the shipped robot models and datasets live, in a checkout and when installed.

A wheel carries ``models/`` and ``datasets/`` inside the package (``fusion/_data``);
a checkout (or an editable install) has them at the repository root.
"""

from __future__ import annotations

from pathlib import Path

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
