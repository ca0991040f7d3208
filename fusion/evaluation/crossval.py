"""Cross-validation: how accurate is the calibration on readings it did not see?

The readings are dealt at random (``seed``) into ``folds`` folds; each fold's readings are
predicted by the estimate fitted to all the others, and the prediction compared with what
was measured. For pose trackers the comparison is ``T_pred^-1 T_meas`` per held-out
reading (translation norm [m], rotation angle [rad]), the measure the peers' examples
use; the statistics are per fold and pooled over every held-out reading. The estimator,
its robust loss and the unknowns are those of the calibration being judged.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fusion.errors import UsageError
from fusion.estimators.joint import difference_statistics, pose_differences
from fusion.estimators.registry import BASE_ONLY, EstimateOptions, EstimatorSpec, run_estimator
from fusion.sensors.base import MeasurementModel


def fold_of(n: int, folds: int, seed: int) -> np.ndarray:
    """The fold (0 .. folds-1) of each of ``n`` readings: a seeded shuffle dealt in turn."""
    order = np.random.default_rng(seed).permutation(n)
    assignment = np.empty(n, dtype=int)
    assignment[order] = np.arange(n) % folds
    return assignment


def cross_validate(
    models: Sequence[MeasurementModel],
    spec: EstimatorSpec,
    *,
    folds: int,
    seed: int = 0,
    options: EstimateOptions = BASE_ONLY,
) -> dict:
    """K-fold held-out prediction errors of the pose-tracker readings (module docstring).

    Returns ``{"folds", "seed", "per_fold": [statistics per fold], **pooled statistics}``
    with the statistics of :func:`~fusion.estimators.joint.difference_statistics`.

    Raises:
        UsageError: fewer than 2 folds, or fewer pose-tracker readings than folds.
    """
    n_pose = sum(m.measures_pose for m in models)
    if folds < 2 or n_pose < folds:
        raise UsageError(
            "cannot cross-validate",
            path="--cross-validate",
            value=folds,
            expected=f"2 or more folds, at most the {n_pose} pose-tracker readings "
            "(the held-out readings predicted are pose-tracker ones)",
        )
    assignment = fold_of(len(models), folds, seed)
    per_fold, pooled = [], []
    for fold in range(folds):
        train = [m for m, f in zip(models, assignment, strict=True) if f != fold]
        held_out = [m for m, f in zip(models, assignment, strict=True) if f == fold]
        estimate = run_estimator(train, spec, options)
        values = {name: u.value for name, u in estimate.unknowns.items()}
        pairs = pose_differences(held_out, estimate.T_planned_actual, values)
        per_fold.append(difference_statistics(pairs))
        pooled += pairs
    return {"folds": folds, "seed": seed, "per_fold": per_fold, **difference_statistics(pooled)}
