"""`vantage cache {info,clear}`: what the user cache holds (MPIs, poses, bounds) and emptying it."""

from __future__ import annotations

import json
import time

HELP = "show or clear the cache of MPIs and poses (size-capped, least recently used evicted first)"


def add_arguments(parser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    info = sub.add_parser("info", help="where the cache is, its size, its cap and its entries")
    info.add_argument("--json", action="store_true", help="print JSON")
    clear = sub.add_parser("clear", help="remove every entry no running job is using")
    for p in (info, clear):
        p.add_argument(
            "--cache-dir", metavar="DIR", help="the cache folder (default $VANTAGE_CACHE_DIR or ~/.cache/vantage)"
        )


def run(args) -> int:
    from pathlib import Path

    from server.pipeline import cache

    root = Path(args.cache_dir) if args.cache_dir else cache.cache_root()
    cap = cache.max_cache_bytes()
    if args.action == "clear":
        result = cache.clear(root)
        left = f", {result.total_bytes / cache.GB:.2f} GB left in use by running jobs" if result.total_bytes else ""
        print(f"{root}: removed {len(result.removed)} entries ({result.freed_bytes / cache.GB:.2f} GB){left}")
        return 0
    found = cache.entries(root)
    total = cache.cache_bytes(root)
    if getattr(args, "json", False):
        print(
            json.dumps(
                {
                    "root": str(root),
                    "bytes": total,
                    "cap_bytes": cap,
                    "entries": [
                        {"path": str(e.path), "bytes": e.bytes, "last_used": e.last_used} for e in reversed(found)
                    ],
                },
                indent=1,
            )
        )
        return 0
    print(
        f"{root}: {total / cache.GB:.2f} GB of {cap / cache.GB:.1f} GB (cap: --cache-max-gb / VANTAGE_CACHE_MAX_GB), "
        f"{len(found)} entries"
    )
    now = time.time()
    for e in reversed(found):  # most recently used first
        age = now - e.last_used
        when = (
            f"{age / 86400:.0f} d" if age >= 86400 else f"{age / 3600:.0f} h" if age >= 3600 else f"{age / 60:.0f} min"
        )
        print(f"  {e.bytes / 2**20:9.1f} MB  used {when:>6} ago  {e.path.relative_to(root)}")
    return 0
