"""Pose conversions: ZYX Euler angles, quaternions, gtsam and Pinocchio agree."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fusion.geometry import (
    GIMBAL_LOCK_COS,
    GimbalLock,
    adjoint_v_omega,
    local,
    pose_from_pin,
    pose_from_rpy_zyx,
    pose_to_pin,
    quaternion_wxyz_from_rot,
    retract,
    rot_from_quaternion_wxyz,
    rot_from_rpy_zyx,
    rpy_zyx_covariance,
    rpy_zyx_from_rot,
    rpy_zyx_jacobian,
)
from tests.conftest import poses, rotations
from tests.jacobians import assert_jacobian_close


def _rz(a):
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def _ry(a):
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _rx(a):
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


angles = st.tuples(
    st.floats(-np.pi + 1e-6, np.pi - 1e-6),
    st.floats(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3),
    st.floats(-np.pi + 1e-6, np.pi - 1e-6),
)


@given(rpy=angles)
def test_rpy_zyx_is_rz_ry_rx_and_round_trips(rpy):
    R = rot_from_rpy_zyx(rpy)
    np.testing.assert_allclose(R.matrix(), _rz(rpy[0]) @ _ry(rpy[1]) @ _rx(rpy[2]), atol=1e-15)
    np.testing.assert_allclose(rpy_zyx_from_rot(R), rpy, atol=1e-9)


@given(R=rotations())
def test_quaternion_round_trip_has_one_sign(R):
    q = quaternion_wxyz_from_rot(R)
    assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
    assert rot_from_quaternion_wxyz(q).equals(R, 1e-12)
    w, x, y, z = q  # the rotation matrix of a unit quaternion, written out
    M = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    np.testing.assert_allclose(M, R.matrix(), atol=1e-12)


@given(T=poses())
def test_gtsam_and_pinocchio_poses_are_the_same_transform(T):
    M = pose_to_pin(T)
    p = np.array([0.3, -0.2, 0.1])
    np.testing.assert_allclose(M.act(p), T.transformFrom(p), atol=1e-14)
    assert pose_from_pin(M).equals(T, 1e-14)


@given(T=poses(), xi=st.tuples(*[st.floats(-0.5, 0.5)] * 6).map(np.array))
def test_retract_and_local_are_inverse_right_perturbations(T, xi):
    T2 = retract(T, xi)
    np.testing.assert_allclose(local(T, T2), xi, atol=1e-9)
    # right perturbation: the rotation part acts in the body frame
    np.testing.assert_allclose(
        T2.rotation().matrix(),
        T.rotation().matrix() @ gtsam.Rot3.Expmap(xi[:3]).matrix(),
        atol=1e-12,
    )


@given(T=poses())
def test_adjoint_maps_body_twists_to_spatial_twists(T):
    """Ad_T [v; w] = [R v + p x R w; R w] (paper eq. 38, 43), compared with gtsam's [w; v] one."""
    twist = np.array([0.1, -0.2, 0.3, 0.4, 0.5, -0.6])  # [v, omega]
    mine = adjoint_v_omega(T) @ twist
    theirs = T.AdjointMap() @ np.concatenate([twist[3:], twist[:3]])  # [omega, v]
    np.testing.assert_allclose(mine, np.concatenate([theirs[3:], theirs[:3]]), atol=1e-12)


def test_paper_example_pose():
    T = pose_from_rpy_zyx([-0.0118, -0.0577, 0.0026], [0.38, 0, 0])
    np.testing.assert_allclose(T.rotation().matrix(), _rz(0.38), atol=1e-15)


@given(T=poses(2.0))
def test_the_vectorised_se3_log_and_its_derivative_are_gtsams(T):
    """``pose_logs``, ``pose_log_derivatives`` and ``inverse_adjoints`` (the factor graph's
    blocks) equal GTSAM's one by one, near identity, generic and beyond 170 degrees. The
    log's derivative is checked against the inverse of GTSAM's Exp derivative: GTSAM's own
    ``LogmapDerivative`` is off by up to 5e-8 within 1e-3 rad of 180 degrees
    (:func:`test_pose_log_derivatives_hold_their_precision_near_180_degrees`)."""
    from fusion.geometry import inverse_adjoints, pose_log_derivatives, pose_logs

    H = np.array([T.matrix(), T.inverse().matrix()])
    logs = pose_logs(H)
    for i, pose in enumerate((T, T.inverse())):
        np.testing.assert_allclose(logs[i], gtsam.Pose3.Logmap(pose), atol=1e-11)
        np.testing.assert_allclose(
            pose_log_derivatives(logs[i : i + 1])[0],
            np.linalg.inv(gtsam.Pose3.ExpmapDerivative(logs[i])),
            atol=1e-9,
        )
        np.testing.assert_allclose(
            inverse_adjoints(H[i : i + 1])[0], pose.inverse().AdjointMap(), atol=1e-12
        )


def test_logs_and_derivatives_of_a_stack_mixing_small_and_large_angles_are_gtsams():
    """One call over angles on both sides of the series' thresholds (each coefficient is
    taken from its own branch per reading), and a finite difference of the log itself:
    ``Log(Exp(xi) Exp(d)) ~ xi + LogmapDerivative(xi) d``."""
    from fusion.geometry import pose_log_derivatives, pose_logs

    rng = np.random.default_rng(7)
    axes = rng.normal(size=(10, 3))
    angles = np.array([0.0, 1e-9, 1e-3, 0.0099, 0.0101, 0.049, 0.051, 0.7, 2.5, 3.1])
    omega = axes / np.linalg.norm(axes, axis=1)[:, None] * angles[:, None]
    xi = np.hstack([omega, rng.normal(size=(10, 3))])
    H = np.array([gtsam.Pose3.Expmap(x).matrix() for x in xi])
    for subset in (slice(None), slice(0, 4), slice(7, None)):  # mixed, all small, all large
        np.testing.assert_allclose(
            pose_logs(H[subset]),
            [gtsam.Pose3.Logmap(gtsam.Pose3(h)) for h in H[subset]],
            atol=1e-11,
        )
    J = pose_log_derivatives(xi)
    for i, x in enumerate(xi):
        np.testing.assert_allclose(J[i], gtsam.Pose3.LogmapDerivative(x), atol=1e-12)
        T, h = gtsam.Pose3.Expmap(x), 1e-6
        numeric = np.column_stack(
            [
                (
                    gtsam.Pose3.Logmap(T.compose(gtsam.Pose3.Expmap(h * e)))
                    - gtsam.Pose3.Logmap(T.compose(gtsam.Pose3.Expmap(-h * e)))
                )
                / (2 * h)
                for e in np.eye(6)
            ]
        )
        np.testing.assert_allclose(J[i], numeric, atol=1e-6)


@given(
    roots=st.lists(
        st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=9, max_size=9),
        min_size=1,
        max_size=6,
    ),
    scale=st.sampled_from([1e-12, 1e-6, 1.0, 1e6]),
)
def test_closed_form_inverse_cholesky_equals_numpys(roots, scale):
    """The 3x3 whitening factor equals NumPy's ``inv(cholesky(S))`` on random covariances
    (well and badly conditioned, micrometre to kilometre scales), and whitens them."""
    from fusion.geometry import inverse_cholesky

    A = np.array(roots).reshape(-1, 3, 3)
    S = scale * (A @ A.transpose(0, 2, 1) + 1e-3 * np.eye(3))
    W = inverse_cholesky(S)
    expected = np.linalg.inv(np.linalg.cholesky(S))
    np.testing.assert_allclose(W, expected, rtol=1e-6, atol=1e-6 * np.abs(expected).max())
    np.testing.assert_allclose(
        W @ S @ W.transpose(0, 2, 1), np.broadcast_to(np.eye(3), S.shape), atol=1e-6
    )
    assert np.all(np.triu(W, 1) == 0)


def test_inverse_cholesky_refuses_what_numpy_refuses_and_passes_other_sizes():
    from fusion.geometry import inverse_cholesky

    singular = np.array([np.eye(3), np.diag([1.0, 0.0, 1.0])])
    with pytest.raises(np.linalg.LinAlgError):
        inverse_cholesky(singular)
    with pytest.raises(np.linalg.LinAlgError):
        inverse_cholesky(np.array([np.diag([1.0, -1.0, 1.0])]))
    assert inverse_cholesky(np.zeros((0, 3, 3))).shape == (0, 3, 3)
    six = np.array([np.diag(np.arange(1.0, 7.0))])
    np.testing.assert_allclose(inverse_cholesky(six)[0], np.diag(1 / np.sqrt(np.arange(1.0, 7.0))))


@given(
    rows=st.lists(
        st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=3, max_size=3), max_size=12
    )
)
def test_skew_rows_are_gtsams_hat(rows):
    from fusion.geometry import skew_rows

    p = np.array(rows, dtype=float).reshape(-1, 3)
    S = skew_rows(p)
    assert S.shape == (len(p), 3, 3)
    for p_i, S_i in zip(p, S, strict=True):
        np.testing.assert_array_equal(S_i, gtsam.Rot3.Hat(p_i))


@pytest.mark.parametrize("gap", [1e-1, 1e-3, 4.7e-4, 1e-4, 1e-5])
def test_pose_log_derivatives_hold_their_precision_near_180_degrees(gap):
    """The inverse of the (well-conditioned) Exp derivative is the reference: the closed
    form matches it to round-off within ``gap`` of pi. GTSAM's ``Pose3.LogmapDerivative``
    is off by up to 5e-8 there, which is why the tracker models use the closed form."""
    from fusion.geometry import pose_log_derivatives

    rng = np.random.default_rng(3)
    axis = rng.normal(size=3)
    xi = np.concatenate([axis / np.linalg.norm(axis) * (np.pi - gap), rng.normal(size=3)])
    reference = np.linalg.inv(gtsam.Pose3.ExpmapDerivative(xi))
    np.testing.assert_allclose(pose_log_derivatives(xi[None])[0], reference, atol=1e-13)


# -- the ZYX angles' Jacobian and covariance ----------------------------------------------------


def _wrapped(a: np.ndarray) -> np.ndarray:
    """Angles [rad] into [-pi, pi): a difference across the +-pi cut of phi or psi."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _numerical_rpy_jacobian(R: gtsam.Rot3, step: float = 1e-6) -> np.ndarray:
    """Central differences of the ZYX angles of ``R * Exp(omega)`` along each body axis."""
    columns = []
    for e in np.eye(3):
        plus = rpy_zyx_from_rot(R.compose(gtsam.Rot3.Expmap(step * e)))
        minus = rpy_zyx_from_rot(R.compose(gtsam.Rot3.Expmap(-step * e)))
        columns.append(_wrapped(plus - minus) / (2 * step))
    return np.column_stack(columns)


def _rates_matrix(theta: float, psi: float) -> np.ndarray:
    """E with body rates ``omega = E [phi', theta', psi']``, from its stated columns."""
    e_x, e_y, e_z = np.eye(3)
    return np.column_stack([_rx(psi).T @ _ry(theta).T @ e_z, _rx(psi).T @ e_y, e_x])


@pytest.mark.parametrize(
    "rpy",
    [
        (0.0, 0.0, 0.0),
        (1e-4, -2e-4, 3e-4),
        (0.38, 0.0, 0.0),  # the paper's experiment
        (2.5, -1.2, -2.9),
        (-3.1, 1.5, 3.1),  # 4 deg from gimbal lock, both angles near the +-pi cut
        (0.7, -1.5707, 0.4),  # 1e-4 rad from gimbal lock
    ],
)
def test_rpy_zyx_jacobian_is_the_finite_difference_on_the_manifold(rpy):
    R = rot_from_rpy_zyx(rpy)
    J = rpy_zyx_jacobian(R)
    step = 1e-6 if abs(np.cos(rpy[1])) > 1e-2 else 1e-9  # the curvature grows as 1/cos^3
    assert_jacobian_close(J, _numerical_rpy_jacobian(R, step), rel=1e-6)
    np.testing.assert_allclose(J @ _rates_matrix(rpy[1], rpy[2]), np.eye(3), atol=1e-9)
    H = np.zeros((3, 3), order="F")  # GTSAM's own derivative of Rot3.ypr, another reference
    R.ypr(H)
    assert_jacobian_close(J, H, rel=1e-9)


def test_rpy_zyx_jacobian_at_identity_swaps_the_x_and_z_axes():
    """phi is the rotation about the body z axis, psi the one about x: at the paper's
    orientation (theta = psi = 0) the body-axis sigmas beside phi and psi are swapped."""
    expected = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(rpy_zyx_jacobian(gtsam.Rot3()), expected, atol=1e-15)
    np.testing.assert_allclose(
        rpy_zyx_jacobian(rot_from_rpy_zyx([0.38, 0, 0])), expected, atol=1e-15
    )


@given(rpy=angles)
def test_rpy_zyx_jacobian_is_the_finite_difference_anywhere_away_from_gimbal_lock(rpy):
    R = rot_from_rpy_zyx(rpy)
    J = rpy_zyx_jacobian(R)
    step = 1e-6 if abs(np.cos(rpy[1])) > 1e-2 else 1e-8
    assert_jacobian_close(J, _numerical_rpy_jacobian(R, step), rel=1e-5)
    np.testing.assert_allclose(J @ _rates_matrix(*rpy_zyx_from_rot(R)[1:]), np.eye(3), atol=1e-9)


@given(R=rotations())
def test_rpy_zyx_jacobian_of_any_rotation_or_gimbal_lock(R):
    """Any rotation (hypothesis draws axes and angles, pitches of +-90 deg included): the
    derivative, or GimbalLock exactly where ``|cos theta|`` is below the threshold."""
    theta = rpy_zyx_from_rot(R)[1]
    if abs(np.cos(theta)) < GIMBAL_LOCK_COS:
        with pytest.raises(GimbalLock, match="gimbal lock"):
            rpy_zyx_jacobian(R)
        return
    J = rpy_zyx_jacobian(R)
    np.testing.assert_allclose(J @ _rates_matrix(*rpy_zyx_from_rot(R)[1:]), np.eye(3), atol=1e-9)
    if abs(np.cos(theta)) > 1e-2:
        assert_jacobian_close(J, _numerical_rpy_jacobian(R), rel=1e-5)


@pytest.mark.parametrize("theta", [np.pi / 2, -np.pi / 2, np.pi / 2 - 1e-7])
def test_at_gimbal_lock_the_jacobian_raises_and_the_covariance_is_nan(theta):
    R = rot_from_rpy_zyx([0.3, theta, -0.2])
    with pytest.raises(GimbalLock, match="gimbal lock"):
        rpy_zyx_jacobian(R)
    assert np.isnan(rpy_zyx_covariance(R, np.eye(6))).all()
    just_outside = rot_from_rpy_zyx([0.3, np.sign(theta) * (np.pi / 2 - 1e-4), -0.2])
    assert np.isfinite(rpy_zyx_covariance(just_outside, np.eye(3))).all()


def test_rpy_zyx_covariance_is_the_spread_of_the_angles_of_perturbed_rotations():
    """``J Sigma J^T`` against the sample covariance of the ZYX angles of ``R Exp(omega)``,
    omega ~ N(0, Sigma) (small: the first order holds); the 6x6 form reads its omega block."""
    rng = np.random.default_rng(20)
    rpy = np.array([2.0, 0.9, -1.0])
    R = rot_from_rpy_zyx(rpy)
    A = rng.normal(size=(3, 3))
    Sigma = 1e-6 * (A @ A.T + 0.1 * np.eye(3))
    omegas = rng.multivariate_normal(np.zeros(3), Sigma, size=20000)
    angles_drawn = np.array([rpy_zyx_from_rot(R.compose(gtsam.Rot3.Expmap(w))) for w in omegas])
    sample = np.cov(_wrapped(angles_drawn - rpy).T)
    expected = rpy_zyx_covariance(R, Sigma)
    scale = np.sqrt(np.outer(np.diag(expected), np.diag(expected)))
    np.testing.assert_allclose(sample / scale, expected / scale, atol=0.04)  # 20000 draws
    six = np.zeros((6, 6))
    six[:3, :3], six[3:, 3:], six[:3, 3:] = Sigma, np.eye(3), 1e-4
    six[3:, :3] = 1e-4
    np.testing.assert_array_equal(rpy_zyx_covariance(R, six), expected)
    with pytest.raises(ValueError, match="3x3 or 6x6"):
        rpy_zyx_covariance(R, np.eye(4))
