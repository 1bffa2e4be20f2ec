"""`vantage poses VIDEO` and `vantage recommend VIDEO` on the synthetic handheld video (tile floor, shake, blur):
real decoding, real frame choice, real pycolmap; poses checked against the video's true poses."""
import json

import numpy as np
import pytest

from benchmarks.poses import compare
from server.cli import main
from server.pipeline.scene import read_scene
from server.pipeline.synthetic_video import make_handheld_video


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    video = make_handheld_video(root / "sweep.mp4", seed=0, frames=60, reference_dir=root / "truth")
    return root, video


@pytest.fixture(scope="module")
def posed(sweep):
    root, _ = sweep
    code = main(["poses", str(root / "sweep.mp4"), "-o", str(root / "scene")])
    assert code == 0
    return read_scene(root / "scene")


def test_video_poses_are_right_and_reliable(sweep, posed):
    root, video = sweep
    doc = json.loads((root / "scene" / "scene.json").read_text())
    assert doc["poses_quality"]["reliable"] is True
    chosen = doc["video"]["chosen"]
    assert len(posed.views) == len(chosen) >= 6  # every chosen frame registered
    assert {d["frame"] for d in doc["video"]["dropped"]} >= set(video.blurred)
    errors = compare(posed, read_scene(root / "truth"))
    assert errors["compared"] == len(chosen)
    assert errors["rot_err_deg_median"] <= 0.5 and errors["rot_err_deg_max"] <= 2.0, errors
    assert errors["center_err_rel_median"] <= 0.01, errors


def test_scene_json_keeps_its_contract(posed):
    """The video adds fields; the scene's own fields are the ones every other scene has."""
    assert posed.source == "colmap" and posed.units == "up-to-scale"
    assert all(v.name.startswith("frames/frame_") for v in posed.views)
    names = [v.name for v in posed.views]
    assert names == sorted(names)  # the video's order
