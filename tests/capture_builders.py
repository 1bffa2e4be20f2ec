"""Small synthetic captures in the on-disk formats of other tools (LLFF, COLMAP, transforms.json), for the importer
tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from server.pipeline.geometry import invert_rigid, look_at, rotation_about_axis


def grid_cam_from_worlds(n: int = 6, seed: int = 0) -> list[np.ndarray]:
    """Forward-facing cameras on a small grid, looking roughly at a subject 4 units in front, slightly jittered."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        center = np.array([(i % 3 - 1) * 0.3, (i // 3 - 0.5) * 0.25, 0.0]) + rng.normal(0, 0.02, 3)
        m = look_at(center, np.array([0.0, 0.0, 4.0]) + rng.normal(0, 0.1, 3))
        R = rotation_about_axis(rng.normal(size=3), rng.normal(0, 0.02)) @ m[:, :3]
        out.append(np.concatenate([R, (-R @ center)[:, None]], axis=1))
    return out


def write_png(path: Path, width: int, height: int, seed: int = 0) -> Path:
    import cv2

    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), rng.integers(0, 255, (height, width, 3), dtype=np.uint8))
    return path


def write_llff_capture(
    folder: Path, n: int = 6, full=(160, 120), factors=(1, 4), focal: float = 150.0, seed: int = 0
) -> tuple[np.ndarray, list[np.ndarray]]:
    """``folder/poses_bounds.npy`` and ``images`` / ``images_F`` folders; returns the array and the true poses."""
    cams = grid_cam_from_worlds(n, seed)
    W, H = full
    rng = np.random.default_rng(seed + 1)
    rows = []
    for m in cams:
        world_from_cam = invert_rigid(m)
        llff = np.concatenate(
            [
                world_from_cam[:, 1:2],
                world_from_cam[:, 0:1],
                -world_from_cam[:, 2:3],
                world_from_cam[:, 3:4],
                np.array([[H], [W], [focal]]),
            ],
            axis=1,
        )
        near = 2.0 + rng.uniform(0, 0.5)
        rows.append(np.concatenate([llff.ravel(), [near, near * 3 + rng.uniform(0, 1)]]))
    data = np.stack(rows)
    folder.mkdir(parents=True, exist_ok=True)
    np.save(folder / "poses_bounds.npy", data)
    for f in factors:
        sub = folder / ("images" if f == 1 else f"images_{f}")
        for i in range(n):
            write_png(sub / f"img{i:03d}.png", W // f, H // f, seed=i)
    return data, cams


def subject_points(n: int = 200, seed: int = 0) -> np.ndarray:
    """Points around the subject (z about 3 to 6 in front of the grid cameras)."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.8, 0.8, n), rng.uniform(3, 6, n)])


COLMAP_CAMERAS = [
    ("PINHOLE", [60.0, 62.0, 32.0, 24.0]),
    ("SIMPLE_RADIAL", [61.0, 31.5, 24.5, 0.01]),
    ("OPENCV", [59.0, 60.5, 32.2, 23.9, 0.02, -0.003, 0.001, -0.0005]),
]


def make_reconstruction(n_images: int = 6, size=(64, 48), seed: int = 0):
    """A real ``pycolmap.Reconstruction``: three camera models, posed images, points with tracks (observed where they
    project inside an image). Returns (reconstruction, cam_from_worlds, points)."""
    import pycolmap

    from server.pipeline.geometry import project

    w, h = size
    rec = pycolmap.Reconstruction()
    for cid, (model, params) in enumerate(COLMAP_CAMERAS, start=1):
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=w, height=h, params=params, camera_id=cid))
    cams = grid_cam_from_worlds(n_images, seed)
    points = subject_points(150, seed)
    tracks = [[] for _ in points]
    for i, m in enumerate(cams):
        cam = rec.cameras[i % 3 + 1]
        K = np.asarray(cam.calibration_matrix())
        uv, z = project(K, m, points)
        inside = (z > 0) & (uv[:, 0] > 0) & (uv[:, 0] < w) & (uv[:, 1] > 0) & (uv[:, 1] < h)
        idx = np.flatnonzero(inside)
        image = pycolmap.Image(name=f"img{i:03d}.png", keypoints=uv[idx], camera_id=cam.camera_id, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(m))
        for k, j in enumerate(idx):
            tracks[j].append((i + 1, k))
    for j, elements in enumerate(tracks):
        if len(elements) >= 2:
            track = pycolmap.Track()
            for image_id, k in elements:
                track.add_element(image_id, k)
            rec.add_point3D(points[j], track, np.array([200, 100, 50], dtype=np.uint8))
    return rec, cams, points


def write_colmap_project(folder: Path, binary: bool = True, n_images: int = 6, size=(64, 48), image_factor: int = 1):
    """``folder/images/*.png`` and ``folder/sparse/0`` (binary or text); returns (model dir, reconstruction, poses)."""
    rec, cams, _ = make_reconstruction(n_images, size)
    model = folder / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    (rec.write_binary if binary else rec.write_text)(str(model))
    for image in rec.images.values():
        write_png(folder / "images" / image.name, size[0] // image_factor, size[1] // image_factor, seed=image.image_id)
    return model, rec, cams


def write_transforms_capture(folder: Path, n: int = 4, size=(40, 30), seed: int = 0, **top) -> tuple[dict, list]:
    """``folder/transforms.json`` (nerfstudio style, OpenGL camera-to-world) and ``folder/images``; returns (doc,
    poses)."""
    import json

    cams = grid_cam_from_worlds(n, seed)
    frames = []
    for i, m in enumerate(cams):
        world_from_cam_gl = invert_rigid(np.vstack([m, [0, 0, 0, 1]])) @ np.diag([1.0, -1.0, -1.0, 1.0])
        frames.append({"file_path": f"images/frame_{i:05d}.png", "transform_matrix": world_from_cam_gl.tolist()})
        write_png(folder / "images" / f"frame_{i:05d}.png", *size, seed=i)
    doc = {"fl_x": 35.0, "fl_y": 36.0, "cx": 20.5, "cy": 14.5, "w": size[0], "h": size[1], **top, "frames": frames}
    (folder / "transforms.json").write_text(json.dumps(doc))
    return doc, cams
