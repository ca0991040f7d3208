"""Online hand-off to the replanner (issue 6, part 3) against independent truth.

Truth here: the batch EKF on the same readings, the set's true base error composed with FK
of the recorded joints against the paper's circle formula written out, numerical
derivatives of the believed base, numerical derivatives of the Jacobian, and the joint
rates' steps taken straight from the recorded run.
"""

from __future__ import annotations

import csv
import io
import json

import gtsam
import numpy as np
import pytest

from fusion.cli import main
from fusion.errors import UsageError
from fusion.estimators.ekf import ekf
from fusion.estimators.online import OnlineCalibrator
from fusion.evaluation.synthesis import ZEBRA_ZERO_HOME
from fusion.format import reading_to_dict, write_calibration_set
from fusion.replan.blend import (
    EstimateSchedule,
    OnlineLaw,
    jacobian_lipschitz,
    rate_step_bound,
    schedule_from_stream,
)
from fusion.replan.control import PoseLaw
from fusion.replan.simulation import simulate_replan
from fusion.replan.trajectories import CIRCLE_CENTRE, CircleTrajectory
from fusion.sensors import build_models, load_robot
from fusion.tools.replan import replan_job
from tests.poses import pose_difference

STREAM_SECONDS = 4.0  # the readings arrive over the first 4 s of the 20 s circle
R0, W0 = 0.075, np.pi / 5  # paper §6


@pytest.fixture(scope="module")
def cs(paper_experiment):
    return paper_experiment.calibration_set


@pytest.fixture(scope="module")
def lines(cs):
    n = len(cs.measurements)
    return [
        json.dumps({**reading_to_dict(r), "t": STREAM_SECONDS * i / n})
        for i, r in enumerate(cs.measurements)
    ]


@pytest.fixture(scope="module")
def schedule(cs, lines):
    return schedule_from_stream(cs, lines, io.StringIO())


@pytest.fixture(scope="module")
def robot(cs):
    return load_robot(cs)


@pytest.fixture(scope="module")
def runs(cs, robot, schedule):
    """(method, tau) -> (law, run), simulated once per module."""
    cache = {}

    def get(method: str, tau: float):
        if (method, tau) not in cache:
            law = OnlineLaw(schedule, method=method, tau=tau)
            run = simulate_replan(robot, circle(), law, cs.truth.pose3(), q_guess=ZEBRA_ZERO_HOME)
            cache[method, tau] = law, run
        return cache[method, tau]

    return get


def circle() -> CircleTrajectory:
    return CircleTrajectory(duration=20.0)


def paper_circle(t: float) -> np.ndarray:
    """Paper §6 written out: c + [r0 sin(w0 t), 0, r0 cos(w0 t)]."""
    return np.asarray(CIRCLE_CENTRE) + R0 * np.array([np.sin(W0 * t), 0.0, np.cos(W0 * t)])


def max_rate_step(run) -> float:
    """Largest |q_dot(t + h) - q_dot(t)| [rad/s] of the recorded rates."""
    return float(np.max(np.linalg.norm(run.q_dot[1:] - run.q_dot[:-1], axis=1)))


# -- the schedule --------------------------------------------------------------------------


def test_the_schedule_ends_at_the_batch_ekf(cs, schedule):
    batch = ekf(build_models(cs)).T_planned_actual
    assert pose_difference(schedule.final, batch) <= 1e-12


def test_one_entry_per_accepted_update_at_its_time_stamp(cs, lines, schedule):
    calibrator = OnlineCalibrator(cs)
    statuses = [calibrator.update(r).status for r in cs.measurements]
    accepted = [i for i, s in enumerate(statuses) if s in ("initialised", "fused")]
    times = [json.loads(lines[i])["t"] for i in accepted]
    assert [e.t for e in schedule.entries] == times
    assert 0.0 < times[0] < 1.0 and times[-1] < STREAM_SECONDS
    errors = [pose_difference(e.T_planned_actual, cs.truth.pose3()) for e in schedule.entries]
    assert errors[-1] < errors[0]  # the estimate refines over the first seconds


def test_a_schedule_refuses_times_going_backwards():
    with pytest.raises(ValueError, match="never decrease"):
        EstimateSchedule.from_pairs([(1.0, gtsam.Pose3()), (0.5, gtsam.Pose3())])


# -- the blend -----------------------------------------------------------------------------


def test_the_blend_twist_is_the_derivative_of_the_believed_base(schedule):
    law = OnlineLaw(schedule, tau=0.5)
    first = schedule.entries[0].t
    t = np.r_[np.linspace(first + 1e-4, 4.4, 97), first + 0.25, schedule.entries[-1].t + 0.3]
    step = 1e-6
    base, ahead, behind = law.base(t), law.base(t + step), law.base(t - step)
    v_numeric = (ahead.p - behind.p) / (2 * step)
    dR = ahead.R @ np.transpose(behind.R, (0, 2, 1))
    w_numeric = np.array([gtsam.Rot3.Logmap(gtsam.Rot3(m)) for m in dR]) / (2 * step)
    np.testing.assert_allclose(base.twist[:, :3], v_numeric, atol=1e-7)
    np.testing.assert_allclose(base.twist[:, 3:], w_numeric, atol=1e-6)
    assert np.abs(base.twist).max() > 0.1  # the base does move


def test_the_blend_starts_at_the_prior_and_ends_at_the_last_estimate(schedule):
    law = OnlineLaw(schedule, tau=0.5)
    early = law.base(np.array([0.0, schedule.entries[0].t]))
    np.testing.assert_array_equal(early.R, np.broadcast_to(np.eye(3), (2, 3, 3)))
    np.testing.assert_array_equal(early.p, np.zeros((2, 3)))
    np.testing.assert_array_equal(early.twist, np.zeros((2, 6)))
    late = law.base(np.array([schedule.entries[-1].t + 0.5, 20.0]))
    final = schedule.final
    np.testing.assert_array_equal(late.R[1], final.rotation().matrix())
    np.testing.assert_array_equal(late.p[0], final.translation())
    np.testing.assert_array_equal(late.twist, np.zeros((2, 6)))


def test_an_empty_schedule_is_the_prior_law():
    samples = circle().sample(np.linspace(0.0, 20.0, 41))
    online = OnlineLaw(EstimateSchedule(()), tau=0.5).plan(samples)
    known = PoseLaw(gtsam.Pose3()).plan(samples)
    np.testing.assert_allclose(online.g_v, known.g_v, atol=1e-15)
    np.testing.assert_allclose(online.R_b1d, known.R_b1d, atol=1e-15)


def test_the_law_refuses_other_methods_and_negative_tau(schedule):
    with pytest.raises(ValueError, match="method"):
        OnlineLaw(schedule, method="velocity-space")
    with pytest.raises(ValueError, match="tau"):
        OnlineLaw(schedule, tau=-0.1)


# -- the run -------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["position", "pose"])
def test_the_joint_rate_step_stays_within_the_documented_bound(method, runs, robot, cs):
    law, run = runs(method, 0.5)
    bound = rate_step_bound(robot, circle(), law, run, cs.truth.pose3())
    measured = max_rate_step(run)
    assert bound.measured == pytest.approx(measured, rel=1e-12)
    assert measured <= bound.bound
    assert measured > 1e-3  # the blends do move the arm


@pytest.mark.parametrize("method", ["position", "pose"])
def test_the_tip_converges_on_the_plan_with_the_true_base(method, runs, robot, cs):
    _, run = runs(method, 0.5)
    T_true = cs.truth.pose3()
    tip = T_true.transformFrom(robot.p_actual_tip(run.q[-1]))
    assert np.linalg.norm(tip - paper_circle(20.0)) < 1e-4
    later = [
        np.linalg.norm(T_true.transformFrom(robot.p_actual_tip(run.q[k])) - paper_circle(run.t[k]))
        for k in range(6000, len(run.t), 997)
    ]
    assert max(later) < 1e-4
    assert run.max_position_error > 0.05  # it started far off, with the identity prior


@pytest.mark.parametrize("method", ["position", "pose"])
def test_the_feed_forward_follows_the_moving_reference(method, runs, robot, schedule):
    """Through the blends the tip stays on the believed reference R_c^T (p_bd - p_c)."""
    law, run = runs(method, 0.5)
    ks = np.arange(round(schedule.entries[0].t * 1000), round(5.0 * 1000), 7)
    base = law.base(run.t[ks])
    for k, R_c, p_c in zip(ks, base.R, base.p, strict=True):
        reference = R_c.T @ (paper_circle(run.t[k]) - p_c)  # paper eq. (20)
        assert np.linalg.norm(robot.p_actual_tip(run.q[k]) - reference) < 1e-5
    assert np.abs(base.twist).max() > 0.5  # while the believed base moves fast


def test_the_online_run_ends_where_the_last_estimate_alone_would(runs, robot, cs, schedule):
    _, online = runs("pose", 0.5)
    known = simulate_replan(
        robot, circle(), PoseLaw(schedule.final), cs.truth.pose3(), q_guess=ZEBRA_ZERO_HOME
    )
    np.testing.assert_allclose(online.position_error[-1], known.position_error[-1], atol=1e-9)


def test_without_blending_the_joint_rates_jump_past_the_bound(runs, robot, cs):
    law, blended = runs("pose", 0.5)
    bound = rate_step_bound(robot, circle(), law, blended, cs.truth.pose3()).bound
    _, stepped = runs("pose", 0.0)
    assert max_rate_step(stepped) > 10 * bound


def test_the_blend_step_falls_as_one_over_tau_squared(runs):
    fast = max_rate_step(runs("pose", 0.5)[1])
    slow = max_rate_step(runs("pose", 1.0)[1])
    assert 3.0 < fast / slow < 5.0


def test_the_lipschitz_bound_holds_for_numerical_jacobian_rates(robot):
    L = jacobian_lipschitz(robot)
    rng = np.random.default_rng(7)
    ratios = []
    for _ in range(200):
        q = rng.uniform(robot.lower, robot.upper)
        q_dot = rng.normal(size=robot.dof)
        step = 1e-6
        J_dot = (
            robot.jacobian_actual(q + step * q_dot) - robot.jacobian_actual(q - step * q_dot)
        ) / (2 * step)
        ratios.append(np.linalg.norm(J_dot, 2) / np.linalg.norm(q_dot))
    assert max(ratios) <= L
    assert max(ratios) > L / 10  # and is not vacuous


# -- the command ---------------------------------------------------------------------------


@pytest.fixture
def site(cs, lines, tmp_path):
    set_path, stream = tmp_path / "site.json", tmp_path / "stream.jsonl"
    write_calibration_set(cs, set_path)
    stream.write_text("\n".join(lines) + "\n")
    return set_path, stream


def test_fusion_replan_online_writes_the_run_and_the_estimates(site, schedule, tmp_path):
    set_path, stream = site
    out = tmp_path / "out"
    argv = ["replan", str(set_path), "--online", str(stream), "--out", str(out)]
    assert main([*argv, "--method", "position", "--blend-time", "0.5"]) == 0
    for name in ("trajectory.csv", "tracking.csv", "summary.json", "fig5.png", "fig6.png"):
        assert (out / name).stat().st_size > 0
    with open(out / "estimates.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(schedule.entries)
    assert float(rows[-1]["t"]) == schedule.entries[-1].t
    np.testing.assert_array_equal([float(rows[-1][c]) for c in "xyz"], schedule.final.translation())
    summary = json.loads((out / "summary.json").read_text())
    online = summary["online"]
    assert online["estimates"] == len(schedule.entries) and online["skipped_lines"] == []
    assert online["max_joint_rate_step_rad_s"] <= online["joint_rate_step_bound_rad_s"]
    assert summary["final_position_error_m"] < 1e-4


def test_a_bad_stream_line_is_one_error_line_and_skipped(site, schedule, tmp_path, capsys):
    set_path, stream = site
    lines = stream.read_text().splitlines()
    stream.write_text("\n".join([*lines[:40], "{not json", *lines[40:]]) + "\n")
    out = tmp_path / "out"
    argv = ["replan", str(set_path), "--online", str(stream), "--out", str(out)]
    assert main([*argv, "--duration", "1"]) == 0
    errors = capsys.readouterr().err.splitlines()
    assert len(errors) == 1 and errors[0].startswith(f"fusion: replan: {stream}: line 41: ")
    online = json.loads((out / "summary.json").read_text())["online"]
    assert online["skipped_lines"] == [41] and online["estimates"] == len(schedule.entries)


def test_fusion_replan_online_refuses_another_method(site, tmp_path, capsys):
    set_path, stream = site
    argv = ["replan", str(set_path), "--online", str(stream), "--out", str(tmp_path / "o")]
    assert main([*argv, "--method", "velocity-space"]) == 2
    assert capsys.readouterr().err.startswith("fusion: error: --method: online replanning")


def test_fusion_replan_online_refuses_a_result_and_a_negative_blend_time(site, tmp_path):
    set_path, stream = site
    result = tmp_path / "result.json"
    assert main(["calibrate", str(set_path), "-o", str(result)]) == 0
    with pytest.raises(UsageError, match="not a result"):
        replan_job(result, online=stream)
    with pytest.raises(UsageError, match="blend time"):
        replan_job(set_path, online=stream, blend_time=-1.0)
