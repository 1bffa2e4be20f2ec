"""Export several trained runs as one ONNX model that averages them (and, optionally, each net's mirror-image view).

    python -m models.ensemble --workdirs RUN_A RUN_B --out server/pipeline/aesthetics/models/aesthetic.onnx [--flip]

Why: independently trained from-scratch nets make partly independent mistakes, so their mean ranks photos better than
either; averaging inside one graph keeps the plug-in contract (one file, one input, one (N, 2) output) unchanged.
All runs must share the input size. `--flip` also scores the left-right mirror (raters' scores do not depend on it).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from torch import nn

from models.aesthetic_net import AestheticNet
from models.train_aesthetic import MODEL_NAME, export_onnx


class MeanOfNets(nn.Module):
    """Mean of the member nets' outputs; with flip=True each member also sees the mirrored image."""

    def __init__(self, nets: list[nn.Module], flip: bool = False):
        super().__init__()
        self.nets = nn.ModuleList(nets)
        self.flip = flip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        views = [x, torch.flip(x, dims=[3])] if self.flip else [x]
        outs = [net(v) for net in self.nets for v in views]
        return torch.stack(outs).mean(0)


def load_run(workdir: str | Path, weights: str = "ema") -> tuple[nn.Module, dict, list]:
    """(net, training args, history) of the last checkpoint of a run."""
    ck = torch.load(Path(workdir) / "last.pt", weights_only=False)
    net = AestheticNet(ck["args"]["width"])
    if weights == "ema":
        net.load_state_dict({k[len("module.") :]: v for k, v in ck["ema"].items() if k.startswith("module.")})
    else:
        net.load_state_dict(ck["model"])
    return net.eval(), ck["args"], ck["history"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdirs", nargs="+", required=True, help="training run folders (each with last.pt)")
    ap.add_argument("--out", default="server/pipeline/aesthetics/models/aesthetic.onnx")
    ap.add_argument("--flip", action="store_true", help="also average each net over the mirrored image")
    ap.add_argument("--version", default=None, help="vantage.version to write (default: derived from the runs)")
    args = ap.parse_args(argv)

    runs = [load_run(w) for w in args.workdirs]
    sizes = {r[1]["size"] for r in runs}
    if len(sizes) != 1:
        print(
            f"error: the runs have different input sizes {sorted(sizes)}; an ensemble needs one size", file=sys.stderr
        )
        return 2
    size = sizes.pop()
    model = MeanOfNets([r[0] for r in runs], flip=args.flip).eval()
    x = torch.from_numpy(np.random.default_rng(0).normal(0, 1, (2, 3, size, size)).astype(np.float32))
    with torch.no_grad():
        model(x)
    epochs = "+".join(f"e{r[2][-1]['epoch']}" if r[2] else "e0" for r in runs)
    version = args.version or f"{MODEL_NAME}-ens{len(runs)}{'f' if args.flip else ''}-{epochs}"
    seconds = sum(h.get("seconds", 0) for r in runs for h in r[2])
    params = sum(p.numel() for p in model.parameters())
    meta = {
        "vantage.version": version,
        "vantage.params": params,
        "vantage.train_seconds": round(seconds),
        "vantage.members": ";".join(
            json.dumps({k: r[1][k] for k in ("size", "width", "seed", "crop_min") if k in r[1]}) for r in runs
        ),
        "vantage.data": "PARA (Yang et al., CVPR 2022), OPPO research-only licence",
    }
    out = export_onnx(model, args.out, size, meta)
    print(
        json.dumps(
            {
                "onnx": str(out),
                "version": version,
                "params": params,
                "members": len(runs),
                "flip": args.flip,
                "mb": round(out.stat().st_size / 2**20, 2),
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
