"""`vantage import` / `vantage export`: format detection, one-line summaries, clear one-line errors and exit codes."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from capture_builders import write_colmap_project, write_llff_capture, write_transforms_capture
from server.cli import main
from server.errors import SceneError
from server.pipeline.importers import detect_format, import_capture
from server.pipeline.scene import read_scene


def test_detect_format_prefers_transforms_then_llff_then_colmap(tmp_path):
    write_colmap_project(tmp_path)
    assert detect_format(tmp_path) == "colmap"
    assert detect_format(tmp_path / "sparse" / "0") == "colmap"
    assert detect_format(tmp_path / "sparse" / "0" / "images.bin") == "colmap"
    write_llff_capture(tmp_path, n=6, factors=(4,))
    assert detect_format(tmp_path) == "llff"
    assert detect_format(tmp_path / "poses_bounds.npy") == "llff"
    write_transforms_capture(tmp_path, n=6)
    assert detect_format(tmp_path) == "transforms"
    assert detect_format(tmp_path / "transforms.json") == "transforms"
    (tmp_path / "empty").mkdir()
    with pytest.raises(SceneError, match="no capture found"):
        detect_format(tmp_path / "empty")


def test_import_capture_writes_a_valid_scene(tmp_path):
    write_llff_capture(tmp_path / "cap", n=4, factors=(1, 4))
    scene = import_capture(tmp_path / "cap", images="images_4", out_dir=tmp_path / "scene")
    assert (tmp_path / "scene" / "scene.json").is_file() and len(scene.views) == 4
    # referenced, not copied
    assert not (tmp_path / "scene" / "images").exists()
    assert scene.image_path(0).resolve() == (tmp_path / "cap" / "images_4" / "img000.png").resolve()


def test_import_copy(tmp_path):
    write_colmap_project(tmp_path / "proj")
    scene = import_capture(tmp_path / "proj", copy=True, out_dir=tmp_path / "scene")
    doc = json.loads((tmp_path / "scene" / "scene.json").read_text())
    assert [im["name"] for im in doc["images"]] == [f"images/img{i:03d}.png" for i in range(6)]
    assert all((tmp_path / "scene" / "images" / f"img{i:03d}.png").is_file() for i in range(6))
    assert (tmp_path / "scene" / "points3D.npy").is_file() and scene.points_world.shape == (150, 3)


@pytest.mark.parametrize("fmt", ["llff", "colmap", "transforms"])
def test_cli_import_prints_one_line_summary(tmp_path, capsys, fmt):
    if fmt == "llff":
        write_llff_capture(tmp_path / "cap", n=5, factors=(4,))
    elif fmt == "colmap":
        write_colmap_project(tmp_path / "cap", binary=False)
    else:
        write_transforms_capture(tmp_path / "cap", n=5)
    args = ["import", str(tmp_path / "cap"), "-o", str(tmp_path / "scene")] + (
        ["--images", "images_4"] if fmt == "llff" else []
    )
    assert main(args) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and f"source {fmt}" in out[0] and "up-to-scale" in out[0]
    assert ("5 images" if fmt != "colmap" else "6 images") in out[0]
    assert read_scene(tmp_path / "scene").source == fmt


def _capture_errors(tmp_path):
    """(name, argv) of inputs that must fail cleanly: missing file, malformed JSON / npy, count mismatch, empty
    folder."""
    cases = []
    cases.append(("missing path", ["import", str(tmp_path / "nowhere"), "-o", str(tmp_path / "o1")]))
    (tmp_path / "empty").mkdir()
    cases.append(("empty folder", ["import", str(tmp_path / "empty"), "-o", str(tmp_path / "o2")]))
    bad = tmp_path / "badjson"
    bad.mkdir()
    (bad / "transforms.json").write_text("{not json")
    cases.append(("malformed json", ["import", str(bad), "-o", str(tmp_path / "o3")]))
    badnpy = tmp_path / "badnpy"
    badnpy.mkdir()
    (badnpy / "poses_bounds.npy").write_bytes(b"\x93NUMPY garbage")
    cases.append(("malformed npy", ["import", str(badnpy), "-o", str(tmp_path / "o4")]))
    write_llff_capture(tmp_path / "count", n=4, factors=(4,))
    (tmp_path / "count" / "images_4" / "img000.png").unlink()
    cases.append(
        ("pose count", ["import", str(tmp_path / "count"), "-o", str(tmp_path / "o5"), "--images", "images_4"])
    )
    (tmp_path / "count" / "images_9").mkdir()
    cases.append(
        ("empty image folder", ["import", str(tmp_path / "count"), "-o", str(tmp_path / "o6"), "--images", "images_9"])
    )
    write_transforms_capture(tmp_path / "tcount", n=3)
    (tmp_path / "tcount" / "images" / "frame_00002.png").unlink()
    cases.append(("transforms image missing", ["import", str(tmp_path / "tcount"), "-o", str(tmp_path / "o7")]))
    write_colmap_project(tmp_path / "col")
    (tmp_path / "col" / "sparse" / "0" / "images.bin").unlink()
    cases.append(
        ("incomplete colmap", ["import", str(tmp_path / "col"), "-o", str(tmp_path / "o8"), "--format", "colmap"])
    )
    cases.append(
        ("wrong format", ["import", str(tmp_path / "count"), "-o", str(tmp_path / "o9"), "--format", "transforms"])
    )
    return cases


def test_cli_import_errors_are_one_line(tmp_path, capsys):
    for name, argv in _capture_errors(tmp_path):
        code = main(argv)
        captured = capsys.readouterr()
        err = captured.err.strip()
        assert code != 0, name
        assert err.startswith("vantage import: error: ") and "\n" not in err, (name, err)
        assert "Traceback" not in err and captured.out == "", name
        assert not (Path(argv[3]) / "scene.json").exists(), name


def test_cli_import_subprocess_has_no_traceback(tmp_path):
    bad = tmp_path / "cap"
    bad.mkdir()
    (bad / "transforms.json").write_text('{"frames": 3}')
    exe = Path(sys.executable).with_name("vantage")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "server"]
    proc = subprocess.run(
        cmd + ["import", str(bad), "-o", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "'frames' must be a non-empty list" in proc.stderr


def test_cli_export_both_formats(tmp_path, capsys):
    data, _ = write_llff_capture(tmp_path / "cap", n=4, factors=(4,))
    assert main(["import", str(tmp_path / "cap"), "-o", str(tmp_path / "scene"), "--images", "images_4"]) == 0
    assert main(["export", str(tmp_path / "scene"), "--format", "llff", "-o", str(tmp_path / "llff")]) == 0
    assert np.abs(np.load(tmp_path / "llff" / "poses_bounds.npy") - data).max() < 1e-9
    assert main(["export", str(tmp_path / "scene"), "--format", "colmap", "-o", str(tmp_path / "colmap")]) == 0
    out = capsys.readouterr()
    assert "COLMAP text model of 4 images" in out.out
    assert "distortion" not in out.err
    assert (
        main(
            [
                "import",
                str(tmp_path / "colmap"),
                "-o",
                str(tmp_path / "again"),
                "--images",
                str(tmp_path / "cap" / "images_4"),
            ]
        )
        == 0
    )
    a, b = read_scene(tmp_path / "scene"), read_scene(tmp_path / "again")
    assert np.abs(a.centers - b.centers).max() < 1e-12
    assert main(["export", str(tmp_path / "nope"), "--format", "llff", "-o", str(tmp_path / "x")]) != 0
    assert "vantage export: error:" in capsys.readouterr().err
