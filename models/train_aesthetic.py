"""Train the bundled aesthetics model on PARA and export it to ONNX.

    python -m models.train_aesthetic --data ../shared/data/para-train --out
    server/pipeline/aesthetics/models/aesthetic.onnx

Seeded and resumable (`--resume` continues from the last epoch checkpoint in --workdir). Losses:
- regression (smooth L1) of the aesthetic mean and the quality mean;
- an in-batch pairwise ranking loss (logistic, on every pair whose labels differ), because SRCC is the metric;
- a RankIQA-style auxiliary ranking (Liu et al., ICCV 2017): a few images of every batch get a random synthetic
  degradation (blur, a blacked-out block, under-exposure, noise) and the model is asked to score the degraded copy lower
  than the original.
Augmentation: horizontal flips, and with `--crop-min F < 1` a mild random crop (each side keeps F..100 % of the 160-px
photo, then resized to the model size; always a down-scale, so sharpness is not changed). Colour jitter is never used:
colour and light are what raters judge.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from models.aesthetic_net import AestheticNet
from models.para_data import build_cache, read_labels, split_indices

SCORE_RANGE = (1.0, 5.0)
MODEL_NAME = "vantage-aesthetic"


def srcc_plcc(pred: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    from scipy.stats import pearsonr, spearmanr

    if len(pred) < 3 or np.std(pred) == 0 or np.std(target) == 0:
        return 0.0, 0.0
    return float(spearmanr(pred, target)[0]), float(pearsonr(pred, target)[0])


def resized(images: np.ndarray, size: int) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, size, size, 3) uint8 with INTER_AREA."""
    import cv2
    from tqdm import tqdm

    if images.shape[1] == size:
        return np.ascontiguousarray(images)
    out = np.empty((len(images), size, size, 3), np.uint8)
    for i in tqdm(range(len(images)), desc=f"resize to {size}", unit="img", file=sys.stderr, mininterval=2):
        out[i] = cv2.resize(images[i], (size, size), interpolation=cv2.INTER_AREA)
    return out


def normalise(x01: torch.Tensor) -> torch.Tensor:
    mean = torch.tensor(AestheticNet.MEAN).view(1, 3, 1, 1)
    std = torch.tensor(AestheticNet.STD).view(1, 3, 1, 1)
    return (x01 - mean) / std


def to_input(batch_u8: torch.Tensor) -> torch.Tensor:
    """(N, S, S, 3) uint8 -> (N, 3, S, S) float in [0, 1], channels-last memory (fast on CPU)."""
    return batch_u8.permute(0, 3, 1, 2).float().div_(255.0).contiguous(memory_format=torch.channels_last)


def random_crops(src_u8: torch.Tensor, size: int, crop_min: float, gen: torch.Generator) -> torch.Tensor:
    """(N, H, W, 3) uint8 source photos -> (N, 3, size, size) float in [0, 1]: a random crop of each (side F..1 of the
    photo, F >= crop_min, aspect within +-7 %), bilinearly resized to `size` (a down-scale of at most H/size)."""
    x = src_u8.permute(0, 3, 1, 2).float().div_(255.0)
    n = len(x)
    fx = crop_min + (1 - crop_min) * torch.rand(n, generator=gen)
    fy = (fx * (0.93 + 0.14 * torch.rand(n, generator=gen))).clamp(min=crop_min, max=1.0)
    cx = (1 - fx) * (2 * torch.rand(n, generator=gen) - 1)
    cy = (1 - fy) * (2 * torch.rand(n, generator=gen) - 1)
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0], theta[:, 0, 2], theta[:, 1, 1], theta[:, 1, 2] = fx, cx, fy, cy
    grid = F.affine_grid(theta, [n, 3, size, size], align_corners=False)
    out = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out.clamp_(0, 1).contiguous(memory_format=torch.channels_last)


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    r = max(1, int(math.ceil(2.5 * sigma)))
    t = torch.arange(-r, r + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    c = x.shape[1]
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="reflect"), k.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
    return F.conv2d(F.pad(x, (0, 0, r, r), mode="reflect"), k.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)


def degrade(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """A random strong degradation of each image (N, 3, S, S) in [0, 1]; varied so that no single test setting is
    taught."""
    out = x.clone()
    n, _, h, w = x.shape
    kinds = torch.randint(0, 4, (n,), generator=gen)
    for i in range(n):
        u = float(torch.rand((), generator=gen))
        xi = out[i : i + 1]
        if kinds[i] == 0:  # blur, sigma 1.5..5 px at the model size
            out[i : i + 1] = gaussian_blur(xi, 1.5 + 3.5 * u)
        elif kinds[i] == 1:  # a black (or grey) block covering 20..45 % of the frame
            area = 0.20 + 0.25 * u
            bh = int(h * min(1.0, math.sqrt(area) * (0.7 + 0.6 * float(torch.rand((), generator=gen)))))
            bw = min(w, int(area * h * w / max(bh, 1)))
            y0 = int(torch.randint(0, h - bh + 1, (), generator=gen))
            x0 = int(torch.randint(0, w - bw + 1, (), generator=gen))
            out[i, :, y0 : y0 + bh, x0 : x0 + bw] = 0.0 if float(torch.rand((), generator=gen)) < 0.8 else 0.5
        elif kinds[i] == 2:  # under-exposure: 1.5 to 4 stops darker in linear light
            gain = 2.0 ** -(1.5 + 2.5 * u)
            lin = xi.pow(2.2) * gain
            out[i : i + 1] = lin.pow(1 / 2.2)
        else:  # sensor noise
            sigma = 0.06 + 0.12 * u
            out[i : i + 1] = (xi + sigma * torch.randn(xi.shape, generator=gen)).clamp(0, 1)
    return out.contiguous(memory_format=torch.channels_last)


def pairwise_rank_loss(
    pred: torch.Tensor, target: torch.Tensor, scale: float = 0.25, min_gap: float = 0.05
) -> torch.Tensor:
    """Logistic loss on every pair (i, j) with target_i - target_j > min_gap: softplus(-(pred_i - pred_j) / scale)."""
    dt = target[:, None] - target[None, :]
    dp = pred[:, None] - pred[None, :]
    mask = dt > min_gap
    if not mask.any():
        return pred.sum() * 0.0
    return F.softplus(-dp[mask] / scale).mean()


@torch.no_grad()
def predict(model: torch.nn.Module, images_u8: torch.Tensor, batch: int = 128) -> np.ndarray:
    model.eval()
    out = []
    for i in range(0, len(images_u8), batch):
        out.append(model(normalise(to_input(images_u8[i : i + batch]))))
    return torch.cat(out).numpy() if out else np.zeros((0, 2), np.float32)


def export_onnx(model: torch.nn.Module, path: str | Path, size: int, extra_meta: dict | None = None) -> Path:
    """Export with the Vantage plug-in contract in the ONNX metadata (see docs/aesthetics.md)."""
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    dummy = torch.zeros(1, 3, size, size)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter: exact, and fine for a plain CNN
        torch.onnx.export(
            model,
            (dummy,),
            str(path),
            input_names=["image"],
            output_names=["scores"],
            opset_version=17,
            dynamic_axes={"image": {0: "batch"}, "scores": {0: "batch"}},
            dynamo=False,
        )
    proto = onnx.load(str(path))
    meta = {
        "vantage.contract": "1",
        "vantage.name": MODEL_NAME,
        "vantage.input_size": f"{size},{size}",
        "vantage.layout": "NCHW",
        "vantage.color_order": "RGB",
        "vantage.scale": "0.00392156862745098",
        "vantage.mean": ",".join(str(v) for v in AestheticNet.MEAN),
        "vantage.std": ",".join(str(v) for v in AestheticNet.STD),
        "vantage.resize": "squash",
        "vantage.output_kind": "score",
        "vantage.score_range": f"{SCORE_RANGE[0]},{SCORE_RANGE[1]}",
        "vantage.score_index": "0",
        "vantage.outputs": "aesthetic_mean,quality_mean",
    }
    meta.update({k: str(v) for k, v in (extra_meta or {}).items()})
    del proto.metadata_props[:]
    for k, v in meta.items():
        proto.metadata_props.add(key=k, value=v)
    proto.producer_name = "vantage models.train_aesthetic"
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))
    return path


def load_data(args) -> tuple[torch.Tensor, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(images at the model size, the 160-px source photos (memory-mapped) for crops, labels, train and validation
    indices)."""
    labels = read_labels(args.data)
    n = len(labels.images)
    cache = Path(args.cache) if args.cache else Path(args.workdir) / "images160.npy"
    images = build_cache(args.data, cache, 160, labels)
    small_path = cache.with_name(cache.stem + f"_{args.size}.npy")
    if small_path.exists() and np.load(small_path, mmap_mode="r").shape == (n, args.size, args.size, 3):
        small = np.load(small_path)
    else:
        small = resized(np.asarray(images), args.size)
        np.save(small_path, small)
    y = np.stack([labels.aesthetic, labels.quality], 1).astype(np.float32)
    train_idx, val_idx = split_indices(labels.images)
    if args.limit:
        rng = np.random.default_rng(args.seed)
        train_idx = np.sort(rng.permutation(train_idx)[: args.limit])
        val_idx = val_idx[: max(4, args.limit // 4)] if len(val_idx) else train_idx[:4]
    return torch.from_numpy(small), images, y, train_idx, val_idx


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="PARA folder with labels.csv and images/ (required unless --export-only)")
    ap.add_argument("--out", default="server/pipeline/aesthetics/models/aesthetic.onnx", help="ONNX file to write")
    ap.add_argument(
        "--workdir",
        default=str(Path.home() / ".cache" / "vantage" / "aesthetic_run"),
        help="checkpoints, decoded image cache and history (outside the repository)",
    )
    ap.add_argument("--cache", default=None, help="decoded uint8 cache (.npy); default <workdir>/images160.npy")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--wd", type=float, default=0.05)
    ap.add_argument("--rank-weight", type=float, default=1.0)
    ap.add_argument("--degrade-per-batch", type=int, default=8)
    ap.add_argument("--width", type=float, default=1.0)
    ap.add_argument(
        "--crop-min",
        type=float,
        default=1.0,
        help="random-crop augmentation: each side keeps at least this fraction of the photo (1 = no crops)",
    )
    ap.add_argument("--crop-prob", type=float, default=0.75, help="share of each batch that gets a random crop")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--threads",
        type=int,
        default=2,
        help="torch threads; on a crowded machine 1 is several times faster than 2 (no thread barriers)",
    )
    ap.add_argument(
        "--time-budget-min",
        type=float,
        default=0,
        help="wall-clock budget: the LR schedule runs on max(step fraction, time fraction) and training "
        "stops "
        "when either reaches 1, so a slow shared machine still ends with an annealed model (0 = none)",
    )
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--max-steps", type=int, default=0, help="stop after this many steps (for tests)")
    ap.add_argument("--limit", type=int, default=0, help="use only this many training images (for tests)")
    ap.add_argument("--export-every-epoch", action="store_true", help="also export --out after every epoch")
    ap.add_argument("--export-only", action="store_true", help="export --out from <workdir>/last.pt and stop")
    ap.add_argument("--weights", choices=("ema", "raw"), default="ema", help="which weights to export")
    args = ap.parse_args(argv)
    if args.export_only:
        return export_checkpoint(args)
    if not args.data:
        ap.error("--data is required")

    from tqdm import tqdm

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)

    images, source, y, train_idx, val_idx = load_data(args)
    # into memory (a writable copy): random crops read every training photo each epoch
    crop_source = torch.from_numpy(np.array(source)) if args.crop_min < 1.0 else None
    del source  # (only the copy is read)
    y_t = torch.from_numpy(y)
    val_images = images[torch.from_numpy(val_idx)]
    print(f"train {len(train_idx)} val {len(val_idx)} size {args.size}", file=sys.stderr)

    model = AestheticNet(args.width).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    ema = torch.optim.swa_utils.AveragedModel(
        model, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(0.998), use_buffers=True
    )
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.wd)
    steps_per_epoch = max(1, len(train_idx) // args.batch)
    total_steps = steps_per_epoch * args.epochs

    def lr_at(progress: float) -> float:
        """Linear warm-up over the first 5 % from lr/25, then cosine down to lr/1000."""
        if progress < 0.05:
            return args.lr * (0.04 + 0.96 * progress / 0.05)
        q = min(1.0, (progress - 0.05) / 0.95)
        return args.lr * (1e-3 + (1 - 1e-3) * 0.5 * (1 + math.cos(math.pi * q)))

    gen = torch.Generator().manual_seed(args.seed + 1)
    start_epoch, history, step = 0, [], 0
    last = workdir / "last.pt"
    if args.resume and last.exists():
        ck = torch.load(last, weights_only=False)
        model.load_state_dict(ck["model"])
        ema.load_state_dict(ck["ema"])
        opt.load_state_dict(ck["opt"])
        gen.set_state(ck["gen"])
        start_epoch, history, step = ck["epoch"] + 1, ck["history"], ck["step"]
        print(f"resumed after epoch {ck['epoch']}", file=sys.stderr)

    param_count = sum(p.numel() for p in model.parameters())
    t_start = time.time() - sum(h.get("seconds", 0) for h in history)
    progress = 0.0

    def progress_now() -> float:
        p = step / total_steps
        if args.time_budget_min:
            p = max(p, (time.time() - t_start) / (60 * args.time_budget_min))
        return p

    for epoch in range(start_epoch, args.epochs):
        if progress_now() >= 1.0:
            break
        model.train()
        t0 = time.time()
        perm = torch.from_numpy(train_idx)[torch.randperm(len(train_idx), generator=gen)]
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{args.epochs}", file=sys.stderr, mininterval=5)
        run_loss = 0.0
        for b in bar:
            idx = perm[b * args.batch : (b + 1) * args.batch]
            x = to_input(images[idx])
            if crop_source is not None:  # (crop_min < 1)
                crop = torch.rand(len(idx), generator=gen) < args.crop_prob
                if crop.any():
                    x[crop] = random_crops(crop_source[idx[crop]], args.size, args.crop_min, gen)
            flip = torch.rand(len(idx), generator=gen) < 0.5
            x[flip] = x[flip].flip(3)
            target = y_t[idx]
            k = min(args.degrade_per_batch, len(idx))
            xin = torch.cat([x, degrade(x[:k], gen)]) if k else x
            pred = model(normalise(xin).contiguous(memory_format=torch.channels_last))
            p, pd = pred[: len(idx)], pred[len(idx) :]
            loss = F.smooth_l1_loss(p, target, beta=0.5)
            loss = loss + args.rank_weight * 0.5 * (
                pairwise_rank_loss(p[:, 0], target[:, 0]) + pairwise_rank_loss(p[:, 1], target[:, 1])
            )
            if k:
                loss = loss + 0.5 * F.softplus(-(p[:k] - pd - 0.3) / 0.1).mean()
            progress = progress_now()
            lr = lr_at(progress)
            for g in opt.param_groups:
                g["lr"] = lr
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            ema.update_parameters(model)
            step += 1
            run_loss = 0.98 * run_loss + 0.02 * loss.item() if b else loss.item()
            bar.set_postfix(loss=f"{run_loss:.3f}", lr=f"{lr:.2e}", progress=f"{progress:.3f}")
            if (args.max_steps and step >= args.max_steps) or progress >= 1.0:
                break
        bar.close()
        seconds = time.time() - t0
        rec = {
            "epoch": epoch + 1,
            "seconds": round(seconds, 1),
            "loss": round(run_loss, 4),
            "step": step,
            "progress": round(progress, 4),
        }
        for tag, m in (("ema", ema.module),):  # the EMA weights are what gets exported
            pv = predict(m, val_images)
            s_a, p_a = srcc_plcc(pv[:, 0], y[val_idx, 0])
            s_q, p_q = srcc_plcc(pv[:, 1], y[val_idx, 1])
            rec.update({f"{tag}_srcc": round(s_a, 4), f"{tag}_plcc": round(p_a, 4), f"{tag}_q_srcc": round(s_q, 4)})
        history.append(rec)
        print(json.dumps(rec), file=sys.stderr, flush=True)
        ck = {
            "model": model.state_dict(),
            "ema": ema.state_dict(),
            "opt": opt.state_dict(),
            "gen": gen.get_state(),
            "epoch": epoch,
            "history": history,
            "step": step,
            "args": vars(args),
        }
        torch.save(ck, workdir / "last.tmp.pt")
        os.replace(workdir / "last.tmp.pt", last)
        torch.save(ema.module.state_dict(), workdir / f"ema_epoch{epoch + 1}.pt")
        if args.export_every_epoch:
            _export(ema.module, args, history, param_count, time.time() - t_start, final=False)
        if (args.max_steps and step >= args.max_steps) or progress >= 1.0:
            break

    final = bool(history) and (len(history) >= args.epochs or progress >= 1.0)
    out = _export(ema.module, args, history, param_count, time.time() - t_start, final=final)
    print(json.dumps({"onnx": str(out), "history": history[-1] if history else None}))
    return 0


def export_checkpoint(args) -> int:
    """Export the raw or EMA weights of <workdir>/last.pt with its recorded history (no training)."""
    ck = torch.load(Path(args.workdir) / "last.pt", weights_only=False)
    targs = argparse.Namespace(**{**ck["args"], "out": args.out, "workdir": args.workdir})
    model = AestheticNet(targs.width)
    if args.weights == "ema":
        model.load_state_dict({k[len("module.") :]: v for k, v in ck["ema"].items() if k.startswith("module.")})
    else:
        model.load_state_dict(ck["model"])
    history = ck["history"]
    done = history[-1].get("progress", 0) >= 1.0 or len(history) >= targs.epochs
    param_count = sum(p.numel() for p in model.parameters())
    out = _export(
        model, targs, history, param_count, sum(h.get("seconds", 0) for h in history), final=done, weights=args.weights
    )
    print(json.dumps({"onnx": str(out), "weights": args.weights, "epoch": history[-1]["epoch"] if history else 0}))
    return 0


def _export(model, args, history, param_count, seconds, final: bool, weights: str = "ema") -> Path:
    h = history[-1] if history else {}
    meta = {
        "vantage.version": f"{MODEL_NAME}-e{h.get('epoch', 0)}{'' if weights == 'ema' else '-raw'}"
        f"{'' if final else '-interim'}",
        "vantage.val_srcc": h.get("ema_srcc", ""),
        "vantage.val_plcc": h.get("ema_plcc", ""),
        "vantage.params": param_count,
        "vantage.train_seconds": round(seconds),
        "vantage.train_machine": f"{platform.machine()} {os.cpu_count()} cpu, torch {torch.__version__}, "
        f"{args.threads} threads",
        "vantage.data": "PARA (Yang et al., CVPR 2022), OPPO research-only licence",
    }
    if weights != "ema":
        meta.pop("vantage.val_srcc"), meta.pop("vantage.val_plcc")
    out = export_onnx(model, args.out, args.size, meta)
    (Path(args.workdir) / "history.json").write_text(json.dumps({"history": history, "args": vars(args)}, indent=1))
    return out


if __name__ == "__main__":
    raise SystemExit(main())
