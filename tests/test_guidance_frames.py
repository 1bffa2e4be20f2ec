"""Frame conventions between WebXR / ARCore (OpenGL world_from_cam, column-major) and OpenCV cam_from_world,
checked against hand-worked numbers and against an independent OpenGL projection pipeline."""

import math

import numpy as np
import pytest

from guidance.frames import (
    GL_FROM_CV,
    K_from_projection,
    cam_from_world_from_webxr,
    column_major_from_matrix,
    matrix_from_column_major,
    projection_from_K,
    rotate_about_view_axis,
    webxr_from_cam_from_world,
)
from server.pipeline.geometry import camera_center, project


def test_column_major_layout_puts_translation_at_12_13_14():
    m16 = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 5, 6, 7, 1]
    M = matrix_from_column_major(m16)
    assert M[:3, 3].tolist() == [5, 6, 7]
    assert M[3].tolist() == [0, 0, 0, 1]
    assert column_major_from_matrix(M) == [float(v) for v in m16]


def test_column_major_round_trip_of_a_general_matrix():
    M = np.arange(16, dtype=float).reshape(4, 4)
    m16 = column_major_from_matrix(M)
    assert m16[:4] == [0.0, 4.0, 8.0, 12.0]  # first column first
    np.testing.assert_array_equal(matrix_from_column_major(m16), M)


def test_gl_from_cv_is_its_own_inverse():
    np.testing.assert_array_equal(GL_FROM_CV, np.diag([1.0, -1.0, -1.0, 1.0]))
    np.testing.assert_array_equal(GL_FROM_CV @ GL_FROM_CV, np.eye(4))


def test_identity_phone_pose_at_a_point_by_hand():
    # A phone at (1, 2, 3) looking along world -z with y up. OpenCV camera axes in world: x=(1,0,0), y=(0,-1,0)
    # (down), z=(0,0,-1) (forward); t = -R C = -(1, -2, -3).
    m16 = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 1, 2, 3, 1]
    cam_from_world = cam_from_world_from_webxr(m16)
    np.testing.assert_allclose(cam_from_world[:, :3], [[1, 0, 0], [0, -1, 0], [0, 0, -1]], atol=1e-12)
    np.testing.assert_allclose(cam_from_world[:, 3], [-1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(camera_center(cam_from_world), [1, 2, 3], atol=1e-12)
    # a point 3 m in front of the phone and 0.5 m above its centre: depth 3, above the image centre (y < 0)
    p_cam = cam_from_world[:, :3] @ np.array([1.0, 2.5, 0.0]) + cam_from_world[:, 3]
    np.testing.assert_allclose(p_cam, [0.0, -0.5, 3.0], atol=1e-12)


def test_phone_turned_90_degrees_left_by_hand():
    # turned left 90 deg about gravity: the phone looks along world -x, its right is world -z
    c, s = 0.0, 1.0
    world_from_cam = np.array([[c, 0, s, 0.0], [0, 1, 0, 1.5], [-s, 0, c, 0.0], [0, 0, 0, 1]])
    cam_from_world = cam_from_world_from_webxr(column_major_from_matrix(world_from_cam))
    np.testing.assert_allclose(cam_from_world[2, :3], [-1, 0, 0], atol=1e-12)  # viewing direction
    np.testing.assert_allclose(cam_from_world[0, :3], [0, 0, -1], atol=1e-12)  # image right
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    uv, z = project(K, cam_from_world, np.array([[-2.0, 1.5, -1.0]]))  # 2 m ahead, 1 m to the right
    assert z[0] == pytest.approx(2.0)
    assert uv[0, 0] == pytest.approx(320 + 500 * 0.5)
    assert uv[0, 1] == pytest.approx(240)


def test_webxr_and_cam_from_world_are_inverse():
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R, rng.normal(size=3)
        m16 = column_major_from_matrix(M)
        cfw = cam_from_world_from_webxr(m16)
        np.testing.assert_allclose(webxr_from_cam_from_world(cfw), m16, atol=1e-12)
        np.testing.assert_allclose(camera_center(cfw), M[:3, 3], atol=1e-12)
        # the OpenCV viewing direction is the phone's -z
        np.testing.assert_allclose(cfw[2, :3], -M[:3, 2], atol=1e-12)


def test_intrinsics_from_a_symmetric_projection_by_hand():
    # 90 degree vertical field of view, 4:3 viewport 640 x 480: P[5] = 1/tan(45) = 1, P[0] = P[5] * 480/640
    P = np.zeros((4, 4))
    P[0, 0], P[1, 1], P[2, 2], P[2, 3], P[3, 2] = 0.75, 1.0, -1.0002, -0.020002, -1.0
    K = K_from_projection(column_major_from_matrix(P), 640, 480)
    np.testing.assert_allclose(K, [[240.0, 0, 320.0], [0, 240.0, 240.0], [0, 0, 1]])


def test_intrinsics_from_an_off_centre_projection_by_hand():
    m16 = [2.0, 0, 0, 0, 0, 2.5, 0, 0, 0.1, -0.2, -1.0, -1.0, 0, 0, -0.02, 0]
    K = K_from_projection(m16, 1000, 800)
    # fx = 2*1000/2, fy = 2.5*800/2, cx = (1-0.1)*500, cy = (1-0.2)*400
    np.testing.assert_allclose(K, [[1000.0, 0, 450.0], [0, 1000.0, 320.0], [0, 0, 1]])


def test_intrinsics_agree_with_the_opengl_pipeline():
    """Project camera points with P (clip -> NDC -> pixels, y flipped) and with K (OpenCV): same pixels."""
    rng = np.random.default_rng(0)
    w, h = 720, 1280
    m16 = [1.9, 0, 0, 0, 0, 1.05, 0, 0, 0.03, -0.04, -1.0002, -1.0, 0, 0, -0.020002, 0]
    P = matrix_from_column_major(m16)
    K = K_from_projection(m16, w, h)
    for _ in range(50):
        p_gl = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -rng.uniform(0.5, 5.0), 1.0])
        clip = P @ p_gl
        ndc = clip[:3] / clip[3]
        pix_gl = np.array([(ndc[0] + 1) * w / 2, (1 - ndc[1]) * h / 2])
        p_cv = (GL_FROM_CV @ p_gl)[:3]
        uvw = K @ p_cv
        np.testing.assert_allclose(uvw[:2] / uvw[2], pix_gl, atol=1e-9)


def test_projection_from_K_inverts_K_from_projection():
    K = np.array([[800.0, 0, 330.0], [0, 810.0, 250.0], [0, 0, 1]])
    np.testing.assert_allclose(K_from_projection(projection_from_K(K, 640, 480), 640, 480), K, atol=1e-9)


def test_rotate_about_view_axis_is_counter_clockwise_on_screen():
    L = rotate_about_view_axis(np.eye(4), 90.0)
    # the screen's right now points where the portrait screen's top pointed (world up)
    np.testing.assert_allclose(L[:3, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(L[:3, 2], [0, 0, 1], atol=1e-12)  # the view axis is unchanged
    np.testing.assert_allclose(rotate_about_view_axis(L, -90.0), np.eye(4), atol=1e-12)


@pytest.mark.parametrize("bad", [[0.0] * 15, [0.0] * 17, [math.nan] + [0.0] * 15, [math.inf] * 16])
def test_bad_matrices_are_rejected(bad):
    with pytest.raises(ValueError):
        cam_from_world_from_webxr(bad)


def test_bad_viewport_is_rejected():
    with pytest.raises(ValueError):
        K_from_projection([1.0] * 16, 0, 480)
