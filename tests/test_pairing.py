"""Pairing tracker readings with the joints (:mod:`fusion.recordings.pairing`): what a real
recording throws at it — noise, duplicate stamps, drivers that report zero velocities,
lost targets — against joint tracks whose motion is known."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fusion.recordings.pairing import (
    MOVING,
    NO_JOINTS,
    JointTrack,
    PairingRules,
    pair_static,
)
from fusion.recordings.rosbag import _finite, _reported_covariance

RATE = 200.0


def track(still_until: float, speed: float, *, velocities: bool, noise: float = 2e-5, seed=0):
    """Two joints at rest until ``still_until`` [s], then moving at ``speed`` [rad/s]."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 4.0, 1 / RATE)
    q = np.column_stack([0.3 + speed * np.clip(t - still_until, 0, None), np.full_like(t, -0.2)])
    v = np.column_stack([np.where(t > still_until, speed, 0.0), np.zeros_like(t)])
    q_noisy = q + noise * rng.normal(size=q.shape)
    return JointTrack(t, q_noisy, v if velocities else np.zeros_like(v)), q


@settings(max_examples=25)
@example(stamp=3.875, velocities=False, window=0.5)  # its window runs past the last state
@given(
    stamp=st.floats(0.1, 3.9),
    velocities=st.booleans(),
    window=st.sampled_from([0.0, 0.005, 0.2, 0.5]),
)
def test_a_reading_is_kept_only_where_the_robot_stood_still(stamp, velocities, window):
    """With the driver's velocities or zeros in their place, a reading is kept only if
    the joints stood still around it; kept joints are finite and the rest pose's."""
    data, q_true = track(2.0, 0.3, velocities=velocities)
    rules = PairingRules(static_window=window, max_joint_speed=0.01, sync_tolerance=0.05)
    pairing = pair_static(np.array([stamp]), data, rules)
    margin = max(window / 2, 0.0) + rules.sync_tolerance
    if stamp + margin + 0.01 < 2.0 and stamp - margin > 0.0:
        assert pairing.kept == [0]
        assert np.all(np.isfinite(pairing.joints[0]))
        np.testing.assert_allclose(pairing.joints[0], q_true[0], atol=1e-4)
    if stamp > 2.0 + 0.02:
        assert pairing.kept == []
        if stamp + margin < data.times[-1]:  # else: past the joint states' end
            assert pairing.dropped[MOVING] == 1


def test_repeated_stamps_count_once_and_do_not_look_like_motion():
    data, _ = track(10.0, 0.0, velocities=False)
    doubled = JointTrack(
        np.repeat(data.times, 2), np.repeat(data.positions, 2, axis=0) + 1e-6, None
    )
    pairing = pair_static(np.array([1.0, 2.0]), doubled, PairingRules(max_joint_speed=0.05))
    assert pairing.kept == [0, 1]


def test_a_gap_in_the_joint_states_drops_the_readings_in_it():
    data, _ = track(10.0, 0.0, velocities=True)
    keep = (data.times < 1.0) | (data.times > 1.6)
    gapped = JointTrack(data.times[keep], data.positions[keep], data.velocities[keep])
    pairing = pair_static(np.array([1.3, 2.5]), gapped, PairingRules())
    assert pairing.kept == [1] and pairing.dropped[NO_JOINTS] == 1


def test_lost_targets_and_unknown_covariances():
    nan = (0.0, "f", np.array([np.nan, 0.0, 0.0]), None, None)
    assert not _finite(nan)
    assert _finite((0.0, "f", np.zeros(3), np.array([1.0, 0, 0, 0]), None))
    wxyz = np.array([1.0, 0.0, 0.0, 0.0])
    assert _reported_covariance(np.zeros(36), wxyz) is None  # "not reported"
    unknown = np.zeros(36)
    unknown[0] = -1.0  # ROS's "unknown"
    assert _reported_covariance(unknown, wxyz) is None
    stated = np.diag([1e-6] * 3 + [1e-4] * 3).ravel()
    assert _reported_covariance(stated, wxyz) == pytest.approx(np.diag([1e-4] * 3 + [1e-6] * 3))
