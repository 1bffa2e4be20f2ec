"""Attribute estimators behave on constructed images, and every output stays in [-1, 1]."""

import cv2
import numpy as np
import pytest

from server.pipeline.aesthetics.attributes import (
    ATTRIBUTES,
    analyse,
    colourfulness,
    compute_attributes,
    content_type,
)


def _background(h=160, w=240, seed=0):
    rng = np.random.default_rng(seed)
    n = rng.normal(0, 1, (h // 8, w // 8, 3)).astype(np.float32)
    return np.clip(120 + 15 * cv2.resize(n, (w, h), interpolation=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)


def _with_disc(img, cx, cy, r=18, colour=(220, 40, 30)):
    out = img.copy()
    cv2.circle(out, (int(round(cx)), int(round(cy))), r, colour, -1)
    return out


def _texture(h=160, w=240, seed=1):
    rng = np.random.default_rng(seed)
    n = rng.uniform(0, 255, (h // 4, w // 4, 3)).astype(np.float32)
    return cv2.resize(n, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)


def test_mirrored_image_is_symmetric():
    t = _texture()
    half = t[:, : t.shape[1] // 2]
    mirrored = np.concatenate([half, half[:, ::-1]], axis=1)
    assert compute_attributes(mirrored)["symmetry"] > 0.95
    assert compute_attributes(t)["symmetry"] < 0.5


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("corner", [(1, 1), (2, 1), (1, 2), (2, 2)])
def test_subject_at_third_intersection_beats_centre(seed, corner):
    bg = _background(seed=seed)
    h, w = bg.shape[:2]
    at_third = compute_attributes(_with_disc(bg, w * corner[0] / 3, h * corner[1] / 3))
    at_centre = compute_attributes(_with_disc(bg, w / 2, h / 2))
    assert at_third["rule_of_thirds"] > at_centre["rule_of_thirds"] + 0.5
    assert at_third["no_middle"] > at_centre["no_middle"]
    assert at_centre["balancing_element"] > at_third["balancing_element"]


def test_subject_cut_by_the_edge_and_golden_ratio():
    bg = _background()
    h, w = bg.shape[:2]
    inside = compute_attributes(_with_disc(bg, w * 0.618, h * 0.382))
    at_edge = compute_attributes(_with_disc(bg, 4, h / 2, r=24))
    assert inside["edge_subject"] > at_edge["edge_subject"]
    assert inside["golden_ratio"] > compute_attributes(_with_disc(bg, w / 2, h / 2))["golden_ratio"]


def test_colour_light_blur_repetition():
    t = _texture()
    grey = cv2.cvtColor(cv2.cvtColor(t, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
    assert colourfulness(grey) < 1.0 < colourfulness(t)
    assert compute_attributes(t)["vivid_color"] > compute_attributes(grey)["vivid_color"]

    dark = (t.astype(np.float32) * 0.08).astype(np.uint8)
    assert compute_attributes(t)["light"] > compute_attributes(dark)["light"]

    sharp = _with_disc(_texture(seed=3), 120, 80)
    kernel = np.zeros((15, 15), np.float32)
    kernel[7, :] = 1 / 15
    smeared = cv2.filter2D(sharp, -1, kernel)
    assert compute_attributes(sharp)["motion_blur"] > compute_attributes(smeared)["motion_blur"]

    tile = _with_disc(np.full((32, 32, 3), 200, np.uint8), 16, 16, r=8)
    pattern = np.tile(tile, (5, 7, 1))
    assert compute_attributes(pattern)["repetition"] > compute_attributes(_texture(seed=4))["repetition"] + 0.5


def test_hue_harmony_prefers_one_hue_family():
    rng = np.random.default_rng(5)
    h, w = 120, 160
    hsv = np.zeros((h, w, 3), np.uint8)
    hsv[..., 1], hsv[..., 2] = 200, 200
    hsv[..., 0] = (100 + rng.integers(-4, 5, (h, w))).astype(np.uint8)  # one hue family (OpenCV hue 0..180)
    mono = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    hsv[..., 0] = rng.integers(0, 180, (h, w)).astype(np.uint8)  # every hue at once
    rainbow = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    assert compute_attributes(mono)["color_harmony"] > compute_attributes(rainbow)["color_harmony"]


def test_shallow_depth_of_field():
    t = _texture(seed=6)
    blurred = cv2.GaussianBlur(t, (0, 0), 6)
    isolated = blurred.copy()
    isolated[50:110, 90:150] = _texture(seed=7)[50:110, 90:150]
    isolated = np.ascontiguousarray(isolated)
    assert compute_attributes(isolated)["depth_of_field"] > compute_attributes(t)["depth_of_field"]


@pytest.mark.parametrize("seed", range(6))
def test_all_outputs_in_range(seed):
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(20, 400)), int(rng.integers(20, 400))
    kind = seed % 3
    if kind == 0:
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    elif kind == 1:
        img = np.full((h, w, 3), int(rng.integers(0, 256)), np.uint8)
    else:
        img = _with_disc(_texture(h=max(h, 8), w=max(w, 8), seed=seed), w / 3, h / 3, r=max(2, min(h, w) // 8))
    attrs = compute_attributes(img)
    assert set(attrs) == set(ATTRIBUTES)
    assert all(-1.0 <= v <= 1.0 and np.isfinite(v) for v in attrs.values())
    assert content_type(analyse(img)) in ("portrait", "landscape", "architecture", "other")


def test_content_type_architecture_and_landscape():
    grid = np.full((160, 240, 3), 170, np.uint8)
    for x in range(10, 240, 22):
        cv2.line(grid, (x, 5), (x, 155), (40, 40, 40), 2)
    for y in range(10, 160, 30):
        cv2.line(grid, (5, y), (235, y), (40, 40, 40), 2)
    assert content_type(analyse(grid)) == "architecture"
    land = np.zeros((160, 240, 3), np.uint8)
    land[:70] = (110, 160, 230)  # sky
    land[70:] = (60, 140, 50)  # meadow
    assert content_type(analyse(land)) == "landscape"
