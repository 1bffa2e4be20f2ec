"""`vantage score IMAGE... [--json] [--aesthetic-model PATH]`: rating, overall score and attributes of each image."""
from __future__ import annotations

import json
from pathlib import Path

from server.errors import VantageError

HELP = "score images for aesthetics (rating, overall score, attributes)"


def add_arguments(parser) -> None:
    parser.add_argument("images", nargs="+", metavar="IMAGE", help="image files (JPEG, PNG, ...)")
    parser.add_argument("--json", action="store_true", help="print one JSON document instead of a table")
    parser.add_argument("--aesthetic-model", metavar="PATH", default=None,
                        help="a plug-in ONNX model with the Vantage contract metadata (default: the bundled model)")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime threads (default: all cores)")
    parser.add_argument("--batch-size", type=int, default=32)


def read_rgb(path: str | Path):
    import cv2

    p = Path(path)
    if not p.is_file():
        raise VantageError(f"image {p} does not exist")
    bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if bgr is None:
        raise VantageError(f"cannot read {p} as an image (JPEG, PNG, TIFF, WebP, BMP are supported)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def run(args) -> int:
    from server.pipeline.aesthetics import load_scorer

    if args.batch_size < 1:
        raise VantageError("--batch-size must be at least 1")
    images = [read_rgb(p) for p in args.images]
    scorer = load_scorer(args.aesthetic_model, threads=args.threads)
    results = scorer.score(images, batch_size=args.batch_size)
    if args.json:
        doc = {"format": "vantage.scores/1", "model": scorer.name, "version": scorer.version,
               "images": [{"image": str(p), **a.to_json()} for p, a in zip(args.images, results)]}
        print(json.dumps(doc, indent=1))
        return 0
    print(f"model: {scorer.name} ({scorer.version})")
    for path, a in zip(args.images, results):
        print(f"\n{path}\n  rating {a.rating}/10   overall {a.overall:.3f}   content {a.content}")
        for name, value in a.attributes.items():
            bar = "+" * round(max(0.0, value) * 10) if value >= 0 else "-" * round(-value * 10)
            extra = f"   (contributes {a.contributions[name]:+.3f})" if a.contributions and name in a.contributions else ""
            print(f"  {name:18s} {value:+.2f} {bar:10s}{extra}")
    return 0
