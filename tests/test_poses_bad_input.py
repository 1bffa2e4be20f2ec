"""Bad input to `vantage poses`: each case gives a clear outcome (skipped and listed, or a one-line error that
says why and what to try), never a crash or a traceback."""

import json
import shutil

import cv2
import numpy as np
import pytest

from server.cli import main as cli_main
from server.errors import VantageError
from server.pipeline.poses import estimate_poses, list_images
from server.pipeline.synthetic import make_scene


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    scene = make_scene(tmp_path_factory.mktemp("truth"), seed=0, n_views=12, width=320, height=240)
    return scene.root / "images"


def _unrelated(folder, n, seed=0):
    """Textured images that show nothing in common (random blobs, a new random layout each)."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        img = np.full((240, 320, 3), rng.integers(0, 255, 3), np.uint8)
        for _ in range(300):
            c = tuple(int(x) for x in rng.integers(0, 255, 3))
            cv2.circle(img, (int(rng.integers(0, 320)), int(rng.integers(0, 240))), int(rng.integers(2, 12)), c, -1)
        cv2.imwrite(str(folder / f"unrelated_{i:02d}.png"), img)
    return folder


@pytest.fixture(scope="module")
def messy(views, tmp_path_factory):
    """12 good views plus a text file, a corrupt JPEG, an identical duplicate and 2 unrelated photos."""
    folder = tmp_path_factory.mktemp("messy")
    images = folder / "images"
    shutil.copytree(views, images)
    (images / "notes.txt").write_text("shopping list")
    good = cv2.imencode(".jpg", cv2.imread(str(views / "view_003.png")))[1].tobytes()
    (images / "broken.jpg").write_bytes(good[: len(good) // 3])  # truncated mid-scan
    shutil.copy(views / "view_005.png", images / "view_005_copy.png")
    _unrelated(images, 2, seed=5)
    scene = estimate_poses(images, folder / "out", seed=0)
    return scene, folder / "out"


def _skipped(scene):
    return {s["name"]: s["reason"] for s in scene.extra.get("skipped", [])}


def test_non_image_file_skipped_and_listed(messy):
    scene, _ = messy
    assert _skipped(scene)["notes.txt"] == "not an image file"


def test_corrupt_jpeg_skipped_and_listed(messy):
    scene, _ = messy
    assert _skipped(scene)["broken.jpg"].startswith("cannot be decoded")


def test_identical_duplicate_skipped_and_listed(messy):
    scene, _ = messy
    assert _skipped(scene)["view_005_copy.png"] == "identical duplicate of view_005.png"


def test_unrelated_photos_are_named_unregistered_and_the_rest_succeeds(messy):
    scene, out = messy
    assert len(scene.views) == 12
    assert sorted(n.split("/")[-1] for n in scene.unregistered) == ["unrelated_00.png", "unrelated_01.png"]
    doc = json.loads((out / "scene.json").read_text())
    assert sorted(n.split("/")[-1] for n in doc["unregistered"]) == ["unrelated_00.png", "unrelated_01.png"]
    assert {s["name"] for s in doc["skipped"]} == {"notes.txt", "broken.jpg", "view_005_copy.png"}
    # 12 of 14 is under 90%: the other mapper was tried as well
    assert [a["attempt"] for a in doc["poses_quality"]["attempts"]][:2] == ["first", "fallback"]


def test_fewer_than_three_images(views, tmp_path):
    folder = tmp_path / "two"
    folder.mkdir()
    for name in ("view_000.png", "view_001.png"):
        shutil.copy(views / name, folder / name)
    (folder / "clip.mov").write_bytes(b"\x00" * 100)
    with pytest.raises(VantageError, match=r"holds 2 usable image\(s\).*clip\.mov.*at least 3"):
        estimate_poses(folder, tmp_path / "out")


def test_only_duplicates_count_once(views, tmp_path):
    folder = tmp_path / "dups"
    folder.mkdir()
    for i in range(4):
        shutil.copy(views / "view_000.png", folder / f"same_{i}.png")
    with pytest.raises(VantageError, match="holds 1 usable image.*identical duplicate"):
        estimate_poses(folder, tmp_path / "out")


def test_unrelated_images_fail_with_why_and_what_to_try(tmp_path):
    folder = _unrelated(tmp_path / "unrelated", 5)
    with pytest.raises(VantageError) as info:
        estimate_poses(folder, tmp_path / "out")
    message = str(info.value)
    assert "of 5 images registered" in message and "too few feature matches" in message
    assert "Try" in message and "\n" not in message
    assert (tmp_path / "out" / "colmap.log").stat().st_size > 0


def test_missing_folder_and_bad_options(tmp_path, views):
    with pytest.raises(VantageError, match="does not exist"):
        estimate_poses(tmp_path / "nope", tmp_path / "out")
    with pytest.raises(VantageError, match="mapper"):
        estimate_poses(views, tmp_path / "out", mapper="magic")
    with pytest.raises(VantageError, match="focal"):
        estimate_poses(views, tmp_path / "out", focal_px=-3)


def test_cli_reports_errors_on_one_line_without_traceback(tmp_path, capsys):
    folder = tmp_path / "empty"
    folder.mkdir()
    (folder / "a.txt").write_text("x")
    rc = cli_main(["poses", str(folder), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "vantage poses: error:" in err and "Traceback" not in err
    assert cli_main(["poses", str(folder)]) == 2
    assert cli_main(["poses", "--refine", str(folder), "-o", str(tmp_path / "o")]) == 2


def test_list_images_sorted_and_hidden_files_ignored(views, tmp_path):
    folder = tmp_path / "imgs"
    shutil.copytree(views, folder)
    (folder / ".DS_Store").write_bytes(b"junk")
    found = list_images(folder)
    assert found.names == sorted(found.names) and len(found.names) == 12 and not found.skipped


def test_output_folder_inside_the_image_folder_is_not_read_as_input(views, tmp_path):
    images = tmp_path / "photos"
    shutil.copytree(views, images)
    (images / "scene").mkdir()
    (images / "scene" / "old.png").write_bytes((views / "view_000.png").read_bytes())
    found = list_images(images, exclude=images / "scene")
    assert len(found.names) == 12 and not found.skipped
