"""The pycolmap steps before mapping, shared by structure from motion (`server.pipeline.sfm`) and known-pose
triangulation (`server.pipeline.triangulation`): feature extraction, focal-length and position priors, matching
(exhaustive, sequential with loop pairs, spatial) with geometric verification, view-graph calibration, and
triangulation from fixed poses."""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import numpy as np

from server.pipeline.colmap_util import (
    colmap_log,
    database,
    extraction_options,
    matching_options,
    threads,
    verification_options,
)

EXHAUSTIVE_MAX_IMAGES = 60  # above this, sequential (or spatial) matching
SEQUENTIAL_OVERLAP = 10  # neighbours each frame is matched with (plus quadratic ones: 2, 4, 8, ...)
LOOP_KEYFRAMES = 20  # frames matched pairwise for loop closure in a long sequence
SEQUENTIAL_MAX_FEATURES = 4096  # SIFT features per image when matching sequentially (COLMAP's default: 8192)
# matching one pair costs about this share of extracting one image's features (flower images_8: 561 pairs in
# 10.9 s, 34 images in 7.3 s): the time-based progress estimate while matching runs (display only)
MATCH_PAIR_COST = 0.09


def extract_in_chunks(db: Path, folder: Path, names: list[str], stages, log: Path, **options) -> None:
    """``pycolmap.extract_features`` over ``names`` in ten chunks (one progress step each), ``options`` as given."""
    import pycolmap

    chunk = max(1, len(names) // 10)
    for i in range(0, len(names), chunk):
        part = names[i : i + chunk]
        with colmap_log(log):
            pycolmap.extract_features(str(db), str(folder), image_names=part, **options)
        stages.update(len(part))


def extract(
    db: Path, images, max_size: int, focal_px: float | None, stages, log: Path, max_features: int | None = None
) -> None:
    """Import ``images`` (an `ImageSet`: one SIMPLE_RADIAL camera when all have one size) and extract SIFT."""
    import pycolmap

    same_size = len(set(images.sizes.values())) == 1
    mode = pycolmap.CameraMode.SINGLE if same_size else pycolmap.CameraMode.AUTO
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    extraction = extraction_options(max_size, max_features)
    stages.start("features", len(images.names), "extracting features")
    with colmap_log(log):
        with database(db):
            pass  # (creates it)
        pycolmap.import_images(str(db), str(images.folder), camera_mode=mode, image_names=images.names, options=reader)
    if focal_px is not None:
        set_focal_prior(db, float(focal_px))
    extract_in_chunks(
        db,
        images.folder,
        images.names,
        stages,
        log,
        camera_mode=mode,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )


def focal_prior_source(db_path: Path) -> str:
    """Where the cameras' focal lengths come from: "exif" (all), "exif (some)" or "guess" (1.2 x the longest side)."""
    with database(db_path) as db:
        flags = [cam.has_prior_focal_length for cam in db.read_all_cameras()]
    return "exif" if flags and all(flags) else "exif (some)" if any(flags) else "guess"


def set_focal_prior(db_path: Path, focal_px: float | dict) -> None:
    """Give the database's cameras this focal length (pixels at the image's resolution; or {camera_id: focal} for
    some of them) as a prior."""
    with database(db_path) as db:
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


def write_pose_priors(db_path: Path, centres_by_file: dict) -> int:
    """Position priors (camera centres, e.g. from AR poses; keyed by file name) for the database's images, for
    spatial matching; returns how many images got one."""
    import pycolmap

    count = 0
    with database(db_path) as db:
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
    return count


def looks_ordered(names: list[str]) -> bool:
    """Whether file names look like one numbered sequence (video frames, a phone's IMG_0001...): one prefix and
    a frame number for at least 80% of them."""
    prefixes = []
    for name in names:
        m = re.match(r"^(.*?)(\d+)\.[A-Za-z0-9]+$", Path(name).name)
        if m:
            prefixes.append((str(Path(name).parent), m.group(1)))
    if len(names) < 4 or not prefixes:
        return False
    return Counter(prefixes).most_common(1)[0][1] >= 0.8 * len(names)


def loop_pairs(n: int, overlap: int = 10, keyframes: int = LOOP_KEYFRAMES) -> list[tuple[int, int]]:
    """Index pairs (i < j) between ``keyframes`` frames spread evenly over a sequence of ``n``, leaving out pairs
    that sequential matching with ``overlap`` already covers: a vocabulary-tree-free loop detection, so that a
    capture circling back on itself closes the loop."""
    if n <= overlap + 1:
        return []
    step = max(1, n // keyframes)
    keys = list(range(0, n, step))
    return [(a, b) for k, a in enumerate(keys) for b in keys[k + 1 :] if b - a > overlap]


def expected_pairs(n: int, strategy: str) -> int:
    """Roughly how many image pairs a strategy matches (for the progress estimate only)."""
    if strategy == "exhaustive":
        return n * (n - 1) // 2
    if strategy == "sequential":
        return n * min(n - 1, SEQUENTIAL_OVERLAP + int(np.log2(max(n, 2)))) + len(loop_pairs(n, SEQUENTIAL_OVERLAP))
    return n * min(50, max(10, n // 2))


def resolve_strategy(strategy: str, n: int) -> str:
    return ("exhaustive" if n <= EXHAUSTIVE_MAX_IMAGES else "sequential") if strategy == "auto" else strategy


def match(
    db: Path,
    n: int,
    strategy: str,
    seed: int,
    stages,
    log: Path,
    loops: bool = True,
    seconds_per_image: float | None = None,
) -> str:
    """Feature matching + geometric verification; returns the strategy used. ``seconds_per_image`` (what feature
    extraction took per image) sizes the time-based progress estimate."""
    import pycolmap

    matching = matching_options()
    verification = verification_options(seed)
    strategy = resolve_strategy(strategy, n)
    expected = (
        MATCH_PAIR_COST * seconds_per_image * expected_pairs(n, strategy)
        if seconds_per_image and strategy in ("exhaustive", "sequential", "spatial")
        else None
    )
    stages.start("matching", 1, f"matching ({strategy})", expected_s=expected)
    with colmap_log(log):
        if strategy == "exhaustive":
            pycolmap.match_exhaustive(
                str(db), matching_options=matching, verification_options=verification, device=pycolmap.Device.cpu
            )
        elif strategy == "sequential":
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = SEQUENTIAL_OVERLAP
            pairing.quadratic_overlap = True
            pycolmap.match_sequential(
                str(db),
                matching_options=matching,
                pairing_options=pairing,
                verification_options=verification,
                device=pycolmap.Device.cpu,
            )
            if loops:
                _match_loop_pairs(db, matching, verification)
        elif strategy == "spatial":
            spatial = pycolmap.SpatialPairingOptions()
            spatial.ignore_z = False  # AR positions are 3D
            spatial.max_num_neighbors = min(50, max(10, n // 2))
            pycolmap.match_spatial(
                str(db),
                matching_options=matching,
                pairing_options=spatial,
                verification_options=verification,
                device=pycolmap.Device.cpu,
            )
        else:
            raise ValueError(f"unknown matching strategy {strategy!r}")
    stages.update()
    return strategy


def _match_loop_pairs(db: Path, matching, verification) -> None:
    """Loop closure without a vocabulary tree: keyframes spread over the sequence are matched pairwise."""
    import pycolmap

    with database(db) as d:
        names = sorted(im.name for im in d.read_all_images())
    pairs = loop_pairs(len(names), SEQUENTIAL_OVERLAP)
    if not pairs:
        return
    pair_file = Path(db).with_suffix(".loop_pairs.txt")
    pair_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
    imported = pycolmap.ImportedPairingOptions()
    imported.match_list_path = str(pair_file)
    pycolmap.match_image_pairs(
        str(db),
        matching_options=matching,
        pairing_options=imported,
        verification_options=verification,
        device=pycolmap.Device.cpu,
    )


def clear_matches(db: Path) -> None:
    """Drop a database's matches and verified pairs (its features stay)."""
    with database(db) as d:
        d.clear_matches()
        d.clear_two_view_geometries()


def calibrate_view_graph(db: Path, seed: int, log: Path) -> bool:
    """Focal lengths of the database's cameras from the fundamental matrices of its verified pairs (GLOMAP's view
    graph calibration), written back as priors with the re-estimated relative poses; False when it fails."""
    import pycolmap

    calibration = pycolmap.ViewGraphCalibrationOptions()
    calibration.random_seed = seed
    with colmap_log(log):
        return bool(pycolmap.calibrate_view_graph(str(db), calibration))


def triangulate(rec, db: Path, root: Path, work: Path, seed: int, log: Path, loose: float = 1.0):
    """Points from the model's poses and the database's matches (poses and intrinsics fixed); ``loose`` > 1 widens
    COLMAP's reprojection and angle tolerances that many times (poses still off by their noise)."""
    import pycolmap

    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = threads()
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
        return pycolmap.triangulate_points(
            rec, str(db), str(root), str(tri_dir), clear_points=True, options=options, refine_intrinsics=False
        )
