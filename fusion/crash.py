"""Crash logs: what a user sends us when the command meets a bug.

An exception that no input explains (not a :class:`~fusion.errors.FusionError`) is
written with its traceback, the command line and the versions of Python, the platform and
the libraries into ``fusion-crash-<time>-<pid>.log`` in ``$FUSION_CRASH_DIR`` (default:
the system's temporary folder); the command prints one line naming it.
"""

from __future__ import annotations

import os
import platform
import sys
import tempfile
import time
import traceback
from importlib import metadata
from pathlib import Path

#: The distributions whose versions a crash log lists.
LIBRARIES = (
    "fusion",
    "numpy",
    "scipy",
    "gtsam",
    "pin",
    "opencv-python-headless",
    "filterpy",
    "rosbags",
    "dask",
    "typer",
)


def versions() -> dict[str, str]:
    """Python, the platform and each library's version (``"not installed"`` if absent)."""
    found = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in LIBRARIES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found


def write_crash_log(exc: BaseException, argv: list[str]) -> Path | None:
    """Write the crash log of ``exc``; its path, or None when no folder would take it."""
    folder = Path(os.environ.get("FUSION_CRASH_DIR") or tempfile.gettempdir())
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = folder / f"fusion-crash-{stamp}-{os.getpid()}.log"
    lines = [
        "fusion crashed: this is a bug. Please send this file with the command's inputs.",
        f"command: fusion {' '.join(argv)}",
        *(f"{name}: {version}" for name, version in versions().items()),
        "",
        *traceback.format_exception(exc),
    ]
    try:
        folder.mkdir(parents=True, exist_ok=True)
        path.write_text("\n".join(line.rstrip("\n") for line in lines) + "\n", encoding="utf-8")
    except OSError:
        return None
    return path
