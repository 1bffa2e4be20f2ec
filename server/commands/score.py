"""`vantage score IMAGE... [--json] [--scene SCENE] [--aesthetic-model PATH]`: the photo score (rating, overall,
attributes) and the viewpoint objective of each image.

Two scores come out per image (docs/aesthetics.md): ``overall``, the photo score of the report (the full scorer,
quality included), and ``viewpoint``, the objective the recommendation decides with (the learned model, blurred and
averaged over small shifts; ``mean`` and ``spread`` over those shifts). With ``--scene``, images that are views of
the scene (same file, else same file name) also get the subject term from the scene's geometry at their pose:
``viewpoint.mean = viewpoint.image + viewpoint.subject``, and ``subject`` says how that pose frames the subject.
The subject is the one ``vantage recommend`` last found for that input from its MPIs' depth (kept in the input's
cache folder), else the sparse estimate; ``scene.subject.source`` says which.
"""

from __future__ import annotations

import json
from pathlib import Path

from server.errors import VantageError

HELP = "score images for aesthetics (photo score, attributes, and the viewpoint objective)"


def add_arguments(parser) -> None:
    parser.add_argument("images", nargs="+", metavar="IMAGE", help="image files (JPEG, PNG, ...)")
    parser.add_argument("--json", action="store_true", help="print one JSON document instead of a table")
    parser.add_argument(
        "--scene",
        metavar="SCENE",
        default=None,
        help="a scene folder (scene.json) or a capture the recommender reads: images that are its "
        "views also get the subject term of the viewpoint objective at their pose",
    )
    parser.add_argument(
        "--aesthetic-model",
        metavar="PATH",
        default=None,
        help="a plug-in ONNX model with the Vantage contract metadata (default: the bundled model)",
    )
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


def load_scene(path: str):
    """The scene for ``--scene`` (anything ``vantage recommend`` reads), with depth bounds; VantageError otherwise."""
    from server.pipeline.inputs import load_input

    p = Path(path)
    if not p.exists():
        raise VantageError(f"--scene {p} does not exist; give a scene folder (scene.json) or a capture")
    try:
        scene, _ = load_input(p, show_progress=False)
    except VantageError as exc:
        raise VantageError(f"--scene: {exc}") from None
    return scene


def match_views(scene, paths: list[str]) -> list[int | None]:
    """The scene view each image is (by resolved path, else by a file name only one view has), or None."""
    by_path: dict[str, int] = {}
    by_name: dict[str, list[int]] = {}
    for i in range(len(scene.views)):
        file = scene.image_path(i)
        by_path.setdefault(str(file.resolve()), i)
        by_name.setdefault(file.name, []).append(i)
    out: list[int | None] = []
    for p in paths:
        found = by_path.get(str(Path(p).resolve()))
        if found is None:
            same = by_name.get(Path(p).name, [])
            found = same[0] if len(same) == 1 else None
        out.append(found)
    return out


class SceneSubject:
    """The scene's 3D subject (as the recommender estimates it) and its framing at each view's pose."""

    def __init__(self, scene, objective, scene_path: Path):
        from server.pipeline.inputs import default_cache_dir
        from server.pipeline.recommend import cached_depth_subject, scene_subject

        self.scene, self.objective = scene, objective
        self.subject = scene_subject(scene)  # scene.json's "subject" was validated when the scene was read
        if self.subject.source != "given":  # the dense extent a recommendation found from its MPIs, when there is one
            self.subject = cached_depth_subject(default_cache_dir(scene_path), scene) or self.subject

    def at_view(self, index: int) -> tuple[dict, float]:
        """(framing entry, subject term) of view ``index``'s pose."""
        from server.pipeline.subject import frame_subject

        view = self.scene.views[index]
        framing = frame_subject(
            self.subject,
            view.camera.K,
            view.camera.width,
            view.camera.height,
            view.cam_from_world[None],
            self.objective.config.framing,
        )
        return framing.entry(0), float(self.objective.subject_term(framing)[0])


def run(args) -> int:
    from server.pipeline.aesthetics import load_scorer
    from server.pipeline.aesthetics.viewpoint import ViewpointObjective

    if args.batch_size < 1:
        raise VantageError("--batch-size must be at least 1")
    images = [read_rgb(p) for p in args.images]
    scene = load_scene(args.scene) if args.scene is not None else None
    scorer = load_scorer(args.aesthetic_model, threads=args.threads)
    results = scorer.score(images, batch_size=args.batch_size)
    objective = ViewpointObjective(scorer.model)
    vp = objective.image_scores(images)
    subject = SceneSubject(scene, objective, Path(args.scene)) if scene is not None else None
    matches = match_views(scene, args.images) if scene is not None else [None] * len(images)

    entries = []
    for k, (path, a) in enumerate(zip(args.images, results)):
        image_term, spread = round(float(vp.mean[k]), 6), round(float(vp.spread[k]), 6)
        entry = {"image": str(path), **a.to_json(), "viewpoint": {"mean": image_term, "spread": spread}}
        if subject is not None:
            i = matches[k]
            if i is None:
                entry["note"] = "not a view of the scene (no view with this file or file name): no subject term"
            else:
                framing, term = subject.at_view(i)
                term = round(term, 6)
                entry["view"] = {"name": subject.scene.views[i].name, "index": i}
                entry["subject"] = framing
                entry["viewpoint"] = {
                    "mean": round(image_term + term, 6),
                    "spread": spread,
                    "image": image_term,
                    "subject": term,
                }
        entries.append(entry)

    if args.json:
        doc: dict[str, object] = {
            "format": "vantage.scores/1",
            "model": scorer.name,
            "version": scorer.version,
            "viewpoint_objective": objective.name,
            "images": entries,
        }
        if subject is not None:
            doc["scene"] = {
                "path": str(args.scene),
                "views": len(subject.scene.views),
                "subject": subject.subject.to_json(),
            }
        print(json.dumps(doc, indent=1))
        return 0
    print(f"model: {scorer.name} ({scorer.version})")
    print(f"viewpoint objective: {objective.name}")
    if subject is not None:
        s = subject.subject
        print(f"scene: {args.scene} ({len(subject.scene.views)} views); subject from {s.source}, radius {s.radius:.3g}")
    for path, a, entry in zip(args.images, results, entries):
        v = entry["viewpoint"]
        print(f"\n{path}\n  rating {a.rating}/10   overall {a.overall:.3f}   content {a.content}")
        line = f"  viewpoint {v['mean']:.3f} ± {v['spread']:.3f}"
        if "subject" in v:
            f = entry["subject"]
            line += (
                f"   (image {v['image']:.3f} {'+' if v['subject'] >= 0 else '-'} subject {abs(v['subject']):.3f};"
                f" view {entry['view']['index'] + 1} of the scene: {f['inside']:.0%} of the subject inside,"
                f" placement {f['placement']:+.2f}{', cuts it' if f['cuts'] else ''})"
            )
        elif "note" in entry:
            line += "   (not a view of the scene: no subject term)"
        print(line)
        for name, value in a.attributes.items():
            bar = "+" * round(max(0.0, value) * 10) if value >= 0 else "-" * round(-value * 10)
            extra = (
                f"   (contributes {a.contributions[name]:+.3f})" if a.contributions and name in a.contributions else ""
            )
            print(f"  {name:18s} {value:+.2f} {bar:10s}{extra}")
    return 0
