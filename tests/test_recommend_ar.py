"""A phone-style scene (AR poses, no depth bounds): triangulated with the known poses first (real pycolmap), and the
best pose is also given in the phone's AR frame (WebXR world_from_cam, column-major)."""

import json
from pathlib import Path

import numpy as np

from guidance.frames import cam_from_world_from_webxr, webxr_from_cam_from_world
from recommend_fixtures import build_thirds_model, make_scene
from server.pipeline.candidates import CandidateConfig
from server.pipeline.recommend import run_recommendation


def _ar_scene(folder: Path) -> Path:
    make_scene(folder)
    doc = json.loads((folder / "scene.json").read_text())
    doc["source"] = "ar"
    doc.pop("bounds", None)
    for image in doc["images"]:
        image.pop("bounds", None)
        image["ar_world_from_cam"] = webxr_from_cam_from_world(np.asarray(image["cam_from_world"]))
    (folder / "scene.json").write_text(json.dumps(doc))
    return folder


def test_ar_scene_is_triangulated_and_the_best_pose_comes_in_the_ar_frame(tmp_path):
    scene = _ar_scene(tmp_path / "scene")
    model = build_thirds_model(tmp_path / "thirds.onnx")
    kwargs = dict(
        aesthetic_model=model,
        scoring_width=96,
        planes=8,
        top_k=3,
        refine_budget=8,
        show_progress=False,
        candidates=CandidateConfig(grid=(4, 3), offsets_deg=((0.0, 0.0),), arc=(0, 0)),
        cache_dir=tmp_path / "cache",
    )
    doc = run_recommendation(scene, tmp_path / "out", **kwargs)
    assert "metric" in doc["summary"]["scene"] and "near" in doc["summary"]["scene"]  # bounds came from triangulation
    assert (tmp_path / "cache" / "triangulated" / "scene.json").is_file()
    for entry in [doc["best"]] + doc["top"]:
        ar = entry["ar_world_from_cam"]
        assert len(ar) == 16
        np.testing.assert_allclose(cam_from_world_from_webxr(ar), np.asarray(entry["cam_from_world"]), atol=1e-6)
    stamp = (tmp_path / "cache" / "triangulated" / "scene.json").stat().st_mtime_ns
    again = run_recommendation(scene, tmp_path / "out2", **kwargs)  # the triangulation is cached
    assert (tmp_path / "cache" / "triangulated" / "scene.json").stat().st_mtime_ns == stamp
    assert again["summary"]["mpi"]["from_cache"] is True
