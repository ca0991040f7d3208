"""The headline's orientation 3-sigma are those of phi, theta, psi (issue 20, item 5).

A Monte Carlo campaign (:mod:`fusion.evaluation.montecarlo`) re-draws the paper
experiment's noise around its truth and estimates each copy with the factor graph; the
spread of each ZYX angle of the estimates, times 3, must be what the headline (the fused
graph run on the recorded set) states beside it, ``sigma3_rpy_zyx_rad``, within 15 %.

The trial count: the sample sd of n Gaussian draws has a relative sd of about
``1 / sqrt(2 (n - 1))``, 3.2 % for n = 500, so 15 % is 4.7 of those: a true match fails
with probability 2e-6 per angle (chi-square with n - 1 dof), 7e-6 for the three. The
linearised sigmas lie within 2 % of the spread (2000 trials of another seed: ratios
0.98, 0.98, 1.00), which still leaves more than 4 of them. The seed is fixed.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from fusion.estimators.registry import EstimatorSpec
from fusion.evaluation.comparison import compare_sets
from fusion.geometry import rpy_zyx_from_rot

TRIALS = 500
SEED = 5
#: How far 3 x the sample sd of an angle may lie from the stated 3 sigma (relative).
TOLERANCE = 0.15


@pytest.fixture(scope="module")
def spread(paper_experiment):
    """The headline of the recorded set, its fused graph run, and ``3 x`` the sample sd of
    each ZYX angle of the campaign's estimates [rad]."""
    cs = paper_experiment.calibration_set
    comparison = compare_sets(
        [cs], estimators=[EstimatorSpec("graph")], trials=TRIALS, seed=SEED, serial=True
    )
    entry = comparison.doc["sets"][0]
    head = entry["headline"]
    (run,) = (
        r for r in entry["runs"] if (r["estimator"], r["sensors_requested"]) == ("graph", "all")
    )
    campaign = comparison.campaigns[0]
    k = campaign.index("graph", "all")
    ok = campaign.ok()[:, k]
    assert ok.all(), f"{(~ok).sum()} trials failed"
    # T_true = T_est Exp(xi): the estimate's rotation is R_true Exp(-omega).
    R_true = cs.truth.pose3().rotation()
    rpy = np.array(
        [
            rpy_zyx_from_rot(R_true.compose(gtsam.Rot3.Expmap(-xi[:3])))
            for xi in campaign.errors[:, k]
        ]
    )
    assert np.ptp(rpy, axis=0).max() < 0.1  # no angle wraps at +-pi (phi is 0.38 rad)
    return head, run, 3 * rpy.std(axis=0, ddof=1)


def test_the_trial_count_makes_the_check_sound():
    """A true match fails the 15 % check with probability below 1e-5 (the three angles)."""
    dof = TRIALS - 1
    per_angle = chi2.cdf(dof * (1 - TOLERANCE) ** 2, dof) + chi2.sf(dof * (1 + TOLERANCE) ** 2, dof)
    assert 3 * per_angle < 1e-5


@pytest.mark.slow  # the campaign: 500 trials of the fused graph, about 11 s
def test_the_headline_states_the_spread_of_each_zyx_angle(spread):
    head, run, sigma3 = spread
    ratio = sigma3 / np.asarray(head["sigma3_rpy_zyx_rad"])
    print(f"3 sd / headline 3-sigma (phi, theta, psi), {TRIALS} trials: {np.round(ratio, 3)}")
    assert np.all(np.abs(ratio - 1) <= TOLERANCE), ratio
    ratio = sigma3 / np.asarray(run["sigma3_rpy_zyx_rad"])  # the run's, as results.json has it
    assert np.all(np.abs(ratio - 1) <= TOLERANCE), ratio


@pytest.mark.slow
def test_the_body_axis_sigmas_would_fail_the_same_check(spread):
    """The check can fail: the body-axis sigmas, which the headline used to print beside
    phi, theta, psi, miss psi's spread by about 2x (and phi's by 1/2) on this set, where
    phi turns about the body z axis and psi about x."""
    head, _, sigma3 = spread
    ratio = sigma3 / np.asarray(head["sigma3_rotation_rad"])
    print(f"3 sd / body-axis 3-sigma (phi, theta, psi): {np.round(ratio, 3)}")
    assert ratio[2] > 1.5 and ratio[0] < 1 / 1.5, ratio
    assert not np.all(np.abs(ratio - 1) <= TOLERANCE)
