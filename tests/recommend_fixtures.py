"""Fixtures for the recommendation tests: a synthetic scene whose aesthetic optimum is known by construction, and a
plug-in ONNX scorer (built with the onnx helper API) whose preference is simple and known.

The scene: parallel basis cameras on a 4 x 3 grid in the plane z = 0 (mean camera = identity at the origin), a
textured backdrop at z = 6 and one bright yellow disc (the subject) at z = 3. The scorer rewards the subject blob's
centroid at a rule-of-thirds intersection: ``exp(-(dx^2 + dy^2) / sigma^2)`` with dx, dy the normalised distances to
the nearest third lines. The subject is placed so that exactly one intersection (the upper-left one) is reachable by
a camera with the mean orientation inside the grid, at ``OPTIMUM_XY`` in the mean camera frame.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from server.pipeline.geometry import look_at
from server.pipeline.scene import Bounds, Camera, Scene, View, write_scene

WIDTH, HEIGHT = 160, 120
FOCAL = 0.9 * WIDTH
SUBJECT_Z = 3.0
BACKDROP_Z = 6.0
OPTIMUM_XY = (0.15, -0.08)  # camera position (mean frame) that puts the subject at (W/3, H/3)
SUBJECT_XY = (
    OPTIMUM_XY[0] - (WIDTH / 2 - WIDTH / 3) * SUBJECT_Z / FOCAL,
    OPTIMUM_XY[1] - (HEIGHT / 2 - HEIGHT / 3) * SUBJECT_Z / FOCAL,
)
SIGMA = 0.12
MODEL_SIZE = 96
YELLOW_THRESHOLD = 0.45  # (R + G) / 2 - B, in [0, 1] units


def K() -> np.ndarray:
    return np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1.0]])


def make_world(seed: int = 0):
    from server.pipeline.synthetic import SyntheticWorld, TexturedPlane, _texture

    rng = np.random.default_rng(seed)
    x, y = np.eye(3)[0], np.eye(3)[1]
    palette = [(30, 60, 120), (60, 110, 160), (40, 90, 60), (110, 120, 140), (160, 170, 190)]
    backdrop = TexturedPlane(
        "backdrop",
        np.array([0.0, 0.0, BACKDROP_Z]),
        x,
        y,
        6.0,
        4.5,
        _texture(rng, (12.0, 9.0), palette, blobs=600, px_per_m=40),
    )
    r = 0.22
    size = 128
    yy, xx = (np.mgrid[:size, :size] - size / 2 + 0.5) / (size / 2)
    tex = np.zeros((size, size, 3), np.uint8)
    tex[:] = (245, 215, 40)
    ring = (np.hypot(xx, yy) * 6).astype(int) % 2 == 0  # a little texture for the plane sweep
    tex[ring] = (255, 190, 20)
    subject = TexturedPlane("subject", np.array([SUBJECT_XY[0], SUBJECT_XY[1], SUBJECT_Z]), x, y, r, r, tex, "disc")
    return SyntheticWorld([backdrop, subject], np.array([SUBJECT_XY[0], SUBJECT_XY[1], SUBJECT_Z]), seed)


def basis_poses(
    cols: int = 4, rows: int = 3, side: float = 0.8, height: float = 0.6, offset=(0.0, 0.0)
) -> list[np.ndarray]:
    poses = []
    for r in range(rows):
        for c in range(cols):
            centre = np.array(
                [(c / (cols - 1) - 0.5) * side + offset[0], (r / (rows - 1) - 0.5) * height + offset[1], 0.0]
            )
            poses.append(look_at(centre, centre + np.array([0.0, 0.0, 1.0])))
    return poses


OPTIMUM_CAPTURED = (OPTIMUM_XY[0] - 0.8 / 6, OPTIMUM_XY[1])  # a grid offset that puts basis view 6 at the optimum
SUBJECT = {"center": [SUBJECT_XY[0], SUBJECT_XY[1], SUBJECT_Z], "radius": 0.22}  # the disc, as a tap would name it


def make_scene(folder: Path, seed: int = 0, offset=(0.0, 0.0), subject: dict | None = None) -> Scene:
    """Render the basis views into ``folder/images`` and write ``folder/scene.json`` (exact poses and bounds);
    ``offset`` moves the capture grid, ``subject`` names the scene's subject in scene.json."""
    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    world = make_world(seed)
    views = []
    for i, pose in enumerate(basis_poses(offset=offset)):
        rgb, depth = world.render(K(), pose, WIDTH, HEIGHT)
        name = f"images/view_{i:02d}.png"
        cv2.imwrite(str(folder / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        views.append(View(name, Camera(K(), WIDTH, HEIGHT), pose, Bounds(SUBJECT_Z * 0.9, BACKDROP_Z * 1.05)))
    scene = Scene(
        views,
        units="metric",
        source="synthetic",
        bounds=Bounds(SUBJECT_Z * 0.9, BACKDROP_Z * 1.05),
        root=folder,
        extra={} if subject is None else {"subject": subject},
    )
    write_scene(scene, folder)
    return scene


def third_score(rgb: np.ndarray) -> float:
    """What the ONNX model computes, in numpy (for checking the model)."""
    img = cv2.resize(rgb, (MODEL_SIZE, MODEL_SIZE), interpolation=cv2.INTER_AREA).astype(np.float64) / 255.0
    w = np.maximum((img[..., 0] + img[..., 1]) / 2 - img[..., 2] - YELLOW_THRESHOLD, 0)
    xs = (np.arange(MODEL_SIZE) + 0.5) / MODEL_SIZE
    mass = w.sum() + 1e-6
    cx, cy = (w.sum(0) * xs).sum() / mass, (w.sum(1) * xs).sum() / mass
    dx2 = min((cx - 1 / 3) ** 2, (cx - 2 / 3) ** 2)
    dy2 = min((cy - 1 / 3) ** 2, (cy - 2 / 3) ** 2)
    return float(np.exp(-(dx2 + dy2) / SIGMA**2))


def build_thirds_model(path: Path, metadata: dict | None = None) -> Path:
    """An ONNX model (onnx.helper) that scores a bright yellow blob's centroid at a third-line intersection, carrying
    the Vantage plug-in contract metadata (docs/aesthetics.md): input (N, 3, 96, 96) RGB in [0, 1], output a score in
    [0, 1]."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    n = MODEL_SIZE
    xs = ((np.arange(n) + 0.5) / n).astype(np.float32)
    inits = [
        numpy_helper.from_array(np.array([0.5, 0.5, -1.0], np.float32).reshape(1, 3, 1, 1), "mix"),
        numpy_helper.from_array(np.array([YELLOW_THRESHOLD], np.float32), "thr"),
        numpy_helper.from_array(xs.reshape(1, 1, 1, n), "gx"),
        numpy_helper.from_array(xs.reshape(1, 1, n, 1), "gy"),
        numpy_helper.from_array(np.array([1e-6], np.float32), "eps"),
        numpy_helper.from_array(np.array([1 / 3], np.float32), "t1"),
        numpy_helper.from_array(np.array([2 / 3], np.float32), "t2"),
        numpy_helper.from_array(np.array([-1.0 / SIGMA**2], np.float32), "neg_inv_s2"),
        numpy_helper.from_array(np.array([1], np.int64), "axis_c"),
        numpy_helper.from_array(np.array([2, 3], np.int64), "axes_hw"),
        numpy_helper.from_array(np.array([-1, 1], np.int64), "shape_out"),
    ]
    nodes = [  # yellow = (R + G) / 2 - B per pixel: (N, 1, H, W); w = relu(yellow - thr)
        helper.make_node("Mul", ["image", "mix"], ["mixed"]),
        helper.make_node("ReduceSum", ["mixed", "axis_c"], ["yellow"], keepdims=1),
        helper.make_node("Sub", ["yellow", "thr"], ["shifted"]),
        helper.make_node("Relu", ["shifted"], ["w"]),
        helper.make_node("ReduceSum", ["w", "axes_hw"], ["mass0"], keepdims=1),
        helper.make_node("Add", ["mass0", "eps"], ["mass"]),
        helper.make_node("Mul", ["w", "gx"], ["wx"]),
        helper.make_node("Mul", ["w", "gy"], ["wy"]),
        helper.make_node("ReduceSum", ["wx", "axes_hw"], ["sx"], keepdims=1),
        helper.make_node("ReduceSum", ["wy", "axes_hw"], ["sy"], keepdims=1),
        helper.make_node("Div", ["sx", "mass"], ["cx"]),
        helper.make_node("Div", ["sy", "mass"], ["cy"]),
    ]
    for c in ("cx", "cy"):
        for t in ("t1", "t2"):
            nodes += [
                helper.make_node("Sub", [c, t], [f"{c}_{t}"]),
                helper.make_node("Mul", [f"{c}_{t}", f"{c}_{t}"], [f"{c}_{t}_2"]),
            ]
        nodes.append(helper.make_node("Min", [f"{c}_t1_2", f"{c}_t2_2"], [f"{c}_d2"]))
    nodes += [
        helper.make_node("Add", ["cx_d2", "cy_d2"], ["d2"]),
        helper.make_node("Mul", ["d2", "neg_inv_s2"], ["logit"]),
        helper.make_node("Exp", ["logit"], ["score4"]),
        helper.make_node("Reshape", ["score4", "shape_out"], ["score"]),
    ]
    graph = helper.make_graph(
        nodes,
        "thirds",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, n, n])],
        [helper.make_tensor_value_info("score", TensorProto.FLOAT, ["N", 1])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="vantage tests")
    meta = {
        "vantage.contract": "1",
        "vantage.name": "test-thirds",
        "vantage.version": "1",
        "vantage.input_size": f"{n},{n}",
        "vantage.layout": "NCHW",
        "vantage.color_order": "RGB",
        "vantage.scale": str(1 / 255),
        "vantage.mean": "0,0,0",
        "vantage.std": "1,1,1",
        "vantage.resize": "squash",
        "vantage.output_kind": "score",
        "vantage.score_range": "0,1",
        "vantage.score_index": "0",
    }
    meta.update(metadata or {})
    for k, v in meta.items():
        model.metadata_props.add(key=k, value=str(v))
    onnx.checker.check_model(model)
    path = Path(path)
    onnx.save(model, str(path))
    return path
