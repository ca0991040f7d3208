"""The real recording: industrial_calibration's two-axis positioner seen by a fixed 3D
camera (205 observations, ../shared/data/two-axis-positioner, Apache-2.0).

Thresholds: the differences ``T_pred^-1 T_meas`` (translation norm, rotation angle) as the
source's example measures them; the bounds for base + target come from a reference
least-squares fit of the same 205 measurements (scipy least_squares over the base and
target poses, rotation weighted 1 mrad to 1 mm: 0.412-0.420 mm and 0.047-0.049 deg
depending on that weight), and the source's own test asks < 2 mm and < 0.2 deg.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fusion.cli import main
from fusion.format import read_calibration_result, read_calibration_set

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "two-axis-positioner"
pytestmark = pytest.mark.skipif(
    not (DATA / "measurements.yaml").is_file(),
    reason=f"the real recording is not here ({DATA}): it is not shipped with the project",
)


@pytest.fixture(scope="module")
def imported(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("positioner") / "positioner.json"
    code = main(
        [
            "import", "industrial-calibration", str(DATA / "measurements.yaml"),
            "--guesses", str(DATA / "pose_initial_guesses.yaml"), "-o", str(out),
        ]
    )  # fmt: skip
    assert code == 0
    return out


def test_the_import_holds_every_observation(imported):
    cs = read_calibration_set(imported)
    assert len(cs.measurements) == 205 and cs.sensors["camera"].type == "pose-tracker"
    assert cs.robot.urdf == "two_axis_positioner.urdf" and cs.robot.joint_names == ("j1", "j2")
    assert json.loads(imported.read_text())["version"] == 2


def test_base_and_target_fit_the_recording_as_the_reference_least_squares(imported, tmp_path):
    result_path = tmp_path / "r.json"
    assert (
        main(["calibrate", str(imported), "--unknowns", "base,target", "-o", str(result_path)]) == 0
    )
    result = read_calibration_result(result_path)
    fit = result.fit["in_sample"]
    assert fit["n"] == 205
    assert fit["position_mean_m"] <= 0.42e-3
    assert np.rad2deg(fit["rotation_mean_rad"]) <= 0.05
    (target,) = result.unknowns
    assert target.name == "target:camera" and target.kind == "pose"
    assert result.noise["camera"]["estimated"]  # the recording states no sigmas
    reference = reference_fit(read_calibration_set(imported))
    assert fit["position_mean_m"] <= reference[0] * 1.01
    assert fit["rotation_mean_rad"] <= reference[1] * 1.05
    doc = json.loads(result_path.read_text())
    assert doc["fit"]["in_sample"]["position_mean_m"] == fit["position_mean_m"]


def reference_fit(cs) -> tuple[float, float]:
    """A second method: scipy least_squares over base and target (6 + 6 tangent
    parameters, rotation weighted 1 mrad to 1 mm), its mean differences [m, rad]."""
    import gtsam
    from scipy.optimize import least_squares

    from fusion.robot import Robot
    from fusion.sensors import load_robot

    robot: Robot = load_robot(cs)
    tips = [robot.T_actual_tip(np.array(r.joints)) for r in cs.measurements]
    measured = [r.pose.pose3() for r in cs.measurements]
    T0 = gtsam.Pose3(gtsam.Rot3(), np.array([-2.2, -0.7, -1.075]))  # the guess, inverted
    X0 = cs.sensors["camera"].T_tip_target.pose3()

    def poses(x):
        return T0.compose(gtsam.Pose3.Expmap(x[:6])), X0.compose(gtsam.Pose3.Expmap(x[6:]))

    def residuals(x):
        T, X = poses(x)
        pairs = zip(tips, measured, strict=True)
        # [omega (rad), v (m)] both scaled by 1e3: 1 mrad weighs as 1 mm
        return 1e3 * np.concatenate(
            [gtsam.Pose3.Logmap(M.between(T.compose(F).compose(X))) for F, M in pairs]
        )

    T, X = poses(least_squares(residuals, np.zeros(12), method="lm").x)
    differences = [T.compose(F).compose(X).between(M) for F, M in zip(tips, measured, strict=True)]
    position = np.mean([np.linalg.norm(d.translation()) for d in differences])
    rotation = np.mean([np.linalg.norm(gtsam.Rot3.Logmap(d.rotation())) for d in differences])
    return float(position), float(rotation)


def test_the_guessed_target_leaves_centimetres_and_a_base_only_estimator_says_why(imported, capsys):
    """Base only, the target as guessed: the graph estimates the noise the data show
    (millimetres, not the sub-millimetre the camera has) instead of claiming 0.5 mm; an
    estimator that takes the noise as known is refused, naming the graph."""
    assert main(["calibrate", str(imported)]) == 0
    out = capsys.readouterr().out
    assert "estimated" in out
    assert main(["calibrate", str(imported), "--estimator", "newton"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--estimator graph" in err


def test_five_fold_cross_validation_on_the_recording(imported, tmp_path, capsys):
    result_path = tmp_path / "cv.json"
    argv = ["calibrate", str(imported), "--unknowns", "base,target", "--cross-validate", "5"]
    assert main([*argv, "-o", str(result_path)]) == 0
    assert "cross-val 5 folds" in capsys.readouterr().out
    cv = read_calibration_result(result_path).fit["cross_validation"]
    assert cv["folds"] == 5 and cv["n"] == 205 and len(cv["per_fold"]) == 5
    assert cv["position_mean_m"] <= 0.43e-3
    in_sample = read_calibration_result(result_path).fit["in_sample"]
    assert cv["position_mean_m"] >= in_sample["position_mean_m"]


def test_joint_offsets_are_named_inseparable_and_never_drift(imported, tmp_path, capsys):
    """Offsets of j1 and j2 cannot be told from the base and target rotations: the report
    names both with them, and their priors hold them near zero instead of the values an
    unconstrained least-squares solve drifts to (about -0.6 rad)."""
    result_path = tmp_path / "offsets.json"
    argv = ["calibrate", str(imported), "--unknowns", "base,target,joint-offsets"]
    assert main([*argv, "-o", str(result_path)]) == 0
    out = capsys.readouterr().out
    assert "WARNING" in out and "joint-offsets.j1" in out and "joint-offsets.j2" in out
    result = read_calibration_result(result_path)
    (subspace,) = result.identifiability["unobservable"]
    assert {"joint-offsets.j1", "joint-offsets.j2"} <= set(subspace["parameters"])
    assert any(p.startswith("base.omega") for p in subspace["parameters"])
    assert any(p.startswith("target:camera.omega") for p in subspace["parameters"])
    offsets = next(u for u in result.unknowns if u.name == "joint-offsets")
    assert max(abs(v) for v in offsets.value) < 0.01
    assert main([*argv, "--unobservable", "error"]) == 2


def test_joint_origin_corrections_explain_what_base_and_target_cannot(imported, capsys):
    """Base + target + the joints' origin corrections: in sample <= 0.38 mm, five-fold
    held out <= 0.39 mm and at least 8 % below base + target's held-out mean."""
    means = {}
    for unknowns in ("base,target", "base,target,joint-origins"):
        argv = ["calibrate", str(imported), "--unknowns", unknowns, "--cross-validate", "5"]
        assert main(argv) == 0
        out = capsys.readouterr().out
        means[unknowns] = (_mean_after(out, "  fit "), _mean_after(out, "  cross-val "))
    in_sample, held_out = means["base,target,joint-origins"]
    assert in_sample <= 0.38 and held_out <= 0.39
    assert held_out <= 0.92 * means["base,target"][1]


def _mean_after(out: str, prefix: str) -> float:
    """The 'position mean X mm' figure on the summary line starting with ``prefix``."""
    line = next(line for line in out.splitlines() if line.startswith(prefix))
    return float(line.split("position mean ")[1].split(" mm")[0])


def test_the_recording_validates_its_joints_within_the_positioner_limits(imported, capsys):
    """The real readings lie within the URDF's limits (j1 +-pi, j2 +-2 pi): ``ok``."""
    assert main(["validate", str(imported)]) == 0
    assert capsys.readouterr().out.startswith(f"{imported}: ok")


def test_the_recording_in_degrees_is_refused_naming_the_observation(tmp_path, capsys):
    """The same recording with target_joints in degrees: exit 2, one line naming the first
    observation (sorted by key, as imported) with a joint outside the URDF's limits (read
    here from the URDF's XML), its value, and that these look like degrees."""
    import xml.etree.ElementTree as ET

    import yaml

    from fusion.data import models_dir

    doc = yaml.safe_load((DATA / "measurements.yaml").read_text())
    for entry in doc.values():
        entry["target_joints"] = [float(np.rad2deg(q)) for q in entry["target_joints"]]
    measurements = tmp_path / "measurements.yaml"
    measurements.write_text(yaml.safe_dump(doc))
    urdf = ET.parse(models_dir() / "two_axis_positioner.urdf").getroot()
    limits = [
        (float(j.find("limit").get("lower")), float(j.find("limit").get("upper")))
        for name in ("j1", "j2")
        for j in urdf.iter("joint")
        if j.get("name") == name
    ]
    key, j = next(
        (key, j)
        for key in sorted(doc, key=str)
        for j, q in enumerate(doc[key]["target_joints"])
        if not limits[j][0] - 0.01 <= q <= limits[j][1] + 0.01
    )
    out = tmp_path / "positioner.json"
    argv = ["import", "industrial-calibration", str(measurements)]
    argv += ["--guesses", str(DATA / "pose_initial_guesses.yaml"), "-o", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    value = doc[key]["target_joints"][j]
    assert err == (
        f"fusion: error: {measurements}: [\"{key}\"].target_joints[{j}]: joint 'j{j + 1}' "
        f"outside its URDF limits; got {round(value, 9)!r}; expected a value within "
        f"[{limits[j][0]:.6g}, {limits[j][1]:.6g}] rad (its URDF limits, to 0.01 rad); these "
        "look like degrees: industrial_calibration's target_joints are in radians\n"
    )
    assert not out.exists()


def test_the_verdicts_on_the_recording(imported, tmp_path):
    """Base + target: use (the camera's estimated noise, 0.27 mm and 0.54 mrad, is a depth
    camera's; 205 poses leave ~400 degrees of freedom, so the bounds are not widened);
    with the joint origins: check, since 10 combinations are held by the priors (the fit
    itself is the reference's: in sample <= 0.38 mm). The guessed target alone: check,
    naming the target first."""
    verdicts = {}
    for unknowns in ("base,target", "base,target,joint-origins", "base"):
        path = tmp_path / f"{unknowns}.json"
        assert main(["calibrate", str(imported), "--unknowns", unknowns, "-o", str(path)]) == 0
        verdicts[unknowns] = json.loads(path.read_text())
    use = verdicts["base,target"]["verdict"]
    assert use["status"] == "use" and not use["reasons"]
    assert 1.0 <= use["interval_factor"] < 1.01
    assert verdicts["base,target"]["noise"]["camera"]["redundancy"] > 350
    origins = verdicts["base,target,joint-origins"]
    assert origins["verdict"]["status"] == "check"
    assert any("not identifiable" in r for r in origins["verdict"]["reasons"])
    assert origins["fit"]["in_sample"]["position_mean_m"] <= 0.38e-3
    (guessed,) = verdicts["base"]["verdict"]["reasons"]
    assert verdicts["base"]["verdict"]["status"] == "check"
    assert "sigma_rotation" in guessed and guessed.index("tool target") < guessed.index("robot")
