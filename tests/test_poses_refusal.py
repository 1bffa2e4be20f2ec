"""Unreliable poses stop `vantage recommend` (exit code 3, one line saying which check, which frames, what to try)
unless --accept-unreliable-poses; reliable poses go through. The verdict comes from the real checks
(server/pipeline/sfm_quality.py) on a model with a folded branch, the defect a symmetric / tiled scene produces."""

import numpy as np
import pytest

from guidance.rotations import random_rotation
from recommend_fixtures import build_thirds_model, make_scene
from server.cli import main
from server.pipeline import sfm_quality
from server.pipeline.scene import read_scene, write_scene

FAST = [
    "--scoring-width",
    "96",
    "--planes",
    "6",
    "--grid",
    "3x2",
    "--yaw",
    "0",
    "--arc",
    "0x0",
    "--top-k",
    "1",
    "--refine-budget",
    "0",
    "--quiet",
]


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return build_thirds_model(tmp_path_factory.mktemp("model") / "thirds.onnx")


def _scene_with_verdict(folder, fold: bool):
    """The synthetic scene with a poses_quality verdict from the real checks; ``fold`` rotates the second half of
    the (ordered) views away, as a flipped model of a tiled floor does."""
    make_scene(folder)
    scene = read_scene(folder)
    poses = np.stack([np.asarray(v.cam_from_world)[:3] for v in scene.views])
    if fold:
        poses[len(poses) // 2 :, :, :3] = poses[len(poses) // 2 :, :, :3] @ random_rotation(np.random.default_rng(0)).T
    names = [v.name for v in scene.views]
    quality = sfm_quality.assess(names, poses, len(names), 0.6, 5.0, [400] * len(names), 3000, ordered=True)
    scene.extra["poses_quality"] = quality.to_json()
    write_scene(scene, folder)
    return quality


def test_folded_model_is_refused_with_exit_3(tmp_path, model, capsys):
    quality = _scene_with_verdict(tmp_path / "scene", fold=True)
    assert not quality.reliable
    code = main(
        ["recommend", str(tmp_path / "scene"), "-o", str(tmp_path / "out"), "--aesthetic-model", str(model)] + FAST
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 3
    assert len(err) == 1 and "Traceback" not in err[0]
    line = err[0]
    assert "unreliable" in line and "jump" in line  # which check
    first = quality.neighbour_jumps[0]
    assert f"{first['from']} -> {first['to']}" in line  # on which frames
    assert "re-shoot slower" in line and "--focal-px" in line and "phone app" in line  # what to try
    assert not (tmp_path / "out" / "result.json").exists()


def test_accept_unreliable_poses_runs_anyway(tmp_path, model):
    _scene_with_verdict(tmp_path / "scene", fold=True)
    code = main(
        [
            "recommend",
            str(tmp_path / "scene"),
            "-o",
            str(tmp_path / "out"),
            "--aesthetic-model",
            str(model),
            "--accept-unreliable-poses",
        ]
        + FAST
    )
    assert code == 0 and (tmp_path / "out" / "result.json").is_file()


def test_reliable_model_goes_through(tmp_path, model):
    quality = _scene_with_verdict(tmp_path / "scene", fold=False)
    assert quality.reliable
    code = main(
        ["recommend", str(tmp_path / "scene"), "-o", str(tmp_path / "out"), "--aesthetic-model", str(model)] + FAST
    )
    assert code == 0 and (tmp_path / "out" / "result.json").is_file()


def test_refusal_names_view_graph_outliers():
    line = sfm_quality.refusal_message(
        {
            "reliable": False,
            "reasons": ["2 view(s) disagree with their matches"],
            "view_graph_outliers": ["frame_0007.jpg", "frame_0008.jpg"],
        }
    )
    assert "frame_0007.jpg" in line and "\n" not in line
