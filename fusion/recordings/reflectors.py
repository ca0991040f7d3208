"""Which base reflector a laser tracker measured, when the recording does not say.

A laser tracker publishes bare points (``geometry_msgs/msg/PointStamped``, its own frame);
the reflectors on the robot's base are known in the actual frame (``--reflectors``). The
base stands still while it is measured, so the points fall in tight clusters, one per
reflector seen; distances are the same in every frame, so the clusters are matched to
the reflectors by their pairwise distances: the assignment whose distances agree best,
refused when it does not agree to :data:`MATCH_TOLERANCE` or when another assignment
agrees as well (a symmetric layout cannot be told apart by distances alone).
"""

from __future__ import annotations

from itertools import permutations
from pathlib import Path

import numpy as np

from fusion.errors import UsageError

#: Distances between clusters and between the reflectors they are matched to agree to this [m].
MATCH_TOLERANCE = 2e-3


def identify(
    points: np.ndarray, reflectors: dict[str, np.ndarray], *, source: Path | None = None
) -> list[str]:
    """The reflector's name for each point (n, 3) [m, laser frame] (module docstring).

    Raises:
        UsageError: more clusters than reflectors, no assignment that fits, or two that do.
    """
    names = list(reflectors)
    layout = np.array([reflectors[n] for n in names], dtype=float)
    spacing = _min_distance(layout) if len(layout) > 1 else 1.0
    labels, centres = _clusters(points, radius=spacing / 4)
    if len(centres) > len(names):
        raise UsageError(
            f"the laser saw {len(centres)} places, more than the {len(names)} reflectors",
            file=source,
            path="--reflectors",
            value=names,
            expected="every reflector the laser measured, in the actual frame",
        )
    ranked = sorted(
        (_mismatch(centres, layout[list(chosen)]), chosen)
        for chosen in permutations(range(len(names)), len(centres))
    )
    best, chosen = ranked[0]
    if best > MATCH_TOLERANCE:
        raise UsageError(
            "the laser's points do not match the reflectors "
            f"(distances off by {best * 1e3:.1f} mm)",
            file=source,
            path="--reflectors",
            value=names,
            expected="the reflectors' positions in the actual frame, to the millimetre",
        )
    if len(centres) > 1 and len(ranked) > 1 and ranked[1][0] <= MATCH_TOLERANCE:
        raise UsageError(
            "the reflectors cannot be told apart by their distances (a symmetric layout)",
            file=source,
            path="--reflectors",
            value=names,
            expected="reflectors at distinct distances from each other",
        )
    if len(centres) == 1 and len(names) > 1:
        raise UsageError(
            "the laser saw one reflector only: which one cannot be told",
            file=source,
            path="--reflectors",
            value=names,
            expected="readings of at least two reflectors, or only the one in --reflectors",
        )
    return [names[chosen[label]] for label in labels]


def _min_distance(points: np.ndarray) -> float:
    d = np.linalg.norm(points[:, None] - points[None], axis=2)
    return float(d[np.triu_indices(len(points), 1)].min())


def _clusters(points: np.ndarray, radius: float) -> tuple[list[int], np.ndarray]:
    """Greedy clusters: a point joins the first cluster whose first point is within
    ``radius``, else starts one. Returns each point's cluster and the clusters' means."""
    seeds: list[np.ndarray] = []
    labels = []
    for p in np.asarray(points, dtype=float):
        near = [i for i, s in enumerate(seeds) if np.linalg.norm(p - s) <= radius]
        if near:
            labels.append(near[0])
        else:
            seeds.append(p)
            labels.append(len(seeds) - 1)
    labelled = np.array(labels)
    centres = np.array([points[labelled == i].mean(axis=0) for i in range(len(seeds))])
    return labels, centres


def _mismatch(a: np.ndarray, b: np.ndarray) -> float:
    """Largest difference between the pairwise distances of ``a`` and of ``b``."""
    if len(a) < 2:
        return 0.0
    da = np.linalg.norm(a[:, None] - a[None], axis=2)
    db = np.linalg.norm(b[:, None] - b[None], axis=2)
    return float(np.abs(da - db).max())
