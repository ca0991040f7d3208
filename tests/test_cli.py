"""The fusion command: simulate, validate, help, and one-line errors with exit code 2."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fusion.cli import main
from fusion.format import read_calibration_set
from fusion.format.result import VERSION_2_KEYS
from fusion.sensors import build_models
from tests.conftest import check_sources_unchanged

DATA = Path(__file__).parent / "data"


def run(argv, capsys):
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_calibrate_help_lists_every_registered_estimator_and_loss(capsys):
    from fusion.estimators.registry import ESTIMATORS, ROBUST_LOSSES

    code, out, _ = run(["calibrate", "--help"], capsys)
    assert code == 0
    text = " ".join(out.split())
    assert "<" + "|".join(ESTIMATORS) + ">" in text and "velocity-space" in text
    assert "<" + "|".join(ROBUST_LOSSES) + ">" in text


@pytest.mark.parametrize(
    ("argv", "choices"),
    [
        (["calibrate", "--estimator", "kalman", "x.json"], "'newton', 'closed-form'"),
        (["calibrate", "--robust", "tukey", "x.json"], "'none', 'huber'"),
        (["replan", "x.json", "--out", "o", "--method", "warp"], "'position', 'pose'"),
    ],
)
def test_a_bad_choice_is_refused_by_the_parser_listing_the_choices(argv, choices, capsys):
    code, out, err = run(argv, capsys)
    assert code == 2 and out == "" and err.count("\n") == 1 and choices in err


def test_help_lists_the_subcommands(capsys):
    code, out, _ = run(["--help"], capsys)
    assert code == 0
    assert "simulate" in out and "validate" in out


def test_simulate_with_options_then_validate(tmp_path, capsys):
    out_path = tmp_path / "random.json"
    code, out, err = run(
        [
            "simulate", "-o", str(out_path), "--seed", "7", "--rows", "3", "--cols", "3",
            "--levels", "0,0.06", "--orientations", "--outliers", "0.2", "--survey-sigma", "1e-4",
            "--misplacement", "0.01,-0.02,0.003,0.2,0.01,-0.02", "--sensors", "encoders,laser",
        ],
        capsys,
    )  # fmt: skip
    assert code == 0, err
    cs = read_calibration_set(out_path)
    assert len(cs.grid) == 18 and set(cs.sensors) == {"encoders", "laser"}
    assert all(p.orientation_wxyz is not None and p.sigma == 1e-4 for p in cs.grid)
    np.testing.assert_allclose(cs.truth.pose3().translation(), [0.01, -0.02, 0.003], atol=1e-15)
    code, out, _ = run(["validate", str(out_path)], capsys)
    assert code == 0
    assert "18 points, 18 with orientation" in out and "encoders (encoders): 18 readings" in out


def test_simulate_images_writes_detectable_pngs(tmp_path, capsys):
    out_path = tmp_path / "sets" / "img.json"
    code, _, err = run(
        [
            "simulate",
            "--preset",
            "paper-experiment-images",
            "-o",
            str(out_path),
            "--rows",
            "2",
            "--cols",
            "2",
        ],
        capsys,
    )
    assert code == 0, err
    assert sorted(p.name for p in (out_path.parent / "images").iterdir()) == [
        f"g0{i}.png" for i in range(4)
    ]
    cameras = build_models(read_calibration_set(out_path), sensors=["camera"])
    assert len(cameras) == 4 and all(m.area > 500 for m in cameras)


def test_simulate_another_urdf_next_to_the_output(tmp_path, capsys):
    shutil.copy(DATA / "scara6.urdf", tmp_path / "scara6.urdf")
    out_path = tmp_path / "scara.json"
    code, _, err = run(
        [
            "simulate", "-o", str(out_path), "--urdf", "scara6.urdf", "--tip-frame", "probe_tip",
            "--centre", "0.4,0,0.1", "--rows", "2", "--cols", "3", "--spacing", "0.03",
            "--misplacement", "0.02,0.01,0,0.1,0,0", "--noise-scale", "0",
        ],
        capsys,
    )  # fmt: skip
    assert code == 0, err
    cs = read_calibration_set(out_path)
    assert cs.robot.urdf == "scara6.urdf" and "lift" in cs.robot.joint_names
    T = cs.truth.pose3()
    assert max(np.abs(m.residual(T)).max() for m in build_models(cs)) <= 1e-12


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["simulate", "--preset", "nope", "-o", "{tmp}/x.json"], "'--preset'"),
        (["simulate", "--misplacement", "1,2", "-o", "{tmp}/x.json"], "--misplacement"),
        (["simulate", "--sensors", "sonar", "-o", "{tmp}/x.json"], "--sensors"),
        (["simulate", "--urdf", "missing.urdf", "-o", "{tmp}/x.json"], "missing.urdf"),
        (["validate", "{tmp}/absent.json"], "absent.json"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, fragment, tmp_path, capsys):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    code, _, err = run(argv, capsys)
    assert code == 2
    assert err.count("\n") == 1 and fragment in err and "Traceback" not in err


def test_simulate_refuses_to_overwrite_without_force(tmp_path, capsys):
    target = tmp_path / "set.json"
    target.write_text("precious")
    code, _, err = run(["simulate", "--preset", "paper-simulation", "-o", str(target)], capsys)
    assert code == 2 and "--force" in err
    assert target.read_text() == "precious"


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate"],
        ["import", "csv", "t.csv", "--tip", "t", "--length-unit", "m", "--angle-unit", "rad"],
        ["import", "rosbag", "r.bag", "--tip", "t"],
        ["import", "industrial-calibration", "m.yaml", "--guesses", "g.yaml"],
        ["export", "r.json"],
    ],
)
def test_every_command_writing_one_file_refuses_an_existing_one_alike(
    argv, tmp_path, capsys, monkeypatch
):
    """fusion.files.refuse_existing: one message naming -o, the path and --force."""
    monkeypatch.chdir(tmp_path)
    Path("out.json").write_text("precious")
    code, out, err = run([*argv, "-o", "out.json"], capsys)
    assert code == 2 and out == ""
    assert err == (
        "fusion: error: -o: output exists; got 'out.json'; expected a new file, or --force\n"
    )
    assert Path("out.json").read_text() == "precious"


def test_a_command_gets_its_options_as_one_object_with_the_declared_defaults(
    tmp_path, capsys, monkeypatch
):
    """The options a dataclass of fusion.tools.options declares reach the tool as that
    object: the fields not given keep their defaults, a given one its value."""
    import fusion.tools.imports
    import fusion.tools.simulate
    from fusion.tools.options import PairingOptions, RosbagOptions, SimulateOptions

    got = []
    monkeypatch.setattr(fusion.tools.simulate, "simulate_command", lambda *a, **k: got.append(a))
    monkeypatch.setattr(fusion.tools.imports, "rosbag_command", lambda *a, **k: got.append(a))
    out = tmp_path / "x.json"
    assert run(["simulate", "-o", str(out)], capsys)[0] == 0
    assert run(["simulate", "-o", str(out), "--rows", "3", "--no-images"], capsys)[0] == 0
    argv = ["import", "rosbag", "r.bag", "-o", str(out), "--tip", "t", "--static-window", "2"]
    assert run(argv, capsys)[0] == 0
    assert got[0] == (out, SimulateOptions())
    assert got[1] == (out, SimulateOptions(rows=3, images=False))
    assert got[2] == ([Path("r.bag")], out, RosbagOptions(tip="t"), PairingOptions(2.0))


def test_the_command_line_loads_no_tool_before_a_command_runs():
    """Only the options (fusion.tools.options) load with the command line: the tools and
    their slow dependencies (matplotlib, SciPy, YAML, Dask) wait for a command to run."""
    code = (
        "import sys, fusion.cli; print(sorted(m for m in sys.modules if m.startswith("
        "('fusion.tools.', 'matplotlib', 'scipy', 'yaml', 'dask'))))"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert run.stdout.strip() == "['fusion.tools.options']"


def test_console_script_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "calibration-set", "version": 2}))
    exe = shutil.which("fusion") or sys.executable
    args = [exe] if exe.endswith("fusion") else [exe, "-m", "fusion.cli"]
    result = subprocess.run([*args, "validate", str(bad)], capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "version" in result.stderr


# -- fusion calibrate ------------------------------------------------------------------

DATASET = Path(__file__).resolve().parents[1] / "datasets" / "paper-experiment.json"


@pytest.mark.parametrize("estimator", ["graph", "closed-form", "newton", "ekf"])
def test_calibrate_writes_a_result_that_follows_the_format(estimator, tmp_path, capsys):
    out = tmp_path / "result.json"
    code, stdout, err = run(
        ["calibrate", str(DATASET), "--estimator", estimator, "-o", str(out)], capsys
    )
    assert code == 0, err
    doc = json.loads(out.read_text())
    assert doc["format"] == "calibration-result" and doc["estimator"] == estimator
    assert doc["sensors"] == ["encoders", "camera", "laser"]
    np.testing.assert_allclose(
        doc["T_planned_actual"]["position"], [-0.0118, -0.0577, 0.0026], atol=5e-4
    )
    assert np.linalg.eigvalsh(np.array(doc["covariance"])).min() > 0
    assert doc["error_vs_truth"]["position"] < 1e-3
    assert "mm" in stdout and "3-sigma" in stdout and "vs truth" in stdout


def test_calibrate_several_sets_into_a_folder(tmp_path, capsys):
    other = tmp_path / "copy" / "second.json"
    other.parent.mkdir()
    shutil.copy(DATASET, other)
    code, _, err = run(
        ["calibrate", str(DATASET), str(other), "-o", str(tmp_path / "results")], capsys
    )
    assert code == 0, err
    names = sorted(p.name for p in (tmp_path / "results").iterdir())
    assert names == ["paper-experiment.result.json", "second.result.json"]


def test_calibrate_with_a_sensor_subset(tmp_path, capsys):
    out = tmp_path / "r.json"
    code, stdout, _ = run(
        ["calibrate", str(DATASET), "--sensors", "laser,encoders", "-o", str(out)], capsys
    )
    assert code == 0
    assert json.loads(out.read_text())["sensors"] == ["encoders", "laser"]
    assert "camera" not in stdout


def test_calibrate_exit_3_when_not_converged_and_still_writes(tmp_path, capsys, monkeypatch):
    from dataclasses import replace

    import fusion.tools.calibrate as calibrate_module

    real = calibrate_module.estimate_set
    monkeypatch.setattr(
        calibrate_module, "estimate_set", lambda *a, **k: replace(real(*a, **k), converged=False)
    )
    out = tmp_path / "r.json"
    code, stdout, _ = run(["calibrate", str(DATASET), "-o", str(out)], capsys)
    assert code == 3
    assert json.loads(out.read_text())["converged"] is False
    assert "NOT CONVERGED" in stdout


@pytest.mark.parametrize(
    ("extra", "fragment"),
    [
        (["--estimator", "kalman"], "--estimator"),
        (["--robust", "tukey"], "--robust"),
        (["--estimator", "ekf", "--robust", "huber"], "graph"),
        (["--sensors", "sonar"], "sonar"),
    ],
)
def test_calibrate_bad_options_are_one_line_exit_2(extra, fragment, capsys):
    code, _, err = run(["calibrate", str(DATASET), *extra], capsys)
    assert code == 2 and err.count("\n") == 1 and fragment in err


def test_calibrate_refuses_to_overwrite_its_input(tmp_path, capsys):
    target = tmp_path / "set.json"
    shutil.copy(DATASET, target)
    before = target.read_bytes()
    code, _, err = run(["calibrate", str(target), "-o", str(target)], capsys)
    assert code == 2 and err.count("\n") == 1
    assert target.read_bytes() == before


# -- fusion replan ---------------------------------------------------------------------

SIMULATION = DATASET.with_name("paper-simulation.json")


def test_replan_velocity_space_writes_files_and_catches_up_by_the_horizon(tmp_path, capsys):
    out = tmp_path / "run"
    code, _, err = run(
        [
            "replan",
            str(SIMULATION),
            "--method",
            "velocity-space",
            "--duration",
            "6",
            "--out",
            str(out),
        ],
        capsys,
    )
    assert code == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["truth_known"] and summary["method"] == "velocity-space"
    assert summary["final_position_error_m"] <= 1e-4
    assert summary["max_position_error_m"] > 0.05  # it really started far off
    assert 4.0 <= summary["converge_time_s"] <= 5.0 + 1e-9  # the 5 s calibration horizon
    tracking = np.loadtxt(out / "tracking.csv", delimiter=",", skiprows=1)
    header = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert "waist" in " ".join(header) and len(tracking) == 6001
    np.testing.assert_allclose(tracking[-1, -2], summary["final_position_error_m"], rtol=1e-9)
    for name in ("fig5.png", "fig6.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_replan_from_a_result_file(tmp_path, capsys):
    result = tmp_path / "r.json"
    assert run(["calibrate", str(DATASET), "-o", str(result)], capsys)[0] == 0
    code, _, err = run(
        [
            "replan",
            str(result),
            "--method",
            "pose",
            "--duration",
            "2",
            "--out",
            str(tmp_path / "o"),
        ],
        capsys,
    )
    assert code == 0, err
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["estimator"] == "graph" and not summary["truth_known"]
    assert summary["final_position_error_m"] < 1e-6


@pytest.mark.parametrize(
    ("extra", "fragment"),
    [
        (["--method", "teleport"], "--method"),
        (["--trajectory", "missing.csv"], "missing.csv"),
    ],
)
def test_replan_bad_input_is_one_line_exit_2(extra, fragment, tmp_path, capsys):
    code, _, err = run(["replan", str(SIMULATION), "--out", str(tmp_path), *extra], capsys)
    assert code == 2 and err.count("\n") == 1 and fragment in err


def test_replan_unreachable_trajectory_fails_before_motion(tmp_path, capsys):
    far = tmp_path / "far.csv"
    far.write_text("t,x,y,z\n0,2.0,0,0.2\n1,2.1,0,0.2\n")
    code, _, err = run(
        ["replan", str(SIMULATION), "--trajectory", str(far), "--out", str(tmp_path / "o")], capsys
    )
    assert code == 2 and err.count("\n") == 1
    assert not (tmp_path / "o" / "trajectory.csv").exists()


def test_velocity_space_needs_a_set_not_a_result(tmp_path, capsys):
    result = tmp_path / "r.json"
    run(["calibrate", str(DATASET), "-o", str(result)], capsys)
    code, _, err = run(
        ["replan", str(result), "--method", "velocity-space", "--out", str(tmp_path / "o")], capsys
    )
    assert code == 2 and "calibration set" in err


@pytest.mark.parametrize(
    "argv",
    [
        ["stream", "--set", str(DATASET), "--gate", "2"],
        ["calibrate"],
        ["no-such-command"],
        ["simulate", "--rows", "zero", "-o", "x.json"],
        ["validate", str(DATASET), "--bogus"],
    ],
)
def test_usage_errors_are_one_line_exit_2(argv, capsys):
    code, _, err = run(argv, capsys)
    assert code == 2 and err.count("\n") == 1 and err.startswith("fusion: error: ")


# -- replanning names and uses the result's robot ----------------------------------------


def scara_result(tmp_path, capsys) -> Path:
    """A graph result of a simulated SCARA set, written into another folder than the set."""
    shutil.copy(DATA / "scara6.urdf", tmp_path / "scara6.urdf")
    cs_path = tmp_path / "scara.json"
    code, _, err = run(
        [
            "simulate", "-o", str(cs_path), "--urdf", "scara6.urdf", "--tip-frame", "probe_tip",
            "--centre", "0.4,0,0.1", "--rows", "3", "--cols", "3", "--spacing", "0.03",
            "--misplacement", "0.02,0.01,0,0.1,0,0",
        ],
        capsys,
    )  # fmt: skip
    assert code == 0, err
    result = tmp_path / "results" / "scara.result.json"
    assert run(["calibrate", str(cs_path), "-o", str(result)], capsys)[0] == 0
    return result


def test_replan_from_a_result_uses_the_robot_it_names(tmp_path, capsys):
    result = scara_result(tmp_path, capsys)
    doc = json.loads(result.read_text())
    assert doc["version"] == 2 and doc["robot"]["urdf"] == "../scara6.urdf"
    path = tmp_path / "line.csv"
    path.write_text("t,x,y,z\n0,0.40,0.0,0.10\n1,0.42,0.01,0.10\n2,0.40,0.02,0.10\n")
    out = tmp_path / "run"
    code, _, err = run(
        ["replan", str(result), "--trajectory", str(path), "--out", str(out)], capsys
    )
    assert code == 0, err
    header = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    joints = doc["robot"]["joint_names"]
    assert header == ["t", *joints, *(f"{j}_dot" for j in joints)]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["robot"]["tip_frame"] == "probe_tip"
    assert Path(summary["robot"]["urdf"]) == (tmp_path / "scara6.urdf").resolve()
    assert summary["robot"]["joint_names"] == joints
    assert summary["final_position_error_m"] < 1e-6


def test_replan_refuses_a_version_1_result_naming_the_robot_field(tmp_path, capsys):
    result = scara_result(tmp_path, capsys)
    doc = json.loads(result.read_text())
    for key in VERSION_2_KEYS:  # what a version 1 writer would not have written
        doc.pop(key, None)
    doc["version"] = 1
    result.write_text(json.dumps(doc))
    code, out, err = run(["replan", str(result), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and err.count("\n") == 1 and out == ""
    assert f"{result}: robot: " in err and "version 1" in err
    assert not (tmp_path / "o").exists()


def test_replan_summary_names_the_simulated_robot(tmp_path, capsys):
    out = tmp_path / "run"
    code, _, err = run(["replan", str(SIMULATION), "--duration", "1", "--out", str(out)], capsys)
    assert code == 0, err
    robot = json.loads((out / "summary.json").read_text())["robot"]
    assert Path(robot["urdf"]).name == "zebra_zero.urdf" and robot["tip_frame"] == "tool_tip"


def test_a_fleet_on_dask_gives_the_serial_results_exactly(tmp_path, capsys):
    """``fusion calibrate SETS... --workers 2`` (a local Dask cluster) writes, for every set,
    the result the one-after-the-other run writes (elapsed time apart); a bad set among
    them is one line naming it, as in a serial run."""
    import pickle

    from fusion.errors import SetFormatError
    from fusion.evaluation.synthesis import preset, simulate, write_simulated_set

    sets = []
    for seed in range(4):
        config = replace(preset("paper-experiment"), seed=seed, name=f"site{seed}")
        sets.append(
            write_simulated_set(simulate(config, base_dir=tmp_path), tmp_path / f"site{seed}.json")
        )
    docs = {}
    for workers in ("1", "2"):
        out = tmp_path / f"results{workers}"
        assert main(["calibrate", *map(str, sets), "--workers", workers, "-o", str(out)]) == 0
        docs[workers] = {
            p.name: {k: v for k, v in json.loads(p.read_text()).items() if k != "elapsed_s"}
            for p in out.iterdir()
        }
    check_sources_unchanged()
    assert len(docs["2"]) == 4 and docs["1"] == docs["2"]
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "calibration-set", "version": 1}')
    capsys.readouterr()
    assert main(["calibrate", str(sets[0]), str(bad), "--workers", "2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(bad) in err
    # errors cross process boundaries as they are
    error = SetFormatError("bad", file="f.json", path="grid", value=3, expected="a list")
    assert str(pickle.loads(pickle.dumps(error))) == str(error)


def test_a_fleet_task_holds_several_sets_and_a_bad_one_stops_after_those_before_it(
    tmp_path, monkeypatch
):
    """Two sets a Dask task: the same results as one after the other; a bad set second in
    its task stops the run with its error after the first set of that task is out."""
    from fusion.errors import SetFormatError
    from fusion.evaluation.synthesis import preset, simulate, write_simulated_set
    from fusion.tools import calibrate

    assert calibrate._sets_per_task(4, 2) == 1 and calibrate._sets_per_task(200, 2) == 13
    assert calibrate._sets_per_task(10_000, 2) == calibrate.MAX_SETS_PER_TASK
    monkeypatch.setattr(calibrate, "TASKS_PER_WORKER", 1)  # 4 sets, 2 workers: 2 a task
    sets = []
    for seed in range(3):
        config = replace(preset("paper-experiment"), seed=seed, name=f"site{seed}")
        sets.append(
            write_simulated_set(simulate(config, base_dir=tmp_path), tmp_path / f"site{seed}.json")
        )
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "calibration-set", "version": 1}')
    options = {"estimator": "graph", "sensors": None, "robust": "none",
               "unknowns": ["base"], "unobservable": "prior"}  # fmt: skip
    serial = {c.index: c for c in calibrate.calibrate_files(sets, options, workers=1)}
    paths = [sets[0], sets[1], sets[2], bad]  # tasks [0, 1] and [2, bad]
    seen = []
    with pytest.raises(SetFormatError, match=r"bad\.json"):
        for calibrated in calibrate.calibrate_files(paths, options, workers=2):
            seen.append(calibrated)
    check_sources_unchanged()
    # The bad set's task mate came out first; the other task may or may not have finished.
    assert 2 in {c.index for c in seen} and {c.index for c in seen} <= {0, 1, 2}
    for calibrated in seen:
        expected = serial[calibrated.index]
        assert calibrated.result.T_planned_actual == expected.result.T_planned_actual
        assert calibrated.result.covariance == expected.result.covariance


_NUMPY_WATCH = """
import os, sys

class Watch:  # reports what NumPy will read when it loads
    def find_spec(self, name, path=None, target=None):
        if name == "numpy":
            names = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
            print("numpy loads with", *(os.environ.get(n) for n in names), flush=True)
            sys.meta_path.remove(self)
        return None

sys.meta_path.insert(0, Watch())
import fusion.cli
"""


@pytest.mark.parametrize(
    ("given", "expected"),
    [
        ({}, "1 1 1"),
        ({"OPENBLAS_NUM_THREADS": "3"}, "3 None None"),
        ({"OMP_NUM_THREADS": "2"}, "None 2 None"),  # OpenBLAS would read its own first
    ],
)
def test_the_command_runs_blas_on_one_thread_unless_told(given, expected):
    """``fusion.cli`` sets the BLAS threads to 1 before NumPy loads, unless the user set
    any of the variables: then none is touched."""
    import os

    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")} | given
    run = subprocess.run(
        [sys.executable, "-c", _NUMPY_WATCH], env=env, capture_output=True, text=True, check=True
    )
    assert run.stdout.splitlines()[0] == f"numpy loads with {expected}"
