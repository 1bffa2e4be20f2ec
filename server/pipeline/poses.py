"""Camera poses with pycolmap (CPU): structure-from-motion for a folder of photos, and triangulation with known
(AR) poses for phone captures.

`estimate_poses` runs SIFT extraction (downscaled to ``max_size``), matching (exhaustive for small sets, sequential
for long ones, spatial when pose priors exist), geometric verification and GLOMAP (``global_mapping``) or the
incremental mapper, falling back to the other when fewer than 90% of the images register. The model is checked
(`server.pipeline.sfm_quality`) and repaired where possible; an unreliable model is flagged in ``scene.json``.
COLMAP's own log goes to ``OUT/colmap.log``; the terminal gets one progress bar per stage.

`triangulate_known_poses` keeps the views' poses fixed (metric AR poses), matches features and triangulates points,
giving metric depth bounds; ``refine=True`` adds a bundle adjustment, kept (the original poses beside the refined)
only when leave-out renderings say it helps (`server.pipeline.refine_check`).
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from server.errors import VantageError
from server.pipeline import sfm_quality
from server.pipeline.geometry import camera_center
from server.pipeline.scene import Bounds, Camera, Scene, View, depth_bounds_from_points, write_scene

IMAGE_EXTENSIONS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
EXHAUSTIVE_MAX_IMAGES = 60  # above this, sequential (or spatial) matching
REGISTERED_FALLBACK = 0.9  # try the other mapper below this registered fraction
MIN_VIEWS = 3
MAPPERS = ("global", "incremental")
LOG_NAME = "colmap.log"
DB_NAME = "database.db"
MIN_IMAGE_SIDE = 32
SEQUENTIAL_OVERLAP = 10  # neighbours each frame is matched with (plus quadratic ones: 2, 4, 8, ...)
LOOP_KEYFRAMES = 20  # frames matched pairwise for loop closure in a long sequence
SEQUENTIAL_MAX_FEATURES = 4096  # SIFT features per image when matching sequentially (COLMAP's default: 8192)

Progress = Callable[[str, float], None]
_FD_LOCK = threading.Lock()  # the log capture redirects the process's fd 1/2: one capture at a time


# ---------------------------------------------------------------- log capture and progress


@contextlib.contextmanager
def colmap_log(path: Path):
    """Send everything written to fd 1 and 2 (COLMAP's glog, Ceres) to ``path`` for the duration."""
    import pycolmap

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pycolmap.logging.minloglevel = 0
    with _FD_LOCK:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        saved = {n: os.dup(n) for n in (1, 2)}
        try:
            for n in (1, 2):
                os.dup2(fd, n)
            yield path
        finally:
            for n, s in saved.items():
                os.dup2(s, n)
                os.close(s)
            os.close(fd)


class _Stages:
    """One tqdm bar per stage on the real terminal (fd 2 as it was before any log capture) plus the caller's
    ``progress(stage, fraction)`` callback; the fraction is over all stages."""

    WEIGHTS = {"images": 0.03, "features": 0.3, "matching": 0.3, "mapping": 0.3, "quality": 0.07}

    def __init__(self, progress: Progress | None, weights: dict | None = None):
        self.progress = progress
        self.weights = weights or self.WEIGHTS
        self.done = 0.0
        self.bar = None
        self.stage = None
        try:
            self.term = os.fdopen(os.dup(2), "w", buffering=1)
        except OSError:
            self.term = None

    def start(self, stage: str, total: int, desc: str):
        from tqdm import tqdm

        self.finish()
        self.stage, self.total, self.count = stage, max(int(total), 1), 0
        self.bar = tqdm(total=self.total, desc=desc, file=self.term or sys.stderr, leave=True,
                        disable=self.term is None, dynamic_ncols=True)
        self._report()

    def update(self, n: int = 1):
        self.count = min(self.count + n, self.total)
        if self.bar is not None:
            self.bar.update(n)
        self._report()

    def _report(self):
        if self.progress is not None and self.stage is not None:
            w = self.weights.get(self.stage, 0.0)
            self.progress(self.stage, min(1.0, self.done + w * self.count / self.total))

    def finish(self):
        if self.bar is not None:
            self.bar.update(self.total - self.count)
            self.bar.close()
            self.done += self.weights.get(self.stage, 0.0)
            self.bar = None

    def close(self):
        self.finish()
        if self.progress is not None:
            self.progress("done", 1.0)
        if self.term is not None:
            with contextlib.suppress(Exception):
                self.term.close()
            self.term = None


# ---------------------------------------------------------------- input images


@dataclass
class ImageSet:
    """The usable images of a folder (names relative to ``folder``, sorted) and what was skipped, with why."""

    folder: Path
    names: list[str]
    sizes: dict[str, tuple[int, int]]
    skipped: list[dict]


def list_images(images_dir: str | os.PathLike, stages: _Stages | None = None, exclude=None) -> ImageSet:
    """Every decodable image in ``images_dir`` (recursively, sorted by name, hidden files and the ``exclude``
    folder left out); non-images, corrupt files, tiny images and identical duplicates are skipped and listed with
    a reason."""
    from PIL import Image

    folder = Path(images_dir)
    if not folder.is_dir():
        raise VantageError(f"image folder {folder} does not exist; give a folder of photos")
    skip = Path(exclude).resolve() if exclude is not None else None
    files = sorted(p for p in folder.rglob("*") if p.is_file() and not any(part.startswith(".")
                   for part in p.relative_to(folder).parts)
                   and not (skip is not None and p.resolve().is_relative_to(skip)))
    if stages:
        stages.start("images", len(files), "checking images")
    names, sizes, skipped, seen = [], {}, [], {}
    for path in files:
        name = path.relative_to(folder).as_posix()
        if stages:
            stages.update()
        if path.suffix.lower() not in IMAGE_EXTENSIONS:
            skipped.append({"name": name, "reason": "not an image file"})
            continue
        try:
            with Image.open(path) as im:
                im.load()  # decodes everything: a truncated or corrupt file fails here
                size = im.size
                pixels = np.asarray(im.convert("RGB"))
        except Exception as exc:  # PIL raises many types for corrupt data
            skipped.append({"name": name, "reason": f"cannot be decoded ({type(exc).__name__}: {exc})"[:200]})
            continue
        if min(size) < MIN_IMAGE_SIDE:
            skipped.append({"name": name, "reason": f"too small ({size[0]}x{size[1]})"})
            continue
        digest = hashlib.sha1(pixels.tobytes()).hexdigest()
        if digest in seen:
            skipped.append({"name": name, "reason": f"identical duplicate of {seen[digest]}"})
            continue
        seen[digest] = name
        names.append(name)
        sizes[name] = size
    return ImageSet(folder, names, sizes, skipped)


def _describe_skipped(skipped: list[dict], limit: int = 3) -> str:
    if not skipped:
        return ""
    parts = [f"{s['name']} ({s['reason'].split(' (')[0]})" for s in skipped[:limit]]
    more = f" and {len(skipped) - limit} more" if len(skipped) > limit else ""
    return f"; skipped {', '.join(parts)}{more}"


# ---------------------------------------------------------------- pycolmap steps


def _threads() -> int:
    return max(1, min(os.cpu_count() or 1, 8))


def _extraction_options(max_size: int, max_features: int | None = None, upsample: bool = False):
    """SIFT on the image downscaled to ``max_size`` (keypoints come back in full-resolution pixels). No upsampled
    first octave (``upsample``: only for refining known poses from small photos): on flower's SfM it costs 3-4x the
    time for no gain in accuracy. ``max_features`` caps the features per image (COLMAP's default 8192 when None)."""
    import pycolmap

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = int(max_size)
    extraction.num_threads = _threads()
    extraction.use_gpu = False
    extraction.sift.first_octave = -1 if upsample else 0
    if max_features is not None:
        extraction.sift.max_num_features = int(max_features)
    return extraction


def _extract(db: Path, images: ImageSet, max_size: int, focal_px: float | None, seed: int, stages: _Stages,
             log: Path, max_features: int | None = None) -> None:
    import pycolmap

    same_size = len(set(images.sizes.values())) == 1
    mode = pycolmap.CameraMode.SINGLE if same_size else pycolmap.CameraMode.AUTO
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    extraction = _extraction_options(max_size, max_features)
    stages.start("features", len(images.names), "extracting features")
    with colmap_log(log):
        pycolmap.Database.open(str(db)).close()
        pycolmap.import_images(str(db), str(images.folder), camera_mode=mode, image_names=images.names,
                               options=reader)
    if focal_px is not None:
        _set_focal_prior(db, float(focal_px))
    chunk = max(1, len(images.names) // 10)
    for i in range(0, len(images.names), chunk):
        part = images.names[i:i + chunk]
        with colmap_log(log):
            pycolmap.extract_features(str(db), str(images.folder), image_names=part, camera_mode=mode,
                                      reader_options=reader, extraction_options=extraction,
                                      device=pycolmap.Device.cpu)
        stages.update(len(part))


def _focal_prior_source(db_path: Path) -> str:
    """Where the cameras' focal lengths come from: "exif" (all), "exif (some)" or "guess" (1.2 x the longest side)."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        flags = [cam.has_prior_focal_length for cam in db.read_all_cameras()]
    finally:
        db.close()
    return "exif" if flags and all(flags) else "exif (some)" if any(flags) else "guess"


def _set_focal_prior(db_path: Path, focal_px: float | dict) -> None:
    """Give the database's cameras this focal length (pixels at the image's resolution; or {camera_id: focal} for
    some of them) as a prior."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        for cam in db.read_all_cameras():
            f = focal_px.get(cam.camera_id) if isinstance(focal_px, dict) else focal_px
            if f is None:
                continue
            for idx in cam.focal_length_idxs():
                params = cam.params
                params[idx] = f
                cam.params = params
            cam.has_prior_focal_length = True
            db.update_camera(cam)
    finally:
        db.close()


def looks_ordered(names: list[str]) -> bool:
    """Whether file names look like one numbered sequence (video frames, a phone's IMG_0001...): one prefix and
    a frame number for at least 80% of them."""
    import re

    prefixes = []
    for name in names:
        m = re.match(r"^(.*?)(\d+)\.[A-Za-z0-9]+$", Path(name).name)
        if m:
            prefixes.append((str(Path(name).parent), m.group(1)))
    if len(names) < 4 or not prefixes:
        return False
    from collections import Counter

    return Counter(prefixes).most_common(1)[0][1] >= 0.8 * len(names)


def loop_pairs(n: int, overlap: int = 10, keyframes: int = LOOP_KEYFRAMES) -> list[tuple[int, int]]:
    """Index pairs (i < j) between ``keyframes`` frames spread evenly over a sequence of ``n``, leaving out pairs
    that sequential matching with ``overlap`` already covers: a vocabulary-tree-free loop detection, so that a
    capture circling back on itself closes the loop."""
    if n <= overlap + 1:
        return []
    step = max(1, n // keyframes)
    keys = list(range(0, n, step))
    return [(a, b) for k, a in enumerate(keys) for b in keys[k + 1:] if b - a > overlap]


def _write_pose_priors(db_path: Path, centres_by_file: dict) -> int:
    """Position priors (camera centres, e.g. from AR poses; keyed by file name) for the database's images, for
    spatial matching; returns how many images got one."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    count = 0
    try:
        for image in db.read_all_images():
            centre = centres_by_file.get(Path(image.name).name)
            if centre is None or not np.all(np.isfinite(centre)):
                continue
            prior = pycolmap.PosePrior()
            prior.corr_data_id = image.data_id
            prior.position = np.asarray(centre, dtype=np.float64).reshape(3, 1)
            prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
            db.write_pose_prior(prior)
            count += 1
    finally:
        db.close()
    return count


def _match(db: Path, n: int, strategy: str, seed: int, stages: _Stages, log: Path, loops: bool = True) -> str:
    """Feature matching + geometric verification; returns the strategy used."""
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = _threads()
    matching.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    if strategy == "auto":
        strategy = "exhaustive" if n <= EXHAUSTIVE_MAX_IMAGES else "sequential"
    stages.start("matching", 1, f"matching ({strategy})")
    with colmap_log(log):
        if strategy == "exhaustive":
            pycolmap.match_exhaustive(str(db), matching_options=matching, verification_options=verification,
                                      device=pycolmap.Device.cpu)
        elif strategy == "sequential":
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = SEQUENTIAL_OVERLAP
            pairing.quadratic_overlap = True
            pycolmap.match_sequential(str(db), matching_options=matching, pairing_options=pairing,
                                      verification_options=verification, device=pycolmap.Device.cpu)
            # loop closure without a vocabulary tree: keyframes spread over the sequence are matched pairwise
            d = pycolmap.Database.open(str(db))
            names = sorted(im.name for im in d.read_all_images())
            d.close()
            pairs = loop_pairs(len(names), SEQUENTIAL_OVERLAP) if loops else []
            if pairs:
                pair_file = Path(db).with_suffix(".loop_pairs.txt")
                pair_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
                imported = pycolmap.ImportedPairingOptions()
                imported.match_list_path = str(pair_file)
                pycolmap.match_image_pairs(str(db), matching_options=matching, pairing_options=imported,
                                           verification_options=verification, device=pycolmap.Device.cpu)
        elif strategy == "spatial":
            pairing = pycolmap.SpatialPairingOptions()
            pairing.ignore_z = False  # AR positions are 3D
            pairing.max_num_neighbors = min(50, max(10, n // 2))
            pycolmap.match_spatial(str(db), matching_options=matching, pairing_options=pairing,
                                   verification_options=verification, device=pycolmap.Device.cpu)
        else:
            raise ValueError(f"unknown matching strategy {strategy!r}")
    stages.update()
    return strategy


def _calibrate_view_graph(db: Path, seed: int, log: Path) -> bool:
    """Focal lengths of the database's cameras from the fundamental matrices of its verified pairs (GLOMAP's view
    graph calibration), written back as priors with the re-estimated relative poses; False when it fails."""
    import pycolmap

    calibration = pycolmap.ViewGraphCalibrationOptions()
    calibration.random_seed = seed
    with colmap_log(log):
        return bool(pycolmap.calibrate_view_graph(str(db), calibration))


def _map(db: Path, image_dir: Path, out: Path, mapper: str, n: int, seed: int, stages: _Stages, log: Path,
         pycolmap_options=None):
    """Run one mapper; returns the largest reconstruction or None. ``pycolmap_options`` {call: {option: value}}
    overrides the configuration tree's (``config.PYCOLMAP_OPTIONS``)."""
    import pycolmap

    from server.pipeline.config import PYCOLMAP_OPTIONS, merge_options, set_options

    conf = merge_options(PYCOLMAP_OPTIONS, pycolmap_options)

    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    pycolmap.set_random_seed(seed)
    stages.start("mapping", n if mapper == "incremental" else 1, f"mapping ({mapper})")
    with colmap_log(log):
        if mapper == "global":
            options = pycolmap.GlobalPipelineOptions()
            options.num_threads = _threads()
            options.random_seed = seed
            options.mapper.keep_max_num_tracks = max(3000, 100 * n)  # scales with the views (an override wins)
            set_options(options, conf.get("global_mapping", {}), "global_mapping")
            recs = pycolmap.global_mapping(str(db), str(image_dir), str(out), options)
        elif mapper == "incremental":
            options = pycolmap.IncrementalPipelineOptions()
            options.num_threads = _threads()
            options.random_seed = seed
            set_options(options, conf.get("incremental_mapping", {}), "incremental_mapping")
            recs = pycolmap.incremental_mapping(str(db), str(image_dir), str(out), options,
                                                next_image_callback=lambda: stages.update())
        else:
            raise VantageError(f"unknown mapper {mapper!r}; use one of {', '.join(MAPPERS)}")
    if not recs:
        return None
    return max(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))


# ---------------------------------------------------------------- model -> numbers -> scene


def _cam_from_world(image) -> np.ndarray:
    return np.asarray(image.cam_from_world().matrix(), dtype=np.float64)


def _registered(rec) -> dict[str, object]:
    return {img.name: img for img in rec.images.values() if img.has_pose}


VIEW_GRAPH_MIN_INLIERS = 30  # pairs checked against the model need this many verified matches
VIEW_GRAPH_MAX_MATCHES = 300  # matches per pair used for the check


def pair_agreements(rec, db_path: Path) -> list[tuple[str, str, float, int]]:
    """(name a, name b, share of their verified matches the model explains, inliers) for every verified pair of
    registered views with enough inliers, not marked degenerate: the input of the view-graph check
    (`sfm_quality.view_graph_outliers`)."""
    import pycolmap

    reg = {img.image_id: img for img in rec.images.values() if img.has_pose}
    by_name = {img.name: img for img in reg.values()}
    db = pycolmap.Database.open(str(db_path))
    try:
        db_names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
        rays: dict[str, np.ndarray] = {}
        out = []
        for pid, geom in zip(pair_ids, geoms):
            matches = np.asarray(geom.inlier_matches)
            if len(matches) < VIEW_GRAPH_MIN_INLIERS or geom.config == pycolmap.TwoViewGeometryConfiguration.DEGENERATE:
                continue  # (view-graph calibration marks the pairs it found inconsistent degenerate)
            a, b = pycolmap.pair_id_to_image_pair(pid)
            na, nb = db_names.get(a), db_names.get(b)
            if na not in by_name or nb not in by_name:
                continue
            for name, db_id in ((na, a), (nb, b)):
                if name not in rays:
                    img = by_name[name]
                    keypoints = np.asarray(db.read_keypoints(db_id))[:, :2].astype(np.float64)
                    rays[name] = np.asarray(rec.cameras[img.camera_id].cam_from_img(keypoints))
            if len(matches) > VIEW_GRAPH_MAX_MATCHES:
                matches = matches[np.linspace(0, len(matches) - 1, VIEW_GRAPH_MAX_MATCHES).astype(int)]
            ia, ib = by_name[na], by_name[nb]
            focal = float(rec.cameras[ia.camera_id].mean_focal_length())
            share = sfm_quality.pair_agreement(_cam_from_world(ia), _cam_from_world(ib), rays[na][matches[:, 0]],
                                               rays[nb][matches[:, 1]], focal)
            out.append((na, nb, share, len(geom.inlier_matches)))
        return out
    finally:
        db.close()


def model_quality(rec, names: list[str], ordered: bool, ar_centres: dict | None = None,
                  db_path: Path | None = None) -> sfm_quality.Quality:
    """The quality verdict of a pycolmap model over the input ``names`` (in input order); ``db_path`` (the
    database it was mapped from) adds the view-graph check."""
    reg = _registered(rec)
    order = [n for n in names if n in reg]
    poses = np.stack([_cam_from_world(reg[n]) for n in order]) if order else np.zeros((0, 3, 4))
    ppv = [reg[n].num_points3D for n in order]
    ar = None
    if ar_centres:
        ar = np.array([ar_centres.get(Path(n).name, [np.nan] * 3) for n in order], dtype=np.float64).reshape(-1, 3)
    n_points = rec.num_points3D()
    reproj = rec.compute_mean_reprojection_error() if n_points else float("inf")
    track = rec.compute_mean_track_length() if n_points else 0.0
    agreements = pair_agreements(rec, db_path) if db_path is not None and order else None
    return sfm_quality.assess(order, poses, len(names), reproj, track, ppv, n_points, ordered, ar, agreements)


def _camera_of(cam) -> Camera:
    """A scene Camera (pinhole K, distortion kept as COLMAP's model + params) from a pycolmap camera."""
    K = np.asarray(cam.calibration_matrix(), dtype=np.float64)
    model = cam.model_name if hasattr(cam, "model_name") else str(cam.model).split(".")[-1]
    extra = [float(cam.params[i]) for i in cam.extra_params_idxs()]
    distortion = {"model": model, "params": extra} if extra else None
    return Camera(K, int(cam.width), int(cam.height), distortion)


def points_and_observations(rec) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """All 3D points (N, 3) and, per image id, the indices of the points it observes."""
    ids = list(rec.points3D.keys())
    if not ids:
        return np.zeros((0, 3)), {}
    index = {pid: i for i, pid in enumerate(ids)}
    xyz = np.array([rec.points3D[pid].xyz for pid in ids], dtype=np.float64)
    seen: dict[int, list[int]] = {}
    for pid in ids:
        for el in rec.points3D[pid].track.elements:
            seen.setdefault(el.image_id, []).append(index[pid])
    return xyz, {k: np.asarray(v) for k, v in seen.items()}


def _bounds(xyz: np.ndarray, seen: dict, image_id: int, cam_from_world: np.ndarray) -> Bounds | None:
    pts = xyz[seen[image_id]] if image_id in seen and len(seen[image_id]) >= 5 else xyz
    return depth_bounds_from_points(pts, cam_from_world)


def scene_bounds(views: list[View]) -> Bounds | None:
    known = [v.bounds for v in views if v.bounds is not None]
    if not known:
        return None
    return Bounds(min(b.near for b in known), max(b.far for b in known))


# ---------------------------------------------------------------- structure from motion


def estimate_poses(images_dir, out_dir, max_size: int = 1600, mapper: str = "global", focal_px: float | None = None,
                   seed: int = 0, progress: Progress | None = None, *, matcher: str = "auto",
                   ordered: bool | None = None, repair: bool = True, ar_centres: dict | None = None,
                   pycolmap_options=None) -> Scene:
    """Structure from motion for the photos in ``images_dir``; writes ``out_dir/scene.json`` (units up-to-scale,
    source colmap, per-view and scene depth bounds), ``points3D.npy``, the sparse model ``out_dir/sparse/0`` and
    ``out_dir/colmap.log``, and returns the scene.

    ``mapper`` "global" (GLOMAP) or "incremental"; the other one is tried when fewer than 90% register.
    ``matcher`` "auto" | "exhaustive" | "sequential" | "spatial". ``ordered`` says the names are in capture order
    (video frames, the capture plan's order): neighbour jumps are then checked; None = ordered when sequential
    matching is used or the names are one numbered sequence (`looks_ordered`). ``ar_centres`` {name: AR camera centre} adds the Sim(3) residual check. ``pycolmap_options`` {call: {option: value}} overrides the mappers' options (``config.PosesConfig``). Raises VantageError,
    saying why and what to try, when fewer than 3 views or fewer than half of the images register."""
    import pycolmap  # noqa: F401  (fail early with a clear import error)

    if mapper not in MAPPERS:
        raise VantageError(f"unknown mapper {mapper!r}; use one of {', '.join(MAPPERS)}")
    if int(max_size) < 64:
        raise VantageError(f"--max-size must be at least 64 pixels, got {max_size}")
    if focal_px is not None and not (np.isfinite(focal_px) and focal_px > 0):
        raise VantageError(f"--focal-px must be a positive number of pixels, got {focal_px}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log = out / LOG_NAME
    log.write_text("")
    stages = _Stages(progress)
    timings: dict[str, float] = {}
    try:
        t0 = time.perf_counter()
        inside_out = Path(images_dir).resolve().is_relative_to(out.resolve())  # e.g. a video's frames in OUT/frames
        images = list_images(images_dir, stages, exclude=None if inside_out else out)
        timings["images"] = time.perf_counter() - t0
        n = len(images.names)
        if n < MIN_VIEWS:
            raise VantageError(f"{images.folder} holds {n} usable image(s){_describe_skipped(images.skipped)}; "
                               f"at least {MIN_VIEWS} overlapping photos of the scene are needed")
        work = out / "work"
        if work.exists():
            shutil.rmtree(work)
        work.mkdir()
        db = out / DB_NAME
        if db.exists():
            db.unlink()
        t0 = time.perf_counter()
        sequential = matcher == "sequential" or (matcher == "auto" and n > EXHAUSTIVE_MAX_IMAGES and not ar_centres)
        # a frame matched with ~15 neighbours sharing most of its view needs fewer features (matching cost ~ n^2)
        _extract(db, images, max_size, focal_px, seed, stages, log,
                 max_features=SEQUENTIAL_MAX_FEATURES if sequential else None)
        timings["features"] = time.perf_counter() - t0
        focal_source = "given" if focal_px is not None else _focal_prior_source(db)
        t0 = time.perf_counter()
        priors = _write_pose_priors(db, ar_centres) if ar_centres else 0
        if matcher == "spatial" and priors < n:
            raise VantageError(f"--matcher spatial needs a position prior (AR pose) for every image; {priors} of "
                               f"{n} have one")
        if matcher == "auto" and n > EXHAUSTIVE_MAX_IMAGES and priors == n:
            matcher = "spatial"
        used_matcher = _match(db, n, matcher, seed, stages, log)
        timings["matching"] = time.perf_counter() - t0
        if ordered is None:
            ordered = used_matcher == "sequential" or looks_ordered(images.names)
        calibrated_first = False
        if focal_source == "guess" and used_matcher == "sequential":
            # video frames carry no EXIF and COLMAP's guess (1.2 x the longest side) is far off for a phone (fox:
            # 2304 px for 1375): GLOMAP's first stage, focal lengths from the view graph's fundamental matrices
            t1 = time.perf_counter()
            calibrated_first = _calibrate_view_graph(db, seed, log)
            timings["calibration"] = time.perf_counter() - t1
            if calibrated_first:
                focal_source = "view-graph calibration"

        attempts = []
        t0 = time.perf_counter()

        def attempt(label: str, db_path: Path, which: str):
            rec = _map(db_path, images.folder, work / label, which, n, seed, stages, log, pycolmap_options)
            q = model_quality(rec, images.names, ordered, ar_centres, db_path) if rec is not None else None
            attempts.append({"attempt": label, "mapper": which,
                             "registered": q.registered if q else 0,
                             "reliable": q.reliable if q else False,
                             "reasons": q.reasons if q else ["no model"]})
            return rec, q, label, which

        best = attempt("first", db, mapper)
        other = MAPPERS[1 - MAPPERS.index(mapper)]

        def better(a, b):
            return b if (b[1] is not None and (a[1] is None or b[1].score() > a[1].score())) else a

        if best[1] is None or best[1].registered_fraction < REGISTERED_FALLBACK:
            best = better(best, attempt("fallback", db, other))
        def bad(result) -> bool:
            return result[1] is None or not result[1].reliable

        if repair and bad(best):
            if best[1] is not None and ordered and used_matcher in ("exhaustive", "sequential"):
                seq_db = work / "sequential.db"
                shutil.copy(db, seq_db)
                d = pycolmap.Database.open(str(seq_db))
                d.clear_matches()
                d.clear_two_view_geometries()
                d.close()
                _match(seq_db, n, "sequential", seed, stages, log, loops=False)  # neighbours only
                best = better(best, attempt("sequential-matching", seq_db, mapper))
            if bad(best) and not any(a["mapper"] == other for a in attempts):
                best = better(best, attempt("other-mapper", db, other))
            if bad(best) and focal_source in ("guess", "view-graph calibration") and best[0] is not None:  # no EXIF: refine the guess
                focal_db = work / "focal.db"
                shutil.copy(db, focal_db)
                _set_focal_prior(focal_db, {cam_id: float(cam.mean_focal_length())
                                            for cam_id, cam in best[0].cameras.items()})
                best = better(best, attempt("focal-from-first-pass", focal_db, "global"))
            if bad(best) and focal_source == "guess":  # focal lengths from the fundamental matrices
                calib_db = work / "calibrated.db"
                shutil.copy(db, calib_db)
                calibrated = _calibrate_view_graph(calib_db, seed, log)
                if calibrated:
                    best = better(best, attempt("view-graph-calibration", calib_db, "global"))
        timings["mapping"] = time.perf_counter() - t0
        rec, quality, chosen, chosen_mapper = best
        if rec is None:
            raise VantageError(_failure_message(db, images, 0))
        registered = quality.registered
        if registered < MIN_VIEWS or registered < n / 2:
            raise VantageError(_failure_message(db, images, registered, rec))
        stages.start("quality", 1, "writing the scene")
        scene = _scene_from_model(rec, images, out, quality, attempts, used_matcher, max_size, seed, timings)
        scene.extra["colmap"].update({"mapper": chosen_mapper, "kept_attempt": chosen, "focal_prior": focal_source})
        sparse = out / "sparse" / "0"
        if sparse.exists():
            shutil.rmtree(sparse)
        sparse.mkdir(parents=True)
        rec.write(str(sparse))
        shutil.rmtree(work, ignore_errors=True)
        if ar_centres:
            scene = make_metric(scene, ar_centres, seed)
        write_scene(scene, out)
        stages.update()
        return scene
    except (RuntimeError, ValueError) as exc:  # pycolmap raises these for a failed check inside COLMAP
        raise VantageError(f"COLMAP failed ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); "
                           f"see {log} for details") from exc
    finally:
        stages.close()


def _failure_message(db: Path, images: ImageSet, registered: int, rec=None) -> str:
    """Why the reconstruction failed and what to try."""
    import pycolmap

    n = len(images.names)
    connected = set()
    try:
        d = pycolmap.Database.open(str(db))
        id_to_name = {im.image_id: im.name for im in d.read_all_images()}
        pair_ids, geoms = d.read_two_view_geometries()
        for pid, g in zip(pair_ids, geoms):
            if len(g.inlier_matches) >= 15:
                a, b = pycolmap.pair_id_to_image_pair(pid)
                connected.update({id_to_name.get(a), id_to_name.get(b)})
        d.close()
    except Exception:  # diagnosis is best effort; the failure itself is certain
        pass
    lonely = [name for name in images.names if name not in connected]
    why = []
    if lonely:
        shown = ", ".join(lonely[:4]) + (f" and {len(lonely) - 4} more" if len(lonely) > 4 else "")
        why.append(f"{len(lonely)} of {n} images share too few feature matches with any other ({shown})")
    if registered == 0:
        why.append("no initial image pair with enough matches and baseline was found")
    reason = "; ".join(why) or "the images do not form one consistent model"
    return (f"only {registered} of {n} images registered (need at least {MIN_VIEWS} and at least half): {reason}"
            f"{_describe_skipped(images.skipped)}. Try photos of one scene that overlap by 60-80% and are sharp and "
            f"textured, a larger --max-size, --focal-px if you know the focal length, or --mapper incremental")


def _scene_from_model(rec, images: ImageSet, out: Path, quality: sfm_quality.Quality, attempts: list,
                      matcher: str, max_size: int, seed: int, timings: dict) -> Scene:
    reg = _registered(rec)
    xyz, seen = points_and_observations(rec)
    views = []
    for name in images.names:
        if name not in reg:
            continue
        img = reg[name]
        cam_from_world = _cam_from_world(img)
        path = images.folder / name
        rel = Path(os.path.relpath(path.resolve(), out.resolve())).as_posix()
        views.append(View(rel, _camera_of(rec.cameras[img.camera_id]), cam_from_world,
                          _bounds(xyz, seen, img.image_id, cam_from_world)))
    unregistered = [Path(os.path.relpath((images.folder / n).resolve(), out.resolve())).as_posix()
                    for n in images.names if n not in reg]
    extra = {"poses_quality": quality.to_json() | {"attempts": attempts},
             "colmap": {"matcher": matcher, "max_size": int(max_size), "seed": int(seed), "log": LOG_NAME,
                        "sparse": "sparse/0", "timings_s": {k: round(v, 2) for k, v in timings.items()}}}
    if images.skipped:
        extra["skipped"] = images.skipped
    if not quality.reliable:
        extra["poses_quality"]["unreliable"] = "; ".join(quality.reasons)
    return Scene(views, units="up-to-scale", source="colmap", bounds=scene_bounds(views), root=out,
                 unregistered=unregistered, points_world=xyz, extra=extra)


def estimate_poses_from_video(video, out_dir, max_size: int = 1600, mapper: str = "global",
                              focal_px: float | None = None, seed: int = 0, progress: Progress | None = None, *,
                              repair: bool = True, frame_choice=None, pycolmap_options=None) -> Scene:
    """Structure from motion for a handheld video: frames chosen (sharp, with parallax, capped, in order; see
    `server.pipeline.video`) into ``out_dir/frames``, then `estimate_poses` with sequential matching (neighbours,
    quadratic steps and loop pairs: COLMAP's advice for video) and the neighbour-jump check of an ordered input.
    ``scene.json`` gains ``"video"``: the file, its rotation metadata, the chosen frames and why the others were
    dropped."""
    from server.pipeline.video import FRAMES_DIR, choose_frames

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if progress is not None:
        progress("video", 0.0)
    frames = choose_frames(video, out / FRAMES_DIR, frame_choice)
    if len(frames.names) < MIN_VIEWS:
        raise VantageError(f"only {len(frames.names)} usable frame(s) in {video} (the others blurred or without "
                           f"motion); sweep the phone slowly and steadily past the subject for 10-30 s")
    scene = estimate_poses(out / FRAMES_DIR, out, max_size=max_size, mapper=mapper, focal_px=focal_px, seed=seed,
                           progress=progress, matcher="sequential", ordered=True, repair=repair,
                           pycolmap_options=pycolmap_options)
    scene.extra["video"] = frames.record()
    write_scene(scene, out)
    return scene


# ---------------------------------------------------------------- AR poses: residual and metric scale


def ar_centres_of(scene: Scene) -> dict[str, np.ndarray]:
    """{image file name: AR camera centre (metres)} of a scene's views: from ``ar_world_from_cam`` (column-major,
    translation in elements 12-14) where present, else the pose's centre when the scene is metric."""
    out = {}
    for view in scene.views:
        if view.ar_world_from_cam is not None:
            out[Path(view.name).name] = np.asarray(view.ar_world_from_cam, dtype=np.float64)[12:15]
        elif scene.units == "metric":
            out[Path(view.name).name] = camera_center(np.asarray(view.cam_from_world))
    return out


def make_metric(scene: Scene, ar_centres: dict, seed: int = 0) -> Scene:
    """The SfM scene moved into the AR frame (metres) by a robust Sim(3) of its camera centres onto the AR centres
    of the same images (by file name); unchanged, with the reason recorded, when fewer than 3 match or the fit fails."""
    from guidance.align import ransac_umeyama

    pairs = [(i, ar_centres[Path(v.name).name]) for i, v in enumerate(scene.views) if Path(v.name).name in ar_centres]
    record = scene.extra.setdefault("metric_from_ar", {})
    if len(pairs) < 3:
        record["applied"] = False
        record["reason"] = f"only {len(pairs)} views have AR poses; 3 are needed"
        return scene
    idx = [i for i, _ in pairs]
    src = scene.centers[idx]
    dst = np.stack([np.asarray(c, dtype=np.float64) for _, c in pairs])
    try:
        sim = ransac_umeyama(src, dst, seed=seed)
    except ValueError as exc:
        record["applied"] = False
        record["reason"] = str(exc)
        return scene
    for view in scene.views:
        view.cam_from_world = sim.transform_cam_from_world(view.cam_from_world)
        if view.bounds is not None:
            view.bounds = Bounds(view.bounds.near * sim.scale, view.bounds.far * sim.scale)
    if scene.points_world is not None:
        scene.points_world = sim.apply(scene.points_world)
    scene.bounds = scene_bounds(scene.views)
    scene.units = "metric"
    record.update({"applied": True, "scale": float(sim.scale), "rms_m": float(sim.rms),
                   "inliers": int(sim.inliers.sum()), "views_with_ar": len(pairs),
                   "note": "sparse/0 stays in the SfM frame; scene.json and points3D.npy are in the AR frame"})
    return scene


# ---------------------------------------------------------------- known poses

REFINE_ROUNDS = 2  # bundle adjustments, each after a fresh triangulation with the poses of the one before
# the first of them triangulates with COLMAP's tolerances (4 px, 2 deg) widened this many times: 0.5 deg of AR noise
# is ~6 px on fox at 1000 px, and views whose observations were all refused stayed uncorrected (fox: median 0.076 ->
# 0.028 deg, max 0.50 -> 0.22 deg; flower unchanged)
REFINE_FIRST_LOOSE = 5.0
# no lens model in the scene: a one-term radial distortion is fitted along with the poses. On flower images_8
# (k = 0.025 at 4032 px unmodelled), a pinhole adjustment of the exact poses lands 0.15 deg off at the same
# reprojection error; with the radial term 0.03 deg (k found: 0.024)
REFINE_FREE_RADIAL = True
REFINE_CHECK = True  # keep a refinement only when the leave-out renderings say it helps (`refine_check`)
# photos whose extraction size is below this get SIFT's upsampled first octave for a refinement: on flower images_8
# (504 px) 3x the features, exact poses move 0.020 deg instead of 0.027 and held-out PSNR changes -0.04 dB, not -0.14
REFINE_UPSAMPLE_BELOW = 1000


def _colmap_camera(camera: Camera, camera_id: int, free_radial: bool):
    """The pycolmap camera of a scene camera: its own lens model and parameters when the scene has one (held
    fixed); else PINHOLE, or with ``free_radial`` a radial model starting at k = 0 that bundle adjustment fits
    (SIMPLE_RADIAL; OPENCV when fx and fy differ)."""
    import pycolmap

    K = np.asarray(camera.K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if camera.distortion:
        model = str(camera.distortion["model"]).upper()
        extra = [float(p) for p in camera.distortion.get("params", [])]
    elif free_radial:
        model, extra = ("SIMPLE_RADIAL", [0.0]) if abs(fx - fy) <= 1e-6 * fx else ("OPENCV", [0.0] * 4)
    else:
        model, extra = "PINHOLE", []
    try:
        cam = pycolmap.Camera.create_from_model_name(camera_id, model, float(fx), int(camera.width),
                                                     int(camera.height))
    except Exception as exc:  # an unknown model name
        raise VantageError(f"lens model {model} is not a COLMAP camera model ({exc})") from None
    params = np.asarray(cam.params, dtype=np.float64)
    focal, pp = list(cam.focal_length_idxs()), list(cam.principal_point_idxs())
    extra_idx = list(cam.extra_params_idxs())
    params[focal] = [fx, fy][:len(focal)] if len(focal) == 2 else [0.5 * (fx + fy)]
    params[pp] = [cx, cy]
    if len(extra) != len(extra_idx):
        raise VantageError(f"lens model {model} has {len(extra_idx)} distortion parameters, the scene gives "
                           f"{len(extra)}")
    params[extra_idx] = extra
    cam.params = params
    return cam


def _triangulate(rec, db: Path, root: Path, work: Path, seed: int, log: Path, loose: float = 1.0):
    """Points from the model's poses and the database's matches (poses and intrinsics fixed); ``loose`` > 1 widens
    COLMAP's reprojection and angle tolerances that many times (poses still off by their noise)."""
    import pycolmap

    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = _threads()
    options.random_seed = seed
    if loose != 1.0:
        tri = options.triangulation
        tri.create_max_angle_error *= loose
        tri.continue_max_angle_error *= loose
        tri.merge_max_reproj_error *= loose
        tri.complete_max_reproj_error *= loose
        options.mapper.filter_max_reproj_error *= loose
    pycolmap.set_random_seed(seed)
    tri_dir = work / "triangulated"
    tri_dir.mkdir(exist_ok=True)
    with colmap_log(log):
        return pycolmap.triangulate_points(rec, str(db), str(root), str(tri_dir), clear_points=True,
                                           options=options, refine_intrinsics=False)


def _adjust(rec, free_lens: bool, log: Path) -> None:
    """Bundle adjustment of poses and points (Cauchy loss); focal length and principal point fixed, the lens
    distortion refined only when ``free_lens`` (no lens model was given)."""
    import pycolmap

    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = False
    ba.refine_extra_params = bool(free_lens)
    ba.refine_principal_point = False
    ba.print_summary = False
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    with colmap_log(log):
        pycolmap.bundle_adjustment(rec, ba)


def _write_cameras(db: Path, rec) -> None:
    """The model's cameras (refined lens) into the database, so the next triangulation uses them."""
    import pycolmap

    d = pycolmap.Database.open(str(db))
    try:
        for cam in rec.cameras.values():
            d.update_camera(cam)
    finally:
        d.close()


def _posed_views(scene: Scene, poses: np.ndarray, rec, names: list[str]) -> list[View]:
    """The scene's views with these poses and per-view depth bounds from the model's points."""
    by_name = {img.name: img for img in rec.images.values()}
    xyz, seen = points_and_observations(rec)
    return [View(v.name, v.camera, poses[i], _bounds(xyz, seen, by_name[names[i]].image_id, poses[i]),
                 v.ar_world_from_cam, dict(v.extra)) for i, v in enumerate(scene.views)]


def shift_record(before: np.ndarray, after: np.ndarray, units: str) -> dict:
    """How far a refinement moved the cameras, in the scene's units (metres only for a metric scene), relative to
    the mean camera spacing, and how far it turned them (degrees)."""
    from server.pipeline.geometry import mean_camera_spacing, rotation_error_deg

    shift = np.linalg.norm(camera_center(after) - camera_center(before), axis=1)
    turn = rotation_error_deg(after[:, :, :3], before[:, :, :3])
    spacing = mean_camera_spacing(camera_center(before))
    return {"refined_shift_median": round(float(np.median(shift)), 6),
            "refined_shift_max": round(float(np.max(shift)), 6),
            "refined_shift_units": "m" if units == "metric" else "up-to-scale (scene units)",
            "refined_shift_rel_spacing_median": round(float(np.median(shift) / spacing), 5) if spacing > 0 else None,
            "refined_turn_deg_median": round(float(np.median(turn)), 5),
            "refined_turn_deg_max": round(float(np.max(turn)), 5)}


def triangulate_known_poses(scene: Scene, work_dir, refine: bool = False, progress: Progress | None = None,
                            *, max_size: int = 1600, seed: int = 0, matcher: str = "auto") -> Scene:
    """Sparse points and depth bounds for a scene whose poses are known (the phone's metric AR poses): match
    features, triangulate with the poses and intrinsics (and the lens model, when the scene has one) fixed.

    ``refine=True`` then runs bundle adjustment from the given poses (twice, re-triangulating in between, with a
    radial lens term when the scene has no lens model), maps the result back onto the given frame by a Sim(3) of
    orientations and centres, and judges it by leave-out renderings (`server.pipeline.refine_check`): the refined
    poses are kept only when they render the held-out views better by more than the measure's noise, otherwise the
    given poses stay. Which happened and why is in ``extra["known_pose_triangulation"]["refinement"]``; a kept
    refinement records each original pose in ``view.extra["ar_cam_from_world"]`` and the shift in the scene's units.
    Returns a new Scene (units unchanged, points_world filled, bounds set); COLMAP's log goes to
    ``work_dir/colmap.log``. Matching is exhaustive up to 60 views, else spatial (neighbours by the known
    positions); ``matcher`` forces one."""
    import pycolmap

    if len(scene.views) < 2:
        raise VantageError(f"known-pose triangulation needs at least 2 views, the scene has {len(scene.views)}")
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    log = work / LOG_NAME
    log.write_text("")
    stages = _Stages(progress, {"features": 0.35, "matching": 0.35, "mapping": 0.25, "quality": 0.05})
    try:
        paths = [scene.image_path(i).resolve() for i in range(len(scene.views))]
        for p in paths:
            if not p.is_file():
                raise VantageError(f"image {p} of the scene does not exist; check the scene's image names")
        root = Path(os.path.commonpath([p.parent for p in paths]))
        names = [p.relative_to(root).as_posix() for p in paths]
        db = work / DB_NAME
        if db.exists():
            db.unlink()
        free_lens = bool(refine and REFINE_FREE_RADIAL and not any(v.camera.distortion for v in scene.views))
        rec = pycolmap.Reconstruction()
        cam_ids: dict[tuple, int] = {}
        for i, view in enumerate(scene.views):
            cam = view.camera
            key = (cam.width, cam.height, tuple(np.round(np.asarray(cam.K).ravel(), 6)), repr(cam.distortion))
            if key not in cam_ids:
                cam_ids[key] = len(cam_ids) + 1
                rec.add_camera_with_trivial_rig(_colmap_camera(cam, cam_ids[key], free_lens))
            image = pycolmap.Image(name=names[i], camera_id=cam_ids[key], image_id=i + 1)
            rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.asarray(view.cam_from_world)[:3]))
        # the database mirrors the model's cameras, rigs, frames and images (same ids); then features and matches
        d = pycolmap.Database.open(str(db))
        for cam_id in sorted(rec.cameras):
            d.write_camera(rec.cameras[cam_id], use_camera_id=True)
        for rig_id in sorted(rec.rigs):
            d.write_rig(rec.rigs[rig_id], use_rig_id=True)
        for frame_id in sorted(rec.frames):
            d.write_frame(rec.frames[frame_id], use_frame_id=True)
        for image_id in sorted(rec.images):
            d.write_image(rec.images[image_id], use_image_id=True)
        given = np.stack([np.asarray(v.cam_from_world, dtype=np.float64)[:3] for v in scene.views])
        centres = camera_center(given)
        n = len(scene.views)
        strategy = matcher if matcher != "auto" else ("exhaustive" if n <= EXHAUSTIVE_MAX_IMAGES else "spatial")
        d.close()
        if strategy == "spatial":
            _write_pose_priors(db, {Path(nm).name: c for nm, c in zip(names, centres)})
        longest = max(max(v.camera.width, v.camera.height) for v in scene.views)
        upsample = bool(refine and min(int(max_size), longest) < REFINE_UPSAMPLE_BELOW)
        extraction = _extraction_options(max_size, upsample=upsample)
        stages.start("features", n, "extracting features")
        chunk = max(1, n // 10)
        for i in range(0, n, chunk):
            with colmap_log(log):
                pycolmap.extract_features(str(db), str(root), image_names=names[i:i + chunk],
                                          extraction_options=extraction, device=pycolmap.Device.cpu)
            stages.update(len(names[i:i + chunk]))
        _match(db, n, strategy, seed, stages, log)
        steps = 1 + (REFINE_ROUNDS + int(REFINE_CHECK) if refine else 0)
        stages.start("mapping", steps, "triangulating (poses fixed)" + (", refining" if refine else ""))
        rec = _triangulate(rec, db, root, work, seed, log)
        stages.update()
        if rec.num_points3D() < 5:
            raise VantageError(f"triangulation with the known poses found {rec.num_points3D()} 3D points: the views "
                               "share too few feature matches or the poses do not fit the images; capture more "
                               "overlapping, textured views")
        refinement = None
        if refine:
            rec, refinement = _refine(scene, rec, given, names, db, root, work, seed, log, free_lens, stages)
            refinement["upsampled_features"] = upsample
        kept = bool(refinement and refinement["kept"])
        stages.start("quality", 1, "writing the scene")
        by_name = {img.name: img for img in rec.images.values()}
        poses = np.stack([_cam_from_world(by_name[nm]) for nm in names]) if kept else given
        views = _posed_views(scene, poses, rec, names)
        if kept:
            for view, original in zip(views, given):
                view.extra["ar_cam_from_world"] = original.tolist()
        reproj = float(rec.compute_mean_reprojection_error())
        track = float(rec.compute_mean_track_length())
        empty = [v.name for v, nm in zip(scene.views, names) if by_name[nm].num_points3D == 0]
        if len(empty) > n / 2:
            raise VantageError(f"{len(empty)} of {n} views see none of the triangulated points: the poses do not fit "
                               "the images (wrong AR poses, or the wrong images); re-capture or run `vantage poses "
                               "IMAGES_DIR -o SCENE_DIR` to estimate poses from the images")
        reasons = []
        if reproj > sfm_quality.MAX_REPROJ_PX:
            reasons.append(f"mean reprojection error {reproj:.2f} px is above {sfm_quality.MAX_REPROJ_PX} px")
        if track < sfm_quality.MIN_TRACK_LENGTH:
            reasons.append(f"mean track length {track:.2f} is below {sfm_quality.MIN_TRACK_LENGTH} "
                           "(the poses barely agree with the matches)")
        if empty:
            reasons.append(f"{len(empty)} view(s) see no triangulated point: {', '.join(empty[:4])}")
        quality = {"reliable": not reasons, "reasons": reasons, "points": int(rec.num_points3D()),
                   "mean_reprojection_error_px": round(reproj, 4), "mean_track_length": round(track, 4),
                   "views_without_points": empty}
        if reasons:
            quality["unreliable"] = "; ".join(reasons)
        if kept:
            quality |= shift_record(given, poses, scene.units)
        if refinement is not None:
            quality["refinement"] = refinement
        xyz, _ = points_and_observations(rec)
        out = Scene(views, units=scene.units, source=scene.source, bounds=scene_bounds(views), root=scene.root,
                    unregistered=list(scene.unregistered), points_world=xyz,
                    extra=dict(scene.extra) | {"known_pose_triangulation": quality | {"refined": kept,
                                                                                       "log": str(log)}})
        stages.update()
        return out
    finally:
        stages.close()


def _refine(scene: Scene, rec, given: np.ndarray, names: list[str], db: Path, root: Path, work: Path, seed: int,
            log: Path, free_lens: bool, stages: _Stages):
    """Bundle adjustment from the given poses, mapped back onto their frame, then the leave-out check. Returns the
    model to keep (the refined one, or the triangulation with the given poses) and the refinement record."""
    import pycolmap

    from guidance.align import align_poses
    from server.pipeline.refine_check import check_refinement

    t0 = time.perf_counter()
    original = pycolmap.Reconstruction(rec)
    for k in range(REFINE_ROUNDS):
        # the first round triangulates with loose tolerances (the given poses are off by their noise), later ones
        # with COLMAP's own: tracks that wrong poses split join again once the poses are better
        _write_cameras(db, rec)
        rec = _triangulate(rec, db, root, work, seed, log, loose=REFINE_FIRST_LOOSE if k == 0 else 1.0)
        _adjust(rec, free_lens, log)
        stages.update()
    by_name = {img.name: img for img in rec.images.values()}
    refined = np.stack([_cam_from_world(by_name[nm]) for nm in names])
    # bundle adjustment's gauge drifts; map the refined model back onto the given frame (metric for AR poses),
    # fitting orientations and centres together (centres of a forward-facing capture barely fix a rotation)
    sim = align_poses(refined, given)
    rec.transform(pycolmap.Sim3d(sim.scale, pycolmap.Rotation3d(sim.R), sim.t))
    refined = sim.transform_cam_from_world(refined)
    record = {"rounds": REFINE_ROUNDS, "first_round_loose": REFINE_FIRST_LOOSE,
              "sim3_scale": round(float(sim.scale), 6),
              "proposed": shift_record(given, refined, scene.units), "lens": _lens_record(scene, rec, free_lens)}
    adjust_seconds = time.perf_counter() - t0
    if REFINE_CHECK:
        views = _posed_views(scene, given, original, names)
        before = Scene(views, scene.units, scene.source, scene_bounds(views), root=scene.root)
        after = Scene([View(v.name, v.camera, p, v.bounds) for v, p in zip(views, refined)], scene.units,
                      scene.source, before.bounds, root=scene.root)  # the same depth bounds: only the poses differ
        try:
            record = check_refinement(before, after).to_json() | record
        except VantageError as exc:  # (e.g. no depth bounds): unjudged is not kept
            record = {"kept": False, "reason": f"not checked ({exc}); the original poses are kept"} | record
        stages.update()
    else:
        record = {"kept": True, "reason": "kept without a check (REFINE_CHECK off)"} | record
    record["adjust_seconds"] = round(adjust_seconds, 2)
    return (rec if record["kept"] else original), record


def _lens_record(scene: Scene, rec, free_lens: bool) -> dict:
    """What the adjustment assumed about the lens: the scene's model (fixed), pinhole, or the radial term it fitted
    (not written into the scene: the photos are not undistorted by a guess)."""
    if not free_lens:
        models = sorted({str(v.camera.distortion["model"]) for v in scene.views if v.camera.distortion})
        return {"model": models[0] if len(models) == 1 else models or "PINHOLE", "refined": False}
    cams = list(rec.cameras.values())
    return {"model": cams[0].model.name, "refined": True,
            "fitted_params": [[round(float(c.params[i]), 6) for i in c.extra_params_idxs()] for c in cams]}
