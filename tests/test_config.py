"""Issue 19c: one configuration tree (every default written once; CLI flags and job options derived from it) and one
run context (weighted, monotone progress over one stage list; cancellation)."""

from __future__ import annotations

import dataclasses
import inspect

import pytest

from server.errors import Cancelled, VantageError
from server.pipeline import config as conf
from server.pipeline import options as opts
from server.pipeline.config import MPIParams, PosesConfig, RecommendConfig, SearchConfig
from server.pipeline.options import CLIENT, QUEUE, SERVER, InvalidOption, UnknownOption, job_options
from server.pipeline.context import STAGES, RunContext, overall_fraction


def _subparser(name: str):
    from server.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return sub.choices[name]


# ---------------------------------------------------------------- the tree


def test_every_node_of_the_tree_is_frozen():
    config = RecommendConfig()
    nodes = [config]
    while nodes:
        node = nodes.pop()
        for f in dataclasses.fields(node):
            with pytest.raises(dataclasses.FrozenInstanceError):
                setattr(node, f.name, getattr(node, f.name))
            value = getattr(node, f.name)
            if dataclasses.is_dataclass(value):
                nodes.append(value)
    with pytest.raises(TypeError):  # and the pycolmap overrides are a read-only mapping
        config.poses.pycolmap["global_mapping"] = {}


def test_each_default_is_written_once(monkeypatch):
    """The CLI's flag defaults, the job options' defaults and the lower-level functions' defaults are the tree's
    values, read from its fields: change the field's default and every one of them follows."""
    from server.pipeline import cost, mpi, recommend, search

    planes = MPIParams().planes
    for command in ("recommend", "demo", "mpi", "render"):
        assert _subparser(command).get_default("planes") == planes
    assert opts.option("planes").default == planes == RecommendConfig().mpi.planes == conf.default_of("mpi.planes")
    assert cost.job_for_photos(34, 504, 378).planes == planes
    assert _subparser("mpi").get_default("neighbors") == MPIParams().neighbors
    assert mpi.MPIParams is MPIParams  # re-exported, not a copy

    budget = SearchConfig().refine_budget
    assert _subparser("recommend").get_default("refine_budget") == budget == opts.option("refine_budget").default
    assert inspect.signature(search.search).parameters["refine_budget"].default == budget
    assert inspect.signature(search.refine).parameters["budget"].default == budget
    assert cost.DEFAULT_REFINE == budget
    assert _subparser("recommend").get_default("top_k") == SearchConfig().top_k
    assert inspect.signature(search.search).parameters["top_k"].default == SearchConfig().top_k
    assert _subparser("recommend").get_default("scoring_width") == conf.ScoringConfig().width
    assert _subparser("recommend").get_default("grid") == opts.pair_text(RecommendConfig().candidates.grid)
    assert recommend.BOUNDS_MAX_SIZE == PosesConfig().bounds_max_size
    assert recommend.TOP_MIN_ANGLE_DEG == SearchConfig().top_min_angle_deg

    # derived, not copied: the flags and the job option read the field itself
    monkeypatch.setattr(dataclasses.fields(MPIParams)[0], "default", 17)
    assert dataclasses.fields(MPIParams)[0].name == "planes"
    assert opts.option("planes").default == 17
    for command in ("recommend", "mpi", "render"):
        assert _subparser(command).get_default("planes") == 17
    assert "MPI planes per basis view (default 17)" in _subparser("recommend").format_help()


def test_the_cli_keeps_every_flag():
    text = _subparser("recommend").format_help()
    for flag in (
        "--images",
        "--accept-unreliable-poses",
        "--top-k",
        "--scoring-width",
        "--aesthetic-model",
        "--device",
        "--no-synthesis",
        "--mpi-size",
        "--memory-gb",
        "--cache-max-gb",
        "--json",
        "--quiet",
        "--grid",
        "--margin",
        "--yaw",
        "--pitch",
        "--arc",
        "--arc-span",
        "--refine-budget",
        "--planes",
        "-o",
    ):
        assert flag in text, flag
    assert "MPI planes per basis view (default 32)" in text and "(default 48; 0 for none)" in text


def test_flags_make_the_tree():
    parser = _subparser("recommend")
    args = parser.parse_args(
        [
            "scene",
            "-o",
            "out",
            "--planes",
            "16",
            "--refine-budget",
            "5",
            "--top-k",
            "2",
            "--grid",
            "4x3",
            "--yaw",
            "2",
            "--arc",
            "0x0",
            "--mpi-size",
            "320",
            "--no-synthesis",
        ]
    )
    config = opts.from_args(args)
    assert config.mpi.planes == 16 and config.search.refine_budget == 5 and config.search.top_k == 2
    assert config.candidates.grid == (4, 3) and config.candidates.offsets_deg == ((0.0, 0.0), (-2.0, 0.0), (2.0, 0.0))
    assert config.resources.mpi_size == 320 and config.no_synthesis and config.mpi.neighbors == MPIParams.neighbors
    assert opts.from_args(parser.parse_args(["scene", "-o", "out"])) == RecommendConfig()


def test_keyword_options_make_the_tree_and_an_unknown_one_is_an_error(tmp_path):
    config = opts.from_options({"planes": 16, "top_k": 2, "candidates": None, "cache_dir": "/c"})
    assert config.mpi.planes == 16 and config.search.top_k == 2 and config.cache.dir == "/c"
    assert config.candidates == RecommendConfig().candidates
    with pytest.raises(UnknownOption, match="plnaes"):
        opts.from_options({"plnaes": 16})
    from server.pipeline.recommend import run_recommendation

    with pytest.raises(TypeError, match="plnaes"):  # before any work: nothing is written
        run_recommendation(tmp_path / "nowhere", tmp_path / "out", plnaes=16)
    assert not (tmp_path / "out").exists()


def test_job_options_by_scope():
    assert job_options({"top_k": 3, "no_synthesis": True, "accept_unreliable_poses": False}, CLIENT) == {
        "top_k": 3,
        "no_synthesis": True,
        "accept_unreliable_poses": False,
    }
    assert job_options({"top_k": None}, CLIENT) == {}  # a client's null: the default
    for scope, refused in [
        (CLIENT, "planes"),
        (CLIENT, "aesthetic_model"),
        (QUEUE, "aesthetic_model"),
        (QUEUE, "cache_dir"),
        (SERVER, "images"),
        (SERVER, "nope"),
    ]:
        with pytest.raises(UnknownOption) as err:
            job_options({refused: 1}, scope)
        assert err.value.name == refused and repr(refused) in str(err.value)
    assert job_options({"planes": 16, "show_progress": False}, QUEUE) == {"planes": 16, "show_progress": False}
    assert job_options({"aesthetic_model": "/m.onnx", "memory_gb": 2.5, "mpi_size": None}, SERVER)["memory_gb"] == 2.5
    for bad, reason in [
        ({"top_k": 21}, "from 1 to 20"),
        ({"top_k": True}, "whole number"),
        ({"no_synthesis": "yes"}, "true or false"),
        ({"planes": 1}, "from 2 to 256"),
    ]:
        with pytest.raises(InvalidOption, match=reason):
            job_options(bad, QUEUE)


def test_a_queue_message_with_an_unknown_option_fails_its_job_naming_it():
    from server.app.queue_worker import JobMessage, run_job
    from server.app.taskqueue import MESSAGE_FORMAT

    doc = {
        "format": MESSAGE_FORMAT,
        "job": "a" * 32,
        "session": "b" * 32,
        "input": "input",
        "options": {"top_k": 3, "aesthetic_model": "/etc/passwd"},
    }
    m = JobMessage.parse(doc)
    assert m.options == {} and "'aesthetic_model'" in m.bad_options
    assert JobMessage.parse({**doc, "options": {"top_k": 3, "planes": 8}}).options == {"top_k": 3, "planes": 8}

    class Claims:
        finished = None

        def claim(self, job, name, token, lease_s, max_attempts):
            return type("Claim", (), {"outcome": "claimed", "attempt": 1})()

        def finish(self, job, token, state, error=None, result=None):
            Claims.finished = (job, state, error)
            return True

    from server.app.queue_worker import WorkerContext

    ctx = WorkerContext(data=None, name="w", claims=Claims())
    assert run_job(doc, ctx) == "failed"
    assert Claims.finished[:2] == ("a" * 32, "failed") and "'aesthetic_model'" in Claims.finished[2]


def test_pycolmap_overrides_merge_over_the_defaults():
    pycolmap = pytest.importorskip("pycolmap")
    poses = PosesConfig(pycolmap={"incremental_mapping": {"mapper.init_min_tri_angle": 2.0}})
    merged = poses.pycolmap_options()
    assert merged["incremental_mapping"] == {"mapper.init_min_tri_angle": 2.0, "min_model_size": 3}
    assert merged["global_mapping"] == dict(conf.PYCOLMAP_OPTIONS["global_mapping"])
    options = pycolmap.IncrementalPipelineOptions()
    conf.set_options(options, merged["incremental_mapping"], "incremental_mapping")
    assert options.mapper.init_min_tri_angle == 2.0 and options.min_model_size == 3
    with pytest.raises(VantageError, match="mapper.nope"):
        conf.set_options(options, {"mapper.nope": 1}, "incremental_mapping")


def test_build_mpis_honours_mpi_params(tmp_path):
    from server.pipeline.mpi import build_mpis
    from tests.mpi_scenes import plane_scene

    scene, _ = plane_scene(tmp_path / "scene")
    mpis = build_mpis(scene, params=MPIParams(planes=6, neighbors=2), use_cache=False)
    assert mpis.planes == 6 and mpis.params["planes"] == 6 and mpis.params["neighbors"] == 2
    assert build_mpis(scene, planes=5, params=MPIParams(planes=6, neighbors=2), use_cache=False).planes == 5
    with pytest.raises(VantageError, match="planes must be at least 2"):
        build_mpis(scene, params=MPIParams(planes=1), use_cache=False)


@pytest.mark.slow
def test_build_mpis_honours_mpi_params_planes_16(tmp_path):
    """The issue's case: ``build_mpis(scene, params=MPIParams(planes=16))`` builds 16 planes (it built 32)."""
    from server.pipeline.mpi import build_mpis
    from tests.mpi_scenes import plane_scene

    scene, _ = plane_scene(tmp_path / "scene")
    assert build_mpis(scene, params=MPIParams(planes=16), use_cache=False).planes == 16


# ---------------------------------------------------------------- the run context


def test_progress_is_weighted_and_monotone_across_stages():
    seen, calls = [], []
    context = RunContext(
        progress=lambda stage, f: calls.append((stage, f)), sinks=[lambda stage, f, overall: seen.append(overall)]
    )
    total = sum(w for _, w in STAGES)
    done = 0.0
    for name, weight in STAGES:
        for f in (0.0, 0.5, 1.0):
            context.report(name, f)
            assert context.overall == pytest.approx((done + weight * f) / total)
        done += weight
    assert seen == sorted(seen) and seen[-1] == pytest.approx(1.0)
    assert calls[:3] == [("starting", 0.0), ("starting", 0.5), ("starting", 1.0)]  # the caller gets (stage, fraction)
    context.report("mpi", 0.0)  # a late report of an earlier stage never moves it back
    context.report("a plug-in's own stage", 0.5)
    assert context.overall == pytest.approx(1.0)


def test_progress_for_a_sub_step_and_the_jobs_table_agree():
    from server.app.jobs import overall_fraction as jobs_fraction

    context = RunContext()
    sfm = context.progress_for("poses")  # what estimate_poses(progress=...) gets: (its step, fraction over all)
    for step, f in [("images", 0.02), ("features", 0.3), ("matching", 0.6), ("matching", 0.5), ("done", 1.0)]:
        before = context.overall
        sfm(step, f)
        assert context.stage == "poses" and context.overall >= before
    assert context.overall == pytest.approx(overall_fraction("poses", 1.0))
    assert jobs_fraction("mpi", 0.5, 0.0) == pytest.approx(overall_fraction("mpi", 0.5))
    assert jobs_fraction("report", 1.0, 0.0) == 0.99  # the table says 1 only when the job is done


def test_cancel_raises_cancelled():
    flag = [False]
    context = RunContext(cancel=lambda: flag[0])
    context.check_cancel()
    assert context.cancelled() is False
    flag[0] = True
    assert context.cancelled() is True  # the callable a sub-step takes: estimate_poses(cancel=context.cancelled)
    with pytest.raises(Cancelled):
        context.check_cancel()


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    from recommend_fixtures import build_thirds_model, make_scene

    root = tmp_path_factory.mktemp("ctx")
    make_scene(root / "scene")
    return root / "scene", str(build_thirds_model(root / "thirds.onnx"))


def test_a_run_reports_monotone_weighted_progress_and_stops_when_cancelled(small, tmp_path):
    from server.pipeline.candidates import CandidateConfig
    from server.pipeline.recommend import run_recommendation

    scene, model = small
    config = RecommendConfig(
        candidates=CandidateConfig(grid=(3, 2), offsets_deg=((0.0, 0.0),), arc=(0, 0)),
        mpi=MPIParams(planes=6),
        search=SearchConfig(top_k=2, refine_budget=2),
        scoring=conf.ScoringConfig(width=64, aesthetic_model=model),
        cache=conf.CacheConfig(dir=str(tmp_path / "cache")),
    )
    seen = []
    context = RunContext(sinks=[lambda stage, f, overall: seen.append((stage, overall))])
    doc = run_recommendation(scene, tmp_path / "out", config, context)
    assert doc["summary"]["mpi"]["planes"] == 6 and len(doc["top"]) <= 2
    overall = [o for _, o in seen]
    assert overall == sorted(overall) and overall[-1] == pytest.approx(1.0)
    stages = list(dict.fromkeys(stage for stage, _ in seen))
    names = [name for name, _ in STAGES]
    assert {"poses", "mpi", "render", "score", "report"} <= set(stages) <= set(names)
    assert stages == sorted(stages, key=names.index)  # in the one stage list's order (refine only when it ran)

    calls = []

    def cancel():
        return any(stage == "mpi" for stage, _ in calls)

    with pytest.raises(Cancelled):
        run_recommendation(scene, tmp_path / "cancelled", config, RunContext(lambda s, f: calls.append((s, f)), cancel))
    assert not (tmp_path / "cancelled" / "result.json").exists()
    assert not any(stage in ("render", "report") for stage, _ in calls)


def test_structure_from_motion_reports_progress_as_the_poses_stage(small, tmp_path, monkeypatch):
    """A folder of photos goes to estimate_poses with the context's ``progress_for("poses")`` and the tree's pycolmap
    options: its steps move the run's bar (a server job on unposed photos no longer shows a frozen one)."""
    import shutil

    from recommend_fixtures import make_scene
    from server.pipeline import poses
    from server.pipeline.inputs import load_input

    scene_dir, _ = small
    photos = tmp_path / "photos"
    shutil.copytree(scene_dir / "images", photos)
    got = {}

    def fake_estimate_poses(folder, out, progress=None, pycolmap_options=None, **_):
        got["options"] = pycolmap_options
        for step, f in [("images", 0.03), ("features", 0.33), ("matching", 0.63), ("mapping", 0.93), ("done", 1.0)]:
            progress(step, f)
        return make_scene(out)

    monkeypatch.setattr(poses, "estimate_poses", fake_estimate_poses)
    seen = []
    context = RunContext(sinks=[lambda stage, f, overall: seen.append((stage, f, overall))])
    tree = PosesConfig(pycolmap={"global_mapping": {"mapper.track_required_tracks_per_view": 200}})
    scene, how = load_input(photos, cache_dir=tmp_path / "cache", context=context, poses=tree)
    assert how == "poses" and len(scene.views) == 12
    assert [s for s, _, _ in seen] == ["poses"] * 5 and [f for _, f, _ in seen] == [0.03, 0.33, 0.63, 0.93, 1.0]
    assert [o for _, _, o in seen] == sorted(o for _, _, o in seen) and seen[-1][2] == overall_fraction("poses", 1.0)
    assert got["options"]["global_mapping"]["mapper.track_required_tracks_per_view"] == 200
    assert got["options"]["incremental_mapping"] == dict(conf.PYCOLMAP_OPTIONS["incremental_mapping"])
