"""Aesthetics benchmark: rank correlation of the scorer with human scores, and its throughput.

    python -m benchmarks.aesthetics --labels models/para_val_split.csv --root ../shared/data/para-train
    [--aesthetic-model PATH]

CSV columns: image,score (paths relative to --root). Prints one JSON object: n, srcc, plcc (of `overall`), model_srcc
(the learned score alone), images_per_second (the full scorer, model + attributes, batch 32 at the model's input size),
model_images_per_second (the model alone, same batch; each the median of ``--timing-rounds`` interleaved 3-second
rounds, with every round's figure beside it: this VM's speed flickers by a third from second to second), model,
attributes_only_srcc (the best single named attribute) and attributes_srcc (each attribute). Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np


def read_labels(path: str | Path) -> tuple[list[str], np.ndarray]:
    names, scores = [], []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if not reader.fieldnames or "image" not in reader.fieldnames or "score" not in reader.fieldnames:
            raise SystemExit(f"{path}: the labels CSV needs the columns image,score")
        for row in reader:
            names.append(row["image"])
            scores.append(float(row["score"]))
    return names, np.asarray(scores, np.float64)


def load_rgb(path: Path) -> np.ndarray:
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SystemExit(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def throughput(fn, images: list[np.ndarray], batch: int, min_seconds: float = 3.0) -> float:
    """Images per second of fn(batch of images), repeated for at least min_seconds after one warm-up call."""
    chunk = images[:batch]
    fn(chunk)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < min_seconds or n < 2 * batch:
        fn(chunk)
        n += len(chunk)
    return n / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    import cv2
    from scipy.stats import pearsonr, spearmanr
    from tqdm import tqdm

    from server.pipeline.aesthetics import ATTRIBUTES, load_scorer

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--labels", required=True, help="CSV with columns image,score")
    ap.add_argument("--root", required=True, help="folder the image paths are relative to")
    ap.add_argument("--aesthetic-model", default=None, help="plug-in ONNX model (default: the bundled one)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--limit", type=int, default=0, help="only the first N rows")
    ap.add_argument("--timing-rounds", type=int, default=5, help="interleaved timing rounds (the median is printed)")
    args = ap.parse_args(argv)

    names, target = read_labels(args.labels)
    if args.limit:
        names, target = names[: args.limit], target[: args.limit]
    root = Path(args.root)
    scorer = load_scorer(args.aesthetic_model, threads=args.threads)
    overall: list[float] = []
    model_only: list = []  # (model_score: None for a plug-in model without one)
    attrs: dict[str, list[float]] = {k: [] for k in ATTRIBUTES}
    bs = args.batch_size
    for i in tqdm(range(0, len(names), bs), desc="score", unit="batch", file=sys.stderr):
        imgs = [load_rgb(root / n) for n in names[i : i + bs]]
        for a in scorer.score(imgs, batch_size=bs):
            overall.append(a.overall)
            model_only.append(a.model_score)
            for k in ATTRIBUTES:
                attrs[k].append(a.attributes.get(k, 0.0))

    def corr(x) -> tuple[float, float]:
        x = np.asarray(x, np.float64)
        if len(x) < 3 or np.std(x) == 0:
            return 0.0, 0.0
        return float(spearmanr(x, target)[0]), float(pearsonr(x, target)[0])

    srcc, plcc = corr(overall)
    attr_srcc = {k: round(corr(v)[0], 4) for k, v in attrs.items()}
    best = max(attr_srcc, key=lambda k: attr_srcc[k])

    h, w = scorer.input_size
    sample = [cv2.resize(load_rgb(root / n), (w, h), interpolation=cv2.INTER_AREA) for n in names[:bs]]
    while len(sample) < bs:
        sample += sample[: bs - len(sample)]
    print("timing ...", file=sys.stderr)
    rounds_full, rounds_model = [], []
    for _ in range(max(1, args.timing_rounds)):
        rounds_full.append(throughput(lambda b: scorer.score(b, batch_size=bs), sample, bs))
        rounds_model.append(throughput(lambda b: scorer.model_scores(b, batch_size=bs), sample, bs))
    ips_full, ips_model = float(np.median(rounds_full)), float(np.median(rounds_model))
    model_path = Path(args.aesthetic_model) if args.aesthetic_model else scorer.model.path
    print(
        json.dumps(
            {
                "n": len(names),
                "srcc": round(srcc, 4),
                "plcc": round(plcc, 4),
                "model_srcc": round(corr(model_only)[0], 4),
                "images_per_second": round(ips_full, 1),
                "model_images_per_second": round(ips_model, 1),
                "images_per_second_rounds": [round(v, 1) for v in rounds_full],
                "model_images_per_second_rounds": [round(v, 1) for v in rounds_model],
                "model": f"{scorer.name} {scorer.version}",
                "model_file": model_path.name,
                "model_mb": round(model_path.stat().st_size / 2**20, 2),
                "input_size": [h, w],
                "attributes_only_srcc": attr_srcc[best],
                "best_attribute": best,
                "attributes_srcc": attr_srcc,
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
