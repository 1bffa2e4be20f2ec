"""Fit the content-adaptive blend of the learned score with the named attributes, on the validation split only.

    python -m models.fit_blend --data ../shared/data/para-train --model server/pipeline/aesthetics/models/aesthetic.onnx

overall = model_score + bias[c] + sum_k w[c, k] * attribute_k, with c the content type (portrait / landscape /
architecture / other, decided from the image). Weights: ridge regression of the residual (human score - model score,
both on [0, 1]) on the attributes; each content type's weights are shrunk towards the weights fitted on all images
(ridge towards them), so a rare type cannot run off. The blend is judged by session-grouped 6-fold cross-validation
inside the validation split (fit on 5/6 of the sessions, predict the rest) and kept only if the out-of-fold SRCC beats
the model alone by at least 0.002; the decision and the numbers are written to <model>.blend.json beside the model (the
scorer reads it).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from models.para_data import SPLIT_CSV, session_of

CONTENT_TYPES = ("portrait", "landscape", "architecture", "other")
MIN_GAIN = 0.002


def _ridge(X: np.ndarray, r: np.ndarray, lam: float, prior: np.ndarray | None = None) -> np.ndarray:
    reg = lam * np.eye(X.shape[1])
    if prior is None:
        prior = np.zeros(X.shape[1])
        reg[0, 0] = 1e-6  # the global bias is (nearly) free; a content type's bias is shrunk towards it
    return np.linalg.solve(X.T @ X + reg, X.T @ r + reg @ prior)


def fit(X: np.ndarray, r: np.ndarray, kinds: np.ndarray, lam_all: float = 5.0, lam_type: float = 50.0) -> dict:
    """Weights per content type ('all' plus each type seen >= 30 times). X includes a leading column of ones."""
    w_all = _ridge(X, r, lam_all)
    weights = {"all": w_all}
    for c in CONTENT_TYPES:
        m = kinds == c
        if m.sum() >= 30:
            weights[c] = _ridge(X[m], r[m], lam_type, prior=w_all)
    return weights


def predict(weights: dict, X: np.ndarray, kinds: np.ndarray) -> np.ndarray:
    out = np.empty(len(X))
    for i, c in enumerate(kinds):
        out[i] = X[i] @ weights.get(c, weights["all"])
    return out


def _read_rgb(path: Path) -> np.ndarray:
    import cv2

    bgr = cv2.imread(str(path))
    if bgr is None:
        raise FileNotFoundError(f"cannot read the image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _val_attributes(data: Path, names: list[str], cache: Path | None) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Attributes and content type of every validation image (model-independent, so cached between fits)."""
    from tqdm import tqdm

    from server.pipeline.aesthetics.attributes import ATTRIBUTES, analyse, compute_attributes, content_type

    if cache and cache.exists():
        z = np.load(cache, allow_pickle=False)
        if list(z["names"]) == names and list(z["attr_names"]) == list(ATTRIBUTES):
            return list(z["attr_names"]), z["feats"], z["kinds"]
    rows: list[list[float]] = []
    kind_names: list[str] = []
    attr_names: list[str] = []
    for n in tqdm(names, desc="attributes", file=sys.stderr, mininterval=5):
        img = _read_rgb(data / n)
        a = analyse(img)
        attrs = compute_attributes(img, a)
        attr_names = attr_names or list(attrs)
        rows.append([attrs[k] for k in attr_names])
        kind_names.append(content_type(a))
    feats, kinds = np.asarray(rows, np.float32), np.asarray(kind_names)
    if cache:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cache, names=np.asarray(names), attr_names=np.asarray(attr_names), feats=feats, kinds=kinds)
    return attr_names, feats, kinds


def main(argv: list[str] | None = None) -> int:
    from scipy.stats import pearsonr, spearmanr

    from server.pipeline.aesthetics import load_scorer

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--model", default="server/pipeline/aesthetics/models/aesthetic.onnx")
    ap.add_argument("--split", default=str(SPLIT_CSV))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--cache",
        default=str(Path.home() / ".cache" / "vantage" / "val_attributes.npz"),
        help="cache of the validation attributes (they do not depend on the model)",
    )
    args = ap.parse_args(argv)

    rows = list(csv.DictReader(open(args.split, newline="")))
    names = [r["image"] for r in rows]
    y = (np.array([float(r["score"]) for r in rows]) - 1.0) / 4.0
    data = Path(args.data)
    attr_names, feats, kinds = _val_attributes(data, names, Path(args.cache) if args.cache else None)
    scorer = load_scorer(args.model, threads=args.threads, use_blend=False)
    batches = []
    for i in range(0, len(names), 128):
        imgs = [_read_rgb(data / n) for n in names[i : i + 128]]
        batches.append(scorer.model.raw(imgs, 64))
    raw = np.concatenate(batches)
    m = scorer.model.to_unit(raw).astype(np.float64)
    extras = scorer._extras(raw)
    if "quality" in extras:  # the learned quality head, as the scorer reports it
        attr_names = attr_names + ["technical_quality"]
        feats = np.hstack([feats, (2 * extras["quality"] - 1)[:, None]])
    X = np.hstack([np.ones((len(m), 1)), feats.astype(np.float64)])
    r = y - m
    sessions = np.array([session_of(n) for n in names])
    uniq = np.array(sorted(set(sessions)))
    rng = np.random.default_rng(0)
    fold_of = dict(zip(rng.permutation(uniq), np.arange(len(uniq)) % 6))
    folds = np.array([fold_of[s] for s in sessions])
    oof = np.empty(len(m))
    for f in range(6):
        te = folds == f
        w = fit(X[~te], r[~te], kinds[~te])
        oof[te] = m[te] + predict(w, X[te], kinds[te])
    s_model, s_blend = float(spearmanr(m, y)[0]), float(spearmanr(oof, y)[0])
    kept = s_blend >= s_model + MIN_GAIN
    w = fit(X, r, kinds)
    per_type = {c: int((kinds == c).sum()) for c in CONTENT_TYPES}
    attr_srcc = {k: round(float(spearmanr(X[:, j + 1], y)[0]), 4) for j, k in enumerate(attr_names)}
    doc = {
        "format": "vantage.aesthetic_blend/1",
        "model_version": scorer.model.contract.version,
        "kept": bool(kept),
        "rule": f"kept only if the session-grouped 6-fold out-of-fold SRCC beats the model alone by >= {MIN_GAIN}",
        "val_n": len(m),
        "val_srcc_model": round(s_model, 4),
        "val_srcc_blend_oof": round(s_blend, 4),
        "val_plcc_model": round(float(pearsonr(m, y)[0]), 4),
        "val_plcc_blend_oof": round(float(pearsonr(oof, y)[0]), 4),
        "content_counts": per_type,
        "attribute_srcc": attr_srcc,
        "weights": {
            c: {"bias": round(float(v[0]), 5), **{k: round(float(v[j + 1]), 5) for j, k in enumerate(attr_names)}}
            for c, v in w.items()
        },
    }
    out = Path(args.model).with_name(Path(args.model).stem + ".blend.json")
    out.write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps({k: doc[k] for k in ("kept", "val_srcc_model", "val_srcc_blend_oof", "content_counts")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
