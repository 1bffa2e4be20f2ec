"""`vantage score IMAGE... --json [--scene SCENE]` (issue 13): the viewpoint objective of every image, and for views of
a scene the subject term at their pose (mean = image + subject); bad --scene input gives one line and a non-zero
exit."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from server.cli import main
from server.pipeline.aesthetics import load_scorer
from server.pipeline.aesthetics.viewpoint import ViewpointObjective
from server.pipeline.scene import load_rgb
from server.pipeline.synthetic import make_scene


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("score-scene") / "scene"
    make_scene(folder, n_views=8, width=160, height=120)
    return folder


@pytest.fixture(scope="module")
def outsider(scene_dir, tmp_path_factory):
    """An image that is no view of the scene (a copy of view 0 under another name)."""
    path = tmp_path_factory.mktemp("other") / "elsewhere.png"
    shutil.copyfile(scene_dir / "images" / "view_000.png", path)
    return path


def views(scene_dir, *indices):
    return [str(scene_dir / "images" / f"view_{i:03d}.png") for i in indices]


def score_json(capsys, argv):
    code = main(["score", "--json", *argv])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return json.loads(captured.out)


def fails(capsys, argv, pattern):
    code = main(["score", *argv])
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert code != 0
    assert len(err) == 1 and "Traceback" not in captured.err, captured.err
    assert pattern in err[0], err[0]
    return err[0]


def test_json_has_the_viewpoint_objective_of_every_image(capsys, scene_dir, outsider):
    paths = views(scene_dir, 0, 3, 5) + [str(outsider)]
    doc = score_json(capsys, paths)
    assert doc["format"] == "vantage.scores/1" and doc["viewpoint_objective"].startswith("viewpoint(")
    assert [e["image"] for e in doc["images"]] == paths
    expect = ViewpointObjective(load_scorer().model).image_scores([load_rgb(p) for p in paths])
    for e, mean, spread in zip(doc["images"], expect.mean, expect.spread):
        assert {"overall", "rating", "attributes"} <= set(e)  # today's fields stay
        assert set(e["viewpoint"]) == {"mean", "spread"}
        assert e["viewpoint"]["mean"] == pytest.approx(mean, abs=1e-6)
        assert e["viewpoint"]["spread"] == pytest.approx(spread, abs=1e-6) and e["viewpoint"]["spread"] >= 0
        assert "subject" not in e and "note" not in e  # no --scene: no subject term, nothing to say


def test_scene_views_get_the_subject_term_and_others_a_note(capsys, scene_dir, outsider, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # a view given by another (relative) path still matches by its resolved path
    rel = os.path.relpath(scene_dir / "images" / "view_002.png", tmp_path)
    assert not os.path.isabs(rel)
    doc = score_json(capsys, ["--scene", str(scene_dir), *views(scene_dir, 0, 6), rel, str(outsider)])
    assert doc["scene"]["views"] == 8 and doc["scene"]["subject"]["source"] in ("points", "rays", "axis", "given")
    with_normals = doc["scene"]["subject"]["source"] == "points"  # (aimed-at points: how much faces each camera)
    first, sixth, second, other = doc["images"]
    for e, index in ((first, 0), (sixth, 6), (second, 2)):
        assert e["view"] == {"name": f"images/view_{index:03d}.png", "index": index}
        assert set(e["subject"]) == {"inside", "center", "size", "cuts", "placement"} | (
            {"facing", "faces_away"} if with_normals else set()
        )
        v = e["viewpoint"]
        assert set(v) == {"mean", "spread", "image", "subject"}
        assert abs(v["mean"] - (v["image"] + v["subject"])) <= 1e-6
        assert 0.0 <= e["subject"]["inside"] <= 1.0 and -1.0 <= e["subject"]["placement"] <= 1.0
    assert "subject" not in other and "view" not in other and set(other["viewpoint"]) == {"mean", "spread"}
    assert "not a view of the scene" in other["note"]
    # the image term is the same with and without --scene (the outsider is a copy of view 0)
    assert other["viewpoint"]["mean"] == pytest.approx(first["viewpoint"]["image"], abs=1e-6)


def test_subject_term_is_the_objectives_at_the_views_pose(capsys, scene_dir):
    from server.pipeline.candidates import focus_depth
    from server.pipeline.inputs import load_input
    from server.pipeline.recommend import reference_camera, scene_depth_range
    from server.pipeline.subject import estimate_subject, frame_subject

    doc = score_json(capsys, ["--scene", str(scene_dir / "scene.json"), *views(scene_dir, 4)])  # scene.json itself
    scene, _ = load_input(scene_dir, show_progress=False)
    objective = ViewpointObjective(load_scorer().model)
    ref = reference_camera(scene)
    subject = estimate_subject(
        np.stack([v.cam_from_world for v in scene.views]),
        ref.K,
        ref.width,
        ref.height,
        focus_depth(*scene_depth_range(scene)),
        points_world=scene.points_world,
        given=scene.extra.get("subject"),
    )
    view = scene.views[4]
    framing = frame_subject(subject, view.camera.K, view.camera.width, view.camera.height, view.cam_from_world[None])
    e = doc["images"][0]
    assert e["subject"] == framing.entry(0)
    assert e["viewpoint"]["subject"] == pytest.approx(float(objective.subject_term(framing)[0]), abs=1e-6)


def test_a_view_copied_elsewhere_matches_by_file_name(capsys, scene_dir, tmp_path):
    copy = tmp_path / "view_007.png"
    shutil.copyfile(scene_dir / "images" / "view_007.png", copy)
    doc = score_json(capsys, ["--scene", str(scene_dir), str(copy)])
    assert doc["images"][0]["view"]["index"] == 7 and "subject" in doc["images"][0]


def test_table_shows_the_viewpoint_score(capsys, scene_dir, outsider):
    assert main(["score", "--scene", str(scene_dir), *views(scene_dir, 1), str(outsider)]) == 0
    out = capsys.readouterr().out
    assert "viewpoint objective: viewpoint(" in out
    assert out.count("  viewpoint ") == 2 and "subject" in out and "not a view of the scene" in out
    assert main(["score", *views(scene_dir, 1)]) == 0
    assert "  viewpoint " in capsys.readouterr().out


def test_missing_scene(capsys, scene_dir, tmp_path):
    fails(capsys, ["--scene", str(tmp_path / "nope"), *views(scene_dir, 0)], "does not exist")


def test_a_scene_path_that_is_not_a_scene(capsys, scene_dir, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("hello")
    fails(capsys, ["--scene", str(empty), *views(scene_dir, 0)], "--scene")
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    fails(capsys, ["--scene", str(text), *views(scene_dir, 0)], "--scene")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "scene.json").write_text("{not json")
    fails(capsys, ["--scene", str(broken), *views(scene_dir, 0)], "--scene")


def test_a_malformed_given_subject(capsys, scene_dir, tmp_path):
    copy = tmp_path / "scene"
    shutil.copytree(scene_dir, copy)
    doc = json.loads((copy / "scene.json").read_text())
    doc["subject"] = {"centre": [0, 0, 1]}
    (copy / "scene.json").write_text(json.dumps(doc))
    fails(capsys, ["--scene", str(copy), *views(copy, 0)], "subject")
