"""The viewpoint head (issue #13, "composition the model can feel"): the frozen features of the bundled ensemble, the
numpy read-out against the torch head it was trained as, the geometry of the training framings and degradations, the
version check (a read-out of another model version is ignored, the objective falls back to the model score), and the
fitting script end to end on a small synthetic PARA-like folder."""

import csv
import json
import math

import cv2
import numpy as np
import pytest
import torch

import server.pipeline.aesthetics.viewpoint_head as vh
from models.fit_viewpoint_head import (
    KINDS,
    Head,
    blurred,
    crop_side,
    framings,
    ghosted,
    low_level_columns,
    original_crop,
    readout_doc,
    rotated_crop,
    shifted_crop,
    stretched,
    zoomed_crop,
)
from models.fit_viewpoint_head import main as fit_main
from models.para_data import is_val_session
from server.pipeline.aesthetics.model import OnnxAestheticModel
from server.pipeline.aesthetics.resources import bundled_path
from server.pipeline.aesthetics.viewpoint import ViewpointConfig, ViewpointObjective

MODEL = bundled_path("aesthetic.onnx")


def _texture(seed: int, size: int = 160) -> np.ndarray:
    """A random multi-scale texture with a few blocks (RGB uint8)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size, 3), np.float32)
    for cells, amp in ((4, 70), (12, 35), (40, 20)):
        img += amp * cv2.resize(
            rng.normal(0, 1, (cells, cells, 3)).astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC
        )
    for _ in range(4):
        x0, y0 = (int(v) for v in rng.integers(0, size - 40, 2))
        cv2.rectangle(img, (x0, y0), (x0 + 40, y0 + 25), rng.uniform(-90, 90, 3).tolist(), -1)
    return np.clip(128 + img, 0, 255).astype(np.uint8)


def _dot(y: int, x: int, size: int = 160) -> np.ndarray:
    img = np.zeros((size, size, 3), np.uint8)
    img[y, x] = 255
    return img


def _where(img: np.ndarray) -> tuple[int, int]:
    g = img.astype(np.float64).sum(2)
    return tuple(int(v) for v in np.unravel_index(np.argmax(g), g.shape))


@pytest.fixture(scope="module")
def fx():
    return vh.FeatureExtractor(MODEL, threads=2)


@pytest.fixture(scope="module")
def textures():
    return np.stack([_texture(s) for s in range(6)])


def test_features_are_finite_and_repeatable(fx, textures):
    small = [cv2.resize(t, (128, 128), interpolation=cv2.INTER_AREA) for t in textures]
    a, b = fx.features(small), fx.features(np.stack(small), batch_size=4)
    assert a.shape == (6, fx.dim) and a.dtype == np.float32 and np.isfinite(a).all()
    assert np.array_equal(a, b)
    assert fx.dim == sum(fx.widths) + 2 and len(fx.groups) == 4  # pooled and penultimate of two members
    # the model's own score is a column, equal to what the plug-in runner computes
    ref = OnnxAestheticModel(MODEL).raw(small)[:, 0]
    assert np.allclose(a[:, fx.score_index], ref, atol=1e-5)
    # the features vary with the image (not a constant tensor)
    assert np.abs(a[0, : fx.dim - 2] - a[1, : fx.dim - 2]).max() > 1e-3


def test_wire_format_surgery_equals_the_onnx_package(fx, textures):
    onnx = pytest.importorskip("onnx")
    import onnxruntime as ort

    m = onnx.load(str(MODEL))
    for name in (n for g in fx.groups for n in g):
        m.graph.output.append(onnx.ValueInfoProto(name=name))
    ref = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
    x = fx.model.preprocess(list(textures[:3]))
    for u, v in zip(ref.run(fx.outputs, {"image": x}), fx.session.run(fx.outputs, {"image": x})):
        assert np.array_equal(u, v)


@pytest.mark.parametrize("hidden,subset", [(0, False), (8, False), (0, True)])
def test_numpy_readout_equals_the_torch_head(fx, textures, hidden, subset):
    feats = fx.features([cv2.resize(t, (128, 128), interpolation=cv2.INTER_AREA) for t in textures])
    rng = np.random.default_rng(hidden)
    mean, std = feats.mean(0), feats.std(0) + 0.5
    columns = np.r_[0:100, 3000:3100, fx.dim - 2 : fx.dim] if subset else None
    head = Head(fx.dim, fx.score_index, mean, std, hidden, columns=columns)
    with torch.no_grad():  # non-zero weights (a fresh head is exactly the model)
        for p in head.g.parameters():
            p.copy_(torch.from_numpy(rng.normal(0, 0.05, tuple(p.shape)).astype(np.float32)))
    readout = vh.ViewpointHead(readout_doc(head, fx, {}))
    with torch.no_grad():
        expect = head.double()(torch.from_numpy(feats.astype(np.float64))).numpy()
    got = readout.predict(feats)
    assert np.abs(got - feats[:, fx.score_index]).max() > 1e-3  # the correction does something
    assert np.abs(got - expect).max() < 1e-6


def test_low_level_columns_are_the_early_stage_statistics(fx):
    pytest.importorskip("onnx")
    cols = low_level_columns(MODEL, fx)
    # AestheticNet.features: [last-stage mean, max, 2x2 grid | stage-1/2 mean, std] per member; channels (16, 32, 80,
    # 160, 320) x width 1.0 and 1.25 -> 2 * (32 + 80) = 224 and 2 * (40 + 100) = 280 statistics at the end of each
    assert len(cols) == 224 + 280
    assert cols[0] == 320 * 6 and cols[223] == fx.widths[0] - 1
    assert cols[224] == fx.widths[0] + 400 * 6 and cols[-1] == fx.widths[0] + fx.widths[1] - 1


def test_original_and_shifted_crops_move_a_dot_by_the_shift():
    s, c = 160, crop_side(160)
    o = (s - c) // 2
    assert c == 136 and _where(original_crop(_dot(80, 70))) == (80 - o, 70 - o)
    for seed in range(30):
        crop, (dy, dx) = shifted_crop(_dot(80, 70), np.random.default_rng(seed))
        assert crop.shape == (c, c, 3)
        assert _where(crop) == (80 - o - dy, 70 - o - dx)
        assert max(abs(dy), abs(dx)) <= o  # inside the photo
        assert math.hypot(dy, dx) >= 0.08 * c - 1  # at least 8 % of the side even when clamped


def test_rotated_crop_rotates_about_the_centre_without_empty_corners():
    s, c = 160, crop_side(160)
    o = (s - c) // 2
    for seed in range(10):
        crop, angle = rotated_crop(np.full((s, s, 3), 200, np.uint8), np.random.default_rng(seed))
        assert crop.shape == (c, c, 3) and 4 <= abs(angle) <= 8
        assert crop.min() >= 190  # no black (outside the photo) in any corner
        crop, angle = rotated_crop(_dot(80, 120), np.random.default_rng(seed))
        m = cv2.getRotationMatrix2D(((s - 1) / 2, (s - 1) / 2), angle, 1.0)
        ex, ey = m @ np.array([120.0, 80.0, 1.0])
        y, x = _where(crop)
        assert abs(y - (ey - o)) <= 1 and abs(x - (ex - o)) <= 1


def test_zoomed_crop_is_an_off_centre_window():
    s = 160
    for seed in range(20):
        crop, (y0, x0, z) = zoomed_crop(_dot(70, 90), np.random.default_rng(seed))
        assert crop.shape == (z, z, 3) and 0.65 * s - 1 <= z <= 0.75 * s + 1
        assert 0 <= y0 <= s - z and 0 <= x0 <= s - z
        assert math.hypot(y0 - (s - z) / 2, x0 - (s - z) / 2) >= 0.05 * s
        if y0 <= 70 < y0 + z and x0 <= 90 < x0 + z:
            assert _where(crop) == (70 - y0, 90 - x0)


def test_degradations_are_what_they_say():
    rng = np.random.default_rng(0)
    c = crop_side(160)
    dot = np.zeros((c, c, 3), np.uint8)
    dot[60, 60] = 200
    for seed in range(5):  # the dot at half brightness, and a half-bright copy 2-4 px away
        g = ghosted(dot, np.random.default_rng(seed)).astype(np.float64).sum(2)
        assert abs(g[60, 60] - 300) <= 3 and abs(g.sum() - 600) <= 12
        g[60, 60] = 0
        ys, xs = np.indices(g.shape)
        cy, cx = (ys * g).sum() / g.sum(), (xs * g).sum() / g.sum()
        assert 2 - 0.1 <= math.hypot(cy - 60, cx - 60) <= 4 + 0.1
    dot[58:63, 58:63] = 200
    b = blurred(dot, rng)
    assert b.max() < 200 and abs(int(b.astype(np.int64).sum()) - int(dot.astype(np.int64).sum())) < 0.05 * dot.sum()
    tex = _texture(3)[:c, :c]
    sides = set()
    for seed in range(24):
        st = stretched(tex, np.random.default_rng(seed))
        k = round(0.1 * c)
        bands = [st[:k], st[-k:], st[:, :k].transpose(1, 0, 2), st[:, -k:].transpose(1, 0, 2)]
        const = [np.all(band == band[:1]) for band in bands]
        assert sum(const) == 1  # exactly one side is its edge row / column repeated
        side = const.index(True)
        sides.add(side)
        edge = [tex[k], tex[c - k - 1], tex[:, k : k + 1], tex[:, c - k - 1 : c - k]][side]  # the inner edge, repeated
        band = [st[:k], st[c - k :], st[:, :k], st[:, c - k :]][side]
        assert np.array_equal(band, np.broadcast_to(edge, band.shape))
        changed = np.argwhere(np.any(st != tex, axis=2))  # only inside that band
        axis, inner = (0, side == 0) if side < 2 else (1, side == 2)
        assert len(changed) and (np.all(changed[:, axis] < k) if inner else np.all(changed[:, axis] >= c - k))
    assert sides == {0, 1, 2, 3}


def test_framings_are_deterministic_model_inputs():
    img = _texture(7)
    a = framings(img, np.random.default_rng([0, 5]), 1.0)
    b = framings(img, np.random.default_rng([0, 5]), 1.0)
    assert a.shape == (len(KINDS), 128, 128, 3) and a.dtype == np.uint8 and np.array_equal(a, b)
    assert all(np.abs(a[0].astype(int) - a[k].astype(int)).mean() > 1 for k in range(1, len(KINDS)))


def _write_head(tmp_path, fx, version: str, name: str = "h.json"):
    head = Head(fx.dim, fx.score_index, np.zeros(fx.dim), np.ones(fx.dim), 0)
    with torch.no_grad():
        head.g[0].bias.fill_(0.8)  # +0.8 on the 1..5 scale: visibly different from the model score
    doc = readout_doc(head, fx, {"common_side": 0})
    doc["model_version"] = version
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path


def test_a_readout_of_another_model_version_is_ignored(tmp_path, fx, monkeypatch, textures):
    wrong = _write_head(tmp_path, fx, "some-other-model-v0", "wrong.json")
    right = _write_head(tmp_path, fx, fx.version, "right.json")
    assert vh.read_head(wrong, fx.version) is None
    assert vh.read_head(right, fx.version) is not None
    model = OnnxAestheticModel(MODEL)
    imgs = list(textures[:3])
    plain = ViewpointObjective(model, ViewpointConfig(image_model="model")).image_scores(imgs)

    monkeypatch.setattr(vh, "default_head_path", lambda: wrong)
    obj = ViewpointObjective(model, ViewpointConfig(image_model="head"))
    assert obj.image_model == "model"
    assert np.array_equal(obj.image_scores(imgs).mean, plain.mean)

    monkeypatch.setattr(vh, "default_head_path", lambda: right)
    obj = ViewpointObjective(model, ViewpointConfig(image_model="head"))
    assert obj.image_model == "head" and "head" in obj.name
    np.testing.assert_allclose(obj.image_scores(imgs).mean, np.clip(plain.mean + 0.2, 0, 1), atol=1e-5)


def test_a_plug_in_model_keeps_the_model_score(tmp_path, fx, monkeypatch):
    right = _write_head(tmp_path, fx, fx.version)
    monkeypatch.setattr(vh, "default_head_path", lambda: right)
    copy = tmp_path / "mine.onnx"
    copy.write_bytes(MODEL.read_bytes())  # same weights and version, but not the bundled file
    obj = ViewpointObjective(OnnxAestheticModel(copy), ViewpointConfig(image_model="head"))
    assert obj.image_model == "model"
    with pytest.raises(ValueError):
        ViewpointObjective(OnnxAestheticModel(copy), ViewpointConfig(image_model="nope"))


def test_fitting_script_end_to_end(tmp_path, fx, capsys):
    data = tmp_path / "para"
    train = [f"s{k}" for k in range(60) if not is_val_session(f"s{k}")][:6]
    val = [f"s{k}" for k in range(200) if is_val_session(f"s{k}")][:2]
    rows, rng = [], np.random.default_rng(0)
    for j, session in enumerate(train * 6 + val * 3):  # 36 training photos, 6 validation photos
        (data / "images" / session).mkdir(parents=True, exist_ok=True)
        name = f"images/{session}/p{j}.jpg"
        cv2.imwrite(str(data / name), _texture(100 + j)[..., ::-1])
        rows.append([name, f"{rng.uniform(1.5, 4.5):.4f}", f"{rng.uniform(1.5, 4.5):.4f}"])
    with open(data / "labels.csv", "w", newline="") as f:
        csv.writer(f).writerows([["image", "aesthetic_mean", "quality_mean"]] + rows)
    out = tmp_path / "head.json"
    args = [
        "--data",
        str(data),
        "--out",
        str(out),
        "--para-cache",
        str(tmp_path / "c.npy"),
        "--cache-dir",
        str(tmp_path / "feat"),
        "--limit",
        "30",
        "--epochs",
        "1",
        "--grid",
        "0,1;1;0,4",
        "--threads",
        "2",
    ]
    assert fit_main(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["train_photos"] == 30 and summary["val_photos"] == 6
    for part in ("model", "head"):
        assert {"acc_shift", "acc_rotate", "acc_zoom", "inv_mean", "srcc"} <= set(summary["val"][part])
    head = vh.read_head(out, fx.version)
    assert head is not None and head.common_side == 104
    s = head.predict(np.zeros((2, fx.dim), np.float32) + 1.0)
    assert s.shape == (2,) and np.isfinite(s).all()
    # a re-run reads the cached features and gives the same read-out
    first = out.read_text()
    assert fit_main(args) == 0
    assert out.read_text() == first
