"""Fit the `naturalness` read-out (natural-scene statistics -> PARA mean score) on PARA's training split.

    python -m models.fit_naturalness --data ../shared/data/para-train --out
    server/pipeline/aesthetics/models/aesthetic.naturalness.json

Features: server/pipeline/aesthetics/naturalness.py (BRISQUE + exposure / colour / sharpness statistics) of each photo
at the attributes' working size. Read-out: standardisation, MLP F-64-64-1 (GELU), smooth-L1 on the aesthetic mean,
AdamW, seeded. PARA has few badly noisy or dark photos, so a read-out fitted on it alone learns "more high frequencies =
sharper = better" and rewards noise; as for the CNN (RankIQA-style), a random degradation of some training photos (blur,
a black block, under-exposure, sensor noise: train_aesthetic.degrade) must score lower than the photo (a pairwise
hinge). Only training-split photos are used to fit; the validation SRCC is printed for the record, never used to choose.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from models.para_data import DEFAULT_CACHE, build_cache, read_labels, split_indices
from server.pipeline.aesthetics.naturalness import FEATURE_NAMES, FORMAT, nss_features


def features_of(images: np.ndarray, cache: Path | None = None) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, F) features, cached on disk (they take a few minutes for PARA)."""
    from tqdm import tqdm

    if cache and cache.exists():
        z = np.load(cache)
        if z.shape == (len(images), len(FEATURE_NAMES)):
            return z
    out = np.empty((len(images), len(FEATURE_NAMES)), np.float64)
    for i in tqdm(range(len(images)), desc="NSS features", unit="img", file=sys.stderr, mininterval=5):
        out[i] = nss_features(np.asarray(images[i]))
    if cache:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.save(cache, out)
    return out


def degraded_features(images: np.ndarray, seed: int = 0) -> np.ndarray:
    """Features of a random strong degradation of each (N, H, W, 3) uint8 photo (the CNN's training degradations)."""
    import torch
    from tqdm import tqdm

    from models.train_aesthetic import degrade

    gen = torch.Generator().manual_seed(seed)
    out = np.empty((len(images), len(FEATURE_NAMES)), np.float64)
    for i in tqdm(range(0, len(images), 64), desc="degraded copies", file=sys.stderr, mininterval=5):
        x = torch.from_numpy(np.ascontiguousarray(images[i : i + 64])).permute(0, 3, 1, 2).float() / 255.0
        bad = (degrade(x, gen).permute(0, 2, 3, 1).contiguous().numpy() * 255.0 + 0.5).clip(0, 255).astype(np.uint8)
        for j, img in enumerate(bad):
            out[i + j] = nss_features(img)
    return out


def fit_readout(
    X: np.ndarray,
    y: np.ndarray,
    seed: int = 0,
    hidden: int = 64,
    epochs: int = 60,
    weight_decay: float = 1e-2,
    pairs: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict:
    """Train the MLP on (X, y) and return the read-out document (weights as lists, for a JSON file).

    pairs = (features of photos, features of their degraded copies): each copy must score >= 0.3 below its photo."""
    import torch
    from torch import nn

    torch.manual_seed(seed)
    mean, std = X.mean(0), X.std(0) + 1e-6
    xt = torch.tensor((X - mean) / std, dtype=torch.float32)
    yt = torch.tensor(y, dtype=torch.float32)
    net = nn.Sequential(
        nn.Linear(X.shape[1], hidden), nn.GELU("tanh"), nn.Linear(hidden, hidden), nn.GELU("tanh"), nn.Linear(hidden, 1)
    )
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=weight_decay)
    gen = torch.Generator().manual_seed(seed)
    if pairs is not None:
        good = torch.tensor((pairs[0] - mean) / std, dtype=torch.float32)
        bad = torch.tensor((pairs[1] - mean) / std, dtype=torch.float32)
    for _ in range(epochs):
        perm = torch.randperm(len(xt), generator=gen)
        for b in range(0, len(xt), 256):
            i = perm[b : b + 256]
            loss = nn.functional.smooth_l1_loss(net(xt[i])[:, 0], yt[i])
            if pairs is not None:
                k = torch.randint(0, len(good), (64,), generator=gen)
                loss = loss + 0.5 * nn.functional.softplus(-(net(good[k]) - net(bad[k]) - 0.3) / 0.1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        pred = net(xt)[:, 0].numpy().astype(np.float64)
    linears = [m for m in net if isinstance(m, nn.Linear)]
    return {
        "format": FORMAT,
        "features": list(FEATURE_NAMES),
        "feature_mean": mean.tolist(),
        "feature_std": std.tolist(),
        "layers": [
            [m.weight.detach().double().numpy().tolist(), m.bias.detach().double().numpy().tolist()] for m in linears
        ],
        "centre": float(np.median(pred)),
        "spread": float(pred.std()),
    }


def main(argv: list[str] | None = None) -> int:
    from scipy.stats import spearmanr

    from server.pipeline.aesthetics.naturalness import NaturalnessReadout

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="PARA folder with labels.csv and images/")
    ap.add_argument("--out", default="server/pipeline/aesthetics/models/aesthetic.naturalness.json")
    ap.add_argument(
        "--cache", default=str(DEFAULT_CACHE), help="decoded 160-px uint8 image cache (the one models.para_data writes)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--degraded", type=int, default=4000, help="training photos that get a degraded copy (0 = none)")
    ap.add_argument("--limit", type=int, default=0, help="use only this many images (for tests)")
    args = ap.parse_args(argv)

    labels = read_labels(args.data)
    images = build_cache(args.data, Path(args.cache), 160, labels)
    n = len(labels.images) if not args.limit else min(args.limit, len(labels.images))
    feats = features_of(
        images[:n], Path(args.cache).with_name(Path(args.cache).stem + "_nss.npy") if not args.limit else None
    )
    y = np.asarray(labels.aesthetic[:n], np.float64)
    train_idx, val_idx = split_indices(labels.images[:n])
    if len(train_idx) < 8:
        train_idx = np.arange(n)
    pairs = None
    if args.degraded:
        rng = np.random.default_rng(args.seed)
        picked = np.sort(rng.choice(train_idx, min(args.degraded, len(train_idx)), replace=False))
        cache = Path(args.cache).with_name(Path(args.cache).stem + f"_nss_degraded{len(picked)}_s{args.seed}.npy")
        bad = np.load(cache) if cache.exists() and not args.limit else degraded_features(images[picked], args.seed)
        if not args.limit:
            np.save(cache, bad)
        pairs = (feats[picked], bad)
    doc = fit_readout(feats[train_idx], y[train_idx], args.seed, epochs=args.epochs, pairs=pairs)
    readout = NaturalnessReadout(doc)
    s_train = float(spearmanr(readout.predict_mean(feats[train_idx]), y[train_idx])[0])
    s_val = float(spearmanr(readout.predict_mean(feats[val_idx]), y[val_idx])[0]) if len(val_idx) > 2 else float("nan")
    doc.update(
        {
            "fitted_on": f"PARA training split ({len(train_idx)} photos, {args.degraded} with a degraded copy), "
            f"seed {args.seed}, {args.epochs} epochs",
            "train_srcc": round(s_train, 4),
            "val_srcc": round(s_val, 4),
        }
    )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc) + "\n")
    print(json.dumps({"out": args.out, "train_srcc": doc["train_srcc"], "val_srcc": doc["val_srcc"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
