"""What the graph reports about the unknowns beyond the base is true: Monte Carlo
campaigns on the Zebra ZERO and the SCARA test arm with the joint offsets, the joint
origins, both tool targets and every sensor's registration unknown, the truth drawn from
the priors the set states (:mod:`fusion.evaluation.kinematic`); and the model-adequacy
test that catches a robot whose joint origins are off."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from fusion.evaluation.kinematic import (
    design,
    draw_truth,
    kinematic_campaign,
    remeasure,
    unknowns_of,
)
from fusion.format.records import (
    LaserSpec,
    PointTrackerSpec,
    PoseRecord,
    PoseTrackerSpec,
    RobotSpec,
)
from fusion.robot import Robot
from fusion.sensors import build_models
from fusion.tools.calibrate import estimate_set, summary
from tests.conftest import ZEBRA_URDF

SCARA_URDF = Path(__file__).parent / "data" / "scara6.urdf"
ALL_UNKNOWNS = ("base", "target", "joint-offsets", "joint-origins", "sensors")
T_TRUE = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, 0.02, -0.01), np.array([0.05, -0.06, 0.01]))
REFLECTORS = [[0.2, 0.2, 0.0], [-0.2, 0.2, 0.05], [0.2, -0.2, 0.1], [-0.2, -0.2, 0.0]]
#: Typical machining errors of a joint origin [m, rad] (the issue's 0.3 mm and 1 mrad).
ORIGIN_SIGMA_POSITION, ORIGIN_SIGMA_ROTATION = 3e-4, 1e-3


def pose(rz: float, t) -> PoseRecord:
    return PoseRecord.from_pose3(gtsam.Pose3(gtsam.Rot3.Rz(rz), np.array(t, dtype=float)))


def observable_design(robot: Robot, urdf: str, tip: str, centre, n: int = 40, seed: int = 0):
    """40 configurations around ``centre`` seen by a pose tracker (a marker board) and a
    point tracker (a reflector), both placed by hand (1 cm, 10 mrad priors); a surveyed
    laser on four base reflectors (0.2 mm, 0.2 mrad) fixes the base, so the trackers'
    registration is observable; the set states the targets' and the robot's priors."""
    rng = np.random.default_rng(seed)
    configurations = np.clip(
        np.asarray(centre) + rng.uniform(-1, 1, size=(n, robot.dof)), robot.lower, robot.upper
    )
    spec = RobotSpec(
        urdf,
        tip,
        tuple(robot.joint_names),
        joint_offset_sigma=0.002,
        origin_sigma_position=ORIGIN_SIGMA_POSITION,
        origin_sigma_rotation=ORIGIN_SIGMA_ROTATION,
    )
    placed = {"registration_sigma_position": 1e-2, "registration_sigma_rotation": 1e-2}
    sensors = {
        "board": PoseTrackerSpec(
            pose(0.5, [1.5, 0.5, 0.3]),
            sigma_position=2e-4,
            sigma_rotation=1e-3,
            T_tip_target=PoseRecord((0.0, 0.02, 0.05)),
            target_sigma_position=5e-3,
            target_sigma_rotation=1e-2,
            **placed,
        ),
        "reflector": PointTrackerSpec(
            pose(-0.4, [1.2, -0.8, 0.4]),
            sigma=5e-5,
            target=(0.01, 0.0, 0.03),
            target_sigma=5e-3,
            **placed,
        ),
        "laser": LaserSpec(
            pose(2.0, [-1.0, 1.0, 0.5]),
            5e-5,
            registration_sigma_position=2e-4,
            registration_sigma_rotation=2e-4,
        ),
    }
    return design("kinematic", spec, sensors, configurations, REFLECTORS)


ARMS = {
    "zebra": (ZEBRA_URDF, "tool_tip", [0, 0.6, 0.9, 0, 0.5, 0]),
    "scara6": (SCARA_URDF, "probe_tip", [0, 0.15, 0, 0, 0, 0]),
}
#: The issue asks for 200 seeds. With 75 parameters, a per-parameter bound at 200 seeds
#: is within sampling noise even for an efficient estimator (RMSE/CRLB of 200 draws has
#: sd 0.05: the largest of 75 is ~1.12, and ~1.2 parameters would show 3 of 200 outside
#: 3 sigma), so the per-parameter checks run on 1000 seeds; the NEES runs on the first 200
#: as asked (its interval narrows with the seeds until a 1 % linearisation bias shows).
SEEDS = 1000
NEES_SEEDS = 200


@pytest.mark.slow
@pytest.mark.parametrize("arm", sorted(ARMS))
def test_the_reported_covariance_of_every_unknown_is_true(arm):
    """One campaign per arm (about a minute and a half; one test so that one worker runs
    it): the state is every unknown; each parameter is inside its 3 sigma in >= 99 % of
    the seeds; the whole state's mean NEES over the first 200 seeds is inside the
    chi-square 95 % interval; each parameter's RMSE is within 1.1 of the Cramér-Rao bound."""
    urdf, tip, centre = ARMS[arm]
    robot = Robot(urdf, tip)
    campaign = kinematic_campaign(
        observable_design(robot, str(urdf), tip, centre), robot, T_TRUE, ALL_UNKNOWNS, range(SEEDS)
    )
    names, dim = campaign.parameters, len(campaign.parameters)
    assert dim == 6 + 6 + 3 + 6 + 36 + 3 * 6  # base, two targets, offsets, origins, 3 sensors
    assert campaign.converged.all()
    worst = int(np.argmin(campaign.coverage))
    assert campaign.coverage[worst] >= 0.99, (names[worst], campaign.coverage[worst])
    low, high = chi2.ppf([0.025, 0.975], NEES_SEEDS * dim) / NEES_SEEDS
    assert low <= campaign.nees[:NEES_SEEDS].mean() <= high, (low, high)
    ratio = campaign.rmse / campaign.crlb
    worst = int(np.argmax(ratio))
    assert ratio[worst] <= 1.1, (names[worst], ratio[worst])


# -- model adequacy: joint origins off, calibrated with the nominal URDF ----------------


def origins_off(robot: Robot, seed: int):
    """The observable design, its readings taken on an arm whose joint origins are off by
    the typical 0.3 mm and 1 mrad; every other unknown as the set states it."""
    cs = observable_design(robot, str(ZEBRA_URDF), "tool_tip", ARMS["zebra"][2])
    rng = np.random.default_rng(seed)
    origins = unknowns_of(build_models(cs, robot=robot))["joint-origins"]
    truth = draw_truth({"joint-origins": origins}, rng)
    return remeasure(cs, robot, T_TRUE, truth, rng)


def test_origin_errors_fail_the_adequacy_test_and_the_summary_names_the_remedy(zebra):
    flagged = 0
    for seed in range(30):
        cs = origins_off(zebra, seed)
        estimate = estimate_set(cs)
        if not all(test["consistent"] for test in estimate.diagnostics["adequacy"].values()):
            flagged += 1
    assert flagged >= 0.95 * 30
    text = summary(estimate, cs)
    assert "ADEQUACY" in text and "consider --unknowns base,target" in text
    # with the target estimated, what is left points at the joint origins
    with_target = estimate_set(cs, unknowns=("base", "target"))
    assert "consider --unknowns base,target,joint-origins" in summary(with_target, cs)


def test_estimating_the_origins_makes_the_same_data_consistent_again(zebra):
    """The same sets with ``--unknowns base,joint-origins``: every sensor passes its
    chi-square test in 95 % of the sets, and the base's NEES over the sets is inside the
    chi-square 95 % interval."""
    nees, consistent = [], 0
    for seed in range(30):
        estimate = estimate_set(origins_off(zebra, seed), unknowns=("base", "joint-origins"))
        consistent += all(t["consistent"] for t in estimate.diagnostics["adequacy"].values())
        error = gtsam.Pose3.Logmap(estimate.T_planned_actual.between(T_TRUE))
        nees.append(error @ np.linalg.solve(estimate.covariance, error))
    low, high = chi2.ppf([0.025, 0.975], 30 * 6) / 30
    assert low <= np.mean(nees) <= high
    assert consistent >= 0.95 * 30 - 1e-9


def test_a_nominal_robot_passes_the_adequacy_test(zebra):
    """No origin error: the base-only fit is consistent (the test is not always false)."""
    cs = observable_design(zebra, str(ZEBRA_URDF), "tool_tip", ARMS["zebra"][2])
    rng = np.random.default_rng(5)
    estimate = estimate_set(remeasure(cs, zebra, T_TRUE, {}, rng))
    assert all(t["consistent"] for t in estimate.diagnostics["adequacy"].values())
