"""Similarity (Sim(3)) alignment of point sets, e.g. SfM camera centres to the phone's AR camera centres.

Pure numpy, no I/O. ``dst ~ scale * R @ src + t``. Used to make an up-to-scale SfM scene metric (and in the phone's
world frame) from the AR poses of the same views, and to measure how well two pose sets agree (the RMS residual).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Sim3:
    """``dst_from_src``: ``x_dst = scale * R @ x_src + t``; ``rms`` is the fit's residual (dst units) when fitted,
    ``inliers`` the points a robust fit kept (all of them for a plain fit)."""

    scale: float
    R: np.ndarray
    t: np.ndarray
    rms: float = float("nan")
    inliers: np.ndarray | None = field(default=None, repr=False)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Points (..., 3) from the source frame to the destination frame."""
        p = np.asarray(points, dtype=np.float64)
        return self.scale * (p @ self.R.T) + self.t

    def transform_cam_from_world(self, cam_from_world: np.ndarray) -> np.ndarray:
        """``cam_from_world`` (3x4 or 4x4, stacks allowed) expressed in the destination world; stays rigid:
        the camera frame is scaled with the world, so the centre moves to ``apply(centre)`` and the viewing
        direction rotates by ``R``."""
        m = np.asarray(cam_from_world, dtype=np.float64)
        Rc, tc = m[..., :3, :3], m[..., :3, 3]
        R_new = Rc @ self.R.T
        t_new = self.scale * tc - np.einsum("...ij,j->...i", R_new, self.t)
        out = m.copy()
        out[..., :3, :3] = R_new
        out[..., :3, 3] = t_new
        return out

    def matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix ``[[s R, t], [0, 1]]``."""
        M = np.eye(4)
        M[:3, :3] = self.scale * self.R
        M[:3, 3] = self.t
        return M

    def inverse(self) -> "Sim3":
        """``src_from_dst``."""
        R_inv = self.R.T
        return Sim3(1.0 / self.scale, R_inv, -(R_inv @ self.t) / self.scale, self.rms / self.scale)

    def to_json(self) -> dict:
        return {"scale": float(self.scale), "R": self.R.tolist(), "t": self.t.tolist(), "rms": float(self.rms)}


def _check(src, dst) -> tuple[np.ndarray, np.ndarray]:
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"src and dst must both be (N, 3), got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"a Sim(3) fit needs at least 3 point pairs, got {len(src)}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("src and dst must be finite")
    return src, dst


def _residuals(sim: Sim3, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    return np.linalg.norm(sim.apply(src) - dst, axis=1)


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Sim3:
    """Least-squares similarity (Umeyama 1991) mapping ``src`` (N, 3) onto ``dst`` (N, 3); ``with_scale=False``
    fits a rigid transform (scale 1). Raises ValueError for fewer than 3 pairs or a degenerate (collinear) source."""
    src, dst = _check(src, dst)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    var_s = (a * a).sum() / len(src)
    if var_s <= 1e-300:
        raise ValueError("the source points all coincide; a Sim(3) is undefined")
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    if S[1] <= 1e-12 * max(S[0], 1e-300):
        raise ValueError("the points are collinear; the rotation about their line is undefined")
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    scale = float(np.trace(np.diag(S) @ D) / var_s) if with_scale else 1.0
    t = mu_d - scale * R @ mu_s
    sim = Sim3(scale, R, t)
    res = _residuals(sim, src, dst)
    sim.rms = float(np.sqrt(np.mean(res**2)))
    sim.inliers = np.ones(len(src), bool)
    return sim


def ransac_umeyama(
    src: np.ndarray,
    dst: np.ndarray,
    with_scale: bool = True,
    threshold: float | None = None,
    iterations: int = 500,
    seed: int = 0,
    min_inliers: int = 3,
) -> Sim3:
    """Robust Sim(3): RANSAC over minimal 3-point samples, then a least-squares refit on the inliers.

    ``threshold`` is the inlier distance in ``dst`` units (default: 5% of the median distance of ``dst`` from its
    centroid). The returned ``rms`` is over the inliers, ``inliers`` marks them. Deterministic for a given ``seed``.
    Raises ValueError when no sample yields ``min_inliers`` inliers."""
    src, dst = _check(src, dst)
    n = len(src)
    if threshold is None:
        spread = float(np.median(np.linalg.norm(dst - dst.mean(0), axis=1)))
        threshold = 0.05 * spread if spread > 0 else 1e-9
    rng = np.random.default_rng(seed)
    best_mask, best_cost = None, np.inf
    # an all-points fit is a strong candidate whenever there are few outliers
    candidates = [np.arange(n)] + [rng.choice(n, 3, replace=False) for _ in range(iterations if n > 3 else 0)]
    for sample in candidates:
        try:
            sim = umeyama(src[sample], dst[sample], with_scale)
        except ValueError:
            continue
        res = _residuals(sim, src, dst)
        mask = res < threshold
        cost = np.minimum(res, threshold).sum()  # MSAC: inliers count by their residual
        if mask.sum() >= min_inliers and cost < best_cost:
            best_mask, best_cost = mask, cost
    if best_mask is None:
        raise ValueError(f"no Sim(3) explains {min_inliers} or more of the {n} point pairs within {threshold:.3g}")
    for _ in range(3):  # refit on the inliers until the set settles
        sim = umeyama(src[best_mask], dst[best_mask], with_scale)
        mask = _residuals(sim, src, dst) < threshold
        if mask.sum() < max(3, min_inliers) or np.array_equal(mask, best_mask):
            break
        best_mask = mask
    sim = umeyama(src[best_mask], dst[best_mask], with_scale)
    sim.inliers = best_mask
    return sim


def align_poses(src_cam_from_world: np.ndarray, dst_cam_from_world: np.ndarray, with_scale: bool = True) -> Sim3:
    """Sim(3) ``dst_from_src`` between two sets of poses of the same cameras, using orientations as well as centres:
    the rotation is the chordal mean of the per-camera rotations (well conditioned even when the centres lie nearly
    on a plane or a line, as in a forward-facing capture), then scale and translation are fitted to the centres.
    ``rms`` is the centre residual."""
    A = np.asarray(src_cam_from_world, dtype=np.float64)
    B = np.asarray(dst_cam_from_world, dtype=np.float64)
    if A.ndim != 3 or A.shape[1:] not in ((3, 4), (4, 4)) or A.shape[0] != B.shape[0] or len(A) < 2:
        raise ValueError(f"need two equal stacks of at least 2 poses (N, 3, 4), got {A.shape} and {B.shape}")
    # cam_from_world_dst = cam_from_world_src @ world_src_from_world_dst, so R_dst_i = R_src_i Q^T
    # -> Q ~ R_dst_i^T R_src_i
    M = np.einsum("nji,njk->ik", B[:, :3, :3], A[:, :3, :3])
    U, _, Vt = np.linalg.svd(M)
    Q = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    ca = -np.einsum("nji,nj->ni", A[:, :3, :3], A[:, :3, 3])
    cb = -np.einsum("nji,nj->ni", B[:, :3, :3], B[:, :3, 3])
    a = (ca - ca.mean(0)) @ Q.T
    b = cb - cb.mean(0)
    denom = float((a * a).sum())
    scale = float((a * b).sum() / denom) if with_scale and denom > 0 else 1.0
    t = cb.mean(0) - scale * Q @ ca.mean(0)
    sim = Sim3(scale, Q, t)
    sim.rms = float(np.sqrt(np.mean(np.sum((sim.apply(ca) - cb) ** 2, axis=1))))
    sim.inliers = np.ones(len(A), bool)
    return sim
