"""What the readings determine: identifiability, and whether the model explains the data.

**Identifiability.** At the estimate, the readings' whitened Jacobian ``J`` over every
estimated parameter (the base's tangent ``[omega, v]``, then each unknown's), priors left
out, columns scaled to unit norm (so metres and radians compare), is decomposed by SVD.
Its rank and condition number say how well the data fix the state; each right singular
vector whose singular value is below :data:`UNOBSERVABLE` (relative to the largest) is a
direction the readings do not see at all, below :data:`WEAK` one they barely see. Such a
direction is named by the parameters that carry it ("target:camera.omega_z and
base.omega_z: only a combination is determined"), so a user learns *which* parameters the
calibration could not separate — and that their values there come from the priors.

**Adequacy.** Per sensor, the whitened residual sum of squares over its degrees of
freedom (its residual rows less its share of the parameters) is ``chi2_ratio``; the model
explains the sensor's data when that sum is within the chi-square 99 % quantile
(``consistent``). A noise estimated from these residuals (variance components) makes the
ratio 1 by construction: the test then cannot judge, and says so.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

#: Relative singular value below which a direction is unobservable (round-off level).
UNOBSERVABLE = 1e-8
#: Relative singular value below which a direction is weakly observable.
WEAK = 1e-4
#: A parameter "carries" a direction when its share of the unit vector is at least this.
CARRIES = 0.2
#: The adequacy test's probability: residuals beyond the 99 % chi-square quantile fail.
ADEQUACY_PROBABILITY = 0.99

BASE_AXES = ("omega_x", "omega_y", "omega_z", "v_x", "v_y", "v_z")
POINT_AXES = ("x", "y", "z")


@dataclass(frozen=True)
class Direction:
    """A direction of the state the readings do not (or barely) determine."""

    parameters: tuple[str, ...]
    weights: tuple[float, ...]
    singular_value: float
    kind: str  # "unobservable" or "weak"

    @property
    def explanation(self) -> str:
        if len(self.parameters) == 1:
            what = f"{self.parameters[0]} is not determined by the readings"
        else:
            terms = " and ".join(self.parameters)
            what = f"{terms}: only a combination is determined (weights {_weights(self)})"
        level = "unobservable" if self.kind == "unobservable" else "weakly observable"
        return f"{what}; {level}, relative singular value {self.singular_value:.2g}"

    def to_dict(self) -> dict:
        return {
            "parameters": list(self.parameters),
            "weights": [float(w) for w in self.weights],
            "relative_singular_value": float(self.singular_value),
            "kind": self.kind,
            "explanation": self.explanation,
        }


def _weights(direction: Direction) -> str:
    return ", ".join(f"{w:+.2f}" for w in direction.weights)


def parameter_names(blocks: Sequence[tuple[str, str]]) -> list[str]:
    """``[(name, kind), ...]`` (``base`` first) to one name per tangent axis."""
    names = []
    for name, kind in blocks:
        axes = POINT_AXES if kind == "point" else BASE_AXES
        names += [f"{name}.{axis}" for axis in axes]
    return names


def identifiability(J_whitened: np.ndarray, names: Sequence[str]) -> dict:
    """Rank, condition number and the named (weakly) unobservable directions of ``J``.

    Args:
        J_whitened: the readings' whitened Jacobian over the parameters, (rows, p).
        names: one name per parameter (column).
    """
    norms = np.linalg.norm(J_whitened, axis=0)
    scaled = J_whitened / np.where(norms > 0, norms, 1.0)
    _, s, Vt = np.linalg.svd(scaled, full_matrices=False)
    s_rel = s / s[0] if s[0] > 0 else np.zeros_like(s)
    directions = []
    for value, v in zip(s_rel, Vt, strict=True):
        if value >= WEAK:
            continue
        order = np.argsort(-np.abs(v))
        carried = [i for i in order if abs(v[i]) >= CARRIES]
        sign = np.sign(v[carried[0]]) if carried else 1.0
        directions.append(
            Direction(
                tuple(names[i] for i in carried),
                tuple(float(sign * v[i]) for i in carried),
                float(value),
                "unobservable" if value < UNOBSERVABLE else "weak",
            )
        )
    rank = int(np.sum(s_rel >= UNOBSERVABLE))
    smallest = s_rel[-1] if len(s_rel) else 0.0
    return {
        "parameters": list(names),
        "rank": rank,
        "condition_number": float(1.0 / smallest) if smallest > 0 else float("inf"),
        "unobservable": [d.to_dict() for d in directions if d.kind == "unobservable"],
        "weak": [d.to_dict() for d in directions if d.kind == "weak"],
    }


def correlations(covariance: np.ndarray, names: Sequence[str], limit: float = 0.9) -> list:
    """The parameter pairs whose correlation exceeds ``limit`` in magnitude."""
    sigma = np.sqrt(np.diag(covariance))
    R = covariance / np.outer(sigma, sigma)
    pairs = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(R[i, j]) > limit:
                pairs.append({"parameters": [names[i], names[j]], "correlation": float(R[i, j])})
    return pairs


def adequacy(chi2_sum: float, rows: int, parameter_share: float, *, noise_estimated: bool) -> dict:
    """The chi-square test of one sensor's whitened residuals (module docstring)."""
    dof = max(rows - parameter_share, 1.0)
    limit = float(chi2.ppf(ADEQUACY_PROBABILITY, dof))
    return {
        "chi2": float(chi2_sum),
        "dof": float(dof),
        "chi2_ratio": float(chi2_sum / dof),
        "consistent": bool(chi2_sum <= limit),
        "noise_estimated": noise_estimated,
    }
