"""Untrusted inputs: files a set refers to, size limits, what C++ libraries print.

Each refusal is one line on stderr naming the field and the path, exit code 2; nothing
is read outside the set's folder unless the user allows it.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import gtsam
import numpy as np
import pytest

from fusion.cli import main
from fusion.data import datasets_dir, models_dir
from fusion.errors import FileRefused
from fusion.evaluation.synthesis import ZEBRA_ZERO_HOME
from fusion.files import FilePolicy, using_file_policy
from fusion.format import read_calibration_set
from fusion.format.records import PoseRecord
from fusion.format.schema import pose_to_dict
from fusion.geometry import pose_from_rpy_zyx, quaternion_wxyz_from_rot
from fusion.robot import Robot
from fusion.sensors import build_models
from fusion.sensors.images import image_dimensions, read_target_image


def _set(folder: Path, name: str = "set.json", **robot) -> Path:
    doc = json.loads((datasets_dir() / "paper-experiment.json").read_text())
    doc["robot"].update(robot)
    path = folder / name
    path.write_text(json.dumps(doc))
    return path


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    return err


@pytest.mark.parametrize("urdf", ["/etc/passwd", "../../../../etc/hostname"])
def test_a_urdf_outside_the_sets_folder_is_refused_naming_the_field(tmp_path, capsys, urdf):
    path = _set(tmp_path, urdf=urdf)
    assert main(["validate", str(path)]) == 2
    err = _one_line(capsys)
    assert "robot.urdf: refers to a file outside the set's folder" in err
    assert repr(urdf) in err and "--allow-external-files" in err


def test_allow_external_files_lets_the_user_read_them(tmp_path, capsys):
    (tmp_path / "robots").mkdir()
    (tmp_path / "sets").mkdir()
    (tmp_path / "robots" / "arm.urdf").write_bytes((models_dir() / "zebra_zero.urdf").read_bytes())
    path = _set(tmp_path / "sets", urdf="../robots/arm.urdf")
    assert main(["validate", str(path)]) == 2
    assert main(["--allow-external-files", "validate", str(path)]) == 0, capsys.readouterr().err


def test_a_link_that_leads_out_of_the_folder_is_refused(tmp_path, capsys):
    outside = tmp_path / "outside.urdf"
    outside.write_bytes((models_dir() / "zebra_zero.urdf").read_bytes())
    (tmp_path / "site").mkdir()
    os.symlink(outside, tmp_path / "site" / "arm.urdf")
    path = _set(tmp_path / "site", urdf="arm.urdf")
    assert main(["validate", str(path)]) == 2
    assert "refers to a file outside" in _one_line(capsys)


def test_an_image_outside_the_folder_is_refused_naming_its_reading(tmp_path, capsys):
    doc = json.loads((datasets_dir() / "paper-experiment-images.json").read_text())
    index = next(i for i, m in enumerate(doc["measurements"]) if "image" in m)
    doc["measurements"][index]["image"] = "../../etc/x.png"
    path = tmp_path / "set.json"
    path.write_text(json.dumps(doc))
    assert main(["validate", str(path)]) == 2
    err = _one_line(capsys)
    assert f"measurements[{index}].image: refers to a file outside" in err


def test_only_regular_files_are_read(tmp_path, capsys):
    (tmp_path / "arm.urdf").mkdir()
    path = _set(tmp_path, urdf="arm.urdf")
    assert main(["validate", str(path)]) == 2
    assert "robot.urdf: not a regular file" in _one_line(capsys)
    zero = _set(tmp_path, "b.json", urdf="/dev/zero")
    assert main(["--allow-external-files", "validate", str(zero)]) == 2
    assert "not a regular file" in _one_line(capsys)


def test_size_limits_refuse_big_files_and_can_be_raised(tmp_path, capsys):
    path = _set(tmp_path)
    size = path.stat().st_size
    limit_mib = size / 2 / (1 << 20)
    assert main(["--size-limit", f"json={limit_mib}", "validate", str(path)]) == 2
    err = _one_line(capsys)
    assert "json file too large" in err and "--size-limit json=" in err
    assert main(["--size-limit", f"json={4 * limit_mib}", "validate", str(path)]) == 0
    capsys.readouterr()
    (tmp_path / "arm.urdf").write_bytes((models_dir() / "zebra_zero.urdf").read_bytes())
    urdf_set = _set(tmp_path, "u.json", urdf="arm.urdf")
    assert main(["--size-limit", "urdf=0.001", "validate", str(urdf_set)]) == 2
    assert "robot.urdf: urdf file too large" in _one_line(capsys)
    assert main(["--size-limit", "bogus=3", "validate", str(path)]) == 2
    assert "--size-limit: bad size limit" in _one_line(capsys)


def _png_header(width: int, height: int) -> bytes:
    """A PNG signature and IHDR claiming ``width x height``, and no pixels."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    chunk = struct.pack(">I", 13) + b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + chunk + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))


def _tiff_header(width: int, height: int, order: str = "<") -> bytes:
    magic = b"II*\x00" if order == "<" else b"MM\x00*"
    entries = [(256, 4, 1, width), (257, 3, 1, height)]
    body = struct.pack(order + "H", len(entries))
    for tag, kind, count, value in entries:
        packed = struct.pack(order + ("H2x" if kind == 3 else "I"), value)
        body += struct.pack(order + "HHI", tag, kind, count) + packed
    return magic + struct.pack(order + "I", 8) + body + b"\x00\x00\x00\x00"


def test_image_dimensions_are_read_from_the_header_before_decoding(tmp_path):
    assert image_dimensions(_png_header(640, 480)) == (640, 480)
    assert image_dimensions(_tiff_header(1024, 768)) == (1024, 768)
    assert image_dimensions(_tiff_header(1024, 768, ">")) == (1024, 768)
    bomb = tmp_path / "bomb_g00.png"
    bomb.write_bytes(_png_header(100_000, 100_000))  # 10^10 pixels in 33 bytes
    with pytest.raises(FileRefused, match=r"bomb_g00\.png: image too large \(100000 x 100000"):
        read_target_image(bomb)
    with (
        using_file_policy(FilePolicy().with_limits(image=10)),
        pytest.raises(FileRefused, match="image file too large"),
    ):
        read_target_image(bomb)


def test_a_bad_urdf_is_exactly_one_line_on_stderr_what_urdfdom_said_folded_in(tmp_path):
    """The C++ parser writes on descriptor 2 itself: a subprocess sees every byte."""
    text = (models_dir() / "zebra_zero.urdf").read_text()
    (tmp_path / "bad.urdf").write_text(text[: len(text) // 2] + "<<<")
    path = _set(tmp_path, urdf="bad.urdf")
    for command in (["validate"], ["calibrate", "-o", str(tmp_path / "out")]):
        run = subprocess.run(
            [sys.executable, "-m", "fusion.cli", *command, str(path)],
            capture_output=True,
            text=True,
            check=False,
        )
        assert run.returncode == 2
        lines = run.stderr.splitlines()
        assert len(lines) == 1, run.stderr
        assert "robot.urdf: URDF cannot be parsed" in lines[0]
        assert "the library said: Error: Error=XML_ERROR" in lines[0]


def test_a_bug_is_one_line_naming_a_crash_log_and_exit_70(tmp_path, capsys, monkeypatch):
    import fusion.tools.validate

    def broken(path):
        return 1 / 0

    monkeypatch.setattr(fusion.tools.validate, "validate_set", broken)
    monkeypatch.setenv("FUSION_CRASH_DIR", str(tmp_path / "crashes"))
    assert main(["validate", str(_set(tmp_path))]) == 70
    err = _one_line(capsys)
    assert "internal error (ZeroDivisionError: division by zero); this is a bug" in err
    (log,) = (tmp_path / "crashes").iterdir()
    assert str(log) in err
    text = log.read_text()
    assert "Traceback (most recent call last)" in text and "in broken" in text
    assert "command: fusion validate" in text
    assert "gtsam: " in text and "numpy: " in text and "python: " in text


# -- rank-deficient encoder noise ------------------------------------------------------------

T_TRUE = pose_from_rpy_zyx([0.01, -0.02, 0.005], [0.02, -0.01, 0.03])


def _set_from_configurations(
    folder: Path, urdf: str, tip: str, configurations: np.ndarray, orientations: bool
) -> Path:
    """A noise-free encoder set whose grid is where the tip is (through the true base)."""
    robot = Robot(models_dir() / urdf, tip)
    grid, measurements = [], []
    for i, q in enumerate(configurations):
        T = T_TRUE.compose(robot.T_actual_tip(q))
        point = {"id": f"g{i}", "position": [float(c) for c in T.translation()]}
        if orientations:
            point["orientation_wxyz"] = [float(c) for c in quaternion_wxyz_from_rot(T.rotation())]
        grid.append(point)
        measurements.append({"sensor": "encoders", "point": f"g{i}", "joints": list(map(float, q))})
    doc = {
        "format": "calibration-set",
        "version": 1,
        "name": Path(urdf).stem,
        "robot": {"urdf": urdf, "tip_frame": tip, "joint_names": list(robot.joint_names)},
        "grid": grid,
        "sensors": {"encoders": {"type": "encoders", "sigma": 0.0005}},
        "measurements": measurements,
        "truth": {"T_planned_actual": pose_to_dict(PoseRecord.from_pose3(T_TRUE))},
    }
    path = folder / f"{Path(urdf).stem}.json"
    path.write_text(json.dumps(doc))
    return path


def _two_joint_set(folder: Path) -> Path:
    rng = np.random.default_rng(4)
    configurations = rng.uniform([-1.5, -1.0], [1.5, 1.0], size=(12, 2))
    urdf = "two_axis_positioner.urdf"
    return _set_from_configurations(folder, urdf, "tool0", configurations, False)


def _wrist_singular_set(folder: Path) -> Path:
    """The Zebra ZERO with its wrist pitch at 0: wrist roll and tool roll turn about one
    axis, so the 6-D readings' Jacobian loses a rank."""
    rng = np.random.default_rng(5)
    configurations = ZEBRA_ZERO_HOME + rng.uniform(-0.3, 0.3, size=(10, 6))
    configurations[:, 4] = 0.0
    return _set_from_configurations(folder, "zebra_zero.urdf", "tool_tip", configurations, True)


@pytest.mark.parametrize("make", [_two_joint_set, _wrist_singular_set])
def test_rank_deficient_encoder_noise_keeps_every_estimator_well_posed(tmp_path, make):
    from fusion.estimators.registry import ESTIMATORS

    cs = read_calibration_set(make(tmp_path))
    models = build_models(cs)
    for model in models:  # the propagated covariance alone is singular: the floor fills it
        assert np.linalg.eigvalsh(model.covariance(T_TRUE)).min() >= (0.99e-6) ** 2
    for name, entry in ESTIMATORS.items():
        estimate = entry.run(models)
        error = gtsam.Pose3.Logmap(estimate.T_planned_actual.between(T_TRUE))
        assert np.abs(error).max() < 1e-8, name  # noise-free readings: the truth
        assert np.all(np.isfinite(estimate.covariance)), name


@pytest.mark.parametrize(
    ("make", "warning"),
    [
        (_two_joint_set, "2 joints move the tip in fewer than the 3 directions"),
        (_wrist_singular_set, "10 encoder reading(s) near a singularity (measurements[0]"),
    ],
)
def test_calibrate_says_which_readings_the_floor_holds(tmp_path, capsys, make, warning):
    path = make(tmp_path)
    for estimator in ("graph", "ekf", "newton", "closed-form"):
        out_dir = str(tmp_path / estimator)
        code = main(["calibrate", str(path), "--estimator", estimator, "-o", out_dir])
        out, err = capsys.readouterr()
        assert code == 0, err
        assert warning in out


# -- faults: kills, a full disk, a read-only folder -------------------------------------------


def _fusion(*args: str, **options) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "fusion.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        **options,
    )


def _complete_json_files(folder: Path) -> list[Path]:
    """Every file in ``folder`` (recursively) is whole: JSON parses, nothing half written."""
    files = [p for p in folder.rglob("*") if p.is_file()]
    assert not [p for p in files if p.name.startswith(".") and not _stale_temp(p)]
    for path in files:
        if path.suffix == ".json" and not path.name.startswith("."):
            json.loads(path.read_text())  # raises on a partial file
    return files


def _stale_temp(path: Path) -> bool:
    """A killed writer's hidden temporary file (never under the final name)."""
    return path.name.startswith(".") and path.name.endswith(".tmp")


def test_sigkill_during_a_fleet_leaves_whole_results_and_a_rerun_completes(tmp_path):
    import signal
    import time

    sets = []
    for i in range(100):
        doc = json.loads((datasets_dir() / "paper-experiment.json").read_text())
        doc["name"] = f"site{i:03d}"
        sets.append(tmp_path / f"site{i:03d}.json")
        sets[-1].write_text(json.dumps(doc))
    inputs = {p: p.read_bytes() for p in sets}
    out = tmp_path / "out"
    args = ["calibrate", *map(str, sets), "--workers", "1", "-o", str(out)]
    for wait_for in (5, 40):  # killed early, then later in the run
        run = _fusion(*args)
        deadline = time.monotonic() + 120
        while len(list(out.glob("*.result.json"))) < wait_for and time.monotonic() < deadline:
            time.sleep(0.01)
        run.send_signal(signal.SIGKILL)
        run.wait(timeout=60)
        done = [p for p in _complete_json_files(out) if p.name.endswith(".result.json")]
        assert wait_for <= len(done) < 100
    rerun = subprocess.run(
        [sys.executable, "-m", "fusion.cli", *args], capture_output=True, text=True, check=False
    )
    assert rerun.returncode == 0, rerun.stderr
    files = _complete_json_files(out)
    assert len([p for p in files if p.name.endswith(".result.json")]) == 100
    assert not [p for p in files if _stale_temp(p)]  # the rerun removed what the kill left
    assert all(p.read_bytes() == content for p, content in inputs.items())


def test_sigkill_during_compare_and_a_rerun_completes(tmp_path):
    import signal
    import time

    report = tmp_path / "report"
    args = ["compare", str(datasets_dir() / "paper-experiment.json"), "--report", str(report)]
    args += ["--trials", "40", "--serial", "--no-progress"]
    run = _fusion(*args)
    time.sleep(3.0)
    run.send_signal(signal.SIGKILL)
    run.wait(timeout=60)
    if report.exists():
        _complete_json_files(report)
    rerun = subprocess.run(
        [sys.executable, "-m", "fusion.cli", *args], capture_output=True, text=True, check=False
    )
    assert rerun.returncode == 0, rerun.stderr
    files = _complete_json_files(report)
    assert {"report.html", "results.json"} <= {p.name for p in files}
    assert not [p for p in files if _stale_temp(p)]


def test_a_full_disk_is_one_line_and_leaves_no_output_and_the_inputs_intact(
    tmp_path, capsys, monkeypatch
):
    import errno

    import fusion.files

    path = _set(tmp_path)
    before = path.read_bytes()

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(fusion.files.os, "fsync", full)
    out = tmp_path / "out"
    assert main(["calibrate", str(path), "-o", str(out / "r.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "No space left on device" in err and "r.json" in err
    assert not out.exists() or not list(out.iterdir())
    assert path.read_bytes() == before


def test_a_read_only_output_folder_is_one_line(tmp_path, capsys, monkeypatch):
    import errno

    import fusion.files

    path = _set(tmp_path)
    assert main(["calibrate", str(path), "-o", "/proc/fusion-reliability/out"]) == 2
    err = _one_line(capsys)
    assert "/proc/fusion-reliability" in err and "cannot" in err
    real_open = fusion.files.os.open

    def read_only(name, *args, **kwargs):
        if str(name).startswith(str(tmp_path / "ro")):
            raise PermissionError(errno.EACCES, "Permission denied", str(name))
        return real_open(name, *args, **kwargs)

    (tmp_path / "ro").mkdir()
    monkeypatch.setattr(fusion.files.os, "open", read_only)
    assert main(["calibrate", str(path), "-o", str(tmp_path / "ro" / "r.json")]) == 2
    err = _one_line(capsys)
    assert "Permission denied" in err and "r.json" in err
    assert not list((tmp_path / "ro").iterdir())


@pytest.mark.parametrize("name", ["loop.urdf", "x\u0000y.urdf"])
def test_a_link_loop_or_a_nul_byte_is_one_line_not_a_crash(tmp_path, capsys, name):
    if name == "loop.urdf":
        os.symlink(tmp_path / "loop.urdf", tmp_path / "loop.urdf")
    path = _set(tmp_path, urdf=name)
    assert main(["validate", str(path)]) == 2
    assert "robot.urdf" in _one_line(capsys)


@pytest.mark.parametrize("limit", ["json=inf", "json=1e400", "json=nan", "json=-1"])
def test_a_size_limit_that_is_not_a_positive_number_is_refused(tmp_path, capsys, limit):
    assert main(["--size-limit", limit, "validate", str(_set(tmp_path))]) == 2
    assert "--size-limit: bad size limit" in _one_line(capsys)


def test_dask_workers_read_under_the_commands_file_policy(tmp_path):
    """A campaign's trials run in worker processes: they get the caller's policy."""
    import pickle

    from fusion.evaluation.montecarlo import CampaignSpec, run_trial
    from fusion.files import FilePolicy, using_file_policy

    (tmp_path / "robots").mkdir()
    (tmp_path / "sets").mkdir()
    (tmp_path / "robots" / "arm.urdf").write_bytes((models_dir() / "zebra_zero.urdf").read_bytes())
    path = _set(tmp_path / "sets", urdf="../robots/arm.urdf")
    with using_file_policy(FilePolicy(allow_external=True)):
        cs = read_calibration_set(path)
        spec = CampaignSpec(cs, (), 0)
    shipped = pickle.loads(pickle.dumps(spec))  # as a worker receives it
    assert shipped.policy.allow_external
    run_trial(0, shipped)  # under the default policy this would refuse the URDF
