"""Distances between poses, as the tests measure them."""

from __future__ import annotations

import gtsam
import numpy as np


def pose_difference(T_a: gtsam.Pose3, T_b: gtsam.Pose3) -> float:
    """Largest tangent component [rad or m] of ``Log(T_a^-1 T_b)``."""
    return float(np.abs(gtsam.Pose3.Logmap(T_a.between(T_b))).max())


def pose_distance(T_a: gtsam.Pose3, T_b: gtsam.Pose3) -> tuple[float, float]:
    """Translation [m] and rotation angle [rad] between two poses."""
    dp = float(np.linalg.norm(np.asarray(T_a.translation()) - np.asarray(T_b.translation())))
    dR = float(np.linalg.norm(gtsam.Rot3.Logmap(T_a.rotation().between(T_b.rotation()))))
    return dp, dR
