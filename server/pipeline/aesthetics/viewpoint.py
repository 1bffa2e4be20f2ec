"""The viewpoint objective: the score that *decides* where to stand, blind to how an image was made.

The photo score (``Scorer.score``: the learned model, technical quality and ``naturalness`` blended) rates a photograph
as a photograph, and so it also rates rendering artefacts: blur, ghosted edges, stretched borders. Ranking rendered
viewpoints with it ranks how sharp each rendering is (nearest to a captured camera wins). The viewpoint objective keeps
what a viewpoint changes and drops what the renderer changes:

* **image term**: the same learned model, on the frame with its border band (``border_band``: where a rendering may
  show the renderer's hole fill rather than the scene) replaced by the mirror image of its inside, squashed to the
  model's input, lightly blurred (``blur_sigma`` pixels there, where MPI ghosting and sub-pixel resampling vanish)
  and averaged over a small grid of shifts (test-time averaging: one 1-pixel shift moved the raw model by as much as
  the spread between photos). No quality terms.
  With ``image_model="head"`` the score of each view is the viewpoint head's instead (``viewpoint_head.py``: the
  model's score plus a read-out of its frozen features trained on PARA to rank a photo's own framing above shifted,
  tilted and zoomed ones and to ignore ghosting, blur and stretched borders); only for the bundled model, and only when
  the bundled ``aesthetic.viewpoint.json`` (``resources.py``) belongs to its version (otherwise the model's score).
* **subject term**: from the scene's 3D subject (``server.pipeline.subject``) projected into the candidate camera:
  ``subject_weight * placement`` (thirds or middle is good, edges are bad) and ``cut_penalty`` when the frame cuts the
  subject or faces away from it (sees its back or top), so such a candidate never wins over one that frames it whole. It
  needs a pose, so photos without one get the image term alone.

Both are deterministic; the spread over the shifts is kept, so decisions can weigh a gain against noise. The settings
were chosen on the fox capture's photos (``benchmarks.score_stability`` reports them on flower).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from server.pipeline.subject import Framing, FramingConfig


@dataclass(frozen=True)
class ViewpointConfig:
    """The viewpoint objective's settings (see the module docstring)."""

    # the frame's border band, a fraction of each side, replaced by the mirror image of the inner frame before the
    # image term: what a rendering may show there is the renderer's fill, not the scene (a candidate counts with up to
    # 1 - search.MIN_COVERAGE = 3 % of its pixels unseen, a band along its border). On the synthetic keep-the-photo
    # scene the fill raised novel candidates by 0.0044 on average (std 0.0054, a third of the true spread); with the
    # band replaced the fill's effect was 0.0000
    border_band: float = 0.03
    # Gaussian blur at the model's input size, pixels (chosen on fox: 1.0 left a 0.012 photo-render gap)
    blur_sigma: float = 1.5
    shift_px: float = 1.0  # test-time shifts: a shift_grid x shift_grid lattice over +-shift_px at the input size
    shift_grid: int = 3
    subject_weight: float = 0.02  # weight of the subject's placement ([-1, 1]) in the objective
    # subtracted when the candidate cuts (or faces away from) the subject: below every whole framing
    cut_penalty: float = 1.0
    framing: FramingConfig = field(default_factory=FramingConfig)
    # the image term's scorer: "head" = the viewpoint head (the bundled aesthetic.viewpoint.json: the model's score plus
    # a read-out trained to rank a photo's own framing above shifted / tilted / zoomed ones and to ignore rendering
    # artefacts), used when the objective's model is the bundled one and the read-out belongs to its version;
    # otherwise (and with "model") the model's score
    image_model: str = "model"


def without_border(image: np.ndarray, border: float) -> np.ndarray:
    """``image`` with the band of ``border`` (a fraction of each side) along its edges replaced by the mirror image of
    what lies inside it: whatever a renderer filled there is gone, while the frame keeps its size and geometry (the
    thirds lines stay where the photographer's frame has them; cropping instead moved them by 1 % of the width)."""
    if border <= 0:
        return image
    h, w = image.shape[:2]
    dy, dx = min(int(round(border * h)), (h - 1) // 3), min(int(round(border * w)), (w - 1) // 3)
    if dy == 0 and dx == 0:
        return image
    inner = np.ascontiguousarray(image[dy : h - dy, dx : w - dx])
    return cv2.copyMakeBorder(inner, dy, dy, dx, dx, cv2.BORDER_REFLECT_101)


@dataclass
class ViewpointScores:
    """The image term per image: mean over the test-time shifts and their spread (std)."""

    mean: np.ndarray  # (N,)
    spread: np.ndarray  # (N,)


class ViewpointObjective:
    """Scores images (and, given a subject framing, viewpoints) with a learned aesthetics model."""

    def __init__(self, model, config: ViewpointConfig | None = None):
        self.model = model  # an OnnxAestheticModel (the scorer's)
        self.config = config or ViewpointConfig()
        if self.config.image_model not in ("head", "model"):
            raise ValueError(f"ViewpointConfig.image_model must be 'head' or 'model', not {self.config.image_model!r}")
        self.head = None  # viewpoint_head.HeadScorer when the head is in use
        if self.config.image_model == "head":
            from server.pipeline.aesthetics.viewpoint_head import head_scorer_for

            self.head = head_scorer_for(model)

    @property
    def image_model(self) -> str:
        """What the image term uses: "head" or "model" (a plug-in model, or no read-out for this model, gives
        "model")."""
        return "head" if self.head is not None else "model"

    @property
    def name(self) -> str:
        c = self.config
        head = f", head {self.head.head.version}" if self.head is not None else ""
        return f"viewpoint(blur {c.blur_sigma:g}px, {c.shift_grid}x{c.shift_grid} shifts of {c.shift_px:g}px{head})"

    def _views(self, rgb: np.ndarray) -> list[np.ndarray]:
        """The image at the model's input size, blurred, under each test-time shift."""
        h, w = self.model.input_size
        a = without_border(np.asarray(rgb), self.config.border_band)
        interp = cv2.INTER_AREA if a.shape[0] > h else cv2.INTER_LINEAR
        side = self.head.head.common_side if self.head is not None else 0
        if 0 < side < min(h, w):  # the head's common resolution (as in its training): area down, then up
            x = cv2.resize(
                cv2.resize(a, (side, side), interpolation=cv2.INTER_AREA), (w, h), interpolation=cv2.INTER_LINEAR
            )
        else:
            x = cv2.resize(a, (w, h), interpolation=interp)
        x = x.astype(np.float32)
        c = self.config
        if c.blur_sigma > 0:
            x = cv2.GaussianBlur(x, (0, 0), c.blur_sigma)
        steps = np.linspace(-c.shift_px, c.shift_px, c.shift_grid) if c.shift_grid > 1 else np.zeros(1)
        out = []
        for dy in steps:
            for dx in steps:
                m = np.array([[1, 0, dx], [0, 1, dy]], np.float32)
                v = (
                    x
                    if dx == 0 and dy == 0
                    else cv2.warpAffine(x, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
                )
                out.append(np.clip(v + 0.5, 0, 255).astype(np.uint8))
        return out

    def image_scores(self, images: list[np.ndarray], batch_size: int = 72) -> ViewpointScores:
        """The image term of each RGB uint8 image: mean and spread over the test-time shifts."""
        if not len(images):
            return ViewpointScores(np.zeros(0), np.zeros(0))
        views = [v for img in images for v in self._views(img)]
        if self.head is not None:
            lo, hi = self.model.contract.score_range
            unit = np.clip((self.head.scores(views, batch_size) - lo) / (hi - lo), 0.0, 1.0)
        else:
            unit = self._unclipped(self.model.raw(views, batch_size))
        unit = unit.reshape(len(images), -1).astype(np.float64)
        return ViewpointScores(unit.mean(1), unit.std(1))

    def _unclipped(self, raw: np.ndarray) -> np.ndarray:
        """The model's score over its declared range, *not* clipped to [0, 1]: blurred images of a dim scene can
        score below the range's bottom, and clipping them all to 0 would erase the ranking between them (5 of the fox
        capture's 67 photos were 0 in all nine shifted copies)."""
        c = self.model.contract
        if c.output_kind != "score":
            return self.model.to_unit(raw)
        lo, hi = c.score_range
        return (raw[:, c.score_index] - lo) / (hi - lo)

    def subject_term(self, framing: Framing) -> np.ndarray:
        """What the subject adds to each candidate's objective (N,)."""
        c = self.config
        return c.subject_weight * framing.placement - c.cut_penalty * framing.rejected().astype(np.float64)
