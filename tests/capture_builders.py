"""Small synthetic captures in the on-disk formats of other tools (LLFF, COLMAP, transforms.json), for the importer tests."""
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


def write_llff_capture(folder: Path, n: int = 6, full=(160, 120), factors=(1, 4), focal: float = 150.0,
                       seed: int = 0) -> tuple[np.ndarray, list[np.ndarray]]:
    """``folder/poses_bounds.npy`` and ``images`` / ``images_F`` folders; returns the array and the true poses."""
    cams = grid_cam_from_worlds(n, seed)
    W, H = full
    rng = np.random.default_rng(seed + 1)
    rows = []
    for m in cams:
        world_from_cam = invert_rigid(m)
        llff = np.concatenate([world_from_cam[:, 1:2], world_from_cam[:, 0:1], -world_from_cam[:, 2:3],
                               world_from_cam[:, 3:4], np.array([[H], [W], [focal]])], axis=1)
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
