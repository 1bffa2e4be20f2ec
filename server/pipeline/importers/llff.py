"""LLFF ``poses_bounds.npy`` importer.

The file holds one row of 17 numbers per image (images sorted by file name): a 3x5 matrix ``[R | t | hwf]`` flattened
row-major, where ``[R | t]`` is camera-to-world with camera axes [down, right, back] and ``hwf`` = (height, width,
focal) at the full resolution of the capture, then the view's near and far depth. The world frame is COLMAP's (LLFF
writes the file from a COLMAP model), so the capture's ``sparse/0/points3D.bin`` lies in the same frame.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from server.errors import SceneError
from server.pipeline.geometry import invert_rigid
from server.pipeline.importers.common import list_images, resolve_folder, scale_factor
from server.pipeline.scene import Bounds, Camera, Scene, View, checked_rotation, image_size

POSES_BOUNDS = "poses_bounds.npy"

# LLFF camera axes [down, right, back] -> OpenCV [right, down, forward]: columns (1, 0, -2).
CV_FROM_LLFF_AXES = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def world_from_cam_cv(world_from_cam_llff: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world (3x4) of an LLFF camera-to-world (3x4, axes [down, right, back]); stacks allowed.
    The rotation's columns are the camera axes in the world: new columns are [col1, col0, -col2]."""
    m = np.asarray(world_from_cam_llff, dtype=np.float64)
    out = m.copy()
    out[..., :3, :3] = m[..., :3, :3] @ CV_FROM_LLFF_AXES
    return out


def world_from_cam_llff(world_from_cam_cv_: np.ndarray) -> np.ndarray:
    """Inverse of :func:`world_from_cam_cv` (the axis permutation is its own inverse)."""
    return world_from_cam_cv(world_from_cam_cv_)


def load_poses_bounds(path: Path) -> np.ndarray:
    """The (N, 17) array of a ``poses_bounds.npy`` with clear errors for a missing or malformed file."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path} does not exist; an LLFF capture needs poses_bounds.npy beside its images*/ folders")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:  # numpy raises ValueError / OSError / EOFError for bad files
        raise SceneError(f"{path} is not a readable .npy file ({type(exc).__name__}: {exc})") from None
    if data.ndim == 1 and data.size == 17:
        data = data[None]
    if data.ndim != 2 or data.shape[1] != 17 or data.shape[0] == 0:
        raise SceneError(
            f"{path} must hold an N x 17 array (3x5 pose+hwf and near, far per image), got shape {list(data.shape)}"
        )
    try:
        data = data.astype(np.float64)
    except (TypeError, ValueError):
        raise SceneError(f"{path} does not hold numbers") from None
    bad = np.argwhere(~np.isfinite(data))
    if len(bad):
        raise SceneError(f"{path}: row {bad[0][0]} (image {bad[0][0]}) holds a non-finite number in column {bad[0][1]}")
    return data


def default_images_folder(capture_dir: Path) -> Path:
    """``images`` if present, else the highest-resolution ``images_N`` folder."""
    if (capture_dir / "images").is_dir():
        return capture_dir / "images"
    candidates = []
    for p in capture_dir.glob("images_*"):
        suffix = p.name[len("images_") :]
        if p.is_dir() and suffix.isdigit():
            candidates.append((int(suffix), p))
    if not candidates:
        raise SceneError(f"{capture_dir} has no images/ or images_N/ folder; give the image folder with --images")
    return min(candidates)[1]


def read_llff(capture_dir: str | os.PathLike, images: str | os.PathLike | None = None) -> Scene:
    """Scene of an LLFF capture: ``capture_dir/poses_bounds.npy`` (or the file itself) and an image folder
    (``images`` by default; ``images="images_8"`` picks the 1/8 one). Intrinsics are scaled from the stored
    full-resolution ``h, w, f`` to the chosen folder's image size; the principal point is the image centre (LLFF's
    assumption). Names are relative to the capture dir ("images_8/image000.png"); per-view bounds come from the file,
    the scene's bounds are the smallest near and the largest far. Sparse points in ``sparse/0/points3D.bin``, when
    present, are attached as ``points_world`` (same world frame)."""
    path = Path(capture_dir)
    if path.is_file() or path.suffix == ".npy":
        file, capture = path, path.parent
    else:
        file, capture = path / POSES_BOUNDS, path
    if not capture.is_dir():
        raise SceneError(f"capture folder {capture} does not exist")
    data = load_poses_bounds(file)
    folder = resolve_folder(capture, images) if images is not None else default_images_folder(capture)
    files = list_images(folder)
    if not files:
        raise SceneError(f"image folder {folder} holds no images (.png/.jpg); choose another with --images")
    if len(files) != len(data):
        raise SceneError(
            f"{file} has {len(data)} poses but {folder} holds {len(files)} images; "
            f"the counts must match (one row per image, sorted by name)"
        )

    mats = data[:, :15].reshape(-1, 3, 5)
    hwf = mats[:, :, 4]
    near_far = data[:, 15:17]
    views = []
    for i, image in enumerate(files):
        name = _name(image, capture)
        H, W, f = hwf[i]
        if not (H > 0 and W > 0 and f > 0):
            raise SceneError(f"{file}: image {name!r}: hwf must be positive, got h={H:g}, w={W:g}, f={f:g}")
        world_from_cam = world_from_cam_cv(mats[i, :, :4])
        world_from_cam[:, :3] = checked_rotation(world_from_cam[:, :3], f"{file}: image {name!r}: rotation")
        cam_from_world = invert_rigid(world_from_cam)
        w, h = image_size(image)
        sx, sy = scale_factor((W, H), (w, h), f"image {name!r}")
        K = np.array([[f * sx, 0.0, w / 2.0], [0.0, f * sy, h / 2.0], [0.0, 0.0, 1.0]])
        near, far = near_far[i]
        if not 0 < near < far:
            raise SceneError(
                f"{file}: image {name!r}: bounds must satisfy 0 < near < far, got near={near:g}, far={far:g}"
            )
        views.append(View(name, Camera(K, int(w), int(h)), cam_from_world, Bounds(float(near), float(far))))

    scene = Scene(
        views,
        units="up-to-scale",
        source="llff",
        bounds=Bounds(float(near_far[:, 0].min()), float(near_far[:, 1].max())),
        root=capture,
    )
    full = {(int(round(h)), int(round(w))) for h, w, _ in hwf}
    if len(full) == 1:
        ((H, W),) = full
        scene.extra["llff"] = {"full_width": W, "full_height": H}
    points = capture / "sparse" / "0" / "points3D.bin"
    if points.is_file():
        from server.pipeline.importers.colmap import read_points3D_binary

        try:
            scene.points_world = read_points3D_binary(points)
        except SceneError:
            scene.points_world = None  # the poses and bounds stand on their own
    return scene


def _name(image: Path, capture: Path) -> str:
    try:
        return image.resolve().relative_to(capture.resolve()).as_posix()
    except ValueError:
        return str(image.resolve())
