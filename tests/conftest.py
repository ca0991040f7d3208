"""Shared fixtures and hypothesis strategies for poses (near-identity, generic, > 170 deg)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import gtsam
import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

import fusion
from fusion.data import models_dir
from fusion.evaluation.synthesis import SimulatedSet, preset, simulate
from fusion.robot import Robot

#: The package's sources, hashed when the suite starts (its modules are imported then).
_SOURCES = Path(fusion.__file__).parent


def _sources_digest() -> str:
    digest = hashlib.sha256()
    for path in sorted(_SOURCES.rglob("*.py")):
        digest.update(path.relative_to(_SOURCES).as_posix().encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


_SOURCES_AT_START = _sources_digest()


def check_sources_unchanged() -> None:
    """For a test comparing this process with fresh ones (Dask workers, subprocesses):
    those import fusion/ as it is on disk when they start, this process as it was when the
    suite started, so an edit in between makes them run different code. Say so, rather
    than report the numbers that differ."""
    if _sources_digest() != _SOURCES_AT_START:
        pytest.fail(
            "fusion/ was edited while the suite ran: the fresh worker processes imported "
            "the new code, this process the old one; run the suite again (or on a copy)",
            pytrace=False,
        )


settings.register_profile(
    "ci", max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("dev", max_examples=25, deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")

ZEBRA_URDF = models_dir() / "zebra_zero.urdf"


@pytest.fixture(scope="session")
def zebra() -> Robot:
    return Robot(ZEBRA_URDF, "tool_tip")


def unit_vectors():
    return (
        st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3)
        .map(np.array)
        .filter(lambda v: np.linalg.norm(v) > 0.1)
        .map(lambda v: v / np.linalg.norm(v))
    )


def rotation_angles():
    """Near-identity, generic, and beyond 170 degrees (all three branches of Exp/Log)."""
    return st.one_of(
        st.floats(1e-9, 1e-4),
        st.floats(1e-4, 3.0),
        st.floats(np.deg2rad(170.5), np.pi - 1e-6),
    )


def rotations():
    return st.builds(
        lambda axis, angle: gtsam.Rot3.AxisAngle(axis, angle), unit_vectors(), rotation_angles()
    )


def poses(max_translation: float = 1.0):
    translations = st.tuples(*[st.floats(-max_translation, max_translation)] * 3).map(np.array)
    return st.builds(lambda R, t: gtsam.Pose3(R, t), rotations(), translations)


# -- the paper presets, simulated once per session ----------------------------------------


@pytest.fixture(scope="session")
def paper_experiment() -> SimulatedSet:
    """``simulate(preset("paper-experiment"))``: the §6.1 experiment (seed 2024, noisy)."""
    return simulate(preset("paper-experiment"))


@pytest.fixture(scope="session")
def paper_simulation() -> SimulatedSet:
    """``simulate(preset("paper-simulation"))``: the §6.2 N = 18 grid, noise-free."""
    return simulate(preset("paper-simulation"))
