"""Finite differences on the pose manifold: step xi in T * Exp(xi) (right perturbation)."""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np


def numerical_pose_jacobian(
    f: Callable[[gtsam.Pose3], np.ndarray], T: gtsam.Pose3, step: float = 1e-6
) -> np.ndarray:
    """Central differences of f along each tangent axis [omega, v] at T."""
    columns = []
    for i in range(6):
        xi = np.zeros(6)
        xi[i] = step
        plus = f(T.compose(gtsam.Pose3.Expmap(xi)))
        minus = f(T.compose(gtsam.Pose3.Expmap(-xi)))
        columns.append((plus - minus) / (2 * step))
    return np.column_stack(columns)


def numerical_jacobian(f: Callable[[np.ndarray], np.ndarray], x: np.ndarray, step: float = 1e-6):
    """Central differences of f at a vector x."""
    x = np.asarray(x, float)
    columns = []
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = step
        columns.append((f(x + dx) - f(x - dx)) / (2 * step))
    return np.column_stack(columns)


def assert_jacobian_close(analytic: np.ndarray, numeric: np.ndarray, rel: float = 1e-6) -> None:
    """Norm-wise relative agreement ``|A - N| <= rel * max(|N|, 1e-3)``."""
    scale = max(np.linalg.norm(numeric), 1e-3)
    error = np.linalg.norm(analytic - numeric)
    assert error <= rel * scale, (
        f"Jacobian mismatch {error:.3g} (scale {scale:.3g})\n{analytic}\n{numeric}"
    )
