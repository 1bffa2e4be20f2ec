"""`vantage recommend --subject-photos`: photos whose centre points at the subject become its marks (the phone's
"Mark subject" for a folder of photos); a name that is not a posed photo is one clear line and a non-zero exit."""

import json

import pytest

from recommend_fixtures import build_thirds_model, make_scene
from server.cli import main
from test_recommend_decision import CONFIG

FAST = ["--planes", "8", "--scoring-width", "96", "--refine-budget", "8", "--top-k", "2", "--quiet", "--json"]


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return build_thirds_model(tmp_path_factory.mktemp("model") / "thirds.onnx")


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("marks")
    make_scene(root / "scene")
    return root / "scene"


def test_named_photos_mark_the_subject(tmp_path, scene_dir, model, capsys):
    argv = ["recommend", str(scene_dir), "-o", str(tmp_path / "out"), "--aesthetic-model", str(model), *FAST]
    grid = ["--grid", f"{CONFIG.grid[0]}x{CONFIG.grid[1]}", "--arc", "0x0"]
    assert main([*argv, *grid, "--subject-photos", "view_02.png, images/view_07.png"]) == 0
    capsys.readouterr()
    doc = json.loads((tmp_path / "out" / "result.json").read_text())
    assert doc["subject"]["source"] == "marked", doc["subject"]
    assert main([*argv, *grid]) == 0
    capsys.readouterr()
    plain = json.loads((tmp_path / "out" / "result.json").read_text())
    assert plain["subject"]["source"] not in ("marked",)


def test_a_name_that_is_not_a_photo_is_one_clear_line(tmp_path, scene_dir, model, capsys):
    code = main(
        [
            "recommend",
            str(scene_dir),
            "-o",
            str(tmp_path / "out"),
            "--aesthetic-model",
            str(model),
            *FAST,
            "--subject-photos",
            "view_02.png,lamp.jpg",
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0 and len(err) == 1 and "Traceback" not in err[0], err
    assert "--subject-photos" in err[0] and "'lamp.jpg'" in err[0] and "view_00.png" in err[0], err[0]
    assert not (tmp_path / "out" / "result.json").exists()  # nothing written before the error
