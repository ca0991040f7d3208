"""Verdicts a user can act on (issue 20): "use" only for an answer that holds, "check" or
"not determined" naming the cause for each way a real import goes wrong, and the
adequacy test at its nominal level on correctly modelled sets (:mod:`fusion.estimators.
verdict`, :func:`fusion.estimators.identifiability.adequacy`)."""

from __future__ import annotations

import json
from dataclasses import replace

import gtsam
import numpy as np
import pytest
from scipy.special import ndtr, stdtrit

from fusion.cli import main
from fusion.estimators.identifiability import adequacy, interval_factor, redundancy_for
from fusion.evaluation.synthesis import PointTrackerSetup, preset, simulate, write_simulated_set
from fusion.tools.calibrate import estimate_set, summary

pytest.importorskip("cmeel", reason="the UR5 comes from example-robot-data (the robots extra)")


def ur5_tracker(poses: int, seed: int = 5, *, stated: bool = False):
    """The shipped ur5-tracker preset with ``poses`` configurations; the tracker's sigma
    withheld unless ``stated`` (as every real import leaves it)."""
    config = preset("ur5-tracker")
    config = replace(
        config, seed=seed, point_tracker=replace(PointTrackerSetup(), configurations=poses)
    )
    simulated = simulate(config)
    cs = simulated.calibration_set
    if not stated:
        cs = replace(cs, sensors={"tracker": replace(cs.sensors["tracker"], sigma=None)})
    return replace(simulated, calibration_set=cs)


# -- the table, row by row ----------------------------------------------------------


def test_three_poses_leave_the_noise_and_every_interval_not_determined(tmp_path, capsys):
    """3 poses, base + target: 9 rows for 9 parameters. Before: 3 sigma [0, 0, 0] mm, noise
    0.0000 mm, USE THIS CALIBRATION. Now: not determined, no interval, the poses to add."""
    path = write_simulated_set(ur5_tracker(3), tmp_path / "three.json")
    argv = ["calibrate", str(path), "--unknowns", "base,target", "-o", str(tmp_path / "r.json")]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "verdict   NOT DETERMINED" in out and "more pose" in out
    assert "3-sigma not determined" in out and "[0.000, 0.000, 0.000]" not in out
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["verdict"]["status"] == "not determined"
    assert result["verdict"]["interval_factor"] is None
    assert result["noise"]["tracker"]["determined"] is False
    assert result["noise"]["tracker"]["redundancy"] < 1.0

    report = tmp_path / "report"
    assert main(["compare", str(path), "--unknowns", "base,target", "--report", str(report)]) == 0
    capsys.readouterr()
    markdown = (report / "report.md").read_text()
    assert "ur5-tracker: not determined" in markdown and "use this calibration" not in markdown
    entry = json.loads((report / "results.json").read_text())["sets"][0]
    head = entry["headline"]
    assert head["verdict"] == "not determined"
    assert head["sigma3_position_m"] is None and head["sigma3_rpy_zyx_rad"] is None
    graph = next(r for r in entry["runs"] if r["estimator"] == "graph")
    assert graph["sigma3_position_m"] is None  # the tables show no bound either


def test_a_fourth_pose_determines_the_noise_and_widens_the_bounds_by_student_t(tmp_path):
    """4 poses: 3 degrees of freedom left. The verdict may say use, with the bounds widened
    by t_3(Phi(3)) / 3 (about 3.1x) and the poses that would bring them within 10 %."""
    cs = ur5_tracker(4).calibration_set
    estimate = estimate_set(cs, unknowns=("base", "target"))
    noise = estimate.diagnostics["noise"]["tracker"]
    assert noise["determined"] and noise["redundancy"] == pytest.approx(3.0, abs=0.05)
    verdict = estimate.diagnostics["verdict"]
    # One estimated noise carries (almost) all of the base: Welch-Satterthwaite's dof is
    # its redundancy (the priors' share, a few 1e-5, adds a little).
    dof = estimate.diagnostics["intervals"]["quantities"]["base"]["dof"]
    assert dof == pytest.approx(noise["redundancy"], rel=1e-3)
    expected = stdtrit(dof, ndtr(3.0)) / 3.0
    assert verdict["interval_factor"] == pytest.approx(expected, rel=1e-9)
    assert 2.9 < verdict["interval_factor"] < 3.3
    assert any("Student-t" in note and "more poses" in note for note in verdict["notes"])
    assert f"(x{expected:.2f}, Student-t)" in summary(estimate, cs)


def test_the_widened_bounds_hold_their_probability_where_the_plain_ones_do_not():
    """6 poses, the noise estimated from 9 degrees of freedom, 300 sets: the base and the
    target inside the widened 3 sigma as often as 3 sigma promises (99.73 %, at least 99 %
    of the 2700 axis draws), the plain bounds visibly less often (Student-t's 98.5 %)."""
    inside_widened = inside_plain = total = 0
    for seed in range(300):
        simulated = ur5_tracker(6, seed=1000 + seed)
        estimate = estimate_set(simulated.calibration_set, unknowns=("base", "target"))
        factor = estimate.diagnostics["verdict"]["interval_factor"]
        T_true = simulated.calibration_set.truth.pose3()
        error = gtsam.Pose3.Logmap(estimate.T_planned_actual.between(T_true))
        sigma = np.sqrt(np.diag(estimate.covariance))
        target = estimate.unknowns["target:tracker"]
        error = np.concatenate([error, np.asarray(PointTrackerSetup().target) - target.value])
        sigma = np.concatenate([sigma, target.sigma()])
        inside_widened += int(np.sum(np.abs(error) <= 3 * factor * sigma))
        inside_plain += int(np.sum(np.abs(error) <= 3 * sigma))
        total += error.size
    assert inside_widened / total >= 0.99
    assert inside_plain / total <= 0.993 < inside_widened / total


def test_an_encoder_sigma_stated_1000_times_too_large_is_said_so(paper_experiment):
    """Before: chi2/dof 9.7e-7, consistent, 3 sigma of 150-795 mm, no warning."""
    cs = paper_experiment.calibration_set
    loose = replace(cs.sensors["encoders"], sigma=cs.sensors["encoders"].sigma * 1000)
    cs = replace(cs, sensors={**cs.sensors, "encoders": loose})
    estimate = estimate_set(cs)
    test = estimate.diagnostics["adequacy"]["encoders"]
    assert test["finding"] == "too small" and not test["consistent"]
    verdict = estimate.diagnostics["verdict"]
    assert verdict["status"] == "check"
    overstated = next(r for r in verdict["reasons"] if "overstated" in r)
    factor = float(overstated.split("overstated by about ")[1].split("x")[0])
    assert 500 < factor < 2000  # the truth: 1000
    assert any("encoders's stated sigma" in r and "above" in r for r in verdict["reasons"])


def test_no_redundancy_with_the_noise_stated_cannot_say_use():
    """3 poses, the tracker's sigma stated: nothing left to test the model with. With the
    right robot: check ("no sensor's fit can be tested"); with a UR10's model for the UR5
    (a base ~0.3 m off, residuals 1000 sigmas): check, the fit failed however few the dof."""
    cs = ur5_tracker(3, stated=True).calibration_set
    verdict = estimate_set(cs, unknowns=("base", "target")).diagnostics["verdict"]
    assert verdict["status"] == "check"
    assert any("no sensor's fit can be tested" in r for r in verdict["reasons"])
    wrong = replace(cs, robot=replace(cs.robot, urdf="robot:ur10"))
    estimate = estimate_set(wrong, unknowns=("base", "target"))
    assert estimate.diagnostics["adequacy"]["tracker"]["finding"] == "too large"
    verdict = estimate.diagnostics["verdict"]
    assert verdict["status"] == "check"
    assert any("does not explain tracker" in r and "robot model" in r for r in verdict["reasons"])


@pytest.mark.parametrize("estimator", ["newton", "velocity-space"])
def test_estimators_that_do_not_weigh_the_readings_test_nothing(paper_experiment, estimator):
    """Newton (unweighted) and the velocity-space calibration (encoders only, unweighted)
    leave residuals that are no chi-square: untested, said so, never "the model does not
    explain" a correct set; the weighted ones say use on the same set."""
    cs = paper_experiment.calibration_set
    estimate = estimate_set(cs, estimator=estimator)
    assert all(t["finding"] == "not tested" for t in estimate.diagnostics["adequacy"].values())
    verdict = estimate.diagnostics["verdict"]
    assert verdict["status"] == "check"
    (reason,) = verdict["reasons"]
    assert "does not weigh the readings" in reason and "--estimator graph" in reason
    for weighted in ("graph", "closed-form", "ekf"):
        assert estimate_set(cs, estimator=weighted).diagnostics["verdict"]["status"] == "use"


def test_a_robust_loss_leaves_its_outliers_out_of_the_noise_estimate():
    """Two tracker readings 10 mm off, the noise estimated (truth 0.05 mm): with Cauchy or
    Huber both are named outliers and the noise comes out within 30 % of the truth;
    without a robust loss they inflate it (the bounds then still cover the truth)."""
    simulated = ur5_tracker(40)
    cs = simulated.calibration_set
    readings = list(cs.measurements)
    for i in (3, 17):
        readings[i] = replace(readings[i], position=tuple(np.asarray(readings[i].position) + 0.01))
    cs = replace(cs, measurements=tuple(readings))
    plain_dof = estimate_set(simulated.calibration_set, unknowns=("base", "target"))
    plain_dof = plain_dof.diagnostics["intervals"]["quantities"]["base"]["dof"]
    for robust in ("cauchy", "huber"):
        estimate = estimate_set(cs, unknowns=("base", "target"), robust=robust)
        assert estimate.outliers == (3, 17)
        sigma = estimate.diagnostics["noise"]["tracker"]["sigma"]
        assert abs(sigma / PointTrackerSetup().sigma - 1.0) < 0.3
        # what the statistics say leaves the outliers out, as the noise estimate does
        assert estimate.residuals["tracker"].n == 38
        assert estimate.residuals["tracker"].rms < 3 * PointTrackerSetup().sigma
        # the shares of the base's variance add up to 1 (the robust weights left out):
        # 38 readings, 114 - 9 rows of redundancy, as the clean set's 120 - 9 less 6
        dof = estimate.diagnostics["intervals"]["quantities"]["base"]["dof"]
        assert dof == pytest.approx(plain_dof - 6.0, abs=0.1)
    plain = estimate_set(cs, unknowns=("base", "target"))
    assert plain.diagnostics["noise"]["tracker"]["sigma"] > 10 * PointTrackerSetup().sigma
    error = gtsam.Pose3.Logmap(plain.T_planned_actual.between(cs.truth.pose3()))
    assert np.all(np.abs(error) <= 3 * np.sqrt(np.diag(plain.covariance)))


def test_a_sensor_without_redundancy_leaves_open_only_what_it_carries():
    """The zebra design (board and laser stated) with one or two reflector readings whose
    noise is estimated: one reading leaves the reflector's noise undetermined, but it
    carries almost none of the base (the base's bounds stay, its own target's open); two
    widen the base by Welch-Satterthwaite's effective dof (x1.1), not the reflector's 3
    dof alone (x5.5)."""
    from fusion.evaluation.kinematic import remeasure
    from fusion.robot import Robot
    from tests.test_kinematic_campaign import ARMS, T_TRUE, observable_design

    urdf, tip, centre = ARMS["zebra"]
    robot = Robot(urdf, tip)
    cs = remeasure(
        observable_design(robot, str(urdf), tip, centre),
        robot,
        T_TRUE,
        {},
        np.random.default_rng(0),
    )
    reflector = [i for i, r in enumerate(cs.measurements) if r.sensor == "reflector"]
    factors = {}
    for kept in (1, 2):
        dropped = set(reflector[kept:])
        readings = tuple(r for i, r in enumerate(cs.measurements) if i not in dropped)
        few = _unstated(replace(cs, measurements=readings), ["reflector"])
        estimate = estimate_set(few, unknowns=("base", "target"))
        verdict = estimate.diagnostics["verdict"]
        assert verdict["status"] == "use", verdict["reasons"]
        factors[kept] = estimate.diagnostics["intervals"]["quantities"]
    assert (
        factors[1]["base"]["factor"] == 1.0 and factors[1]["target:reflector"]["factor"] == np.inf
    )
    assert 1.0 < factors[2]["base"]["factor"] < 1.3
    assert factors[2]["target:reflector"]["factor"] > factors[2]["base"]["factor"]


def test_a_correct_set_says_use(paper_experiment):
    estimate = estimate_set(paper_experiment.calibration_set)
    verdict = estimate.diagnostics["verdict"]
    assert verdict["status"] == "use", verdict["reasons"]
    assert verdict["interval_factor"] == 1.0 and not verdict["reasons"]


def test_a_tracker_noise_outside_its_kind_range_names_the_likely_causes(tmp_path):
    """The readings of a UR5 fitted with a UR10's model: the tracker's noise "estimated"
    at centimetres. Before: no warning, exit 0. Now: check, the robot model named first."""
    from fusion.data import robot_urdf
    from fusion.recordings.synthetic import ur5_plan, write_recording
    from fusion.robot import Robot
    from fusion.tools.imports import rosbag_set

    ur5 = Robot(*robot_urdf("ur5"))
    bag = write_recording(ur5_plan(ur5, n_poses=20, seed=3), ur5, tmp_path / "run", "sqlite3")
    cs, _ = rosbag_set(
        [bag],
        tmp_path / "run.json",
        tip_frame="tool0",
        joint_topic="/joint_states",
        point_tracker="/tracker/point",
        robot="ur10",
    )
    estimate = estimate_set(cs, unknowns=("base", "target"))
    sigma = estimate.diagnostics["noise"]["tracker_point"]["sigma"]
    assert sigma > 5e-3  # centimetres: no tracker is that poor
    verdict = estimate.diagnostics["verdict"]
    assert verdict["status"] == "check"
    (reason,) = [r for r in verdict["reasons"] if "estimated sigma" in r]
    assert "above" in reason and reason.index("robot model") < reason.index("units")
    assert "VERDICT" not in summary(estimate, cs) and "verdict   CHECK" in summary(estimate, cs)


def test_expected_noise_overrides_the_kind_range(tmp_path, capsys):
    """A user who knows the tracker reads to 1 mm: 0.05 mm estimated is then implausible
    (wrong units?); an unknown sensor name is refused, listing the sensors."""
    path = write_simulated_set(ur5_tracker(20), tmp_path / "s.json")
    argv = ["calibrate", str(path), "--unknowns", "base,target"]
    assert main(argv) == 0
    assert "verdict   USE" in capsys.readouterr().out
    assert main([*argv, "--expected-noise", "tracker=1e-3"]) == 0
    out = capsys.readouterr().out
    assert "verdict   CHECK" in out and "--expected-noise gives" in out
    assert main([*argv, "--expected-noise", "tracker=2e-5:1e-4"]) == 0
    assert "verdict   USE" in capsys.readouterr().out
    assert main([*argv, "--expected-noise", "trackr=1e-3"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'tracker'" in err and "trackr" in err


def test_a_base_a_kilometre_away_is_a_unit_error():
    """The tracker's readings in millimetres read as metres (its placement in metres): the
    base lands a kilometre away. The verdict names the unit options."""
    cs = ur5_tracker(20, stated=True).calibration_set
    scaled = tuple(
        replace(r, position=tuple(1e3 * np.asarray(r.position))) for r in cs.measurements
    )
    cs = replace(cs, measurements=scaled, truth=None)
    estimate = estimate_set(cs, unknowns=("base",))
    assert np.linalg.norm(estimate.T_planned_actual.translation()) > 500.0
    verdict = estimate.diagnostics["verdict"]
    assert verdict["status"] == "check"
    assert any("unit error" in r and "--length-unit" in r for r in verdict["reasons"])
    fine = estimate_set(ur5_tracker(20, stated=True).calibration_set, unknowns=("base",))
    assert not any("unit error" in r for r in fine.diagnostics["verdict"]["reasons"])


# -- the adequacy test itself ----------------------------------------------------------------


@pytest.mark.parametrize("dof", [3.0, 40.5, 600.0])
def test_the_two_sided_test_rejects_half_a_percent_in_each_tail(dof):
    """Chi-square draws with ``dof`` degrees of freedom: 0.5 % too large, 0.5 % too small
    (20 000 draws: within 0.2 %), each finding with the noise factor it implies."""
    rng = np.random.default_rng(1)
    rows, leverage = dof + 7.25, 7.25
    findings = [
        adequacy(x, rows, leverage, noise_estimated=False)["finding"]
        for x in rng.chisquare(dof, 20_000)
    ]
    assert abs(findings.count("too large") / 20_000 - 0.005) < 0.002
    assert abs(findings.count("too small") / 20_000 - 0.005) < 0.002
    overstated = adequacy(dof * 1e-6, rows, leverage, noise_estimated=False)
    assert overstated["noise_factor"] == pytest.approx(1e-3)


def test_no_degrees_of_freedom_or_an_estimated_noise_is_not_tested():
    assert adequacy(0.0, 9, 9.0, noise_estimated=False)["finding"] == "not tested"
    assert adequacy(5.0, 30, 6.0, noise_estimated=True)["finding"] == "not tested"
    assert adequacy(5.0, 30, 6.0, noise_estimated=True)["consistent"]


def test_the_interval_factor_is_student_t_and_tends_to_one():
    assert interval_factor(0.0) == np.inf
    assert interval_factor(1e6) == pytest.approx(1.0, abs=1e-4)
    assert interval_factor(3.0) == pytest.approx(stdtrit(3.0, ndtr(3.0)) / 3.0)
    r = redundancy_for(1.1)
    assert interval_factor(r) <= 1.1 < interval_factor(r - 1)


def test_leverages_add_up_to_the_determined_directions(paper_experiment):
    """Base only, every noise stated: the three sensors' leverages add up to the 6
    directions of the base (each between 0 and 6), the dof to the rows less 6."""
    estimate = estimate_set(paper_experiment.calibration_set)
    tests = estimate.diagnostics["adequacy"].values()
    assert sum(t["leverage"] for t in tests) == pytest.approx(6.0, abs=1e-9)
    assert all(0.0 < t["leverage"] < 6.0 for t in tests)


def test_leverages_charge_no_sensor_for_what_only_priors_hold():
    """UR5 + point tracker, base + target + joint origins: many directions only the priors
    hold (the rank is far below the 51 parameters). The leverage adds up to about the
    rank, not to the parameter count a row share would charge."""
    cs = ur5_tracker(40, stated=True).calibration_set
    estimate = estimate_set(cs, unknowns=("base", "target", "joint-origins"))
    found = estimate.diagnostics["identifiability"]
    (test,) = estimate.diagnostics["adequacy"].values()
    assert len(found["parameters"]) == 6 + 3 + 36 and found["rank"] < 40
    assert abs(test["leverage"] - found["rank"]) < 1.0
    assert test["dof"] == pytest.approx(120 - test["leverage"])


# -- the test's level and power over 200 correctly modelled (and one wrong) sets -------------

SETS = 200
#: 1 % nominal: over 200 sets the count of rejections is Binomial(200, 0.01), P(> 6) = 0.5 %.
MOST_REJECTED = 6


def _zebra_cases():
    from fusion.robot import Robot
    from tests.test_kinematic_campaign import ALL_UNKNOWNS, ARMS, observable_design

    urdf, tip, centre = ARMS["zebra"]
    robot = Robot(urdf, tip)
    design = observable_design(robot, str(urdf), tip, centre)
    origins = ("base", "target", "joint-origins")
    return robot, {
        "every unknown, noise stated": (design, ALL_UNKNOWNS, ()),
        "board + laser, origins, board noise estimated": (
            _only(design, ("board", "laser")), origins, ("board",),
        ),
        "reflector + laser, origins, reflector noise estimated": (
            _only(design, ("reflector", "laser")), origins, ("reflector",),
        ),
    }  # fmt: skip


def _only(cs, sensors):
    return replace(
        cs,
        sensors={k: v for k, v in cs.sensors.items() if k in sensors},
        measurements=tuple(r for r in cs.measurements if r.sensor in sensors),
    )


def _unstated(cs, sensors):
    found = dict(cs.sensors)
    for name in sensors:
        spec = found[name]
        found[name] = (
            replace(spec, sigma=None)
            if spec.type == "point-tracker"
            else replace(spec, sigma_position=None, sigma_rotation=None)
        )
    return replace(cs, sensors=found)


@pytest.mark.slow
def test_each_sensor_test_rejects_correct_sets_at_its_nominal_level():
    """200 sets per case, re-measured under a truth drawn from the priors of what is
    estimated (so the model is right): each stated sensor's test rejects at most 6 of
    200 (3 %; nominal 1 %); each estimated noise's variance is unbiased (mean of
    sigma_hat^2 / sigma^2 within 3 % of 1: its sd over 200 sets of ~110 dof is 1 %).
    Before, the pose tracker was flagged in 15 % of such sets."""
    from fusion.estimators.joint import joint_graph
    from fusion.evaluation.kinematic import draw_truth, remeasure, unknowns_of
    from fusion.sensors import build_models
    from tests.test_kinematic_campaign import T_TRUE

    robot, cases = _zebra_cases()
    for case, (design, unknowns, estimated) in cases.items():
        nominal = unknowns_of(build_models(design, robot=robot))
        drawn = {k: u for k, u in nominal.items() if u.option in unknowns}
        rejected: dict[str, int] = {}
        variance: dict[str, list[float]] = {}
        for seed in range(SETS):
            rng = np.random.default_rng(seed)
            cs = remeasure(design, robot, T_TRUE, draw_truth(drawn, rng), rng)
            estimate = joint_graph(
                build_models(_unstated(cs, estimated), robot=robot), unknowns=unknowns
            )
            for sensor, test in estimate.diagnostics["adequacy"].items():
                rejected[sensor] = rejected.get(sensor, 0) + (not test["consistent"])
                assert test["tested"] == (sensor not in estimated)
            for sensor in estimated:
                noise, spec = estimate.diagnostics["noise"][sensor], design.sensors[sensor]
                for quantity in ("sigma", "sigma_position", "sigma_rotation"):
                    if quantity in noise:
                        ratio = (noise[quantity] / getattr(spec, quantity)) ** 2
                        variance.setdefault(f"{sensor}.{quantity}", []).append(ratio)
        assert max(rejected.values()) <= MOST_REJECTED, (case, rejected)
        for name, ratios in variance.items():
            assert abs(np.mean(ratios) - 1.0) < 0.03, (case, name, np.mean(ratios))


@pytest.mark.slow
def test_encoders_cameras_and_lasers_are_rejected_at_the_nominal_level():
    """200 paper-experiment sets (encoders, camera, laser; every noise stated), base only
    and with the joint offsets: each sensor's test rejects at most 6 of 200."""
    rejected: dict[tuple[str, str], int] = {}
    for seed in range(SETS):
        for name, unknowns in (
            ("paper-experiment", ("base",)),
            ("paper-experiment-kinematic", ("base", "joint-offsets")),
        ):
            cs = simulate(replace(preset(name), seed=10_000 + seed)).calibration_set
            estimate = estimate_set(cs, unknowns=unknowns)
            for sensor, test in estimate.diagnostics["adequacy"].items():
                key = (name, sensor)
                rejected[key] = rejected.get(key, 0) + (not test["consistent"])
    assert max(rejected.values()) <= MOST_REJECTED, rejected


@pytest.mark.slow
def test_origin_errors_of_a_third_of_a_millimetre_are_flagged_in_95_percent_of_sets():
    """The nominal model fitted to readings of an arm whose joint origins are off by
    0.3 mm and 1 mrad (200 sets): "check" in at least 95 %, naming the sensor."""
    from tests.test_kinematic_campaign import origins_off

    robot, _ = _zebra_cases()
    flagged = 0
    for seed in range(SETS):
        verdict = estimate_set(origins_off(robot, seed)).diagnostics["verdict"]
        flagged += verdict["status"] == "check" and any(
            "does not explain" in r for r in verdict["reasons"]
        )
    assert flagged >= 0.95 * SETS, flagged


def test_the_joint_graph_weighs_encoders_at_the_base_it_estimates(paper_experiment):
    """Base only, every noise stated: the joint graph (the path of every unknown beyond
    the base) and the base graph are the same maximum likelihood, so the same estimate —
    also when the base is turned (the encoders' point covariance turns with it; the joint
    graph once evaluated it at the identity, and its encoder chi-square was 13 % high)."""
    from fusion.estimators.graph import graph
    from fusion.estimators.joint import joint_graph
    from fusion.sensors import build_models
    from tests.poses import pose_difference

    models = build_models(paper_experiment.calibration_set)
    assert (
        np.linalg.norm(gtsam.Rot3.Logmap(paper_experiment.calibration_set.truth.pose3().rotation()))
        > 0.3
    )
    joint, base = joint_graph(models, unknowns=("base",)), graph(models)
    assert pose_difference(joint.T_planned_actual, base.T_planned_actual) <= 1e-9
    np.testing.assert_allclose(joint.covariance, base.covariance, rtol=1e-6, atol=1e-18)


def test_results_written_before_the_verdicts_still_read(tmp_path):
    """A version 2 result as the library wrote it before (no verdict; adequacy without
    leverage, finding, tested or noise_factor; noise without redundancy) reads and writes
    back unchanged; a results document's run without a verdict gets its headline from its
    adequacy and identifiability, as before."""
    from fusion.evaluation.headline import headline
    from fusion.format import read_calibration_result, write_calibration_result

    path = write_simulated_set(ur5_tracker(20), tmp_path / "s.json")
    assert (
        main(["calibrate", str(path), "--unknowns", "base,target", "-o", str(tmp_path / "r.json")])
        == 0
    )
    doc = json.loads((tmp_path / "r.json").read_text())
    del doc["verdict"]
    for test in doc["adequacy"].values():
        for key in ("leverage", "tested", "finding", "noise_factor"):
            del test[key]
    for noise in doc["noise"].values():
        del noise["redundancy"], noise["determined"]
    old = tmp_path / "old.json"
    old.write_text(json.dumps(doc))
    result = read_calibration_result(old)
    assert result.verdict is None and result.adequacy["tracker"]["consistent"]
    write_calibration_result(result, tmp_path / "again.json")
    assert json.loads((tmp_path / "again.json").read_text())["adequacy"] == doc["adequacy"]

    run = {
        "status": "ok", "estimator": "graph", "sensors_requested": "all",
        "pose": {"position": [0, 0, 0], "orientation_wxyz": [1, 0, 0, 0],
                 "rpy_zyx": [0, 0, 0]},
        "covariance": np.eye(6).tolist(), "sigma3_position_m": [3e-3] * 3,
        "sigma3_rotation_rad": [3e-3] * 3, "outliers": [], "identifiability": [],
        "adequacy": {"laser": {"chi2_ratio": 40.0, "dof": 30.0, "consistent": False}},
    }  # fmt: skip
    head = headline({"runs": [run]})
    assert head["verdict"] == "check" and head["reasons"] == ["the model does not explain laser"]
    run["adequacy"]["laser"]["consistent"] = True
    assert headline({"runs": [run]})["verdict"] == "use"
