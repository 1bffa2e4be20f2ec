"""Camera poses with pycolmap (CPU): structure from motion for a folder of photos, and triangulation with known
(AR) poses for phone captures. This module is the public face of the pose steps; the work is done in:

- `server.pipeline.sfm`: `estimate_poses` / `estimate_poses_from_video`. SIFT extraction (downscaled to
  ``max_size``), matching (exhaustive for small sets, sequential for long ones, spatial when pose priors exist),
  geometric verification and GLOMAP (``global_mapping``) or the incremental mapper, falling back to the other when
  fewer than 90% of the images register; the model is checked (`server.pipeline.sfm_quality`) and repaired where
  possible (`server.pipeline.sfm_repair`); an unreliable model is flagged in ``scene.json``. pycolmap runs in a child
  process (`server.pipeline.colmap_process`), so progress moves during its long calls and ``cancel()`` stops it.
- `server.pipeline.triangulation`: `triangulate_known_poses` keeps the views' poses fixed (metric AR poses), matches
  features and triangulates points, giving metric depth bounds; ``refine=True`` adds a bundle adjustment
  (`server.pipeline.pose_refinement`), kept only when leave-out renderings say it helps
  (`server.pipeline.refine_check`).
- `server.pipeline.ar_alignment`: the Sim(3) that makes an SfM scene metric in the phone's AR frame.
- `server.pipeline.image_set` (the input photos), `server.pipeline.colmap_steps` (extraction, priors, matching),
  `server.pipeline.colmap_model` (model -> numbers, quality), `server.pipeline.colmap_util` (log capture, databases,
  options), `server.pipeline.pose_stages` (progress bars and the progress callback).

COLMAP's own log goes to ``OUT/colmap.log``; the terminal gets one progress bar per stage. The constants below are
re-exported for reading; to change one, set it on the module that owns it.
"""

from __future__ import annotations

from server.pipeline.ar_alignment import ar_centres_of, make_metric
from server.pipeline.colmap_model import (
    VIEW_GRAPH_MAX_MATCHES,
    VIEW_GRAPH_MIN_INLIERS,
    model_quality,
    pair_agreements,
    points_and_observations,
    scene_bounds,
)
from server.pipeline.colmap_steps import (
    EXHAUSTIVE_MAX_IMAGES,
    LOOP_KEYFRAMES,
    SEQUENTIAL_MAX_FEATURES,
    SEQUENTIAL_OVERLAP,
    looks_ordered,
    loop_pairs,
)
from server.pipeline.colmap_util import DB_NAME, LOG_NAME, colmap_log
from server.pipeline.image_set import IMAGE_EXTENSIONS, MIN_IMAGE_SIDE, ImageSet, list_images
from server.pipeline.pose_refinement import (
    REFINE_CHECK,
    REFINE_FIRST_LOOSE,
    REFINE_FREE_RADIAL,
    REFINE_ROUNDS,
    REFINE_UPSAMPLE_BELOW,
    shift_record,
)
from server.pipeline.pose_stages import Progress
from server.pipeline.sfm import MIN_VIEWS, estimate_poses, estimate_poses_from_video
from server.pipeline.sfm_repair import MAPPERS, REGISTERED_FALLBACK
from server.pipeline.triangulation import colmap_camera as _colmap_camera
from server.pipeline.triangulation import triangulate_known_poses

__all__ = [
    "estimate_poses",
    "estimate_poses_from_video",
    "triangulate_known_poses",
    "ar_centres_of",
    "make_metric",
    "list_images",
    "ImageSet",
    "model_quality",
    "pair_agreements",
    "points_and_observations",
    "scene_bounds",
    "looks_ordered",
    "loop_pairs",
    "shift_record",
    "colmap_log",
    "Progress",
    "IMAGE_EXTENSIONS",
    "MIN_IMAGE_SIDE",
    "MIN_VIEWS",
    "MAPPERS",
    "REGISTERED_FALLBACK",
    "EXHAUSTIVE_MAX_IMAGES",
    "SEQUENTIAL_OVERLAP",
    "LOOP_KEYFRAMES",
    "SEQUENTIAL_MAX_FEATURES",
    "VIEW_GRAPH_MIN_INLIERS",
    "VIEW_GRAPH_MAX_MATCHES",
    "LOG_NAME",
    "DB_NAME",
    "REFINE_ROUNDS",
    "REFINE_FIRST_LOOSE",
    "REFINE_FREE_RADIAL",
    "REFINE_CHECK",
    "REFINE_UPSAMPLE_BELOW",
    "_colmap_camera",
]
