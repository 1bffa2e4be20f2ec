"""The scene model (cameras, poses, bounds) and the ``scene.json`` format (``vantage.scene/1``).

Every importer produces a :class:`Scene`; every later step (poses, MPIs, rendering, recommendation) reads one.
Poses are ``cam_from_world`` in the OpenCV / COLMAP frame; see DESIGN.md.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from server.errors import SceneError
from server.pipeline.geometry import camera_center, orthonormalize, scale_intrinsics

SCENE_FORMAT = "vantage.scene/1"
SCENE_FILE = "scene.json"
UNITS = ("metric", "up-to-scale")
SOURCES = ("colmap", "ar", "llff", "transforms", "synthetic", "images")
ROTATION_INPUT_TOL = 1e-3  # input rotations may be off by this much; they are re-orthonormalised
ROTATION_TOL = 1e-6  # what the model holds after re-orthonormalising


@dataclass
class Bounds:
    """Depth range (along the camera's z) that holds the scene content."""

    near: float
    far: float

    def to_json(self) -> dict:
        return {"near": float(self.near), "far": float(self.far)}


@dataclass
class Camera:
    """A pinhole camera: K in pixels (origin at the top-left pixel's corner), image size, optional distortion."""

    K: np.ndarray
    width: int
    height: int
    distortion: dict | None = None  # {"model": "OPENCV", "params": [...]}, kept as given

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera for an image resized to ``width x height``."""
        K = scale_intrinsics(self.K, width / self.width, height / self.height)
        return Camera(K, int(width), int(height), self.distortion)


@dataclass
class View:
    """One photo of the scene and where it was taken from."""

    name: str  # image path relative to the scene folder (or absolute)
    camera: Camera
    cam_from_world: np.ndarray  # 3x4
    bounds: Bounds | None = None
    ar_world_from_cam: list[float] | None = None  # 16 numbers, column-major, as the phone sent them
    extra: dict = field(default_factory=dict)  # other per-image fields, preserved on write

    @property
    def center(self) -> np.ndarray:
        return camera_center(self.cam_from_world)


@dataclass
class Scene:
    """A set of posed views plus what is known about the scene's depth and scale."""

    views: list[View]
    units: str = "up-to-scale"
    source: str = "synthetic"
    bounds: Bounds | None = None
    root: Path = field(default_factory=Path.cwd)  # folder the image names are relative to
    unregistered: list[str] = field(default_factory=list)  # images that got no pose
    points_world: np.ndarray | None = None  # sparse 3D points (N, 3), when known; not part of scene.json
    extra: dict = field(default_factory=dict)  # other top-level fields, preserved on write

    def image_path(self, index: int) -> Path:
        path = Path(self.views[index].name)
        return path if path.is_absolute() else self.root / path

    def load_image(self, index: int) -> np.ndarray:
        """RGB uint8 image of view ``index``."""
        return load_rgb(self.image_path(index))

    def load_pinhole_image(self, index: int) -> np.ndarray:
        """RGB uint8 image of view ``index`` with its lens distortion undone (same K and size): what every step
        that models the camera as a pinhole (MPIs, rendering, held-out comparisons) must read."""
        from server.pipeline.lens import undistort

        camera = self.views[index].camera
        return undistort(self.load_image(index), camera.K, camera.distortion)

    def load_images(self) -> list[np.ndarray]:
        return [self.load_image(i) for i in range(len(self.views))]

    @property
    def centers(self) -> np.ndarray:
        return np.stack([v.center for v in self.views]) if self.views else np.zeros((0, 3))

    def view_bounds(self, index: int) -> Bounds:
        bounds = self.views[index].bounds or self.bounds
        if bounds is None:
            raise SceneError("the scene has no depth bounds; run `vantage poses` or give bounds in scene.json")
        return bounds


def load_rgb(path: Path) -> np.ndarray:
    """Read an image file as RGB uint8, with a clear error if it cannot be decoded."""
    import cv2

    data = np.fromfile(str(path), dtype=np.uint8) if Path(path).is_file() else None
    if data is None:
        raise SceneError(f"image {path} does not exist")
    image = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if image is None:
        raise SceneError(f"image {path} cannot be decoded (not an image, or a corrupt file)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file without decoding more than needed."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return im.size
    except FileNotFoundError:
        raise SceneError(f"image {path} does not exist") from None
    except Exception as exc:  # PIL raises many types for corrupt files
        raise SceneError(f"image {path} cannot be read: {exc}") from None


# ---------------------------------------------------------------- validation helpers


def _matrix(value, shape: tuple[int, int], where: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneError(f"{where} must be a {shape[0]}x{shape[1]} matrix of numbers") from None
    if m.shape != shape:
        raise SceneError(f"{where} must be {shape[0]}x{shape[1]}, got shape {list(m.shape)}")
    if not np.all(np.isfinite(m)):
        raise SceneError(f"{where} contains a non-finite number")
    return m


def checked_rotation(R: np.ndarray, where: str) -> np.ndarray:
    """Re-orthonormalised rotation, or an error if ``R`` is not a rotation to ``ROTATION_INPUT_TOL``."""
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > ROTATION_INPUT_TOL or np.linalg.det(R) < 0:
        raise SceneError(f"{where} rotation is not orthonormal (|R R^T - I| = {err:.2g}, det = {np.linalg.det(R):.3g})")
    R = orthonormalize(R)
    assert np.abs(R @ R.T - np.eye(3)).max() < ROTATION_TOL
    return R


def checked_pose(value, where: str) -> np.ndarray:
    """A validated 3x4 ``cam_from_world`` (a 4x4 is accepted and cut)."""
    m = np.asarray(value, dtype=object)
    rows = 4 if getattr(m, "shape", (0,))[:1] == (4,) else 3
    m = _matrix(value, (rows, 4), where)[:3]
    m[:, :3] = checked_rotation(m[:, :3], where)
    return m


def checked_K(value, where: str) -> np.ndarray:
    K = _matrix(value, (3, 3), where)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1 or K[1, 0] or K[2, 0] or K[2, 1]:
        raise SceneError(f"{where} must be [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
    return K


def checked_bounds(value, where: str) -> Bounds:
    try:
        near, far = float(value["near"]), float(value["far"])
    except (TypeError, KeyError, ValueError):
        raise SceneError(f'{where} must be {{"near": number, "far": number}}') from None
    if not (math.isfinite(near) and math.isfinite(far)) or not 0 < near < far:
        raise SceneError(f"{where} must satisfy 0 < near < far, got near={near}, far={far}")
    return Bounds(near, far)


def checked_distortion(value, where: str) -> dict:
    """``{"model": name, "params": [finite numbers]}`` (COLMAP camera model names and parameter order)."""
    if (
        not isinstance(value, dict)
        or not isinstance(value.get("model"), str)
        or not isinstance(value.get("params"), list)
    ):
        raise SceneError(f'{where} must be {{"model": "OPENCV", "params": [k1, k2, p1, p2]}}')
    params = value["params"]
    if not all(isinstance(p, (int, float)) and not isinstance(p, bool) and math.isfinite(p) for p in params):
        raise SceneError(f"{where}: params must be finite numbers")
    from server.errors import VantageError
    from server.pipeline.lens import coefficients

    try:
        coefficients(value)  # a model the lens module cannot undo is refused here, not halfway through a job
    except VantageError as exc:
        raise SceneError(f"{where}: {exc}") from None
    return value


def checked_subject(value, where: str) -> dict:
    """The optional named subject: ``{"center": [x, y, z], "radius": r}`` (world frame, scene units, r > 0), or
    ``{"marks": [cam_from_world, ...]}``: poses (3x4 or 4x4, OpenCV) of a camera whose optical axis was pointed at
    the subject (the phone's "Mark subject"), one or more."""
    if isinstance(value, dict) and "marks" in value and "center" not in value:
        marks = value["marks"]
        try:
            arr = np.asarray(marks, dtype=np.float64)
        except (TypeError, ValueError):
            arr = np.zeros(0)
        if arr.ndim != 3 or len(arr) < 1 or arr.shape[1:] not in ((3, 4), (4, 4)) or not np.all(np.isfinite(arr)):
            raise SceneError(
                f'{where}: "marks" must be a list of one or more cam_from_world poses (3x4 or 4x4 finite numbers), '
                f"got {marks!r}"
            )
        R = arr[:, :3, :3]
        if np.abs(R @ np.transpose(R, (0, 2, 1)) - np.eye(3)).max() > 1e-3:
            raise SceneError(f'{where}: "marks" must be rigid poses (their 3x3 part a rotation)')
        return {**value, "marks": arr[:, :3].tolist()}
    try:
        center = np.asarray(value["center"], dtype=np.float64)
        radius = float(value["radius"])
    except (KeyError, TypeError, ValueError):
        center, radius = np.zeros(0), float("nan")
    if center.shape != (3,) or not np.all(np.isfinite(center)) or not np.isfinite(radius) or radius <= 0:
        raise SceneError(
            f'{where} must be {{"center": [x, y, z], "radius": r}} with finite numbers and r > 0, or '
            f'{{"marks": [cam_from_world, ...]}}, got {value!r}'
        )
    return {**value, "center": center.tolist(), "radius": radius}


def _positive_int(value, where: str) -> int:
    if isinstance(value, float) and not math.isfinite(value):
        raise SceneError(f"{where} is a non-finite number ({value!r}); it must be a positive whole number")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value) or value <= 0:
        raise SceneError(f"{where} must be a positive whole number, got {value!r}")
    return int(value)


# ---------------------------------------------------------------- scene.json


def scene_file(path: str | os.PathLike) -> Path:
    """``scene.json`` inside a folder, or the file itself."""
    path = Path(path)
    return path / SCENE_FILE if path.is_dir() else path


def read_json_file(file: Path):
    """The parsed JSON of a file, or a SceneError that says what is wrong with it."""
    try:
        return json.loads(Path(file).read_text())
    except json.JSONDecodeError as exc:
        raise SceneError(f"{file} is not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except UnicodeDecodeError:
        raise SceneError(f"{file} is not a text file") from None


def read_scene(path: str | os.PathLike, check_images: bool = True) -> Scene:
    """Read and validate a ``scene.json`` (or the folder holding one)."""
    file = scene_file(path)
    if not file.exists():
        raise SceneError(f"{file} does not exist; create it with `vantage import` or `vantage poses`")
    doc = read_json_file(file)
    scene = scene_from_json(doc, root=file.parent, check_images=check_images, where=str(file))
    points = file.parent / "points3D.npy"
    if points.exists():
        scene.points_world = np.load(points)
    return scene


def scene_from_json(doc, root: Path, check_images: bool = True, where: str = "scene.json") -> Scene:
    if not isinstance(doc, dict):
        raise SceneError(f"{where}: the top level must be a JSON object")
    fmt = doc.get("format")
    if fmt != SCENE_FORMAT:
        raise SceneError(f"{where}: format must be {SCENE_FORMAT!r}, got {fmt!r}")
    units = doc.get("units", "up-to-scale")
    if units not in UNITS:
        raise SceneError(f"{where}: units must be one of {UNITS}, got {units!r}")
    source = doc.get("source", "synthetic")
    bounds = checked_bounds(doc["bounds"], f"{where}: bounds") if doc.get("bounds") is not None else None
    images = doc.get("images")
    if not isinstance(images, list) or not images:
        raise SceneError(f"{where}: 'images' must be a non-empty list")
    views = []
    for i, item in enumerate(images):
        if not isinstance(item, dict) or not isinstance(item.get("name"), str):
            raise SceneError(f"{where}: images[{i}] must be an object with a 'name'")
        name = item["name"]
        at = f"{where}: image {name!r}"
        for key in ("width", "height", "K", "cam_from_world"):
            if key not in item:
                raise SceneError(f"{at}: field '{key}' is missing")
        width, height = _positive_int(item["width"], f"{at}: width"), _positive_int(item["height"], f"{at}: height")
        K = checked_K(item["K"], f"{at}: K")
        pose = checked_pose(item["cam_from_world"], f"{at}: cam_from_world")
        view_bounds = checked_bounds(item["bounds"], f"{at}: bounds") if item.get("bounds") is not None else None
        ar = item.get("ar_world_from_cam")
        if ar is not None:
            try:
                arr = np.asarray(ar, dtype=np.float64).ravel() if isinstance(ar, list) else np.zeros(0)
            except (TypeError, ValueError):
                arr = np.zeros(0)
            if arr.size != 16 or not np.all(np.isfinite(arr)):
                raise SceneError(f"{at}: ar_world_from_cam must be 16 finite numbers (column-major)")
        if item.get("distortion") is not None:
            checked_distortion(item["distortion"], f"{at}: distortion")
        known = {"name", "width", "height", "K", "cam_from_world", "bounds", "distortion", "ar_world_from_cam"}
        views.append(
            View(
                name,
                Camera(K, width, height, item.get("distortion")),
                pose,
                view_bounds,
                ar,
                {k: v for k, v in item.items() if k not in known},
            )
        )
    extra = {k: v for k, v in doc.items() if k not in {"format", "units", "source", "bounds", "images", "unregistered"}}
    if extra.get("subject") is not None:
        extra["subject"] = checked_subject(extra["subject"], f"{where}: subject")
    scene = Scene(views, units, source, bounds, Path(root), list(doc.get("unregistered", [])), None, extra)
    if check_images:
        check_scene_images(scene, where)
    return scene


def check_scene_images(scene: Scene, where: str = "scene") -> None:
    """Every image exists and has the size its view says."""
    for i, view in enumerate(scene.views):
        path = scene.image_path(i)
        if not path.is_file():
            raise SceneError(f"{where}: image {view.name!r}: name: file {path} does not exist")
        w, h = image_size(path)
        if (w, h) != (view.camera.width, view.camera.height):
            raise SceneError(
                f"{where}: image {view.name!r}: width/height say {view.camera.width}x{view.camera.height}"
                f" but the file is {w}x{h}"
            )


def scene_to_json(scene: Scene, folder: Path | None = None) -> dict:
    """The ``scene.json`` document; image names are made relative to ``folder`` where possible."""
    folder = Path(folder) if folder is not None else scene.root
    images = []
    for i, view in enumerate(scene.views):
        item = {
            "name": _relative_name(scene.image_path(i), folder),
            "width": view.camera.width,
            "height": view.camera.height,
            "K": np.asarray(view.camera.K).tolist(),
            "cam_from_world": np.asarray(view.cam_from_world)[:3].tolist(),
        }
        if view.bounds is not None:
            item["bounds"] = view.bounds.to_json()
        if view.camera.distortion is not None:
            item["distortion"] = view.camera.distortion
        if view.ar_world_from_cam is not None:
            item["ar_world_from_cam"] = [float(x) for x in view.ar_world_from_cam]
        item.update(view.extra)
        images.append(item)
    doc: dict[str, Any] = {"format": SCENE_FORMAT, "units": scene.units, "source": scene.source}
    if scene.bounds is not None:
        doc["bounds"] = scene.bounds.to_json()
    doc["images"] = images
    if scene.unregistered:
        doc["unregistered"] = list(scene.unregistered)
    doc.update(scene.extra)
    return doc


def _relative_name(path: Path, folder: Path) -> str:
    try:
        return Path(os.path.relpath(Path(path).resolve(), Path(folder).resolve())).as_posix()
    except ValueError:  # another drive
        return str(Path(path).resolve())


def write_scene(scene: Scene, folder: str | os.PathLike) -> Path:
    """Write ``folder/scene.json`` atomically (and ``points3D.npy`` when points are known); returns the file."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    doc = scene_to_json(scene, folder)
    file = folder / SCENE_FILE
    atomic_write_text(file, json.dumps(doc, indent=1))
    if scene.points_world is not None:
        with tempfile.NamedTemporaryFile(dir=folder, suffix=".npy", delete=False) as tmp:
            np.save(tmp, np.asarray(scene.points_world, dtype=np.float64))
        os.replace(tmp.name, folder / "points3D.npy")
    return file


def atomic_write_text(path: Path, text: str) -> None:
    """Write a file so that readers see the old or the new content, never half of it."""
    path = Path(path)
    with tempfile.NamedTemporaryFile("w", dir=path.parent, prefix=f".{path.name}.", delete=False) as tmp:
        tmp.write(text)
    os.replace(tmp.name, path)


def summary(scene: Scene) -> str:
    """One line: images, units, bounds."""
    bounds = f"near {scene.bounds.near:.3g}, far {scene.bounds.far:.3g}" if scene.bounds else "no bounds"
    extra = f", {len(scene.unregistered)} unregistered" if scene.unregistered else ""
    return f"{len(scene.views)} images{extra}, {scene.units}, {bounds}, source {scene.source}"


def depth_bounds_from_points(
    points_world: np.ndarray | None, cam_from_world: np.ndarray, low: float = 0.1, high: float = 99.9
) -> Bounds | None:
    """LLFF-style robust depth bounds of the points in front of a camera (percentiles of their z)."""
    if points_world is None or len(points_world) == 0:
        return None
    m = np.asarray(cam_from_world)
    z = np.asarray(points_world) @ m[2, :3] + m[2, 3]
    z = z[z > 0]
    if len(z) < 5:
        return None
    near, far = np.percentile(z, low), np.percentile(z, high)
    return Bounds(float(near), float(max(far, near * 1.01)))
