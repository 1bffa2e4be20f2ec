"""Lens distortion is undone once per photo: a distorted photo of straight lines comes back as the pinhole photo."""

import cv2
import numpy as np
import pytest

from server.errors import VantageError
from server.pipeline.lens import coefficients, undistort

W, H = 320, 240
K = np.array([[260.0, 0, 161.0], [0, 255.0, 119.0], [0, 0, 1]])  # COLMAP pixel-corner convention


def pinhole_pattern() -> np.ndarray:
    """A smooth grid of lines (smooth, so linear resampling is near exact)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    img = 127 + 60 * np.sin(u / 7.0) + 60 * np.cos(v / 9.0)
    return np.clip(img, 0, 255).astype(np.uint8)


def distort(pinhole: np.ndarray, kind: str, coeffs: np.ndarray, K: np.ndarray = K) -> np.ndarray:
    """What a lens with ``coeffs`` makes of the pinhole image: each distorted pixel looks where its undistorted ray
    lands in the pinhole image (the forward model, independent of the code under test's remap tables)."""
    K_cv = K.copy()
    K_cv[:2, 2] -= 0.5
    H, W = pinhole.shape[:2]
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    pts = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
    if kind == "fisheye":
        und = cv2.fisheye.undistortPoints(pts, K_cv, coeffs, P=K_cv)
    else:
        und = cv2.undistortPoints(pts, K_cv, coeffs, P=K_cv)
    und = und.reshape(H, W, 2).astype(np.float32)
    return cv2.remap(pinhole, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


@pytest.mark.parametrize(
    "distortion, kind",
    [
        ({"model": "OPENCV", "params": [0.058, -0.080, 0.001, -0.0005]}, "perspective"),  # fox's k1, k2 and a little p
        ({"model": "SIMPLE_RADIAL", "params": [-0.12]}, "perspective"),
        ({"model": "OPENCV_FISHEYE", "params": [0.05, 0.01, 0.0, 0.0]}, "fisheye"),
    ],
)
def test_undistort_recovers_the_pinhole_photo(distortion, kind):
    pinhole = pinhole_pattern()
    found = coefficients(distortion)
    assert found is not None and found[0] == kind
    photo = distort(pinhole, kind, found[1])
    inner = (slice(24, H - 24), slice(24, W - 24))  # away from the border, where the source leaves the frame
    before = np.abs(photo.astype(float) - pinhole)[inner].mean()
    after = np.abs(undistort(photo, K, distortion).astype(float) - pinhole)[inner].mean()
    assert before > 2.0  # the distortion is visible (fox's is ~1.5 px at this size) ...
    assert after < 0.15 * before and after < 1.5  # ... and undone to resampling error


def test_colour_images_and_scaled_cameras():
    """Coefficients live in normalised coordinates: the same distortion on a half-size photo needs K halved."""
    d = {"model": "RADIAL", "params": [0.1, -0.05]}
    pinhole = cv2.cvtColor(pinhole_pattern(), cv2.COLOR_GRAY2RGB)
    photo = distort(pinhole, "perspective", coefficients(d)[1])
    out = undistort(photo, K, d)
    assert out.shape == photo.shape and out.dtype == np.uint8
    small = cv2.resize(photo, (W // 2, H // 2), interpolation=cv2.INTER_AREA)
    K_half = K.copy()
    K_half[:2] /= 2
    out_small = undistort(small, K_half, d)
    ref = cv2.resize(pinhole, (W // 2, H // 2), interpolation=cv2.INTER_AREA)
    inner = (slice(12, H // 2 - 12), slice(12, W // 2 - 12))
    assert np.abs(out_small.astype(float) - ref)[inner].mean() < 0.3 * np.abs(small.astype(float) - ref)[inner].mean()


def test_nothing_to_undo_returns_the_same_array():
    img = pinhole_pattern()
    for d in (None, {"model": "PINHOLE", "params": []}, {"model": "OPENCV", "params": [0, 0, 0, 0]}):
        assert coefficients(d) is None
        assert undistort(img, K, d) is img


def test_unsupported_or_short_models_say_what_to_do():
    with pytest.raises(VantageError, match="not supported.*undistort the photos first"):
        coefficients({"model": "FOV", "params": [0.9]})
    with pytest.raises(VantageError, match="needs 4 distortion parameters, got 2"):
        coefficients({"model": "OPENCV", "params": [0.1, 0.2]})


def test_mpis_from_distorted_photos_render_pinhole_views(tmp_path):
    """The MPIs undo each photo's distortion: built from barrel-distorted photos that say so, a new view matches the
    pinhole truth far better than MPIs built from the same photos while the distortion is ignored."""
    from server.pipeline.image_metrics import psnr
    from server.pipeline.mpi import build_mpis
    from server.pipeline.render import render_views
    from server.pipeline.scene import Camera, Scene, View, read_scene, write_scene
    from tests.mpi_scenes import PLANES, plane_scene, translation_pose
    from tests.mpi_scenes import K as K_PLANE

    pinhole_scene, world = plane_scene(tmp_path / "scene")
    lens = {"model": "SIMPLE_RADIAL", "params": [-0.2]}
    coeffs = coefficients(lens)[1]
    views = []
    for i, view in enumerate(pinhole_scene.views):
        path = pinhole_scene.image_path(i)
        photo = distort(cv2.imread(str(path)), "perspective", coeffs, K_PLANE)
        cv2.imwrite(str(path), photo)
        cam = view.camera
        views.append(View(view.name, Camera(cam.K, cam.width, cam.height, lens), view.cam_from_world, view.bounds))
    write_scene(
        Scene(views, units="metric", source="synthetic", bounds=pinhole_scene.bounds, root=tmp_path / "scene"),
        tmp_path / "scene",
    )
    distorted = read_scene(tmp_path / "scene")
    assert distorted.views[0].camera.distortion == lens
    ignored = Scene(
        [
            View(v.name, Camera(v.camera.K, v.camera.width, v.camera.height), v.cam_from_world, v.bounds)
            for v in distorted.views
        ],
        units="metric",
        source="synthetic",
        bounds=distorted.bounds,
        root=distorted.root,
    )
    pose = translation_pose(0.2, 0.2, 0.1)
    w, h = distorted.views[0].camera.width, distorted.views[0].camera.height
    truth, _ = world.render(K_PLANE, pose, w, h)
    inner = np.s_[8:-8, 8:-8]
    scores = {}
    for name, scene in (("undone", distorted), ("ignored", ignored)):
        mpis = build_mpis(scene, planes=PLANES, use_cache=False)
        scores[name] = psnr(render_views(mpis, K_PLANE, pose, w, h).rgb[0][inner], truth[inner])
    assert scores["undone"] > scores["ignored"] + 2.0, scores
