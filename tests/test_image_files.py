"""One definition of which files are photos (server/pipeline/image_files.py), shared by the importers, `vantage poses`
and `vantage recommend`: a folder of photos in nested sub-folders that `poses` accepts, `recommend` accepts too."""

import shutil

import pytest

from server.pipeline import image_files
from server.pipeline import inputs as inputs_module
from server.pipeline.importers.common import list_images as importer_list_images
from server.pipeline.poses import list_images as poses_list_images
from server.pipeline.synthetic import make_scene


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    scene = make_scene(tmp_path_factory.mktemp("truth"), seed=0, n_views=6, width=96, height=72, points=200)
    return sorted((scene.root / "images").iterdir())


class _Reached(Exception):
    """Raised by the stand-in for structure from motion: what recommend would have run it on."""

    def __init__(self, folder, photos):
        super().__init__(folder)
        self.folder, self.photos = folder, photos


@pytest.fixture
def sfm_inputs(monkeypatch):
    """load_input's structure-from-motion step replaced by one that reports its folder and photos."""

    def reached(folder, photos, *_, **__):  # (the step's other arguments: where SfM writes, its context)
        raise _Reached(folder, photos)

    monkeypatch.setattr(inputs_module, "_poses_from_photos", reached)

    def run(path, **kwargs):
        with pytest.raises(_Reached) as info:
            inputs_module.load_input(path, cache_dir=path.parent / "cache", show_progress=False, **kwargs)
        return info.value.folder, info.value.photos

    return run


def _nested(views, folder):
    """The photos in sub-folders only (two days, one of them split again), none at the top."""
    for i, src in enumerate(views):
        sub = folder / ("day1" if i < 3 else "day2/afternoon")
        sub.mkdir(parents=True, exist_ok=True)
        shutil.copy(src, sub / src.name)
    (folder / "day1" / ".hidden.png").write_bytes(views[0].read_bytes())
    (folder / "day1" / "notes.txt").write_text("not a photo")
    return folder


def test_recommend_takes_nested_photos_as_poses_does(views, tmp_path, sfm_inputs):
    folder = _nested(views, tmp_path / "capture")
    listed = poses_list_images(folder)
    assert len(listed.names) == len(views) and all("/" in n for n in listed.names)
    sfm_folder, photos = sfm_inputs(folder)
    assert sfm_folder == folder
    assert [p.relative_to(folder).as_posix() for p in photos] == listed.names


def test_recommend_still_prefers_top_level_photos_and_the_images_folder(views, tmp_path, sfm_inputs):
    top = tmp_path / "top"
    top.mkdir()
    for src in views:
        shutil.copy(src, top / src.name)
    folder, photos = sfm_inputs(top)
    assert folder == top and [p.name for p in photos] == [v.name for v in views]
    capture = tmp_path / "capture"
    shutil.copytree(top, capture / "images")
    (capture / "masks").mkdir()
    shutil.copy(views[0], capture / "masks" / "mask.png")  # beside images/: not a photo of the capture
    folder, photos = sfm_inputs(capture)
    assert folder == capture / "images" and len(photos) == len(views)


def test_one_listing_rule(views, tmp_path):
    folder = _nested(views, tmp_path / "capture")
    for src in views[:2]:
        shutil.copy(src, folder / src.name)
    (folder / "out").mkdir()
    shutil.copy(views[0], folder / "out" / "best.png")
    everything = image_files.list_images(folder)
    assert all(not p.name.startswith(".") and p.suffix == ".png" for p in everything)
    assert folder / "out" / "best.png" in everything
    assert folder / "out" / "best.png" not in image_files.list_images(folder, exclude=folder / "out")
    top = importer_list_images(folder)  # the importers read one folder, not its sub-folders
    assert top == image_files.list_images(folder, recursive=False) == [folder / v.name for v in views[:2]]
    assert image_files.list_images(tmp_path / "missing") == []
    assert image_files.is_image_name("A.JPG") and not image_files.is_image_name("a.txt")
