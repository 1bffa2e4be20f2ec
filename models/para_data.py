"""PARA data for the aesthetics model: a decoded uint8 cache and a fixed, seeded validation split by PARA session.

PARA photos come in sessions (`images/<session>/<name>.jpg`); photos of one session were rated together and often share
a shooter and a subject, so the split holds out whole sessions: a validation image never has a sibling in training.
The split is a pure function of the session names and the seed (sha256 of "seed:session"), so it is reproducible without
storing a file; `models/para_val_split.csv` records it anyway for the benchmark.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

VAL_FRACTION = 0.10
SPLIT_SEED = 0
SPLIT_CSV = Path(__file__).resolve().parent / "para_val_split.csv"
DEFAULT_CACHE = Path.home() / ".cache" / "vantage" / "para160.npy"  # decoded 160-px photos, shared by the scripts


@dataclass
class Labels:
    """Rows of a PARA labels.csv (paths relative to the data root)."""

    images: list[str]
    aesthetic: np.ndarray  # (N,) float32, 1..5
    quality: np.ndarray  # (N,) float32, 1..5


def read_labels(data_dir: str | Path) -> Labels:
    """labels.csv columns: image, aesthetic_mean, quality_mean (quality falls back to aesthetic when absent)."""
    path = Path(data_dir) / "labels.csv"
    images, aes, qual = [], [], []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            images.append(row["image"])
            a = float(row["aesthetic_mean"])
            aes.append(a)
            qual.append(float(row.get("quality_mean") or a))
    return Labels(images, np.asarray(aes, np.float32), np.asarray(qual, np.float32))


def session_of(image: str) -> str:
    """The PARA session of an image path (its parent folder name)."""
    parts = Path(image).parts
    return parts[-2] if len(parts) >= 2 else ""


def is_val_session(session: str, seed: int = SPLIT_SEED, fraction: float = VAL_FRACTION) -> bool:
    """Deterministic session-level assignment: hash the session name with the seed into [0, 1)."""
    h = hashlib.sha256(f"{seed}:{session}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2**64 < fraction


def split_indices(
    images: list[str], seed: int = SPLIT_SEED, fraction: float = VAL_FRACTION
) -> tuple[np.ndarray, np.ndarray]:
    """(train indices, validation indices) for a list of image paths, whole sessions on one side."""
    val = np.array([is_val_session(session_of(p), seed, fraction) for p in images], bool)
    return np.flatnonzero(~val), np.flatnonzero(val)


def decode(path: str | Path, size: int) -> np.ndarray:
    """An image file as RGB uint8 (size, size, 3); INTER_AREA when shrinking."""
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot decode {path}")
    if bgr.shape[:2] != (size, size):
        interp = cv2.INTER_AREA if bgr.shape[0] > size else cv2.INTER_LINEAR
        bgr = cv2.resize(bgr, (size, size), interpolation=interp)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def build_cache(
    data_dir: str | Path, cache_path: str | Path, size: int = 160, labels: Labels | None = None
) -> np.ndarray:
    """Decode every labelled image once into a (N, size, size, 3) uint8 .npy (memory-mapped on later loads)."""
    from tqdm import tqdm

    data_dir, cache_path = Path(data_dir), Path(cache_path)
    labels = labels or read_labels(data_dir)
    n = len(labels.images)
    if cache_path.exists():
        arr = np.load(cache_path, mmap_mode="r")
        if arr.shape == (n, size, size, 3):
            return arr
    cache_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache_path.with_suffix(".tmp.npy")
    arr = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(n, size, size, 3))
    for i, name in enumerate(tqdm(labels.images, desc="decode PARA", unit="img")):
        arr[i] = decode(data_dir / name, size)
    arr.flush()
    del arr
    tmp.replace(cache_path)
    return np.load(cache_path, mmap_mode="r")


def write_split_csv(data_dir: str | Path, out: str | Path = SPLIT_CSV) -> Path:
    """The validation split as a benchmark CSV (image, score = aesthetic mean, quality)."""
    labels = read_labels(data_dir)
    _, val = split_indices(labels.images)
    out = Path(out)
    with open(out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "score", "quality"])
        for i in val:
            w.writerow([labels.images[i], f"{labels.aesthetic[i]:.6f}", f"{labels.quality[i]:.6f}"])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="decode PARA into a uint8 cache and write the validation split CSV")
    ap.add_argument("--data", required=True)
    ap.add_argument("--cache", default=str(DEFAULT_CACHE))
    ap.add_argument("--size", type=int, default=160)
    args = ap.parse_args(argv)
    labels = read_labels(args.data)
    tr, va = split_indices(labels.images)
    print(
        f"{len(labels.images)} images, {len(tr)} train, {len(va)} val, "
        f"{len({session_of(labels.images[i]) for i in va})} val sessions"
    )
    write_split_csv(args.data)
    build_cache(args.data, args.cache, args.size, labels)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
