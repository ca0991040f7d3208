"""Every reader, fed mutated inputs (tests/fuzzing.py): a valid object or a FusionError.

Hypothesis draws the mutations' seeds; the counts are bounded for the suite's time. Long
campaigns: ``python benchmarks/fuzz.py --minutes M``.
"""

from __future__ import annotations

import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.fuzzing import TARGETS, escape, mutate, seed_of

#: Examples per reader in the suite (the slow readers load a robot per input).
EXAMPLES = {"set": 60, "result": 150, "stream-line": 600, "state": 25, "tracker-csv": 300}
EXAMPLES["rosbag"] = 150


@pytest.mark.parametrize("name", TARGETS)
def test_no_mutated_input_escapes_its_reader(name, tmp_path_factory):
    folder = tmp_path_factory.mktemp(name)

    @settings(
        max_examples=EXAMPLES[name],
        deadline=None,
        derandomize=True,
        suppress_health_check=[HealthCheck.too_slow],
        database=None,
    )
    @given(seed=st.integers(0, 2**32 - 1))
    def reader_holds(seed):
        data = mutate(name, random.Random(seed))
        escaped = escape(name, data, folder)
        assert escaped is None, f"{type(escaped).__name__}: {escaped} (seed {seed})"

    reader_holds()


@pytest.mark.parametrize("name", TARGETS)
def test_the_unmutated_input_is_read(name, tmp_path):
    """The seed of each target is valid: the mutations start from a good input."""
    TARGETS[name].read(seed_of(name), tmp_path)
