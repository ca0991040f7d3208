"""Sensor models: residuals at the truth and analytic Jacobians against finite differences."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fusion.evaluation.synthesis import preset, simulate
from fusion.geometry import pose, pose_from_rpy_zyx
from fusion.sensors import (
    Camera,
    CameraMeasurement,
    EncoderMeasurement,
    LaserMeasurement,
    build_models,
)
from fusion.sensors.encoders import ORIENTATION_NOISE_FLOOR
from tests.conftest import poses, rotation_angles, unit_vectors
from tests.jacobians import assert_jacobian_close, numerical_jacobian, numerical_pose_jacobian

CAMERA = Camera(
    K=np.array([[810.0, 0.0, 321.0], [0.0, 790.0, 238.0], [0.0, 0.0, 1.0]]),
    distortion=np.array([-0.21, 0.06, 1e-3, -5e-4, 0.01]),
    T_actual_camera=pose_from_rpy_zyx([0.35, 0.02, 0.9], [1.5, 0.05, 3.1]),
    image_size=(640, 480),
    area_ref=1200.0,
    depth_ref=0.85,
    sigma_pixel=0.5,
    sigma_area=4.0,
)


def random_q(robot, rng):
    return rng.uniform(np.maximum(robot.lower, -3), np.minimum(robot.upper, 3))


# -- residual at the truth of noise-free simulated sets --------------------------------


@pytest.mark.parametrize("name", ["paper-experiment", "paper-simulation"])
def test_every_model_has_zero_residual_at_the_truth_of_a_noise_free_set(name):
    config = preset(name)
    from dataclasses import replace

    simulated = simulate(replace(config, noise_scale=0.0))
    cs = simulated.calibration_set
    models = build_models(cs)
    T_true = cs.truth.pose3()
    assert {m.sensor for m in models} == {"encoders", "camera", "laser"}
    worst = max(np.abs(m.residual(T_true)).max() for m in models)
    assert worst <= 1e-12
    # and a wrong pose is seen by every sensor
    T_off = T_true.compose(gtsam.Pose3.Expmap(np.array([0, 0, 1e-3, 1e-3, 0, 0])))
    assert min(np.abs(m.residual(T_off)).max() for m in models) > 1e-5


# -- encoders + FK ---------------------------------------------------------------------


@given(
    T=poses(), seed=st.integers(0, 2**31), orientation=st.sampled_from(["none", "near", "large"])
)
def test_encoder_jacobian_matches_finite_differences(zebra, T, seed, orientation):
    rng = np.random.default_rng(seed)
    q = random_q(zebra, rng)
    R_grid = None
    if orientation != "none":
        R_tip_planned = T.rotation().compose(zebra.T_actual_tip(q).rotation())
        angle = 1e-7 if orientation == "near" else np.deg2rad(rng.uniform(170.5, 179.0))
        axis = rng.normal(size=3)
        R_grid = R_tip_planned.compose(gtsam.Rot3.AxisAngle(axis / np.linalg.norm(axis), angle))
    model = EncoderMeasurement(zebra, q, [5e-4] * 6, rng.normal(size=3), R_grid, 1e-4)
    assert_jacobian_close(model.jacobian(T), numerical_pose_jacobian(model.residual, T))


@given(T=poses(), seed=st.integers(0, 2**31))
def test_encoder_covariance_is_joint_noise_through_the_fk_jacobian(zebra, T, seed):
    rng = np.random.default_rng(seed)
    q = random_q(zebra, rng)
    sigmas = rng.uniform(1e-4, 1e-3, size=6)
    R_grid = T.rotation().compose(zebra.T_actual_tip(q).rotation()).compose(gtsam.Rot3.Rz(0.3))
    model = EncoderMeasurement(zebra, q, sigmas, np.zeros(3), R_grid, survey_sigma=2e-4)

    def residual_of_joints(q_perturbed):
        other = EncoderMeasurement(zebra, q_perturbed, sigmas, np.zeros(3), R_grid)
        return other.residual(T)

    G = numerical_jacobian(residual_of_joints, q)
    expected = G @ np.diag(sigmas**2) @ G.T
    expected[:3, :3] += (2e-4) ** 2 * np.eye(3)
    expected[3:, 3:] += ORIENTATION_NOISE_FLOOR**2 * np.eye(3)  # the floor (module docstring)
    # central differences (step 1e-6) are good to a few 1e-6 here (a near-identity case)
    np.testing.assert_allclose(model.covariance(T), expected, rtol=2e-5, atol=1e-14)


def test_encoder_residual_is_the_paper_eq4_with_opposite_sign(zebra):
    q = np.array([0.2, 0.5, 1.1, 0.1, 0.4, -0.3])
    T = pose_from_rpy_zyx([-0.0118, -0.0577, 0.0026], [0.38, 0, 0])
    p_grid = np.array([0.4, 0.1, 0.05])
    model = EncoderMeasurement(zebra, q, [5e-4] * 6, p_grid)
    R, p = T.rotation().matrix(), T.translation()
    f_paper = p_grid - p - R @ zebra.p_actual_tip(q)  # eq. (4), one block
    np.testing.assert_allclose(model.residual(T), -f_paper, atol=1e-15)


# -- camera ----------------------------------------------------------------------------


def camera_measurement_in_view(T, rng, camera=CAMERA):
    """A reading whose grid point is in front of the camera whatever T is."""
    p_camera = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.15, 0.15), rng.uniform(0.6, 1.1)])
    p_planned = T.transformFrom(camera.T_actual_camera.transformFrom(p_camera))
    pixel = rng.uniform([0, 0], [640, 480])
    return CameraMeasurement(camera, pixel, rng.uniform(500, 2000), p_planned, survey_sigma=1e-4)


@given(T=poses(), seed=st.integers(0, 2**31))
def test_camera_jacobian_matches_finite_differences(T, seed):
    model = camera_measurement_in_view(T, np.random.default_rng(seed))
    assert_jacobian_close(model.jacobian(T), numerical_pose_jacobian(model.residual, T))


def test_camera_projection_jacobian_includes_distortion():
    p = np.array([0.15, -0.1, 0.8])
    _, J = CAMERA.project(p)
    numeric = numerical_jacobian(lambda x: CAMERA.project(x)[0], p)
    assert_jacobian_close(J, numeric)


def test_camera_back_projection_inverts_projection_with_strong_distortion():
    p = np.array([0.2, -0.14, 0.7])
    pixel, _ = CAMERA.project(p)
    np.testing.assert_allclose(CAMERA.back_project(pixel, p[2]), p, atol=1e-12)


def test_depth_from_area_is_paper_eq17_and_its_sigma_eq16():
    area = 900.0
    z = CAMERA.depth_from_area(area)
    assert z == pytest.approx(0.85 * np.sqrt(1200.0 / 900.0), rel=1e-15)
    assert CAMERA.area_at_depth(z) == pytest.approx(area, rel=1e-13)
    dz_dA = (CAMERA.depth_from_area(area + 1e-3) - CAMERA.depth_from_area(area - 1e-3)) / 2e-3
    assert CAMERA.depth_sigma(area) == pytest.approx(abs(dz_dA) * 4.0, rel=1e-6)


def test_camera_point_behind_is_a_cheirality_error():
    from fusion.errors import CheiralityError

    with pytest.raises(CheiralityError, match="behind the camera"):
        CAMERA.project([0.1, 0.0, -0.5])


@given(
    f_c=st.floats(0.004, 0.02),
    alpha=st.tuples(st.floats(5e4, 2e5), st.floats(5e4, 2e5)),
    phi_c=st.floats(-np.pi, np.pi),
    z0=st.floats(0.3, 1.5),
    seed=st.integers(0, 2**31),
)
def test_paper_eq13_and_the_general_model_give_the_same_pixels(f_c, alpha, phi_c, z0, seed):
    rng = np.random.default_rng(seed)
    z_plane = 0.05
    camera = Camera.from_paper(f_c, alpha[0], alpha[1], phi_c, z0, z_planned_plane=z_plane)
    p_xy = rng.uniform(-0.3, 0.3, size=(10, 2))
    paper = camera.paper_eq13_pixels(f_c, alpha[0], alpha[1], phi_c, z0, p_xy)
    for p, expected in zip(p_xy, paper, strict=True):
        p_camera = camera.T_actual_camera.transformTo(np.array([*p, z_plane]))
        assert p_camera[2] == pytest.approx(f_c + z0, rel=1e-12)  # eq. (12)
        pixel, _ = camera.project(p_camera)
        np.testing.assert_allclose(pixel, expected, rtol=1e-12, atol=1e-9)


def test_camera_spec_round_trip():
    again = Camera.from_spec(CAMERA.to_spec())
    assert again.T_actual_camera.equals(CAMERA.T_actual_camera, 1e-15)
    np.testing.assert_array_equal(again.K, CAMERA.K)
    np.testing.assert_array_equal(again.distortion, CAMERA.distortion)
    assert (again.area_ref, again.depth_ref, again.image_size) == (1200.0, 0.85, (640, 480))


# -- laser -----------------------------------------------------------------------------


@given(T=poses(), T_laser=poses(2.0), seed=st.integers(0, 2**31))
def test_laser_jacobian_matches_finite_differences(T, T_laser, seed):
    rng = np.random.default_rng(seed)
    model = LaserMeasurement(T_laser, rng.normal(size=3) * 0.2, rng.normal(size=3), 5e-5)
    assert_jacobian_close(model.jacobian(T), numerical_pose_jacobian(model.residual, T))


def test_point_pairs_are_consistent_with_residuals_at_the_truth(zebra):
    from dataclasses import replace

    cs = simulate(replace(preset("paper-experiment"), noise_scale=0.0)).calibration_set
    T = cs.truth.pose3()
    for model in build_models(cs, robot=zebra):
        pair = model.point_pair()
        np.testing.assert_allclose(T.transformFrom(pair.p_actual), pair.p_planned, atol=1e-11)
        assert np.all(np.linalg.eigvalsh(pair.covariance_actual) > 0)


@given(axis=unit_vectors(), angle=rotation_angles())
def test_whitening_makes_unit_covariance(axis, angle):
    T = gtsam.Pose3(gtsam.Rot3.AxisAngle(axis, angle), np.zeros(3))
    model = camera_measurement_in_view(T, np.random.default_rng(1))
    W = model.whitening(T)
    np.testing.assert_allclose(W @ model.covariance(T) @ W.T, np.eye(3), atol=1e-9)


def test_models_keep_frames_straight_with_a_translation_only_error(zebra):
    """A pure translation of the base shifts every encoder residual by exactly that much."""
    q = np.array([0.1, 0.5, 1.0, 0.0, 0.6, 0.0])
    p_tip = zebra.p_actual_tip(q)
    model = EncoderMeasurement(zebra, q, [5e-4] * 6, p_tip)
    np.testing.assert_allclose(
        model.residual(pose([0.01, -0.02, 0.03])), [0.01, -0.02, 0.03], atol=1e-15
    )


@pytest.mark.parametrize("orientation", [False, True])
@pytest.mark.parametrize("scale", [1e-7, 0.2])
def test_encoder_jacobians_in_the_joint_offsets_and_origins_match_finite_differences(
    zebra, orientation, scale
):
    rng = np.random.default_rng(11)
    q = random_q(zebra, rng)
    T = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, -0.2, 0.1), np.array([0.1, -0.05, 0.02]))
    R_grid = T.rotation().compose(zebra.T_actual_tip(q).rotation()) if orientation else None
    model = EncoderMeasurement(zebra, q, [5e-4] * 6, rng.normal(size=3), R_grid, 1e-4)
    values = {
        "joint-offsets": scale * rng.normal(size=6),
        "joint-origins": scale * rng.normal(size=36),
    }
    _, _, J = model.residual_and_jacobians(T, values)
    for name in values:

        def residual(x, name=name):
            return model.residual_and_jacobians(T, {**values, name: x})[0]

        assert_jacobian_close(J[name], numerical_jacobian(residual, values[name]), rel=1e-5)
    zero = {"joint-offsets": np.zeros(6), "joint-origins": np.zeros(36)}
    np.testing.assert_allclose(model.residual_and_jacobians(T, zero)[0], model.residual(T))


@pytest.mark.parametrize("name", ["paper-experiment", "ur5-tracker", "oriented"])
def test_each_sensor_chi_square_is_the_sum_of_its_readings(name):
    """A sensor class's vectorised chi-square equals its readings' whitened squares one
    by one, away from the truth (encoders with and without orientation, camera, laser,
    trackers)."""
    import json

    from fusion.data import datasets_dir
    from fusion.format import calibration_set_from_dict, read_calibration_set

    if name == "oriented":  # one encoder point with an orientation among plain ones
        doc = json.loads((datasets_dir() / "paper-experiment.json").read_text())
        doc["grid"][0]["orientation_wxyz"] = [1.0, 0.0, 0.0, 0.0]
        cs = calibration_set_from_dict(doc, base_dir=datasets_dir())
    else:
        cs = read_calibration_set(datasets_dir() / f"{name}.json")
    models = build_models(cs)
    T = cs.truth.pose3().compose(gtsam.Pose3.Expmap(np.array([2e-3, -1e-3, 3e-3, 1e-3, 0, -2e-3])))
    groups = {}
    for model in models:
        groups.setdefault(model.sensor, []).append(model)
    for sensor, group in groups.items():
        one_by_one = sum(float(w @ w) for w in (m.whitened(T)[0] for m in group))
        assert type(group[0]).chi_square(group, T) == pytest.approx(one_by_one, rel=1e-10), sensor
