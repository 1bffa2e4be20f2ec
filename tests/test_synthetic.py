"""The synthetic scene generator: exact, deterministic, and consistent with the scene model's projection."""
import numpy as np

from server.pipeline.geometry import camera_center, project
from server.pipeline.scene import read_scene
from server.pipeline.synthetic import backproject, basis_poses, default_K, make_scene, make_world


def test_rendered_points_project_where_the_scene_model_says():
    world = make_world(0)
    K = default_K(160, 120)
    cam_from_world = basis_poses(world, 9)[4]
    _, depth, points = world.render(K, cam_from_world, 160, 120, return_points=True)
    rows, cols = np.nonzero(np.isfinite(depth))
    uv, z = project(K, cam_from_world, points[rows, cols])
    assert np.all(z > 0)
    np.testing.assert_allclose(uv, np.stack([cols + 0.5, rows + 0.5], -1), atol=0.01)
    np.testing.assert_allclose(z, depth[rows, cols], rtol=1e-5)


def test_a_known_point_renders_at_its_projection():
    """The subject's centre, projected by the scene model, lands on the flower's seeded centre in the image."""
    world = make_world(0)
    K = default_K(200, 150)
    cam_from_world = basis_poses(world, 9)[0]
    rgb, depth = world.render(K, cam_from_world, 200, 150)
    (u, v), = project(K, cam_from_world, world.subject_point[None])[0]
    pixel = rgb[int(v), int(u)]
    assert pixel[0] < 130 and pixel[2] < 40  # the dark brown centre, not the yellow petals or the background
    xyz = backproject(K, cam_from_world, np.array([u]), np.array([v]), np.array([depth[int(v), int(u)]]))
    assert np.linalg.norm(xyz[0] - world.subject_point) < 0.02


def test_make_scene_is_deterministic_and_valid(tmp_path):
    a = make_scene(tmp_path / "a", seed=3, n_views=6, width=96, height=72, points=60)
    b = make_scene(tmp_path / "b", seed=3, n_views=6, width=96, height=72, points=60)
    assert np.array_equal(a.load_image(2), b.load_image(2))
    scene = read_scene(tmp_path / "a")  # validates poses, K and image sizes
    assert scene.units == "metric" and scene.source == "synthetic" and len(scene.views) == 6
    assert 0 < scene.bounds.near < 3.5 < scene.bounds.far
    # basis cameras lie on the z = 0 grid and look at the subject
    centres = np.stack([camera_center(v.cam_from_world) for v in scene.views])
    np.testing.assert_allclose(centres[:, 2], 0, atol=1e-12)
    subject = np.asarray(scene.extra["synthetic"]["subject_point"])
    for view in scene.views:
        uv, _ = project(view.camera.K, view.cam_from_world, subject[None])
        np.testing.assert_allclose(uv[0], [48, 36], atol=1e-6)


def test_other_seeds_give_other_worlds():
    K = default_K(64, 48)
    pose = basis_poses(make_world(0), 4)[0]
    assert not np.array_equal(make_world(0).render(K, pose, 64, 48)[0], make_world(1).render(K, pose, 64, 48)[0])
