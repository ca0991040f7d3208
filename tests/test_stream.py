"""The online calibrator and `fusion stream`: batch equality, resume after SIGKILL, bad lines."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fusion.cli import main
from fusion.estimators.ekf import ekf
from fusion.estimators.online import OnlineCalibrator
from fusion.estimators.stream_state import state_checksum
from fusion.format import read_calibration_result, read_calibration_set, reading_to_dict
from fusion.sensors import build_models
from tests.poses import pose_difference

DATASET = Path(__file__).resolve().parents[1] / "datasets" / "paper-experiment.json"


@pytest.fixture(scope="module")
def cs():
    return read_calibration_set(DATASET)


@pytest.fixture(scope="module")
def lines(cs):
    return [json.dumps({**reading_to_dict(r), "t": 0.5 * i}) for i, r in enumerate(cs.measurements)]


def fusion_command() -> list[str]:
    script = Path(sys.executable).with_name("fusion")
    return [str(script)] if script.exists() else [sys.executable, "-m", "fusion.cli"]


def test_streaming_a_set_ends_at_the_batch_ekf(cs):
    calibrator = OnlineCalibrator(cs)
    statuses = [calibrator.update(r).status for r in cs.measurements]
    online = calibrator.finish()
    batch = ekf(build_models(cs))
    assert pose_difference(online.T_planned_actual, batch.T_planned_actual) <= 1e-12
    np.testing.assert_allclose(online.covariance, batch.covariance, rtol=1e-12, atol=0)
    assert statuses.count("initialised") == 1
    assert statuses.index("initialised") == len(batch.diagnostics["init_indices"]) - 1


@pytest.mark.parametrize("outlier", [False, True])
def test_the_online_estimate_is_the_batch_ekf_estimate_field_by_field(cs, outlier):
    """One "EKF state -> Estimate": converged, NIS, outliers and residuals agree too."""
    readings = list(cs.measurements)
    if outlier:  # a gross encoder error late in the stream: the gate rejects it
        index = next(i for i in range(len(readings) - 1, 0, -1) if readings[i].sensor == "encoders")
        joints = list(readings[index].joints)
        joints[1] += 0.05
        readings[index] = replace(readings[index], joints=tuple(joints))
    calibrator = OnlineCalibrator(cs)
    for reading in readings:
        calibrator.update(reading)
    online = calibrator.finish()
    batch = ekf(build_models(replace(cs, measurements=tuple(readings))))
    assert bool(online.outliers) == outlier
    for name in ("estimator", "converged", "iterations", "outliers", "sensors", "residuals"):
        assert getattr(online, name) == getattr(batch, name), name
    for key in ("nis", "mean_nis", "mean_nis_per_dof", "rejected", "init_indices"):
        np.testing.assert_allclose(online.diagnostics[key], batch.diagnostics[key], rtol=1e-9)


def test_the_calibrator_counts_lines_itself(cs, lines):
    calibrator = OnlineCalibrator(cs)
    results = list(calibrator.take_lines(["", lines[0], "{bad", lines[1]]))
    assert [r.number for r in results] == [2, 3, 4]
    assert results[1].error is not None and results[1].update is None
    assert calibrator.lines_done == 4 and calibrator.readings_seen == 2
    assert calibrator.last_t == 0.5
    with pytest.raises(AttributeError):
        calibrator.lines_done = 0  # the stream's bookkeeping is the calibrator's own


def test_save_and_load_resume_exactly(cs, tmp_path):
    reference = OnlineCalibrator(cs)
    for reading in cs.measurements:
        reference.update(reading)
    for cut in (5, 21, 60):
        first = OnlineCalibrator(cs)
        for reading in cs.measurements[:cut]:
            first.update(reading)
        first.save(tmp_path / "state.json")
        second = OnlineCalibrator.load(tmp_path / "state.json", cs)
        for reading in cs.measurements[cut:]:
            second.update(reading)
        assert second.estimate.T_planned_actual.equals(reference.estimate.T_planned_actual, 0.0)
        np.testing.assert_array_equal(second.estimate.covariance, reference.estimate.covariance)


def test_fusion_stream_at_eof_equals_the_batch_ekf(cs, lines, tmp_path, monkeypatch, capsys):
    import io

    monkeypatch.setattr(sys, "stdin", io.StringIO("\n".join(lines) + "\n"))
    out = tmp_path / "result.json"
    assert main(["stream", "--set", str(DATASET), "-o", str(out)]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["line"] for r in rows] == list(range(1, len(lines) + 1))
    result = read_calibration_result(out)
    batch = ekf(build_models(cs))
    assert pose_difference(result.T_planned_actual.pose3(), batch.T_planned_actual) <= 1e-12
    np.testing.assert_allclose(
        rows[-1]["position"], batch.T_planned_actual.translation(), atol=1e-15
    )


BAD_LINES = {
    "malformed JSON": "{not json",
    "NaN": '{"sensor": "laser", "reflector": [NaN, 0, 0], "position": [0, 0, 0]}',
    "unknown sensor": '{"sensor": "sonar", "point": "g00"}',
    "unknown grid point": '{"sensor": "encoders", "point": "g99", "joints": [0, 0, 0, 0, 0, 0]}',
    "wrong joint count": '{"sensor": "encoders", "point": "g00", "joints": [0, 0]}',
    "joint beyond its limit": '{"sensor": "encoders", "point": "g00", '
    '"joints": [0, 0.5, 1.8, 0, 0.5, 0]}',
    "time going backwards": None,  # built from a good line below
    "not an object": "[1, 2, 3]",
    "bad time stamp": '{"t": "soon", "sensor": "laser", "reflector": [0, 0, 0], '
    '"position": [0, 0, 0]}',
}


@pytest.mark.parametrize("kind", BAD_LINES)
def test_a_bad_line_is_one_error_line_and_changes_nothing(kind, cs, lines, monkeypatch, capsys):
    import io

    bad = BAD_LINES[kind] or json.dumps({**json.loads(lines[30]), "t": 0.0})
    stream = [*lines[:30], bad, *lines[30:]]
    monkeypatch.setattr(sys, "stdin", io.StringIO("\n".join(stream) + "\n"))
    assert main(["stream", "--set", str(DATASET)]) == 0
    captured = capsys.readouterr()
    errors = captured.err.splitlines()
    assert len(errors) == 1 and errors[0].startswith("fusion: stream: line 31: ")
    rows = [json.loads(line) for line in captured.out.splitlines()]
    assert len(rows) == len(lines) and 31 not in [r["line"] for r in rows]
    clean = OnlineCalibrator(cs)
    for reading in cs.measurements:
        clean.update(reading)
    np.testing.assert_array_equal(
        rows[-1]["position"], clean.estimate.T_planned_actual.translation()
    )


def test_a_line_with_a_joint_beyond_its_limit_names_it(cs):
    """The stream checks each line's joints as a set's: the elbow at 1.8 rad (its limit is
    100 deg) is named by its reading's path, value and limits; the filter is as it was."""
    calibrator = OnlineCalibrator(cs)
    result = calibrator.take_line(BAD_LINES["joint beyond its limit"])
    assert calibrator.readings_seen == 0 and result.error is not None
    assert str(result.error) == (
        f"{DATASET}: measurements[0].joints[2]: joint 'elbow' outside its URDF limits; got 1.8; "
        "expected a value within [-0.523599, 1.74533] rad (its URDF limits, to 0.01 rad)"
    )


def run_until_killed(lines: list[str], state: Path, kill_after: int) -> None:
    """Feed lines one at a time; SIGKILL the process once kill_after outputs came back."""
    process = subprocess.Popen(
        [*fusion_command(), "stream", "--set", str(DATASET), "--state", str(state)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        bufsize=1,
    )
    try:
        for line in lines[:kill_after]:
            process.stdin.write(line + "\n")
            process.stdin.flush()
            process.stdout.readline()
        os.kill(process.pid, signal.SIGKILL)
    finally:
        process.wait(timeout=30)


def run_to_end(lines: list[str], state: Path | None, out: Path) -> list[dict]:
    args = [*fusion_command(), "stream", "--set", str(DATASET), "-o", str(out)]
    if state is not None:
        args += ["--state", str(state)]
    done = subprocess.run(
        args, input="\n".join(lines) + "\n", capture_output=True, text=True, check=True
    )
    return [json.loads(line) for line in done.stdout.splitlines()]


def assert_resumed_exactly(out: Path, reference, state: Path, n_lines: int) -> dict:
    """The resumed run's result is the uninterrupted one's (1e-12) and its state applied
    each reading exactly once; returns that final state."""
    resumed = read_calibration_result(out)
    assert (
        pose_difference(resumed.T_planned_actual.pose3(), reference.T_planned_actual.pose3())
        <= 1e-12
    )
    np.testing.assert_allclose(resumed.covariance, reference.covariance, rtol=1e-12, atol=0)
    final = json.loads(state.read_text())
    indices = [u[0] for u in final["updates"]] + final["init_indices"] + final["init_rejected"]
    assert sorted(indices) == list(range(n_lines))  # each reading exactly once
    return final


def test_killed_with_sigkill_and_restarted_resumes_exactly(lines, tmp_path):
    reference_out = tmp_path / "reference.json"
    run_to_end(lines, None, reference_out)
    reference = read_calibration_result(reference_out)
    rng = np.random.default_rng(4)
    for trial, kill_after in enumerate(rng.integers(3, len(lines) - 3, size=3)):
        state = tmp_path / f"state{trial}.json"
        run_until_killed(lines, state, int(kill_after))
        done = json.loads(state.read_text())["lines_done"]
        assert kill_after - 1 <= done <= kill_after + 1
        out = tmp_path / f"result{trial}.json"
        run_to_end(lines[done:], state, out)
        assert_resumed_exactly(out, reference, state, len(lines))


def test_a_state_of_another_set_is_refused(cs, tmp_path):
    other = tmp_path / "other.json"
    shutil.copy(DATASET, other)
    calibrator = OnlineCalibrator(cs)
    calibrator.update(cs.measurements[0])
    state = tmp_path / "state.json"
    calibrator.save(state)
    doc = json.loads(state.read_text())
    doc["set"] = "someone-else"
    doc["checksum"] = state_checksum(doc)  # as fusion wrote it for that other set
    state.write_text(json.dumps(doc))
    from fusion.errors import FusionError

    with pytest.raises(FusionError, match="another set"):
        OnlineCalibrator.load(state, cs)


def test_a_killed_run_replayed_from_its_start_applies_each_line_once(lines, tmp_path):
    """What a user does after a kill: the same command again, the whole stream on stdin."""
    reference_out = tmp_path / "reference.json"
    run_to_end(lines, None, reference_out)
    reference = read_calibration_result(reference_out)
    state = tmp_path / "state.json"
    run_until_killed(lines, state, 40)
    done = json.loads(state.read_text())["lines_done"]
    out = tmp_path / "result.json"
    rows = run_to_end(lines, state, out)  # the full stream again
    assert [r["line"] for r in rows] == list(range(done + 1, len(lines) + 1))
    final = assert_resumed_exactly(out, reference, state, len(lines))
    assert final["lines_done"] == len(lines)


def _stream(state, text, monkeypatch, capsys):
    import io

    monkeypatch.setattr(sys, "stdin", io.StringIO(text))
    code = main(["stream", "--set", str(DATASET), "--state", str(state)])
    return code, capsys.readouterr()


def test_a_replay_that_differs_from_what_was_applied_names_the_first_differing_line(
    lines, tmp_path, monkeypatch, capsys
):
    state = tmp_path / "state.json"
    assert _stream(state, "\n".join(lines[:30]) + "\n", monkeypatch, capsys)[0] == 0
    before = state.read_bytes()
    changed = [*lines[:6], lines[20], *lines[7:]]
    code, captured = _stream(state, "\n".join(changed) + "\n", monkeypatch, capsys)
    assert code == 2 and captured.err.count("\n") == 1
    assert "line 7: line 7 differs from the line 7 the state applied" in captured.err
    assert state.read_bytes() == before  # nothing applied
    # Only the remainder: applied from line 31 on.
    code, captured = _stream(state, "\n".join(lines[30:]) + "\n", monkeypatch, capsys)
    assert code == 0, captured.err
    assert json.loads(captured.out.splitlines()[0])["line"] == 31


@pytest.mark.parametrize("damage", ["truncated", "edited", "not json"])
def test_a_damaged_state_is_refused_naming_it_never_restarted(
    lines, tmp_path, monkeypatch, capsys, damage
):
    state = tmp_path / "state.json"
    assert _stream(state, "\n".join(lines[:30]) + "\n", monkeypatch, capsys)[0] == 0
    text = state.read_text()
    if damage == "truncated":
        state.write_text(text[: len(text) // 2])
    elif damage == "edited":
        doc = json.loads(text)
        doc["covariance"][0][0] *= 2.0
        state.write_text(json.dumps(doc))
    else:
        state.write_bytes(b"\x00\xff garbage")
    damaged = state.read_bytes()
    code, captured = _stream(state, "\n".join(lines) + "\n", monkeypatch, capsys)
    assert code == 2 and captured.err.count("\n") == 1 and captured.out == ""
    assert str(state) in captured.err
    if damage == "edited":
        assert "corrupted (its checksum does not match" in captured.err
    assert state.read_bytes() == damaged


def test_a_second_stream_on_the_same_state_is_refused_naming_the_holder(lines, tmp_path):
    state = tmp_path / "state.json"
    first = subprocess.Popen(
        [*fusion_command(), "stream", "--set", str(DATASET), "--state", str(state)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        for line in lines[:30]:
            first.stdin.write(line + "\n")
            first.stdin.flush()
            first.stdout.readline()  # applied: it holds the lock
        second = subprocess.run(
            [*fusion_command(), "stream", "--set", str(DATASET), "--state", str(state)],
            input="\n".join(lines) + "\n",
            capture_output=True,
            text=True,
            check=False,
        )
        assert second.returncode == 2
        assert f"in use by another fusion stream (process {first.pid})" in second.stderr
        assert second.stderr.count("\n") == 1 and second.stdout == ""
    finally:
        first.stdin.close()
        first.wait(timeout=60)
    assert first.returncode == 0
    assert json.loads(state.read_text())["lines_done"] == 30


def test_a_long_stream_with_bad_lines_reports_each_by_number_in_flat_memory(cs, lines):
    """30 000 lines, 1 % malformed: each bad line named by its number; the memory the
    calibrator holds stops growing once its statistics window is full."""
    import io

    import psutil

    from fusion.estimators.online import STATISTICS_WINDOW
    from fusion.tools.stream import run_stream

    rng = np.random.default_rng(0)
    n = 30_000
    bad = set(rng.choice(np.arange(1, n + 1), size=n // 100, replace=False).tolist())
    readings = [json.dumps(reading_to_dict(r)) for r in cs.measurements]
    rss = {}

    def stream():
        for number in range(1, n + 1):
            if number in (STATISTICS_WINDOW + 5_000, n):
                rss[number] = psutil.Process().memory_info().rss
            yield (
                '{"sensor": "encoders", "point": \n'
                if number in bad
                else readings[number % len(readings)] + "\n"
            )

    out, err = io.StringIO(), io.StringIO()
    run_stream(OnlineCalibrator(cs), stream(), out, err)
    reported = [int(line.split()[3].rstrip(":")) for line in err.getvalue().splitlines()]
    assert reported == sorted(bad)
    assert len(out.getvalue().splitlines()) == n - len(bad)
    growth = rss[n] - rss[STATISTICS_WINDOW + 5_000]
    assert growth < 20e6, f"{growth / 1e6:.1f} MB over {n - STATISTICS_WINDOW - 5_000} lines"


def test_an_estimate_taken_mid_stream_does_not_stop_it(cs, lines):
    calibrator = OnlineCalibrator(cs)
    for line in lines[:60]:
        calibrator.take_line(line)
    middle = calibrator.estimate
    for line in lines[60:]:
        assert calibrator.take_line(line).error is None
    assert len(middle.diagnostics["nis"]) < len(calibrator.finish().diagnostics["nis"])


def test_a_version_2_state_is_refused_with_what_to_do(cs, tmp_path):
    """States written before digests and checksums (version 2) cannot resume a replay."""
    from fusion.errors import FusionError

    calibrator = OnlineCalibrator(cs)
    calibrator.update(cs.measurements[0])
    state = tmp_path / "state.json"
    calibrator.save(state)
    doc = json.loads(state.read_text())
    doc["version"] = 2
    for key in ("checksum", "line_digests"):
        del doc[key]
    state.write_text(json.dumps(doc))
    with pytest.raises(FusionError, match=r"unsupported state version.*run the stream from its"):
        OnlineCalibrator.load(state, cs)


def test_blank_lines_do_not_decide_between_a_replay_and_the_remainder(
    lines, tmp_path, monkeypatch, capsys
):
    stream = ["", *lines]  # the stream begins with a blank line
    state = tmp_path / "state.json"
    assert _stream(state, "\n".join(stream[:31]) + "\n", monkeypatch, capsys)[0] == 0
    code, captured = _stream(state, "\n".join(["", *stream[31:]]) + "\n", monkeypatch, capsys)
    assert code == 0, captured.err  # a remainder that also begins with a blank line
    assert json.loads(captured.out.splitlines()[0])["line"] == 33
    replay = tmp_path / "replay.json"
    assert _stream(replay, "\n".join(stream[:31]) + "\n", monkeypatch, capsys)[0] == 0
    code, captured = _stream(replay, "\n".join(stream) + "\n", monkeypatch, capsys)
    assert code == 0, captured.err  # the whole stream again: its first 31 lines skipped
    assert json.loads(captured.out.splitlines()[0])["line"] == 32
