"""The bundled model on real photos: degrading an image (strong blur, 30 % blacked out, heavy under-exposure) lowers its
score for at least 90 % of 50 fixed validation images; also: the bundled scorer's outputs stay in range."""

import csv

import cv2
import numpy as np
import pytest

from models.para_data import SPLIT_CSV
from server.pipeline.aesthetics import load_scorer


@pytest.fixture(scope="module")
def scorer():
    return load_scorer(threads=2)


def _val_images(para_dir, n=50):
    rows = list(csv.DictReader(open(SPLIT_CSV, newline="")))
    step = max(1, len(rows) // n)
    picked = rows[::step][:n]
    return [cv2.cvtColor(cv2.imread(str(para_dir / r["image"])), cv2.COLOR_BGR2RGB) for r in picked]


def _blur(img):
    return cv2.GaussianBlur(img, (0, 0), 0.025 * max(img.shape[:2]))


def _black_block(img, i):
    h, w = img.shape[:2]
    bh, bw = int(round(0.5477 * h)), int(round(0.5477 * w))  # 0.5477^2 = 0.30 of the frame
    rng = np.random.default_rng(i)
    y0, x0 = int(rng.integers(0, h - bh + 1)), int(rng.integers(0, w - bw + 1))
    out = img.copy()
    out[y0 : y0 + bh, x0 : x0 + bw] = 0
    return out


def _under_expose(img, stops=3.0):
    lin = (img.astype(np.float32) / 255.0) ** 2.2 * 2.0**-stops
    return (np.clip(lin ** (1 / 2.2), 0, 1) * 255 + 0.5).astype(np.uint8)


@pytest.mark.parametrize("name", ["blur", "black_block", "under_exposure"])
def test_degradation_lowers_score(para_dir, scorer, name):
    images = _val_images(para_dir)
    assert len(images) == 50
    degraded = [
        _blur(im) if name == "blur" else _black_block(im, i) if name == "black_block" else _under_expose(im)
        for i, im in enumerate(images)
    ]
    before = np.array([a.overall for a in scorer.score(images)])
    after = np.array([a.overall for a in scorer.score(degraded)])
    share = float((after < before).mean())
    assert share >= 0.9, f"{name}: only {share:.0%} of images scored lower after degradation"


def test_bundled_outputs_in_range(scorer):
    rng = np.random.default_rng(0)
    imgs = [
        rng.integers(0, 256, (int(rng.integers(16, 300)), int(rng.integers(16, 300)), 3), dtype=np.uint8)
        for _ in range(5)
    ] + [np.zeros((64, 64, 3), np.uint8), np.full((90, 120, 3), 255, np.uint8)]
    for a in scorer.score(imgs, batch_size=3):
        assert 0.0 <= a.overall <= 1.0 and 1 <= a.rating <= 10 and 0.0 <= a.model_score <= 1.0
        assert all(-1.0 <= v <= 1.0 for v in a.attributes.values())
        doc = a.to_json()
        assert set(doc) >= {"overall", "rating", "attributes", "contributions"}
    assert scorer.name and scorer.version
