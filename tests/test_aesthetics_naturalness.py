"""The `naturalness` attribute: its features are finite, its numpy read-out equals the torch MLP it was trained as, the
bundled read-out matches the features, it stays in [-1, 1], and strong distortions of real photos lower it."""

import csv
import json

import cv2
import numpy as np
import pytest
import torch

from models.fit_naturalness import fit_readout
from models.fit_naturalness import main as fit_main
from models.para_data import SPLIT_CSV
from server.pipeline.aesthetics.attributes import compute_attributes
from server.pipeline.aesthetics.naturalness import FEATURE_NAMES, NaturalnessReadout, load_readout, nss_features


def _photo(seed: int, h: int = 160, w: int = 160) -> np.ndarray:
    """A sharp, natural-looking test picture: multi-scale smooth noise (1/f-like) with edges."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    for cells, amp in ((4, 70), (10, 40), (30, 25), (80, 15)):
        n = rng.normal(0, 1, (cells, cells, 3)).astype(np.float32)
        img += amp * cv2.resize(n, (w, h), interpolation=cv2.INTER_CUBIC)
    for _ in range(6):
        x0, y0 = rng.integers(0, w - 30), rng.integers(0, h - 30)
        cv2.rectangle(img, (int(x0), int(y0)), (int(x0) + 30, int(y0) + 20), rng.uniform(-90, 90, 3).tolist(), -1)
    return np.clip(128 + img, 0, 255).astype(np.uint8)


def test_features_are_finite_and_named():
    for img in (_photo(0), np.zeros((90, 160, 3), np.uint8), np.full((160, 120, 3), 255, np.uint8)):
        f = nss_features(img)
        assert f.shape == (len(FEATURE_NAMES),) and np.isfinite(f).all()


def test_numpy_readout_equals_the_torch_mlp():
    rng = np.random.default_rng(0)
    X = rng.normal(0, 1, (300, len(FEATURE_NAMES)))
    y = 3 + X[:, 0] - 0.5 * X[:, 1] ** 2 + 0.1 * rng.normal(0, 1, 300)
    doc = fit_readout(X, y, seed=0, epochs=3)
    readout = NaturalnessReadout(json.loads(json.dumps(doc)))
    net = torch.nn.Sequential(
        torch.nn.Linear(X.shape[1], 64),
        torch.nn.GELU("tanh"),
        torch.nn.Linear(64, 64),
        torch.nn.GELU("tanh"),
        torch.nn.Linear(64, 1),
    ).double()
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    for m, (w, b) in zip(linears, doc["layers"]):
        m.weight.data = torch.tensor(w, dtype=torch.float64)
        m.bias.data = torch.tensor(b, dtype=torch.float64)
    xs = (X[:20] - np.asarray(doc["feature_mean"])) / np.asarray(doc["feature_std"])
    with torch.no_grad():
        ref = net(torch.tensor(xs))[:, 0].numpy()
    np.testing.assert_allclose(readout.predict_mean(X[:20]), ref, atol=1e-9)
    a = readout.attribute(X)
    assert a.min() >= -1 and a.max() <= 1


def test_readout_refuses_other_features():
    doc = fit_readout(np.random.default_rng(0).normal(0, 1, (50, len(FEATURE_NAMES))), np.linspace(1, 5, 50), epochs=1)
    doc["features"] = doc["features"][:-1]
    with pytest.raises(ValueError, match="refit"):
        NaturalnessReadout(doc)


def test_bundled_readout_is_used_and_stays_in_range():
    assert load_readout() is not None, "server/pipeline/aesthetics/models/aesthetic.naturalness.json is bundled"
    for seed in range(4):
        img = _photo(seed)
        for v in (img, cv2.GaussianBlur(img, (0, 0), 4), np.zeros_like(img), np.full_like(img, 255)):
            assert -1 <= compute_attributes(v)["naturalness"] <= 1


def test_distortions_lower_naturalness_of_real_photos(para_dir):
    """Blur, sensor noise, 3 stops of under-exposure and a 30 % black block each lower naturalness for >= 90 % of 50
    fixed validation photos (the read-out was fitted on other, training-split photos)."""
    rows = list(csv.DictReader(open(SPLIT_CSV, newline="")))[::45][:50]
    lowered = {"blur": 0, "noise": 0, "dark": 0, "block": 0}
    for i, r in enumerate(rows):
        img = cv2.cvtColor(cv2.imread(str(para_dir / r["image"])), cv2.COLOR_BGR2RGB)
        base = compute_attributes(img)["naturalness"]
        h, w = img.shape[:2]
        block = img.copy()
        block[: int(0.5477 * h), w - int(0.5477 * w) :] = 0
        bad = {
            "blur": cv2.GaussianBlur(img, (0, 0), 3),
            "noise": np.clip(img + np.random.default_rng(i).normal(0, 25, img.shape), 0, 255).astype(np.uint8),
            "dark": (255 * ((img / 255.0) ** 2.2 / 8) ** (1 / 2.2)).astype(np.uint8),
            "block": block,
        }
        for name, b in bad.items():
            lowered[name] += compute_attributes(b)["naturalness"] < base
    assert all(count >= 0.9 * len(rows) for count in lowered.values()), lowered


def test_fit_script_runs_on_a_few_images(tmp_path):
    data = tmp_path / "para"
    rows = []
    for i in range(24):
        session = f"session{i % 6}"
        (data / "images" / session).mkdir(parents=True, exist_ok=True)
        img = _photo(i)
        sigma = 0.3 + 0.2 * (i % 8)
        img = cv2.GaussianBlur(img, (0, 0), sigma)
        name = f"images/{session}/img{i}.jpg"
        cv2.imwrite(str(data / name), img[..., ::-1])
        rows.append((name, 5 - sigma, 5 - sigma))
    with open(data / "labels.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "aesthetic_mean", "quality_mean"])
        w.writerows(rows)
    out = tmp_path / "nat.json"
    assert (
        fit_main(
            [
                "--data",
                str(data),
                "--out",
                str(out),
                "--cache",
                str(tmp_path / "c160.npy"),
                "--epochs",
                "2",
                "--limit",
                "24",
            ]
        )
        == 0
    )
    readout = NaturalnessReadout(json.loads(out.read_text()))
    assert np.isfinite(readout.predict_mean(nss_features(_photo(99))[None])).all()
