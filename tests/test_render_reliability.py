"""How much the MPIs a rendering blends disagree: low where the renderer is faithful, high where it ghosts."""

import numpy as np
import pytest

from mpi_scenes import K, W, H, plane_scene, translation_pose
from server.pipeline.mpi import build_mpis
from server.pipeline.render import mpi_disagreement


@pytest.fixture(scope="module")
def plane_mpis(tmp_path_factory):
    scene, _ = plane_scene(tmp_path_factory.mktemp("plane"))
    return build_mpis(scene, planes=9, cache_dir=tmp_path_factory.mktemp("cache"))


def test_mpis_of_one_plane_agree_between_the_views(plane_mpis):
    poses = np.stack([translation_pose(0.2, 0.1), translation_pose(-0.1, 0.0)])
    d = mpi_disagreement(plane_mpis, K, poses, W, H)
    assert d.shape == (2,) and np.all(np.isfinite(d)) and np.all(d < 4.0)


def test_a_pose_the_capture_does_not_support_disagrees_more(tmp_path):
    from server.pipeline.synthetic import make_scene

    scene = make_scene(tmp_path / "s", n_views=9, width=160, height=120)
    mpis = build_mpis(scene, planes=8, cache_dir=tmp_path / "c")
    captured = scene.views[4].cam_from_world
    far = captured.copy()
    far[:, 3] -= far[:, :3] @ np.array([0.9, 0.0, 0.6])  # 0.9 m right and 0.6 m forward of the capture
    Ks = scene.views[0].camera.scaled(64, 48).K
    d = mpi_disagreement(mpis, Ks, np.stack([captured, far]), 64, 48)
    assert np.all(np.isfinite(d)) and d[1] > 1.5 * d[0]
