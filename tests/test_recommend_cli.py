"""`vantage recommend` / `vantage demo` on the command line: bad input gives one clear line and a non-zero exit."""

import json

import cv2
import numpy as np
import pytest

from recommend_fixtures import build_thirds_model, make_scene
from server.cli import main


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return build_thirds_model(tmp_path_factory.mktemp("model") / "thirds.onnx")


def _fails(capsys, argv, pattern):
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0
    assert len(err) == 1 and "Traceback" not in err[0], err
    assert pattern in err[0], err[0]
    return err[0]


def test_missing_input(capsys, tmp_path, model):
    _fails(
        capsys,
        ["recommend", str(tmp_path / "nope"), "-o", str(tmp_path / "out"), "--aesthetic-model", str(model)],
        "does not exist",
    )
    assert not (tmp_path / "out").exists()


def test_folder_without_images(capsys, tmp_path, model):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("hello")
    _fails(
        capsys,
        ["recommend", str(tmp_path / "empty"), "-o", str(tmp_path / "out"), "--aesthetic-model", str(model)],
        "no images found",
    )


def test_too_few_photos(capsys, tmp_path, model):
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(2):
        cv2.imwrite(str(folder / f"{i}.jpg"), np.full((40, 60, 3), 100, np.uint8))
    _fails(
        capsys, ["recommend", str(folder), "-o", str(tmp_path / "out"), "--aesthetic-model", str(model)], "at least 3"
    )


def test_scene_with_too_few_views(capsys, tmp_path, model):
    scene_dir = tmp_path / "scene"
    make_scene(scene_dir)
    doc = json.loads((scene_dir / "scene.json").read_text())
    doc["images"] = doc["images"][:2]
    (scene_dir / "scene.json").write_text(json.dumps(doc))
    _fails(
        capsys,
        ["recommend", str(scene_dir), "-o", str(tmp_path / "out"), "--aesthetic-model", str(model)],
        "at least 3",
    )


def test_aesthetic_model_that_does_not_fit(capsys, tmp_path):
    scene_dir = tmp_path / "scene"
    make_scene(scene_dir)
    bad = build_thirds_model(tmp_path / "bad.onnx", metadata={"vantage.output_kind": "banana"})
    _fails(
        capsys, ["recommend", str(scene_dir), "-o", str(tmp_path / "out"), "--aesthetic-model", str(bad)], "output_kind"
    )
    _fails(
        capsys,
        ["recommend", str(scene_dir), "-o", str(tmp_path / "out"), "--aesthetic-model", str(tmp_path / "missing.onnx")],
        "does not exist",
    )
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    _fails(
        capsys,
        ["recommend", str(scene_dir), "-o", str(tmp_path / "out"), "--aesthetic-model", str(tmp_path / "junk.onnx")],
        "junk.onnx",
    )
    assert not (tmp_path / "out" / "result.json").exists()


def test_bad_options(capsys, tmp_path, model):
    scene_dir = tmp_path / "scene"
    make_scene(scene_dir)
    _fails(
        capsys,
        ["recommend", str(scene_dir), "-o", str(tmp_path / "out"), "--aesthetic-model", str(model), "--grid", "nine"],
        "--grid",
    )
    (tmp_path / "file").write_text("x")
    _fails(
        capsys,
        ["recommend", str(scene_dir), "-o", str(tmp_path / "file"), "--aesthetic-model", str(model)],
        "not a folder",
    )


def test_small_demo_says_where_the_report_is(capsys, tmp_path, model):
    out = tmp_path / "demo"
    code = main(
        [
            "demo",
            "-o",
            str(out),
            "--views",
            "9",
            "--width",
            "160",
            "--planes",
            "8",
            "--grid",
            "4x3",
            "--yaw",
            "0",
            "--pitch",
            "0",
            "--arc",
            "3x1",
            "--refine-budget",
            "8",
            "--scoring-width",
            "96",
            "--aesthetic-model",
            str(model),
            "--quiet",
            "--json",
        ]
    )
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["report"] == str(out / "report.html")
    assert (out / "report.html").is_file() and (out / "result.json").is_file()
    assert (out / "scene" / "scene.json").is_file()
    # grid + arc + the 9 captured poses + some refinement
    assert 4 * 3 + 3 + 9 < printed["candidates"] <= 4 * 3 + 3 + 9 + 8
    assert printed["candidates_rendered"] <= printed["candidates"]


def test_llff_capture_is_imported_with_bounds(flower_dir, tmp_path):
    from server.pipeline.inputs import default_cache_dir, load_input

    scene, how = load_input(flower_dir, images="images_8", cache_dir=tmp_path / "cache")
    assert how == "import" and len(scene.views) >= 20
    assert scene.bounds is not None or all(v.bounds is not None for v in scene.views)
    assert scene.views[0].camera.width == 504
    assert default_cache_dir(flower_dir) != default_cache_dir(tmp_path)
