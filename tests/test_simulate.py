"""The simulator: determinism, noise statistics, outliers, layouts, any URDF, shipped datasets."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
import pytest

from fusion.data import datasets_dir
from fusion.evaluation.synthesis import (
    PRESETS,
    GridLayout,
    Outliers,
    SimulationConfig,
    preset,
    simulate,
)
from fusion.format.records import PoseRecord
from fusion.geometry import pose_from_rpy_zyx, rotation_angle
from fusion.sensors import build_models

DATA = Path(__file__).parent / "data"


def whitened_chi2(cs):
    T = cs.truth.pose3()
    return [(m, float(np.sum(m.whitened(T)[0] ** 2))) for m in build_models(cs)]


def test_a_seed_gives_the_same_set_and_another_seed_another():
    config = preset("paper-experiment")
    a = simulate(config).calibration_set
    assert simulate(config).calibration_set == a
    assert simulate(replace(config, seed=config.seed + 1)).calibration_set != a


def test_paper_experiment_preset_matches_the_paper(paper_experiment):
    cs = paper_experiment.calibration_set
    assert len(cs.grid) == 50
    assert set(cs.sensors) == {"encoders", "camera", "laser"}
    T = cs.truth.pose3()
    np.testing.assert_allclose(T.translation(), [-0.0118, -0.0577, 0.0026], atol=1e-15)
    np.testing.assert_allclose(T.rotation().ypr(), [0.38, 0, 0], atol=1e-15)


def test_paper_simulation_preset_is_the_n18_grid_with_orientations_and_no_noise(
    paper_simulation,
):
    cs = paper_simulation.calibration_set
    assert len(cs.grid) == 18
    assert all(p.orientation_wxyz is not None for p in cs.grid)
    assert len({p.position[2] for p in cs.grid}) == 2  # two levels
    assert max(chi2 for _, chi2 in whitened_chi2(cs)) < 1e-12


def test_noise_is_drawn_from_the_sensor_sigmas():
    """Whitened residuals at the truth are chi-square with dim degrees of freedom."""
    per_dof = []
    for seed in range(4):
        cs = simulate(
            replace(preset("paper-experiment"), seed=seed, survey_sigma=2e-4)
        ).calibration_set
        per_dof += [chi2 / m.dim for m, chi2 in whitened_chi2(cs)]
    # 4 x 112 readings: the mean of chi2/dim is 1 within a few standard errors
    assert np.mean(per_dof) == pytest.approx(1.0, abs=0.12)


def test_outliers_are_injected_at_the_asked_fraction_and_size():
    config = replace(preset("paper-experiment"), outliers=Outliers(0.2), seed=5)
    chi2 = whitened_chi2(simulate(config).calibration_set)
    gross = [m for m, c in chi2 if m.sensor in ("encoders", "camera") and c > 100]
    n = sum(1 for m, _ in chi2 if m.sensor in ("encoders", "camera"))
    assert 0.08 * n <= len(gross) <= 0.32 * n
    clean = replace(config, outliers=Outliers(0.0))
    assert max(c for _, c in whitened_chi2(simulate(clean).calibration_set)) < 60


def test_random_misplacement_with_the_grid_where_the_actual_base_reaches():
    config = SimulationConfig(
        T_planned_actual=None,
        q_home=(0.0, 0.6, 1.3, 0.0, 0.87, 0.0),
        max_angle=np.pi,
        max_translation=0.5,
        grid=GridLayout(rows=3, cols=4, relative_to="actual"),
        noise_scale=0.0,
        seed=11,
    )
    cs = simulate(config).calibration_set
    T = cs.truth.pose3()
    assert np.all(np.abs(T.translation()) <= 0.5)
    assert max(chi2 for _, chi2 in whitened_chi2(cs)) < 1e-12


def test_survey_noise_moves_the_recorded_grid_points():
    true = simulate(replace(preset("paper-experiment"), noise_scale=0.0)).calibration_set
    noisy = simulate(replace(preset("paper-experiment"), survey_sigma=1e-3)).calibration_set
    offsets = np.array(
        [np.subtract(a.position, b.position) for a, b in zip(noisy.grid, true.grid, strict=True)]
    )
    assert np.std(offsets) == pytest.approx(1e-3, rel=0.25)
    assert all(p.sigma == 1e-3 for p in noisy.grid)


def test_any_serial_urdf_with_joints_listed_in_another_order():
    order = ("lift", "base_yaw", "flange_roll", "arm_yaw", "wrist_b", "wrist_a")
    config = SimulationConfig(
        urdf="scara6.urdf",
        tip_frame="probe_tip",
        joint_names=order,
        grid=GridLayout(
            rows=4, cols=5, centre=(0.4, 0, 0.1), spacing=(0.03, 0.03), orientations=True
        ),
        T_planned_actual=PoseRecord.from_pose3(
            pose_from_rpy_zyx([0.02, -0.03, 0.01], [0.2, 0.05, -0.03])
        ),
        noise_scale=0.0,
        seed=3,
    )
    cs = simulate(config, base_dir=DATA).calibration_set
    assert cs.robot.joint_names == order
    models = build_models(cs)
    assert max(np.abs(m.residual(cs.truth.pose3())).max() for m in models) <= 1e-12
    T_off = cs.truth.pose3().compose(gtsam.Pose3.Expmap(np.full(6, 1e-4)))
    assert all(np.abs(m.residual(T_off)).max() > 1e-6 for m in models)


def test_grid_orientations_are_tool_down_within_the_asked_spread():
    layout = GridLayout(rows=3, cols=3, orientations=True, yaw_spread=0.6, tilt=0.15)
    down = gtsam.Rot3.Ry(np.pi)
    for R in layout.orientations_layout():
        assert rotation_angle(down, R) <= np.hypot(0.3, 0.15) + 1e-9
        assert R.matrix()[2, 2] < -0.9  # approach axis points down


@pytest.mark.parametrize("name", PRESETS)
def test_shipped_datasets_regenerate_from_their_seeds(name, tmp_path):
    from fusion.evaluation.synthesis import write_simulated_set
    from fusion.format import read_calibration_set

    shipped = read_calibration_set(datasets_dir() / f"{name}.json")
    regenerated_path = write_simulated_set(
        simulate(preset(name), base_dir=tmp_path), tmp_path / f"{name}.json"
    )
    regenerated = read_calibration_set(regenerated_path)
    assert regenerated.name == shipped.name
    # Grid points are computed (layout through the base error, survey noise): the shipped
    # file's up to round-off, which differs between CPUs (1e-12: a few ulp of a metre or of
    # a unit quaternion); ids and sigmas are copied, so exactly.
    assert [(g.id, g.sigma) for g in regenerated.grid] == [(g.id, g.sigma) for g in shipped.grid]
    for a, b in zip(regenerated.grid, shipped.grid, strict=True):
        np.testing.assert_allclose(a.position, b.position, rtol=0, atol=1e-12)
        assert (a.orientation_wxyz is None) == (b.orientation_wxyz is None)
        if a.orientation_wxyz is not None:
            np.testing.assert_allclose(a.orientation_wxyz, b.orientation_wxyz, rtol=0, atol=1e-12)
    assert regenerated.sensors == shipped.sensors
    assert len(regenerated.measurements) == len(shipped.measurements)
    for a, b in zip(regenerated.measurements, shipped.measurements, strict=True):
        assert type(a) is type(b) and a.sensor == b.sensor
        for field in ("joints", "pixel", "area", "reflector", "position"):
            if getattr(a, field, None) is not None:
                np.testing.assert_allclose(getattr(a, field), getattr(b, field), rtol=0, atol=1e-12)
    if name.endswith("images"):
        from fusion.sensors.images import read_target_image

        for a in regenerated.measurements:
            if getattr(a, "image", None):
                diff = read_target_image(regenerated.image_path(a)).astype(int) - read_target_image(
                    shipped.image_path(a)
                ).astype(int)
                assert np.abs(diff).max() <= 1


@pytest.mark.parametrize("name", ["ur5-tracker", "panda-tracker"])
def test_real_robot_tracker_presets_calibrate_base_and_reflector(name):
    """A point tracker on a UR5 and on a Panda (fingers locked): base and reflector come
    back within 3 sigma of the truth, the reflector's stated 5 mm error removed."""
    from fusion.estimators.joint import joint_graph
    from fusion.sensors import build_models

    config = preset(name)
    cs = simulate(config).calibration_set
    estimate = joint_graph(build_models(cs), unknowns=("base", "target"))
    error = gtsam.Pose3.Logmap(estimate.T_planned_actual.between(cs.truth.pose3()))
    assert error @ np.linalg.solve(estimate.covariance, error) < 22.5  # chi2(6), 0.999
    reflector = estimate.unknowns["target:tracker"]
    miss = np.asarray(config.point_tracker.target) - reflector.value
    assert miss @ np.linalg.solve(reflector.covariance, miss) < 16.3  # chi2(3), 0.999
    assert np.linalg.norm(miss) < 1e-3


@pytest.mark.parametrize("robot", ["ur5", "panda"])
def test_the_default_camera_is_placed_to_see_any_robots_grid(robot, tmp_path):
    """``fusion simulate --urdf ur5_robot.urdf --tip-frame tool0`` used to write nothing
    ("pixel outside the image": the default camera is placed for the Zebra ZERO). Now the
    camera moves above the grid: every pixel is inside the image, the set validates, and
    the fused estimate is within 3 sigma of the truth."""
    from fusion.cli import main
    from fusion.data import robot_urdf
    from fusion.format import read_calibration_set

    urdf, tip = robot_urdf(robot)
    out = tmp_path / f"{robot}.json"
    assert main(["simulate", "--urdf", str(urdf), "--tip-frame", tip, "-o", str(out)]) == 0
    assert main(["validate", str(out)]) == 0
    cs = read_calibration_set(out)
    camera = cs.sensors["camera"]
    width, height = camera.image_size
    pixels = np.array([r.pixel for r in cs.measurements if r.sensor == "camera"])
    assert len(pixels) == len(cs.grid) and (pixels > 0).all()
    assert (pixels[:, 0] < width).all() and (pixels[:, 1] < height).all()
    from fusion.estimators.graph import graph
    from fusion.sensors import build_models

    estimate = graph(build_models(cs))
    error = gtsam.Pose3.Logmap(estimate.T_planned_actual.between(cs.truth.pose3()))
    assert error @ np.linalg.solve(estimate.covariance, error) < 22.5
