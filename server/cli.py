"""The `vantage` command line: a thin dispatcher over ``server.commands.<name>`` modules."""

from __future__ import annotations

import argparse
import importlib
import sys

from server.errors import VantageError

# name -> one-line help; the module server.commands.<name> implements it.
COMMANDS = {
    "demo": "run the whole pipeline on the bundled synthetic scene and say where the report is",
    "recommend": "recommend the best pose to shoot from for a scene, a capture or a folder of photos",
    "import": "import a COLMAP / LLFF / transforms.json capture into a scene.json",
    "export": "export a scene as a COLMAP text model or an LLFF poses_bounds.npy",
    "poses": "compute camera poses with pycolmap (or triangulate with known AR poses)",
    "mpi": "build or refresh the multi-plane images of a scene",
    "render": "render a novel view of a scene at a given pose",
    "locate": "localize photos in a scene (their cam_from_world in the scene's frame)",
    "score": "score images for aesthetics (rating, overall score, attributes)",
    "serve": "run the web server for the phone client and the dashboard",
    "worker": "run recommendation jobs from the queue of a `vantage serve --queue` (on any machine that reaches it)",
    "cache": "show or clear the cache of MPIs and poses (size-capped, least recently used evicted first)",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vantage", description="Where to stand for the most pleasing photograph.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text in COMMANDS.items():
        cmd = sub.add_parser(name, help=help_text, description=help_text)
        cmd.set_defaults(_module=name)
        module = _load(name)
        if module is not None:
            module.add_arguments(cmd)
    return parser


def _load(name: str):
    module_name = "import_" if name == "import" else name
    try:
        return importlib.import_module(f"server.commands.{module_name}")
    except ModuleNotFoundError as exc:
        if exc.name == f"server.commands.{module_name}":
            return None  # not built yet
        raise


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 1
    module = _load(args._module)
    if module is None:
        print(f"vantage: '{args.command}' is not available in this build", file=sys.stderr)
        return 2
    try:
        return int(module.run(args) or 0)
    except VantageError as exc:
        print(f"vantage {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"vantage {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
