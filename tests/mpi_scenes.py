"""Small scenes for the MPI / render tests: a single textured fronto-parallel plane with exact views."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from server.pipeline.scene import Bounds, Camera, Scene, View, write_scene
from server.pipeline.synthetic import SyntheticWorld, TexturedPlane

W, H = 96, 72
K = np.array([[86.0, 0, W / 2], [0, 86.0, H / 2], [0, 0, 1]])
PLANE_DEPTH = 3.0
NEAR, FAR, PLANES = 2.0, 6.0, 9  # disparities 1/6 .. 1/2 in 8 steps: plane 4 is exactly at depth 3


def texture(seed: int = 0, size=(600, 450)) -> np.ndarray:
    """Multi-scale colour noise: texture at every scale, so the plane sweep has something to match."""
    rng = np.random.default_rng(seed)
    out = np.zeros((size[1], size[0], 3), np.float32)
    for o in range(5):
        cells = 4 * 2**o
        grid = rng.random((cells * 3 // 4 + 1, cells + 1, 3)).astype(np.float32)
        out += cv2.resize(grid, size, interpolation=cv2.INTER_CUBIC) * 0.6**o
    out = (out - out.min()) / np.ptp(out)
    return (out * 230 + 10).astype(np.uint8)


def plane_world(seed: int = 0) -> SyntheticWorld:
    x, y = np.eye(3)[0], np.eye(3)[1]
    plane = TexturedPlane("wall", np.array([0.0, 0.0, PLANE_DEPTH]), x, y, 6.0, 4.5, texture(seed))
    return SyntheticWorld([plane], np.array([0.0, 0.0, PLANE_DEPTH]), seed)


def translation_pose(x: float, y: float, z: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    """cam_from_world of a camera at (x, y, z), looking down +z turned by ``yaw_deg`` about the y axis."""
    a = np.radians(yaw_deg)
    R = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    c = np.array([x, y, z])
    return np.concatenate([R, (-R @ c)[:, None]], axis=1)


def plane_scene(folder: Path, seed: int = 0, spacing: float = 0.4) -> tuple[Scene, SyntheticWorld]:
    """3 x 3 grid of views of one textured plane at depth 3, written to ``folder`` (images + scene.json)."""
    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    world = plane_world(seed)
    views = []
    for i, (gy, gx) in enumerate([(r, c) for r in (-1, 0, 1) for c in (-1, 0, 1)]):
        pose = translation_pose(gx * spacing, gy * spacing)
        rgb, _ = world.render(K, pose, W, H)
        name = f"images/v{i}.png"
        cv2.imwrite(str(folder / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        views.append(View(name, Camera(K.copy(), W, H), pose, Bounds(NEAR, FAR)))
    scene = Scene(views, units="metric", source="synthetic", bounds=Bounds(NEAR, FAR), root=folder)
    write_scene(scene, folder)
    return scene, world
