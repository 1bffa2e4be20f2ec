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


def _flip_view(rec, name):
    """Turn one registered view upside down in place (a roll of 180 degrees about its optical axis, same centre):
    the error a tile floor or a symmetric object makes."""
    import pycolmap

    image = next(img for img in rec.images.values() if img.name == name)
    m = np.asarray(image.cam_from_world().matrix())
    roll = np.diag([-1.0, -1.0, 1.0])
    frame = rec.frames[image.frame_id]
    frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(roll @ m[:, :3]), roll @ m[:, 3])


def test_view_graph_check_catches_a_flipped_view(sweep, posed):
    """The real check on the real model and matches: quiet on the model as estimated, and it names a view that was
    flipped, without needing the input order."""
    import pycolmap

    from server.pipeline.poses import model_quality

    root, _ = sweep
    scene_dir = root / "scene"
    names = sorted(img.name for img in pycolmap.Reconstruction(str(scene_dir / "sparse" / "0")).images.values())
    good = model_quality(
        pycolmap.Reconstruction(str(scene_dir / "sparse" / "0")), names, False, db_path=scene_dir / "database.db"
    )
    assert good.view_graph_pairs >= len(names) and good.view_graph_outliers == [] and good.reliable
    rec = pycolmap.Reconstruction(str(scene_dir / "sparse" / "0"))
    target = names[len(names) // 2]
    _flip_view(rec, target)
    bad = model_quality(rec, names, False, db_path=scene_dir / "database.db")
    assert bad.view_graph_outliers == [target] and not bad.reliable
    assert any("view-graph" in r for r in bad.reasons)


def test_recommend_from_a_video(sweep, tmp_path, monkeypatch):
    from recommend_fixtures import build_thirds_model

    root, _ = sweep
    monkeypatch.setenv("VANTAGE_CACHE_DIR", str(tmp_path / "cache"))
    model = build_thirds_model(tmp_path / "thirds.onnx")
    code = main(
        [
            "recommend",
            str(root / "sweep.mp4"),
            "-o",
            str(tmp_path / "out"),
            "--aesthetic-model",
            str(model),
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
    )
    assert code == 0
    result = json.loads((tmp_path / "out" / "result.json").read_text())
    assert result["format"].startswith("vantage.result/")
    cached = read_scene(next((tmp_path / "cache").glob("input-*")) / "poses")
    assert cached.extra["video"]["chosen"] and cached.extra["poses_quality"]["reliable"]


def test_a_wall_of_identical_tiles_is_refused(tmp_path, monkeypatch, capsys):
    """A capture made to fail (every match ambiguous by a tile): no recommendation is built on it."""
    from recommend_fixtures import build_thirds_model
    from server.pipeline.synthetic_video import make_tile_wall_video

    monkeypatch.setenv("VANTAGE_CACHE_DIR", str(tmp_path / "cache"))
    video = make_tile_wall_video(tmp_path / "tiles.mp4")
    model = build_thirds_model(tmp_path / "thirds.onnx")
    code = main(["recommend", str(video.path), "-o", str(tmp_path / "out"), "--aesthetic-model", str(model), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code in (2, 3) and len(err) == 1 and "Traceback" not in err[0], err
    assert not (tmp_path / "out" / "result.json").exists()
