"""scene_from_ar of a new AR session from localized photos (guidance/relocalize.py): exact on exact data,
robust to one bad photo of three, and honest when the photos disagree or the scale is off."""

import math

import numpy as np

from guidance.frames import cam_from_world_from_webxr, matrix_from_column_major
from guidance.relocalize import first_photo_spot, fit, to_scene


def _yaw(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _gl_pose(centre, yaw_deg, pitch_deg=0.0):
    """world_from_cam (GL, 16 column-major) of a phone at ``centre`` turned ``yaw_deg`` and tilted ``pitch_deg``."""
    p = math.radians(pitch_deg)
    Rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    M = np.eye(4)
    M[:3, :3] = _yaw(yaw_deg) @ Rx
    M[:3, 3] = centre
    return [float(x) for x in M.T.reshape(-1)]


def _truth():
    scene_from_ar = np.eye(4)
    scene_from_ar[:3, :3] = _yaw(15.0)
    scene_from_ar[:3, 3] = [0.6, -0.05, 0.4]
    return scene_from_ar


def _photos(scene_from_ar, centres):
    ar, cam_from_scene = [], []
    for k, c in enumerate(centres):
        m16 = _gl_pose(c, 10 * k - 5, pitch_deg=-8 + 3 * k)
        ar.append(m16)
        cam_from_scene.append(np.asarray(cam_from_world_from_webxr(to_scene(scene_from_ar, m16)))[:3])
    return cam_from_scene, ar


def test_exact_photos_give_the_exact_transform():
    truth = _truth()
    cams, ar = _photos(truth, [[0, 0, 0], [0.2, 0.05, 0.0], [-0.1, 0.0, 0.1]])
    reg = fit(cams, ar)
    assert reg.ok, reg.reason
    np.testing.assert_allclose(reg.scene_from_ar, truth, atol=1e-9)
    assert abs(reg.scale - 1) < 1e-9 and max(reg.centre_residual_m) < 1e-9


def test_one_bad_photo_of_three_is_dropped():
    truth = _truth()
    cams, ar = _photos(truth, [[0, 0, 0], [0.2, 0.05, 0.0], [-0.1, 0.0, 0.1]])
    cams[1] = cams[1].copy()
    cams[1][:, 3] += [0.3, 0.0, 0.0]  # a wrong localization: 30 cm off
    reg = fit(cams, ar)
    assert reg.ok and reg.used == [0, 2]
    np.testing.assert_allclose(reg.scene_from_ar, truth, atol=1e-9)
    assert reg.centre_residual_m[1] > 0.25


def test_disagreeing_photos_and_a_wrong_scale_are_refused():
    truth = _truth()
    cams, ar = _photos(truth, [[0, 0, 0], [0.3, 0.0, 0.0]])
    bad = [cams[0], cams[1].copy()]
    bad[1][:, 3] += [0.0, 0.0, 0.2]
    reg = fit(bad, ar)
    assert not reg.ok and "disagree" in reg.reason
    # the scene 30 % larger than the phone's world: the baseline of the photos shows it
    scaled = np.eye(4)
    scaled[:3, :3] *= 1.3
    cams2, _ = _photos(scaled @ truth, [[0, 0, 0], [0.6, 0.0, 0.0]])
    reg = fit(cams2, ar[:1] + [_gl_pose([0.6, 0.0, 0.0], 5)])
    assert not reg.ok
    assert fit(cams[:1], ar[:1]).ok is False  # one photo is not enough


def test_the_vertical_comes_from_gravity_not_from_the_photos():
    """A small tilt error in the localized photos does not tilt the AR session's frame."""
    truth = _truth()
    cams, ar = _photos(truth, [[0, 0, 0], [0.2, 0.0, 0.0]])
    tilt = np.array([[1, 0, 0], [0, math.cos(0.01), -math.sin(0.01)], [0, math.sin(0.01), math.cos(0.01)]])
    cams = [np.hstack([tilt @ c[:, :3], (tilt @ c[:, 3])[:, None]]) for c in cams]
    reg = fit(cams, ar)
    assert reg.ok
    np.testing.assert_allclose(reg.scene_from_ar[1, :3], [0, 1, 0], atol=1e-12)


def test_first_photo_spot_maps_the_current_pose_onto_the_photo():
    scene_pose = _gl_pose([0.3, 0.1, -0.2], 20)
    here = _gl_pose([1.0, 0.0, 0.5], -10)
    scene_from_ar = first_photo_spot(scene_pose, here)
    np.testing.assert_allclose(
        matrix_from_column_major(to_scene(scene_from_ar, here)), matrix_from_column_major(scene_pose), atol=1e-9
    )


def test_the_fit_says_how_far_off_it_is_likely_to_be():
    """The expected error is the photos' spread over the square root of their number: two photos whose estimates
    are 2 cm apart give 1 cm; two 4 cm apart are not enough on their own, and a third decides."""
    truth = _truth()
    cams, ar = _photos(truth, [[0, 0, 0], [0.2, 0.05, 0.0], [-0.1, 0.0, 0.1]])
    exact = fit(cams, ar)
    assert exact.ok and exact.expected_error_m < 1e-9
    near = [c.copy() for c in cams[:2]]
    near[1][:, 3] -= near[1][:, :3] @ np.array([0.0, 0.0, 0.02])  # camera centre 2 cm off, across the baseline
    reg = fit(near, ar[:2])
    assert reg.ok and abs(reg.expected_error_m - 0.01) < 1e-6
    apart = [c.copy() for c in cams]
    apart[1][:, 3] -= apart[1][:, :3] @ np.array([0.0, 0.0, 0.04])
    two = fit(apart[:2], ar[:2])
    assert not two.ok and "one more photo" in two.reason and abs(two.expected_error_m - 0.02) < 1e-6
    three = fit(apart, ar)
    assert three.ok and len(three.used) == 3
    assert 0.005 < three.expected_error_m < 0.02  # (the third photo halves the doubt)
    np.testing.assert_allclose(three.scene_from_ar[:3, 3], truth[:3, 3], atol=0.03)


def test_a_less_certain_photo_counts_less_and_its_doubt_is_kept():
    """With per-photo uncertainties, the fit leans on the sure photo, and the expected error is never below the
    photos' own uncertainty (two photos from one spot share their error)."""
    truth = _truth()
    cams, ar = _photos(truth, [[0, 0, 0], [0.2, 0.05, 0.0]])
    cams = [c.copy() for c in cams]
    cams[1][:, 3] -= cams[1][:, :3] @ np.array([0.0, 0.0, 0.02])  # the unsure photo is 2 cm off
    reg = fit(cams, ar, centre_std_m=[0.002, 0.02])
    assert reg.ok, reg.reason
    assert np.linalg.norm(reg.scene_from_ar[:3, 3] - truth[:3, 3]) < 0.002  # (an equal mean would be 1 cm off)
    assert reg.expected_error_m >= 0.002
    unsure = fit([c.copy() for c in _photos(truth, [[0, 0, 0], [0.2, 0.05, 0.0]])[0]], ar, centre_std_m=[0.03, 0.03])
    assert not unsure.ok and abs(unsure.expected_error_m - 0.03) < 1e-9 and "one more photo" in unsure.reason
    assert fit(cams, ar, centre_std_m=[None, None]).expected_error_m == fit(cams, ar).expected_error_m
