"""Pairing tracker readings with the joints the robot stood at.

A tracker reading is only worth keeping where the robot stood still: the tracker and the
joint states are stamped by different clocks and sampled at different rates, and a reading
taken while moving pairs with joints the robot did not have. A reading stamped ``t`` is
kept when, over the window ``[t - W/2, t + W/2]`` (``--static-window W``):

- joint states exist within ``--sync-tolerance`` of ``t`` and of both ends of the window
  (else: "no joint state within tolerance");
- every joint's speed stays below ``--max-joint-speed`` at every joint state of the window,
  and no joint travels more than that speed times the window across it (else: "robot
  moving"). The speed is the message's own ``velocity`` where it has one (a real
  driver's), else the finite difference of consecutive positions (noisy encoders then
  need a larger threshold); the travel bound catches a driver that reports zeros;
- the reading is finite (else: "non-finite reading": a tracker that lost its target).

Its joints are the mean over the window (the encoders' noise averaged down); joint states
with the same stamp count once.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

#: Why a reading was not kept, as the import reports it.
MOVING = "robot moving"
NO_JOINTS = "no joint state within tolerance"
UNKNOWN_FRAME = "unknown frame"
NOT_FINITE = "non-finite reading"
DROP_REASONS = (MOVING, NO_JOINTS, UNKNOWN_FRAME, NOT_FINITE)


@dataclass(frozen=True)
class PairingRules:
    """The options of the static pairing [s, rad/s, s] (module docstring)."""

    static_window: float = 0.5
    max_joint_speed: float = 0.01
    sync_tolerance: float = 0.05


@dataclass(frozen=True)
class JointTrack:
    """Joint states in time order: ``times`` (n,) [s], ``positions`` (n, dof) [rad or m] in
    the robot's joint order, ``velocities`` (n, dof) or None when the messages had none."""

    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray | None = None

    def speeds(self) -> np.ndarray:
        """Per state, the largest joint speed [rad/s] (infinite where not finite)."""
        if self.velocities is not None:
            return np.nan_to_num(np.abs(self.velocities).max(axis=1), nan=np.inf)
        if len(self.times) < 2:
            return np.zeros(len(self.times))
        rates = (
            np.abs(np.diff(self.positions, axis=0))
            / np.maximum(np.diff(self.times), 1e-12)[:, None]
        )
        per_step = rates.max(axis=1)
        # each state gets the faster of the steps on either side of it
        return np.maximum(np.r_[per_step, per_step[-1]], np.r_[per_step[0], per_step])


@dataclass
class Pairing:
    """What pairing kept: ``kept`` indices of the readings and their mean ``joints``; and how
    many were dropped for each reason."""

    kept: list[int] = field(default_factory=list)
    joints: list[np.ndarray] = field(default_factory=list)
    dropped: Counter = field(default_factory=Counter)

    def describe(self, what: str) -> str:
        """ "12 of 20 point-tracker readings paired; dropped: robot moving 6, ..."."""
        total = len(self.kept) + sum(self.dropped.values())
        drops = ", ".join(f"{reason} {self.dropped[reason]}" for reason in DROP_REASONS)
        return f"{len(self.kept)} of {total} {what} readings paired; dropped: {drops}"


def pair_static(
    stamps: np.ndarray, track: JointTrack, rules: PairingRules, pairing: Pairing | None = None
) -> Pairing:
    """Pair readings stamped ``stamps`` [s] with the track (module docstring)."""
    pairing = pairing if pairing is not None else Pairing()
    track = _unique_stamps(track)
    speeds = track.speeds()
    half = rules.static_window / 2
    for index, t in enumerate(np.asarray(stamps, dtype=float)):
        lo = np.searchsorted(track.times, t - half - rules.sync_tolerance)
        hi = np.searchsorted(track.times, t + half + rules.sync_tolerance, side="right")
        window = slice(lo, hi)
        times = track.times[window]
        if not _covered(times, t, half, rules.sync_tolerance):
            pairing.dropped[NO_JOINTS] += 1
            continue
        positions = track.positions[window]
        travel = np.ptp(positions, axis=0).max() if len(positions) > 1 else 0.0
        limit = rules.max_joint_speed * max(rules.static_window, 2 * rules.sync_tolerance)
        if np.any(speeds[window] > rules.max_joint_speed) or not travel <= limit:
            pairing.dropped[MOVING] += 1
            continue
        inside = (times >= t - half) & (times <= t + half)
        if not inside.any():  # a window shorter than the joint states' spacing
            inside = np.abs(times - t) <= rules.sync_tolerance
        pairing.kept.append(index)
        pairing.joints.append(positions[inside].mean(axis=0))
    return pairing


def _unique_stamps(track: JointTrack) -> JointTrack:
    """The track with repeated stamps (overlapping bags, republished states) once."""
    times, first = np.unique(track.times, return_index=True)
    if len(times) == len(track.times):
        return track
    velocities = None if track.velocities is None else track.velocities[first]
    return JointTrack(times, track.positions[first], velocities)


def _covered(times: np.ndarray, t: float, half: float, tolerance: float) -> bool:
    """Joint states near the stamp and near both ends of its window."""
    return len(times) > 0 and all(
        np.any(np.abs(times - x) <= tolerance) for x in (t - half, t, t + half)
    )
