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

**Adequacy.** Per sensor, the whitened residual sum of squares ``chi2`` over its degrees of
freedom is ``chi2_ratio``. A sensor's degrees of freedom are its residual rows less its
*leverage*: the trace of its block of the hat matrix ``H = J N^-1 J^T`` (``J`` the readings'
whitened Jacobian, ``N = J^T J + priors`` the information), i.e. ``trace(N^-1 J_s^T J_s)``
(Förstner's redundancy numbers). The leverages of all sensors add up to the number of
directions the readings determine — a direction only a prior holds costs no reading a
degree of freedom, where a row share of the parameter count would charge every sensor
for it. The test is two-sided at :data:`ADEQUACY_PROBABILITY`: ``chi2`` above the upper
``0.5 %`` chi-square quantile means the residuals are larger than the stated noise allows
(the noise is understated or the model is wrong), below the lower ``0.5 %`` quantile
that the stated noise is larger than the scatter ("noise overstated by about
``1 / sqrt(chi2_ratio)``x"). A noise estimated from these residuals (variance
components) makes the ratio 1 by construction, and a sensor with (almost) no degrees of
freedom has nothing to test: the test then says it did not judge (``tested`` false).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import chdtri, ndtr, stdtrit

#: Relative singular value below which a direction is unobservable (round-off level).
UNOBSERVABLE = 1e-8
#: Relative singular value below which a direction is weakly observable.
WEAK = 1e-4
#: A parameter takes part in a subspace when its unit axis projects onto it by at least this.
CARRIES = 0.1
#: The adequacy test's probability: chi2 outside the central 99 % of the chi-square
#: distribution fails (0.5 % in each tail).
ADEQUACY_PROBABILITY = 0.99
#: Fewer degrees of freedom than this leave nothing to test.
MIN_TEST_DOF = 0.5
#: The 3-sigma interval's probability under a normal law.
P_3SIGMA = float(ndtr(3.0))

BASE_AXES = ("omega_x", "omega_y", "omega_z", "v_x", "v_y", "v_z")
POINT_AXES = ("x", "y", "z")


@dataclass(frozen=True)
class Direction:
    """A direction of the state the readings do not (or barely) determine."""

    parameters: tuple[str, ...]
    weights: tuple[float, ...]
    singular_value: float
    kind: str  # "unobservable" or "weak"
    dimension: int = 1

    @property
    def explanation(self) -> str:
        terms = ", ".join(self.parameters)
        if len(self.parameters) == 1:
            what = f"{self.parameters[0]} is not determined by the readings"
        elif self.dimension == 1:
            what = f"{terms}: only a combination is determined (weights {_weights(self)})"
        else:
            what = f"{terms}: only in combination — {self.dimension} combinations of them are free"
        level = (
            "unobservable (held by the priors)"
            if self.kind == "unobservable"
            else ("weakly observable")
        )
        return f"{what}; {level}, relative singular value up to {self.singular_value:.2g}"

    def to_dict(self) -> dict:
        return {
            "parameters": list(self.parameters),
            "weights": [float(w) for w in self.weights],
            "relative_singular_value": float(self.singular_value),
            "kind": self.kind,
            "dimension": self.dimension,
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
    """Rank, condition number and the named (weakly) unobservable subspaces of ``J``.

    Each subspace (the right singular vectors below :data:`UNOBSERVABLE`, and those between
    it and :data:`WEAK`) is named by the parameters that take part in it: those whose unit
    vector projects onto it by at least :data:`CARRIES`. A one-dimensional subspace also
    gives its weights; a larger one says how many combinations of its parameters are free
    (any basis of it would be as right as another, so none is printed).

    Args:
        J_whitened: the readings' whitened Jacobian over the parameters, (rows, p).
        names: one name per parameter (column).
    """
    norms = np.linalg.norm(J_whitened, axis=0)
    scaled = J_whitened / np.where(norms > 0, norms, 1.0)
    # Only s and V are needed: a tall Jacobian is first reduced to its triangular factor
    # (J = Q R: the same singular values and right vectors), whose SVD is small.
    if scaled.shape[0] > scaled.shape[1]:
        scaled = _triangular_factor(scaled)
    _, s, Vt = np.linalg.svd(scaled, full_matrices=scaled.shape[0] < scaled.shape[1])
    s_full = np.zeros(len(names))
    s_full[: len(s)] = s
    s_rel = s_full / s_full[0] if s_full[0] > 0 else np.zeros_like(s_full)
    unobservable = _subspace(Vt[s_rel < UNOBSERVABLE], s_rel[s_rel < UNOBSERVABLE], names)
    weak_mask = (s_rel >= UNOBSERVABLE) & (s_rel < WEAK)
    weak = _subspace(Vt[weak_mask], s_rel[weak_mask], names, kind="weak")
    smallest = s_rel[-1]
    return {
        "parameters": list(names),
        "rank": int(np.sum(s_rel >= UNOBSERVABLE)),
        "condition_number": float(1.0 / smallest) if smallest > 0 else float("inf"),
        "unobservable": [unobservable.to_dict()] if unobservable else [],
        "weak": [weak.to_dict()] if weak else [],
    }


#: Rows per block of :func:`_triangular_factor`.
QR_BLOCK_ROWS = 256


def _triangular_factor(A: np.ndarray) -> np.ndarray:
    """R of ``A = Q R`` (tall A), by blocks of rows: each block's R, then the R of those
    stacked (tall-skinny QR, Demmel et al., SIAM J. Sci. Comput. 34(1), 2012), the same
    factor up to the signs of its rows (so the same singular values and right vectors).
    LAPACK on 1230 x 24 at once is slower than on these blocks (its threads cost more
    than they share on a small problem)."""
    if len(A) <= 2 * QR_BLOCK_ROWS:
        return np.linalg.qr(A, mode="r")
    blocks = [A[i : i + QR_BLOCK_ROWS] for i in range(0, len(A), QR_BLOCK_ROWS)]
    stacked = np.vstack([np.linalg.qr(b, mode="r") for b in blocks])
    return np.linalg.qr(stacked, mode="r")


def _subspace(
    basis: np.ndarray, values: np.ndarray, names: Sequence[str], kind: str = "unobservable"
) -> Direction | None:
    if len(basis) == 0:
        return None
    participation = np.linalg.norm(basis, axis=0)  # |projection of each axis onto it|
    order = [i for i in np.argsort(-participation) if participation[i] >= CARRIES]
    if len(basis) == 1:
        v = basis[0]
        sign = np.sign(v[order[0]]) if order else 1.0
        weights = tuple(float(sign * v[i]) for i in order)
    else:
        weights = ()
    return Direction(tuple(names[i] for i in order), weights, float(values.max()), kind, len(basis))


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


def adequacy(chi2_sum: float, rows: int, leverage: float, *, noise_estimated: bool) -> dict:
    """The two-sided chi-square test of one sensor's whitened residuals (module docstring).

    Args:
        chi2_sum: the sensor's whitened residual sum of squares.
        rows: its residual rows.
        leverage: its share of the determined directions, ``trace(N^-1 J_s^T J_s)``.
        noise_estimated: whether its noise was estimated from these residuals.

    Returns ``chi2``, ``dof`` (rows less leverage), ``leverage``, ``chi2_ratio``,
    ``tested``, ``consistent`` (true where not tested), ``finding`` (``ok``,
    ``too large``, ``too small`` or ``not tested``), ``noise_factor`` (the scatter over
    the stated noise, ``sqrt(chi2_ratio)``) and ``noise_estimated``.
    """
    dof = max(float(rows) - float(leverage), 0.0)
    ratio = chi2_sum / dof if dof > 0 else float("nan")
    tail = (1.0 - ADEQUACY_PROBABILITY) / 2.0
    tested = not noise_estimated and dof >= MIN_TEST_DOF
    finding = "not tested"
    if tested:
        # chi2.ppf(p, dof), from scipy.special: scipy.stats takes half a second to import.
        low, high = float(chdtri(dof, 1.0 - tail)), float(chdtri(dof, tail))
        finding = "too large" if chi2_sum > high else "too small" if chi2_sum < low else "ok"
    elif not noise_estimated and chi2_sum > float(chdtri(1.0, tail)):
        # Almost no dof: a right model leaves (almost) nothing, so a sum beyond one degree
        # of freedom's upper quantile still says the model is wrong.
        tested, finding = True, "too large"
    return {
        "chi2": float(chi2_sum),
        "dof": dof,
        "leverage": float(leverage),
        "chi2_ratio": float(ratio) if dof > 0 else None,
        "tested": tested,
        "consistent": finding in ("ok", "not tested"),
        "finding": finding,
        "noise_factor": float(np.sqrt(ratio)) if dof > 0 else None,
        "noise_estimated": noise_estimated,
    }


def leverages(
    information: np.ndarray, group_information: dict[Any, np.ndarray]
) -> dict[Any, float]:
    """Each group's leverage ``trace(N^-1 F_g)``: ``N`` the whole information (readings and
    priors, p x p), ``F_g = J_g^T J_g`` the group's own (p x p, from its whitened rows)."""
    covariance = np.linalg.inv(0.5 * (information + information.T))
    return {group: float(np.sum(covariance * F)) for group, F in group_information.items()}


def interval_factor(redundancy: float) -> float:
    """How much wider a 3-sigma interval is when the noise is estimated from
    ``redundancy`` degrees of freedom: ``t_r(Phi(3)) / 3`` (inf below 1e-9)."""
    if redundancy <= 1e-9:
        return float("inf")
    return float(stdtrit(redundancy, P_3SIGMA)) / 3.0


def redundancy_for(factor: float) -> int:
    """The least whole redundancy whose :func:`interval_factor` is at most ``factor``."""
    r = 1
    while interval_factor(r) > factor:
        r += 1
    return r
