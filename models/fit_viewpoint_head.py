"""Fit the viewpoint head (``server/pipeline/aesthetics/models/aesthetic.viewpoint.json``) on PARA's training split:
composition the model can feel.

    python -m models.fit_viewpoint_head --data ../shared/data/para-train [--limit 8000]

The View Finding Network idea (Chen et al., 2017) without new labels: a well-rated photo's own framing should beat
shifted, tilted and zoomed framings of the same photo, and a rendering artefact should change nothing. Per photo (160 px
in the decoded cache, ``models.para_data``):

* **original**: the centred crop keeping 85 % of each side (136 px);
* **perturbed** framings of the same crop size: *shift* (8-15 % of the crop side in a random direction, clamped to the
  photo: at 160 px at most 12 px per axis, so 8-12.5 % in practice), *rotate* (4-8 degrees either way, the crop inside
  the rotated photo: no black corners), *zoom* (a 65-75 % crop around a random off-centre point);
* **degraded** copies of the original crop (MPI-like): *ghost* (0.5/0.5 blend with itself shifted 2-4 px), *blur*
  (Gaussian, sigma 1-2 px), *stretch* (the outer 10 % of one side replaced by its edge row/column repeated).

Every crop goes through one common resolution, the smallest crop's side (104 px, INTER_AREA down), then to the model's
128 px and the viewpoint objective's blur (``--input-blur``, ViewpointConfig.blur_sigma): no framing has more detail
than another, so sharpness is no cue, and the head sees what the objective feeds it. Features: the frozen ensemble's
pooled + penultimate vectors and its outputs (``server.pipeline.aesthetics.viewpoint_head.FeatureExtractor``), cached on
disk per photo (``--cache-dir``), so re-runs are cheap.

The head: ``score = model score + g(standardised features)``, ``g`` linear or a one-hidden-layer MLP (zero at start:
the head starts as the model). Losses: (a) a logistic pairwise ranking ``original > perturbed`` with margin, weighted by
the photo's aesthetic score, on photos rated at or above the training median; (b) invariance ``(h(original) -
h(degraded))^2``; (c) smooth-L1 regression of the aesthetic mean on the original crop (keeps the scale). The loss
weights and the head's form are chosen on a held-out part of the TRAINING split (whole sessions); the validation split
(``models/para_val_split.csv``) is only reported. Seeded; prints one JSON summary.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from models.para_data import DEFAULT_CACHE, build_cache, is_val_session, read_labels, session_of, split_indices
from server.pipeline.aesthetics.resources import model_dir
from server.pipeline.aesthetics.viewpoint_head import FORMAT, HEAD_FILE, FeatureExtractor

PIPELINE = "crops-v1"  # change when a framing / degradation / preprocessing step changes (invalidates the cache)
FRAMINGS = ("shift", "rotate", "zoom")
DEGRADATIONS = ("ghost", "blur", "stretch")
KINDS = ("original",) + FRAMINGS + DEGRADATIONS
KEEP = 0.85  # the original framing keeps 85 % of each side
SHIFT = (0.08, 0.15)  # of the crop side
ANGLE = (4.0, 8.0)  # degrees
ZOOM = (0.65, 0.75)  # of the photo side
INPUT = 128
DEFAULT_CACHE_DIR = Path.home() / ".cache" / "vantage" / "viewpoint_head"


# --- framings and degradations (pure functions of an image and a numpy Generator) --------------------------------


def crop_side(size: int) -> int:
    return int(round(KEEP * size))


def original_crop(img: np.ndarray) -> np.ndarray:
    """The centred crop keeping 85 % of each side."""
    s = img.shape[0]
    c = crop_side(s)
    o = (s - c) // 2
    return img[o : o + c, o : o + c]


def shifted_crop(img: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, tuple[int, int]]:
    """The original crop moved by 8-15 % of its side in a random direction, each axis clamped to the photo.
    Returns (crop, (dy, dx)) in pixels."""
    s = img.shape[0]
    c = crop_side(s)
    o = (s - c) // 2
    m = rng.uniform(*SHIFT) * c
    t = rng.uniform(0, 2 * np.pi)
    lo, hi = -o, s - c - o
    dy = int(np.clip(round(m * np.sin(t)), lo, hi))
    dx = int(np.clip(round(m * np.cos(t)), lo, hi))
    return img[o + dy : o + dy + c, o + dx : o + dx + c], (dy, dx)


def rotated_crop(img: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """The photo rotated 4-8 degrees (either way) about its centre, then the centred crop of the original's size;
    it lies inside the rotated photo (side <= S / (cos a + sin a)), so no corner is empty. Returns (crop, degrees)."""
    s = img.shape[0]
    c = crop_side(s)
    a = float(rng.uniform(*ANGLE) * rng.choice([-1.0, 1.0]))
    r = math.radians(abs(a))
    if c > s / (math.cos(r) + math.sin(r)) + 1e-9:
        raise ValueError(f"a {c}-px crop does not fit inside a {s}-px photo rotated {a:.1f} degrees")
    m = cv2.getRotationMatrix2D(((s - 1) / 2, (s - 1) / 2), a, 1.0)
    rot = cv2.warpAffine(img, m, (s, s), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT)
    o = (s - c) // 2
    return rot[o : o + c, o : o + c], a


def zoomed_crop(
    img: np.ndarray, rng: np.random.Generator, min_offset: float = 0.05
) -> tuple[np.ndarray, tuple[int, int, int]]:
    """A crop of 65-75 % of the photo's side around a random point at least `min_offset` of the side off the centre.
    Returns (crop, (y0, x0, side))."""
    s = img.shape[0]
    z = int(round(rng.uniform(*ZOOM) * s))
    free = s - z
    for _ in range(100):
        y0, x0 = int(rng.integers(0, free + 1)), int(rng.integers(0, free + 1))
        if math.hypot(y0 - free / 2, x0 - free / 2) >= min_offset * s:
            break
    return img[y0 : y0 + z, x0 : x0 + z], (y0, x0, z)


def ghosted(crop: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A 0.5 / 0.5 blend with itself shifted 2-4 px in a random direction (MPI ghosting)."""
    d, t = rng.uniform(2, 4), rng.uniform(0, 2 * np.pi)
    m = np.array([[1, 0, d * np.cos(t)], [0, 1, d * np.sin(t)]], np.float32)
    h, w = crop.shape[:2]
    moved = cv2.warpAffine(crop, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return ((crop.astype(np.float32) + moved.astype(np.float32)) * 0.5 + 0.5).astype(np.uint8)


def blurred(crop: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Gaussian blur, sigma 1-2 px."""
    return cv2.GaussianBlur(crop, (0, 0), float(rng.uniform(1, 2)))


def stretched(crop: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The outer 10 % of one side (random) replaced by its inner edge row / column repeated (an MPI's stretched
    border)."""
    out = crop.copy()
    h, w = crop.shape[:2]
    side = int(rng.integers(0, 4))
    k = max(1, int(round(0.10 * (h if side < 2 else w))))
    if side == 0:
        out[:k] = crop[k]
    elif side == 1:
        out[h - k :] = crop[h - k - 1]
    elif side == 2:
        out[:, :k] = crop[:, k : k + 1]
    else:
        out[:, w - k :] = crop[:, w - k - 1 : w - k]
    return out


def to_input(crop: np.ndarray, common: int, blur: float) -> np.ndarray:
    """A crop -> the model's input: INTER_AREA to the common side, to 128 px, the objective's blur; uint8."""
    x = cv2.resize(crop, (common, common), interpolation=cv2.INTER_AREA) if crop.shape[0] != common else crop
    x = cv2.resize(x, (INPUT, INPUT), interpolation=cv2.INTER_AREA if common > INPUT else cv2.INTER_LINEAR)
    if blur > 0:
        x = cv2.GaussianBlur(x.astype(np.float32), (0, 0), blur)
        x = np.clip(x + 0.5, 0, 255).astype(np.uint8)
    return x


def framings(img: np.ndarray, rng: np.random.Generator, blur: float) -> np.ndarray:
    """(len(KINDS), 128, 128, 3) uint8: the original framing, the perturbed framings, the degraded originals."""
    s = img.shape[0]
    common = int(round(ZOOM[0] * s))
    orig = original_crop(img)
    crops = [
        orig,
        shifted_crop(img, rng)[0],
        rotated_crop(img, rng)[0],
        zoomed_crop(img, rng)[0],
        ghosted(orig, rng),
        blurred(orig, rng),
        stretched(orig, rng),
    ]
    return np.stack([to_input(c, common, blur) for c in crops])


# --- features, cached per photo ----------------------------------------------------------------------------------


def cache_key(version: str, labels_csv: Path, n: int, seed: int, blur: float, dim: int) -> str:
    h = hashlib.sha256(json.dumps([PIPELINE, version, n, seed, blur, dim]).encode())
    h.update(labels_csv.read_bytes())
    return h.hexdigest()[:16]


def photo_features(
    images: np.ndarray, idx: np.ndarray, fx: FeatureExtractor, seed: int, blur: float, cache_dir: Path | None, key: str
) -> np.ndarray:
    """(len(idx), len(KINDS), D) float32 features of every framing of the photos `idx` (rows of `images`).
    On disk: a float16 memmap of the features and a float32 one of the model's outputs (precision matters there), per
    photo of the data set, with a mask of what is done."""
    from tqdm import tqdm

    n_all, k, d = len(images), len(KINDS), fx.dim
    nout = fx.n_outputs
    f16: np.ndarray
    o32: np.ndarray
    done: np.ndarray
    if cache_dir is not None:
        cache_dir.mkdir(parents=True, exist_ok=True)
        paths = [cache_dir / f"{key}.{p}.npy" for p in ("feat16", "out32", "done")]
        mode = "r+" if all(p.exists() for p in paths) else "w+"
        f16 = np.lib.format.open_memmap(paths[0], mode=mode, dtype=np.float16, shape=(n_all, k, d - nout))
        o32 = np.lib.format.open_memmap(paths[1], mode=mode, dtype=np.float32, shape=(n_all, k, nout))
        done = np.lib.format.open_memmap(paths[2], mode=mode, dtype=np.bool_, shape=(n_all,))
    else:
        f16 = np.zeros((n_all, k, d - nout), np.float16)
        o32 = np.zeros((n_all, k, nout), np.float32)
        done = np.zeros(n_all, bool)
    todo = np.asarray([i for i in idx if not done[i]], int)
    chunk = 128
    for b in tqdm(
        range(0, len(todo), chunk),
        desc="framings + features",
        unit="chunk",
        file=sys.stderr,
        mininterval=10,
        disable=len(todo) == 0,
    ):
        rows = todo[b : b + chunk]
        batch = np.concatenate(
            [framings(np.asarray(images[i]), np.random.default_rng([seed, int(i)]), blur) for i in rows]
        )
        f = fx.features(batch).reshape(len(rows), k, d)
        f16[rows] = f[..., : d - nout].astype(np.float16)
        o32[rows] = f[..., d - nout :]
        done[rows] = True
        if cache_dir is not None and (b // chunk) % 8 == 7:
            _flush(f16, o32, done)
    if cache_dir is not None:
        _flush(f16, o32, done)
    idx = np.asarray(idx, int)
    return np.concatenate([np.asarray(f16[idx], np.float32), np.asarray(o32[idx], np.float32)], axis=2)


# --- the head ------------------------------------------------------------------------------------------------------


def _flush(*memmaps) -> None:
    for m in memmaps:
        m.flush()


class Head:
    """torch module: score = features[:, base] + g(clip((features - mean) / std, -clip, clip)); g linear or an MLP
    D-H-1 (GELU). The clip bounds the standardised features: many of the pooled ones are almost constant (ReLUs that
    rarely fire), so an unclipped rare activation is hundreds of standard deviations."""

    def __new__(
        cls,
        dim: int,
        base_index: int,
        mean: np.ndarray,
        std: np.ndarray,
        hidden: int = 0,
        clip: float = 5.0,
        columns: np.ndarray | None = None,
    ):
        import torch
        from torch import nn

        cols = np.arange(dim) if columns is None else np.asarray(columns, int)

        class _Head(nn.Module):
            def __init__(self):
                super().__init__()
                self.base_index = base_index
                self.clip = float(clip)
                self.register_buffer("cols", torch.tensor(cols, dtype=torch.long))
                self.register_buffer("mean", torch.tensor(np.asarray(mean)[cols], dtype=torch.float32))
                self.register_buffer("std", torch.tensor(np.asarray(std)[cols], dtype=torch.float32))
                d = len(cols)
                layers = [nn.Linear(d, hidden), nn.GELU("tanh"), nn.Linear(hidden, 1)] if hidden else [nn.Linear(d, 1)]
                self.g = nn.Sequential(*layers)
                nn.init.zeros_(self.g[-1].weight)
                nn.init.zeros_(self.g[-1].bias)

            def forward(self, f):
                z = ((f[..., self.cols] - self.mean) / self.std).clamp(-self.clip, self.clip)
                return f[..., self.base_index] + self.g(z)[..., 0]

        return _Head()


def standardisation(feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of the original framings' features (constant columns get std 1)."""
    x = feats[:, 0].astype(np.float64)
    mean, std = x.mean(0), x.std(0)
    std[std < 1e-4] = 1.0  # (near-)constant: z ~ 0
    return mean, std


def fit_head(
    feats: np.ndarray,
    y: np.ndarray,
    base_index: int,
    w_rank: float,
    w_inv: float,
    hidden: int = 0,
    epochs: int = 15,
    seed: int = 0,
    weight_decay: float = 0.05,
    lr: float = 1e-4,
    margin: float = 0.1,
    tau: float = 0.05,
    median: float | None = None,
    batch: int = 256,
    clip: float = 5.0,
    columns: np.ndarray | None = None,
):
    """Train a head on (n, len(KINDS), D) features and the photos' aesthetic means; returns the torch module."""
    import torch
    from torch import nn

    torch.manual_seed(seed)
    mean, std = standardisation(feats)
    head: nn.Module = Head(feats.shape[2], base_index, mean, std, hidden, clip, columns)  # type: ignore[assignment]
    opt = torch.optim.AdamW(head.parameters(), lr, weight_decay=weight_decay)
    ft = torch.from_numpy(np.ascontiguousarray(feats, np.float32))
    yt = torch.tensor(y, dtype=torch.float32)
    med = float(np.median(y)) if median is None else median
    wt = torch.where(yt >= med, yt / float(np.mean(y[y >= med])) if np.any(y >= med) else yt, torch.zeros_like(yt))
    gen = torch.Generator().manual_seed(seed)
    nf = 1 + len(FRAMINGS)
    for _ in range(epochs):
        perm = torch.randperm(len(ft), generator=gen)
        for b in range(0, len(ft), batch):
            i = perm[b : b + batch]
            s = head(ft[i])  # (B, K)
            loss = nn.functional.smooth_l1_loss(s[:, 0], yt[i])
            if w_rank:
                w = wt[i]
                d = s[:, :1] - s[:, 1:nf]
                r = (tau * nn.functional.softplus((margin - d) / tau)).mean(1)
                loss = loss + w_rank * (w * r).sum() / w.sum().clamp_min(1e-6)
            if w_inv:
                loss = loss + w_inv * (s[:, :1] - s[:, nf:]).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    return head.eval()


def predict(head, feats: np.ndarray) -> np.ndarray:
    """(n, K, D) -> (n, K) head scores."""
    import torch

    with torch.no_grad():
        return head(torch.from_numpy(np.ascontiguousarray(feats, np.float32))).numpy().astype(np.float64)


def evaluate(s: np.ndarray, y: np.ndarray, median: float) -> dict:
    """Figures of (n, K) scores: pairwise accuracy per framing (photos at or above the median, and all), the mean
    |original - degraded| per degradation (absolute and over the spread of the originals), SRCC on the originals."""
    from scipy.stats import spearmanr

    if len(y) == 0:
        return {}
    good = y >= median
    spread = float(s[:, 0].std())
    out = {
        "srcc": round(float(spearmanr(s[:, 0], y)[0]), 4) if len(y) > 2 else float("nan"),
        "spread": round(spread, 4),
    }
    for j, k in enumerate(FRAMINGS, start=1):
        win = s[:, 0] > s[:, j]
        out[f"acc_{k}"] = round(float(win[good].mean()), 4) if good.any() else float("nan")
        out[f"acc_{k}_all"] = round(float(win.mean()), 4)
    out["acc_mean"] = round(float(np.mean([out[f"acc_{k}"] for k in FRAMINGS])), 4)
    base = 1 + len(FRAMINGS)
    for j, k in enumerate(DEGRADATIONS, start=base):
        out[f"inv_{k}"] = round(float(np.abs(s[:, 0] - s[:, j]).mean()), 4)
    out["inv_mean"] = round(float(np.mean([out[f"inv_{k}"] for k in DEGRADATIONS])), 4)
    out["inv_rel"] = round(out["inv_mean"] / max(spread, 1e-9), 4)
    return out


SRCC_SLACK = 0.03  # how much held-out SRCC (vs the model's, under the same blur) the framing terms may cost


def choose(rows: list[dict], base: dict) -> dict:
    """The held-out rule: among settings whose SRCC is within SRCC_SLACK of the model's and whose artefact change
    relative to the spread is no larger than the model's, the best mean pairwise accuracy; with none, the best accuracy
    minus the excess artefact change."""
    ok = [
        r
        for r in rows
        if r["held_out"]["srcc"] >= base["srcc"] - SRCC_SLACK and r["held_out"]["inv_rel"] <= base["inv_rel"]
    ]
    if ok:
        return max(ok, key=lambda r: r["held_out"]["acc_mean"])
    return max(rows, key=lambda r: r["held_out"]["acc_mean"] - max(0.0, r["held_out"]["inv_rel"] - base["inv_rel"]))


def _ranges(cols: np.ndarray) -> list[list[int]]:
    """Sorted column indices as [start, stop) runs (compact in JSON)."""
    out: list[list[int]] = []
    for c in (int(v) for v in cols):
        if out and out[-1][1] == c:
            out[-1][1] = c + 1
        else:
            out.append([c, c + 1])
    return out


def low_level_columns(model_path: str | Path, fx: FeatureExtractor) -> np.ndarray:
    """Feature columns of the early-stage statistics in each pooled vector (AestheticNet.features: after the last
    stage's mean, max and 2x2 grid come the stage-1/2 channel means and stds: sharpness, noise, contrast, what a
    rendering changes and a viewpoint should not be judged by). Found in the graph: the pooled Concat's inputs after its
    Flatten (the grid), with their widths from onnx shape inference."""
    import onnx

    m = onnx.shape_inference.infer_shapes(onnx.load(str(model_path)))
    width = {
        v.name: v.type.tensor_type.shape.dim[1].dim_value
        for v in m.graph.value_info
        if len(v.type.tensor_type.shape.dim) == 2
    }
    producer = {o: n for n in m.graph.node for o in n.output}
    cols: list = []
    off = 0
    for group, w in zip(fx.groups, fx.widths):
        node = producer.get(group[0])
        if node is not None and node.op_type == "Concat":
            k, after_grid = 0, False
            for name in node.input:
                if after_grid:
                    cols.extend(range(off + k, off + k + width[name]))
                after_grid = after_grid or producer[name].op_type == "Flatten"
                k += width[name]
            if k != w:
                raise ValueError(f"{group[0]}: input widths {k} do not add up to {w}")
        off += w
    return np.asarray(cols, int)


def readout_doc(head, fx: FeatureExtractor, meta: dict) -> dict:
    """The read-out document (weights as nested lists, 8 significant digits: float32 precision)."""
    from torch import nn

    def arr(t):
        a = np.asarray(t.detach().numpy(), np.float64)
        return np.vectorize(lambda v: float(f"{v:.8g}"), otypes=[np.float64])(a).tolist() if a.size else a.tolist()

    linears = [m for m in head.g if isinstance(m, nn.Linear)]
    return {
        "format": FORMAT,
        "model_version": fx.version,
        "feature_groups": fx.groups,
        "feature_dim": fx.dim,
        "base_index": fx.score_index,
        "score_range": [1.0, 5.0],
        "head": {
            "kind": "mlp" if len(linears) > 1 else "linear",
            "columns": _ranges(head.cols.numpy()),
            "clip": head.clip,
            "mean": arr(head.mean),
            "std": arr(head.std),
            "layers": [[arr(m.weight), arr(m.bias)] for m in linears],
        },
        **meta,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])  # argparse re-flows the first paragraph
    ap.add_argument("--data", required=True, help="PARA folder with labels.csv and images/")
    ap.add_argument("--out", default=str(model_dir() / HEAD_FILE))
    ap.add_argument("--model", default=str(model_dir() / "aesthetic.onnx"))
    ap.add_argument("--para-cache", default=str(DEFAULT_CACHE), help="decoded 160-px cache (models.para_data)")
    ap.add_argument("--cache-dir", default=str(DEFAULT_CACHE_DIR), help="feature cache folder ('' = none)")
    ap.add_argument("--limit", type=int, default=8000, help="training photos to use (0 = all of the training split)")
    ap.add_argument("--val-limit", type=int, default=0, help="validation photos to report on (0 = all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=15)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument(
        "--input-blur", type=float, default=1.0, help="blur at the model's input (ViewpointConfig.blur_sigma)"
    )
    ap.add_argument(
        "--grid",
        default="0,1,3,10;1,10;0",
        help="w_rank values; w_inv values; hidden widths (0 = linear), ';'-separated lists",
    )
    ap.add_argument(
        "--features",
        choices=("all", "no-low-level"),
        default="all",
        help="what the correction reads: every feature, or all but the early-stage statistics",
    )
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    t0 = time.time()

    data = Path(args.data)
    labels = read_labels(data)
    images = build_cache(data, Path(args.para_cache), 160, labels)
    y_all = np.asarray(labels.aesthetic, np.float64)
    train_idx, val_idx = split_indices(labels.images)
    rng = np.random.default_rng(args.seed)
    if args.limit and args.limit < len(train_idx):
        train_idx = np.sort(rng.choice(train_idx, args.limit, replace=False))
    if args.val_limit and args.val_limit < len(val_idx):
        val_idx = np.sort(rng.choice(val_idx, args.val_limit, replace=False))
    # the held-out part of the training photos, by whole sessions (a second hash of the session names)
    held = np.array(
        [is_val_session(session_of(labels.images[i]), seed=1000 + args.seed, fraction=0.2) for i in train_idx]
    )
    if held.all() or not held.any():
        held = np.arange(len(train_idx)) % 5 == 0
    fit_idx, hold_idx = train_idx[~held], train_idx[held]

    fx = FeatureExtractor(args.model, threads=args.threads)
    cache_dir = Path(args.cache_dir).expanduser() if args.cache_dir else None
    key = cache_key(fx.version, data / "labels.csv", len(labels.images), args.seed, args.input_blur, fx.dim)
    feats = photo_features(images, np.concatenate([train_idx, val_idx]), fx, args.seed, args.input_blur, cache_dir, key)
    f_train, f_val = feats[: len(train_idx)], feats[len(train_idx) :]
    f_fit, f_hold = f_train[~held], f_train[held]
    y_fit, y_hold, y_train, y_val = y_all[fit_idx], y_all[hold_idx], y_all[train_idx], y_all[val_idx]
    median = float(np.median(y_train))
    t_feat = time.time() - t0

    columns = None
    if args.features == "no-low-level":
        columns = np.setdiff1d(np.arange(fx.dim), low_level_columns(args.model, fx))
    w_ranks, w_invs, hiddens = ([float(v) for v in part.split(",")] for part in args.grid.split(";"))
    base_hold = evaluate(f_hold[..., fx.score_index].astype(np.float64), y_hold, median)
    rows = []
    for hidden in hiddens:
        for w_rank in w_ranks:
            for w_inv in w_invs:
                head = fit_head(
                    f_fit,
                    y_fit,
                    fx.score_index,
                    w_rank,
                    w_inv,
                    int(hidden),
                    args.epochs,
                    args.seed,
                    lr=args.lr,
                    median=median,
                    columns=columns,
                )
                r = {
                    "hidden": int(hidden),
                    "w_rank": w_rank,
                    "w_inv": w_inv,
                    "held_out": evaluate(predict(head, f_hold), y_hold, median),
                }
                rows.append(r)
                print(json.dumps(r), file=sys.stderr, flush=True)
    best = choose(rows, base_hold)
    head = fit_head(
        f_train,
        y_train,
        fx.score_index,
        best["w_rank"],
        best["w_inv"],
        best["hidden"],
        args.epochs,
        args.seed,
        lr=args.lr,
        median=median,
        columns=columns,
    )
    val_head = evaluate(predict(head, f_val), y_val, median)
    val_model = evaluate(f_val[..., fx.score_index].astype(np.float64), y_val, median)
    chosen = {
        "features": args.features,
        "hidden": best["hidden"],
        "w_rank": best["w_rank"],
        "w_inv": best["w_inv"],
        "w_reg": 1.0,
        "margin": 0.1,
        "tau": 0.05,
        "epochs": args.epochs,
        "lr": args.lr,
        "weight_decay": 0.05,
        "rule": f"max held-out pairwise accuracy with SRCC >= model - {SRCC_SLACK} and artefact change / spread "
        "<= the model's",
    }
    doc = readout_doc(
        head,
        fx,
        {
            "fitted_on": f"PARA training split: {len(train_idx)} photos (seed {args.seed}), weights chosen on "
            f"{len(hold_idx)} held-out training photos, refitted on all {len(train_idx)}",
            "pipeline": PIPELINE,
            "input_blur_sigma": args.input_blur,
            "common_side": int(round(ZOOM[0] * images.shape[1])),
            "seed": args.seed,
            "chosen": chosen,
            "median": median,
            "held_out_model": base_hold,
            "held_out_best": best["held_out"],
            "val_head": val_head,
            "val_model": val_model,
        },
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, separators=(",", ":")) + "\n")
    print(
        json.dumps(
            {
                "out": str(out),
                "model_version": fx.version,
                "train_photos": len(train_idx),
                "held_out_photos": len(hold_idx),
                "val_photos": len(val_idx),
                "chosen": chosen,
                "held_out": {"model": base_hold, "head": best["held_out"]},
                "val": {"model": val_model, "head": val_head},
                "seconds": {"features": round(t_feat, 1), "total": round(time.time() - t0, 1)},
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
