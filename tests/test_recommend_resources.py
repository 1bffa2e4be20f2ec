"""The recommender within its resources: MPIs at the working resolution, the cost estimate before and the actual
figures after, the cache cap between jobs."""

import cv2
import pytest

from recommend_fixtures import build_thirds_model, make_scene
from server.pipeline import cache, machine_speed
from server.pipeline.candidates import CandidateConfig
from server.pipeline.recommend import run_recommendation

CANDIDATES = CandidateConfig(grid=(3, 2), offsets_deg=((0.0, 0.0),), arc=(0, 0))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("res")
    make_scene(root / "scene")
    return root / "scene", build_thirds_model(root / "thirds.onnx"), root


def run(setup, out, **kw):
    scene, model, _ = setup
    lines = []
    doc = run_recommendation(
        scene,
        out,
        aesthetic_model=model,
        scoring_width=64,
        planes=6,
        top_k=2,
        refine_budget=2,
        show_progress=False,
        candidates=CANDIDATES,
        notify=lines.append,
        **kw,
    )
    return doc, lines


def test_working_resolution_estimate_and_actual(setup, tmp_path):
    # photos 160x120, candidates 64 px wide: --mpi-size 96 builds 96x72 MPIs (1.25 x 64 = 80 < 96)
    doc, lines = run(setup, tmp_path / "out", mpi_size=96, cache_dir=tmp_path / "cache", memory_gb=2)
    mpi = doc["summary"]["mpi"]
    assert (mpi["width"], mpi["height"], mpi["max_side"]) == (96, 72, 96)
    assert doc["best"]["width"] == 160  # the pose's camera stays the photos'
    best = cv2.imread(str(tmp_path / "out" / "best.png"))
    assert best.shape[:2] == (72, 96)  # rendered at the MPIs' size: above it a rendering adds no detail
    cost = doc["summary"]["cost"]
    est, actual = cost["estimate"], cost["actual"]
    assert est["seconds"] > 0 and est["memory_gb"] > 0 and 0 < est["cache_gb"] < 0.01
    assert actual["seconds"] > 0 and actual["peak_rss_gb"] > 0.1 and actual["cache_gb"] > 0
    assert cost["memory_budget_gb"] == 2
    assert any(line.startswith("estimate: 12 photos at 160x120 (MPIs at 96x72") for line in lines), lines
    assert mpi["memory"]["max_mb"] > 0 and mpi["memory"]["misses"] >= 1

    again, lines = run(setup, tmp_path / "out2", mpi_size=96, cache_dir=tmp_path / "cache", memory_gb=2)
    assert again["summary"]["mpi"]["from_cache"] and "MPIs cached" in lines[0]
    assert again["summary"]["cost"]["estimate"]["stage_seconds"]["mpi"] == 0
    full, _ = run(setup, tmp_path / "out3", mpi_size=0, cache_dir=tmp_path / "cache")
    assert (full["summary"]["mpi"]["width"], full["summary"]["mpi"]["height"]) == (160, 120)


def test_a_job_over_the_cap_says_so_runs_and_the_cap_holds_after(setup, tmp_path):
    root = tmp_path / "user-cache"
    doc, lines = run(setup, tmp_path / "out", mpi_size=96, cache_dir=root, cache_max_gb=0.0001)
    assert doc["decision"] in ("move", "keep_photo")
    assert any("more than the cap" in line for line in lines), lines
    assert doc["summary"]["mpi"]["cache_over_cap"] is True
    assert cache.cache_bytes(root) <= 0.0001 * cache.GB  # evicted once the job was done


def test_older_entries_are_evicted_first_between_jobs(setup, tmp_path, monkeypatch):
    root = tmp_path / "user-cache"
    monkeypatch.setenv("VANTAGE_CACHE_DIR", str(root))
    first, _ = run(setup, tmp_path / "out", mpi_size=96)
    one_job = cache.cache_bytes(root)
    assert one_job > 0 and first["summary"]["cost"]["actual"]["cache_gb"] > 0
    monkeypatch.setenv("VANTAGE_CACHE_MAX_GB", str(1.5 * one_job / cache.GB))
    run(setup, tmp_path / "out2", mpi_size=80)  # another MPI set of the same input: the older one makes room
    sets = [e.path.name for e in cache.entries(root) if e.path.name.startswith("mpi-")]
    assert len(sets) == 1 and cache.cache_bytes(root) <= 1.5 * one_job


def test_bad_resource_options_fail_before_any_work(setup, tmp_path):
    from server.errors import VantageError

    for kw in ({"mpi_size": -5}, {"memory_gb": 0.01}, {"cache_max_gb": -1}):
        with pytest.raises(VantageError):
            run(setup, tmp_path / "out", cache_dir=tmp_path / "c", **kw)


def test_a_finished_job_teaches_the_next_estimate_the_machines_speed(setup, tmp_path, monkeypatch):
    monkeypatch.setenv("VANTAGE_STATE_DIR", str(tmp_path / "state"))
    monkeypatch.setattr(machine_speed, "MIN_MODEL_SECONDS", 0.0)  # the test's job is tiny
    first, _ = run(setup, tmp_path / "out", mpi_size=96, cache_dir=tmp_path / "cache")
    est, actual = first["summary"]["cost"]["estimate"], first["summary"]["cost"]["actual"]
    ratio = actual["seconds_after_poses"] / (est["seconds"] / est["slowness"])
    assert actual["slowness"] == pytest.approx(min(max(ratio, 0.25), 4.0), rel=0.02)
    second, lines = run(setup, tmp_path / "out2", mpi_size=96, cache_dir=tmp_path / "cache2")
    assert second["summary"]["cost"]["estimate"]["slowness"] == pytest.approx(actual["slowness"], abs=0.01)
