"""End to end on a synthetic scene whose aesthetic optimum is known by construction, with a plug-in ONNX scorer
(through the real plug-in contract, onnxruntime, the real MPIs and renderer): the recommended pose is within one grid
step of the true optimum, refinement never returns a worse score than the grid's best, and the outputs are complete.
"""

import json
import re

import cv2
import numpy as np
import pytest

from recommend_fixtures import HEIGHT, OPTIMUM_XY, WIDTH, build_thirds_model, make_scene, third_score
from server.pipeline.candidates import CandidateConfig
from server.pipeline.geometry import camera_center
from server.pipeline.recommend import OUTPUTS, PARTIAL, run_recommendation

# positions only (the mean orientation): the optimum is a unique camera position; refinement still turns the camera
CONFIG = CandidateConfig(grid=(9, 7), offsets_deg=((0.0, 0.0),), arc=(0, 0))
PLANES = 12
SCORING_WIDTH = 128


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("recommend")
    scene_dir = root / "scene"
    make_scene(scene_dir)
    model = build_thirds_model(root / "thirds.onnx")
    stages = []
    doc = run_recommendation(
        scene_dir,
        root / "out",
        aesthetic_model=model,
        scoring_width=SCORING_WIDTH,
        planes=PLANES,
        candidates=CONFIG,
        top_k=4,
        show_progress=False,
        progress=lambda stage, f: stages.append((stage, f)),
        cache_dir=root / "cache",
    )
    return {"root": root, "scene": scene_dir, "model": model, "doc": doc, "out": root / "out", "stages": stages}


def doc_why(out):
    import html

    return html.escape(json.loads((out / "result.json").read_text())["why"])


def _centre(entry):
    return camera_center(np.asarray(entry["cam_from_world"]))


def test_the_onnx_scorer_prefers_the_constructed_optimum(run):
    """The scene and the scorer agree with the construction: the optimum pose scores ~1, others less."""
    from recommend_fixtures import K, basis_poses, make_world
    from server.pipeline.aesthetics import load_scorer

    scorer = load_scorer(run["model"])
    world = make_world()
    pose = basis_poses()[0].copy()
    images = []
    for xy in (OPTIMUM_XY, (0.0, 0.0), (-0.3, 0.2)):
        pose[:, 3] = -np.array([xy[0], xy[1], 0.0])
        images.append(world.render(K(), pose, WIDTH, HEIGHT)[0])
    scores = [a.overall for a in scorer.score(images, attributes=False)]
    assert scores[0] > 0.99 and scores[0] > scores[1] > scores[2]
    np.testing.assert_allclose(scores, [third_score(i) for i in images], atol=1e-3)


def test_recommended_pose_is_within_one_grid_step_of_the_true_optimum(run):
    doc = run["doc"]
    step = doc["summary"]["grid"]["step"]
    c = _centre(doc["best"])
    assert abs(c[0] - OPTIMUM_XY[0]) <= step and abs(c[1] - OPTIMUM_XY[1]) <= step, (c, step)
    # the grid's own best is the grid position nearest the optimum, or its neighbour
    grid = [e for e in doc["candidates"] if e["kind"] == "grid" and e["valid"]]
    grid_best = max(grid, key=lambda e: e["overall"])
    g = _centre(grid_best)
    assert abs(g[0] - OPTIMUM_XY[0]) <= step and abs(g[1] - OPTIMUM_XY[1]) <= step
    assert doc["best"]["overall"] > 0.9
    # no captured camera stands at the optimum (the nearest is 0.08 m away): the move is worth it
    assert doc["decision"] == "move" and doc["target"]["kind"] == "move"
    assert doc["best"]["gain"]["mean"] > doc["best"]["gain"]["threshold"]


def test_refinement_never_returns_worse_than_the_grid_best(run):
    doc = run["doc"]
    s = doc["summary"]
    # candidates' overall is the objective the search ranks (the captured poses, kind basis, are no move)
    moves = [e for e in doc["candidates"] if e["kind"] != "basis" and e["valid"]]
    grid_scores = [e["overall"] for e in moves if e["kind"] != "refine"]
    assert s["grid_best_overall"] == pytest.approx(max(grid_scores), abs=1e-6)
    best_found = max(e["overall"] for e in moves)
    assert best_found >= max(grid_scores) - 1e-9
    assert s["refine_gain"] == pytest.approx(best_found - max(grid_scores), abs=1e-5)
    assert s["refine_gain"] >= 0
    assert 0 < s["refine_renders"] <= 48
    assert s["captured_candidates"] == 12
    assert s["candidates"] == len(doc["candidates"]) == 63 + 12 + s["refine_renders"]
    assert s["candidates_rendered"] + s["coverage_prechecked_invalid"] + s["beyond_reach"] == s["candidates"]
    skipped = [c for c in doc["candidates"] if not c["rendered"]]
    assert len(skipped) == s["coverage_prechecked_invalid"] + s["beyond_reach"]
    assert all(c["overall"] is None and not c["valid"] and (c["coverage"] < 0.97 or c["reach"] > 1) for c in skipped)
    assert all(c["reach"] <= 1 for c in doc["candidates"] if c["valid"])


def test_result_json_has_the_documented_shape(run):
    doc = json.loads((run["out"] / "result.json").read_text())
    assert doc["format"] == "vantage.result/1"
    for key in ("best", "top", "candidates", "best_basis", "timings", "versions"):
        assert key in doc
    best = doc["best"]
    assert np.asarray(best["cam_from_world"]).shape == (3, 4) and np.asarray(best["K"]).shape == (3, 3)
    assert (best["width"], best["height"]) == (WIDTH, HEIGHT)
    assert 0 <= best["overall"] <= 1 and 1 <= best["rating"] <= 10 and best["coverage"] >= 0.97
    assert best["attributes"] and all(-1 <= v <= 1 for v in best["attributes"].values())
    assert "ar_world_from_cam" not in best  # a synthetic scene has no phone frame
    assert doc["top"][0] == best | {"gain": doc["top"][0].get("gain")} or doc["top"][0]["index"] == best["index"]
    assert len(doc["top"]) == 4 and all(t["kind"] != "basis" for t in doc["top"])
    means = [t["viewpoint"]["mean"] for t in doc["top"]]
    assert means == sorted(means, reverse=True)  # ranked by the jittered viewpoint objective
    assert doc["decision"] in ("move", "keep_photo") and set(best["gain"]) >= {"mean", "sigma", "threshold"}
    target = doc["target"]
    assert target["kind"] == ("photo" if doc["decision"] == "keep_photo" else "move")
    assert target["cam_from_world"] == (doc["keep"] if doc["decision"] == "keep_photo" else best)["cam_from_world"]
    assert doc["best_captured"]["name"] == doc["best_basis"]["name"] and doc["why"]
    for c in doc["candidates"]:
        assert set(c) >= {"cam_from_world", "overall", "coverage", "valid", "grid"}
        assert c["valid"] == (c["coverage"] >= 0.97)
        assert (c["grid"] is None) == (c["kind"] != "grid")
    assert sum(c["kind"] == "basis" for c in doc["candidates"]) == 12
    assert doc["best_basis"]["name"].startswith("images/") and doc["best_basis"]["attributes"]
    assert set(doc["timings"]) >= {"poses", "mpi", "render", "score", "refine", "report"}
    assert doc["versions"]["scorer"]["name"] == "test-thirds"
    assert doc == run["doc"]


def test_stages_report_progress(run):
    stages = {s for s, _ in run["stages"]}
    assert {"poses", "mpi", "render", "refine", "report"} <= stages
    assert all(0 <= f <= 1 for _, f in run["stages"])
    assert run["stages"][-1] == ("report", 1.0)


def test_images_and_report_are_complete(run):
    out = run["out"]
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUTS)  # no staging folder left behind
    best = cv2.imread(str(out / "best.png"))
    assert best.shape == (HEIGHT, WIDTH, 3)
    heat = cv2.imread(str(out / "heatmap.png"))
    top = cv2.imread(str(out / "top.png"))
    assert heat.shape[0] > 200 and heat.shape[1] > 400 and top.shape[1] >= 2 * 256
    html = (out / "report.html").read_text()
    srcs = re.findall(r'src="([^"]*)"', html)
    assert len(srcs) == 5 and all(s.startswith("data:image/") for s in srcs)  # self-contained
    assert "http://" not in html and "https://" not in html
    assert "your photo" in html and "rule of thirds" in html and doc_why(out) in html
    # the recommended view is the subject at the third point: the rendered best view scores high in numpy too
    assert third_score(cv2.cvtColor(best, cv2.COLOR_BGR2RGB)) > 0.85


def test_rerun_with_other_candidates_reuses_the_mpis(run, tmp_path):
    out = tmp_path / "rerun"
    doc = run_recommendation(
        run["scene"],
        out,
        aesthetic_model=run["model"],
        scoring_width=SCORING_WIDTH,
        planes=PLANES,
        candidates=CandidateConfig(grid=(3, 3), offsets_deg=((0.0, 0.0), (4.0, 0.0)), arc=(3, 1)),
        top_k=2,
        refine_budget=8,
        show_progress=False,
        cache_dir=run["root"] / "cache",
    )  # the MPIs live in the job's cache, not beside the scene
    assert doc["summary"]["mpi"]["from_cache"] is True
    assert doc["timings"]["mpi"] < 5
    assert {c["kind"] for c in doc["candidates"]} == {"grid", "arc", "refine", "basis"}
    assert (
        json.loads((out / "result.json").read_text())["summary"]["candidates_rendered"]
        == doc["summary"]["candidates_rendered"]
    )


def test_cancelled_run_leaves_no_complete_looking_out_dir(run, tmp_path):
    from server.errors import Cancelled

    out = tmp_path / "out"
    out.mkdir()
    (out / "result.json").write_text('{"format": "vantage.result/1"}')  # a stale result from an older run
    (out / "report.html").write_text("old")
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 4

    with pytest.raises(Cancelled):
        run_recommendation(
            run["scene"],
            out,
            aesthetic_model=run["model"],
            scoring_width=SCORING_WIDTH,
            planes=PLANES,
            candidates=CONFIG,
            show_progress=False,
            cancel=cancel,
        )
    assert not (out / "result.json").exists() and not (out / "report.html").exists()
    assert not (out / PARTIAL).exists()


def test_no_synthesis_scores_the_basis_views_only(run, tmp_path):
    doc = run_recommendation(
        run["scene"],
        tmp_path / "basis",
        aesthetic_model=run["model"],
        no_synthesis=True,
        scoring_width=SCORING_WIDTH,
        top_k=3,
        show_progress=False,
    )
    assert {c["kind"] for c in doc["candidates"]} == {"basis"} and len(doc["candidates"]) == 12
    assert doc["best"]["name"] == doc["best_basis"]["name"] == doc["keep"]["name"]
    assert doc["decision"] == "keep_photo" and doc["target"]["kind"] == "photo"
    assert doc["summary"]["candidates_rendered"] == 0
    assert (tmp_path / "basis" / "report.html").is_file()


def test_no_valid_candidate_is_a_clear_error(run, tmp_path):
    from server.errors import VantageError

    turned_away = CandidateConfig(grid=(2, 2), offsets_deg=((35.0, 0.0),), arc=(0, 0))
    with pytest.raises(VantageError, match="no candidate view is fully covered"):
        run_recommendation(
            run["scene"],
            tmp_path / "x",
            aesthetic_model=run["model"],
            scoring_width=64,
            planes=PLANES,
            candidates=turned_away,
            show_progress=False,
        )
    assert not (tmp_path / "x" / "result.json").exists()
