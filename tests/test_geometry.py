import numpy as np
import pytest

from depfusion.workers import geometry
from tests.conftest import look_at


def _camera():
    K = np.array([[800.0, 0.5, 320.0], [0, 780.0, 240.0], [0, 0, 1]])
    C = np.array([0.3, -0.2, -5.0])
    R = look_at(C, (0.1, 0.0, 0.0))
    return K, R, C


def test_projection_matrix_matches_project():
    K, R, C = _camera()
    P = geometry.projection_matrix(K, R, C)
    X = np.array([[0.2, 0.1, 0.3], [-0.5, 0.4, 1.0]])
    h = P @ np.hstack([X, np.ones((2, 1))]).T
    x, depth = geometry.project(K, R, C, X)
    np.testing.assert_allclose(x, (h[:2] / h[2]).T, atol=1e-9)
    np.testing.assert_allclose(depth, h[2], atol=1e-12)  # eq. (2.1): lambda is the third coordinate


def test_centre_projects_to_nothing_and_p_c_is_zero():
    K, R, C = _camera()
    P = geometry.projection_matrix(K, R, C)
    np.testing.assert_allclose(P @ np.append(C, 1), 0, atol=1e-12)


def test_back_project_inverts_project():
    K, R, C = _camera()
    rng = np.random.default_rng(1)
    X = rng.normal(size=(50, 3))
    x, depth = geometry.project(K, R, C, X)
    np.testing.assert_allclose(geometry.back_project(K, R, C, x, depth), X, atol=1e-9)  # eq. (2.5)


def test_depth_is_z_in_camera_frame():
    K, R, C = _camera()
    X = C + 7.0 * R[2]  # 7 units along the optical axis
    x, depth = geometry.project(K, R, C, X[None])
    np.testing.assert_allclose(depth, [7.0])
    np.testing.assert_allclose(x[0], K[:2, 2], atol=1e-9)  # principal point


def test_triangulate_exact_and_angle():
    K, R1, C1 = _camera()
    C2 = C1 + np.array([1.0, 0, 0])
    R2 = look_at(C2, (0.1, 0, 0))
    rng = np.random.default_rng(2)
    X = rng.uniform(-1, 1, (30, 3))
    x1, _ = geometry.project(K, R1, C1, X)
    x2, _ = geometry.project(K, R2, C2, X)
    P1 = geometry.projection_matrix(K, R1, C1)
    P2 = geometry.projection_matrix(K, R2, C2)
    np.testing.assert_allclose(geometry.triangulate(P1, P2, x1, x2), X, atol=1e-8)
    F = geometry.fundamental_matrix(K, R1, C1, K, R2, C2)
    assert np.max(geometry.epipolar_distance(F, x1, x2)) < 1e-8
    shifted = x2 + np.array([0.0, 3.0])
    assert np.median(geometry.epipolar_distance(F, x1, shifted)) > 0.5
    angle = geometry.triangulation_angle(C1, C2, np.zeros((1, 3)))
    expected = np.degrees(np.arccos(np.dot(C1, C2) / np.linalg.norm(C1) / np.linalg.norm(C2)))
    np.testing.assert_allclose(angle, [expected])


def test_camera_centre_from_extrinsics():
    _, R, C = _camera()
    t = -R @ C
    np.testing.assert_allclose(geometry.camera_centre_from_extrinsics(R, t), C)


def test_bad_shapes_name_the_argument():
    K, R, C = _camera()
    with pytest.raises(ValueError, match="points"):
        geometry.project(K, R, C, np.zeros((3, 2)))
    with pytest.raises(ValueError, match="depth"):
        geometry.back_project(K, R, C, np.zeros((3, 2)), np.zeros(2))
