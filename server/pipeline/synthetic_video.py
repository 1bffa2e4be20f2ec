"""A synthetic handheld phone video of the synthetic world, with the true pose of every frame.

The ground becomes a floor of identical tiles (the repetitive texture that fools feature matching), the camera
sweeps sideways with a hand's shake (smooth position wobble and small rotations), and a few frames get a strong
motion blur (a jerk of the hand) on top of the mild blur every frame has. Written by OpenCV (``mp4v``) or, for
phone-like files (H.264 with a rotation tag, stored landscape and displayed portrait), by PyAV when installed.
Tests and ``benchmarks/poses.py --video`` use it, so a fresh clone covers the video path.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import cv2
import numpy as np

from server.pipeline.geometry import look_at
from server.pipeline.scene import Camera, Scene, View, write_scene
from server.pipeline.synthetic import default_K, make_world

TILE_M = 0.3  # tile side on the floor


@dataclass
class HandheldVideo:
    path: Path
    K: np.ndarray
    cam_from_world: np.ndarray  # (N, 3, 4), one per frame, as displayed
    width: int  # displayed size
    height: int
    fps: float
    blurred: list[int]  # frames given the strong motion blur


def tile_texture(px_per_m: float, size_m: tuple[float, float], seed: int = 0) -> np.ndarray:
    """Identical square tiles with grout lines: every tile looks like every other."""
    rng = np.random.default_rng(seed)
    n = max(8, int(round(TILE_M * px_per_m)))
    tile = np.full((n, n, 3), (185, 175, 160), np.uint8)
    for _ in range(6):  # a fixed speckle, the same in every tile
        c = rng.integers(2, n - 2, 2)
        cv2.circle(
            tile,
            (int(c[0]), int(c[1])),
            int(rng.integers(1, max(2, n // 8))),
            tuple(int(v) for v in rng.integers(90, 150, 3)),
            -1,
        )
    tile[: max(1, n // 12)] = (90, 85, 80)
    tile[:, : max(1, n // 12)] = (90, 85, 80)
    h, w = int(size_m[1] * px_per_m), int(size_m[0] * px_per_m)
    return np.tile(tile, (h // n + 1, w // n + 1, 1))[:h, :w].copy()


def tiled_world(seed: int = 0):
    """The synthetic world with its ground replaced by a tile floor."""
    world = copy.deepcopy(make_world(seed))
    for plane in world.planes:
        if plane.name == "ground":
            h, w = plane.texture.shape[:2]
            plane.texture = tile_texture(w / (2 * plane.half_u), (2 * plane.half_u, 2 * plane.half_v), seed)
    return world


def _smooth_noise(rng, n: int, dims: int, scale: float, width: float) -> np.ndarray:
    raw = rng.normal(0, 1, (n + 40, dims))
    kernel = np.exp(-0.5 * (np.arange(-20, 21) / width) ** 2)
    smooth = np.stack([np.convolve(raw[:, d], kernel / kernel.sum(), "same") for d in range(dims)], 1)[20 : 20 + n]
    return scale * smooth / max(float(smooth.std()), 1e-9)


def _small_rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.radians([rx, ry, rz]).reshape(3, 1))[0]


def handheld_poses(world, frames: int, sweep_m: float = 1.0, seed: int = 0) -> np.ndarray:
    """cam_from_world of a sideways sweep past the subject with a hand's shake."""
    rng = np.random.default_rng(seed)
    s = np.linspace(-0.5, 0.5, frames)
    wobble = _smooth_noise(rng, frames, 3, 0.02, 4.0)  # metres
    shake = _smooth_noise(rng, frames, 3, 0.6, 2.0)  # degrees
    poses = []
    for i in range(frames):
        centre = np.array([s[i] * sweep_m, 0.05 * np.sin(np.pi * s[i]), 0.1 * s[i] ** 2]) + wobble[i]
        m = look_at(centre, world.subject_point)
        m[:3, :3] = _small_rotation(*shake[i]) @ m[:3, :3]
        m[:3, 3] = -m[:3, :3] @ centre
        poses.append(m[:3])
    return np.stack(poses)


def _motion_blur(rgb: np.ndarray, length: int, angle_deg: float) -> np.ndarray:
    if length <= 1:
        return rgb
    k: np.ndarray = np.zeros((length, length), np.float32)
    k[length // 2, :] = 1.0
    rot = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), angle_deg, 1.0)
    k = cv2.warpAffine(k, rot, (length, length))
    return cv2.filter2D(rgb, -1, (k / max(float(k.sum()), 1e-9)).astype(np.float32))


def _write_opencv(path: Path, frames_bgr: list[np.ndarray], fps: float) -> None:
    h, w = frames_bgr[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))  # type: ignore[attr-defined]
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write {path}")
    for f in frames_bgr:
        writer.write(f)
    writer.release()


def _write_pyav(path: Path, frames_bgr: list[np.ndarray], fps: float, codec: str, rotation: int) -> None:
    """H.264 / HEVC as a phone writes it: frames stored rotated, with a display-rotation tag to undo it."""
    import av

    stored = [np.ascontiguousarray(np.rot90(f, k=-rotation // 90)) for f in frames_bgr]  # what the sensor wrote
    h, w = stored[0].shape[:2]
    with av.open(str(path), "w") as container:
        stream = cast(
            "av.video.stream.VideoStream",
            container.add_stream({"h264": "libx264", "hevc": "libx265"}[codec], rate=int(round(fps))),
        )
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.options = {"crf": "18"}
        if rotation:
            stream.set_display_rotation(rotation)  # counter-clockwise degrees, as FFmpeg's display matrix says
        for f in stored:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="bgr24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def make_tile_wall_video(
    path, frames: int = 40, width: int = 320, height: int = 240, fps: float = 15.0, seed: int = 0
) -> HandheldVideo:
    """A capture made to fail: the same handheld sweep in front of a wall of identical tiles and nothing else, so
    every match is ambiguous by a tile. Vantage must refuse it, never pose it silently."""
    from server.pipeline.synthetic import SyntheticWorld, TexturedPlane

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    wall = TexturedPlane(
        "tiles",
        np.array([0.0, 0.0, 3.0]),
        np.array([1.0, 0, 0]),
        np.array([0, 1.0, 0]),
        6.0,
        4.0,
        tile_texture(160, (12.0, 8.0), seed),
    )
    world = SyntheticWorld([wall], np.array([0.0, 0.0, 3.0]), seed)
    K = default_K(width, height)
    poses = handheld_poses(world, frames, seed=seed)
    out = [cv2.cvtColor(world.render(K, m, width, height)[0], cv2.COLOR_RGB2BGR) for m in poses]
    _write_opencv(path, out, fps)
    return HandheldVideo(path, K, poses, width, height, fps, [])


def make_handheld_video(
    path,
    seed: int = 0,
    frames: int = 90,
    width: int = 320,
    height: int = 240,
    fps: float = 15.0,
    codec: str = "mp4v",
    rotation: int = 0,
    blur_every: int = 11,
    reference_dir=None,
) -> HandheldVideo:
    """Render and write the video; ``rotation`` (0 / 90 / 270, with codec "h264" or "hevc") stores the frames
    rotated with a tag that displays them upright. Every ``blur_every``-th frame gets a strong motion blur.
    ``reference_dir`` also writes the true poses as a scene (frames as PNG, named frame_NNNNNN like the video's
    chosen frames) for the benchmark."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    world = tiled_world(seed)
    K = default_K(width, height)
    poses = handheld_poses(world, frames, seed=seed)
    blurred = [i for i in range(frames) if blur_every and i % blur_every == blur_every // 2]
    out, views = [], []
    ref = Path(reference_dir) if reference_dir is not None else None
    if ref is not None:
        (ref / "images").mkdir(parents=True, exist_ok=True)
    for i, cam_from_world in enumerate(poses):
        rgb, _ = world.render(K, cam_from_world, width, height)
        step = poses[min(i + 1, frames - 1)][:3, 3] - poses[max(i - 1, 0)][:3, 3]
        angle = float(np.degrees(np.arctan2(step[1], step[0])))
        frame = _motion_blur(rgb, 9 if i in blurred else 2, angle)
        bgr = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
        out.append(bgr)
        if ref is not None:
            name = f"images/frame_{i:06d}.png"
            cv2.imwrite(str(ref / name), bgr)
            views.append(View(name, Camera(K.copy(), width, height), cam_from_world))
    if codec == "mp4v":
        if rotation:
            raise ValueError("OpenCV writes no rotation metadata; use codec h264 or hevc (PyAV) for a rotated file")
        _write_opencv(path, out, fps)
    else:
        _write_pyav(path, out, fps, codec, rotation)
    if ref is not None:
        write_scene(
            Scene(
                views,
                units="metric",
                source="synthetic",
                root=ref,
                extra={"synthetic_video": {"seed": seed, "fps": fps, "video": str(path)}},
            ),
            ref,
        )
    return HandheldVideo(path, K, poses, width, height, fps, blurred)
