"""Plane-induced homographies (the thesis's Eq. 4.2) and the warps that apply them.

Pixels use the COLMAP convention (origin at the top-left pixel's corner, pixel i's centre at i + 0.5).
A homography ``H_b_from_a`` maps homogeneous pixels of camera a to camera b through a plane; it is scaled so that
the third homogeneous coordinate is positive exactly where the mapping is physical (the ray from a meets the plane in
front of a, and the meeting point lies in front of b), which lets every warp mask out the rest.

Two warp back-ends: OpenCV's ``warpPerspective`` on the CPU (about 8x faster than ``torch.grid_sample`` on a 2-core
machine, measured) and ``torch.grid_sample`` on CUDA (or anywhere, for checking the two agree).
"""

from __future__ import annotations

import os

import cv2
import numpy as np
import torch
import torch.nn.functional as F

W_EPS = 1e-8


def relative_pose(b_from_world: np.ndarray, a_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` of ``b_from_a`` for two 3x4 ``cam_from_world`` poses."""
    Rb, tb = np.asarray(b_from_world)[:3, :3], np.asarray(b_from_world)[:3, 3]
    Ra, ta = np.asarray(a_from_world)[:3, :3], np.asarray(a_from_world)[:3, 3]
    R = Rb @ Ra.T
    return R, tb - R @ ta


def plane_homographies(
    K_a: np.ndarray,
    a_from_world: np.ndarray,
    K_b: np.ndarray,
    b_from_world: np.ndarray,
    depths: np.ndarray,
    plane_in: str = "a",
) -> np.ndarray:
    """``H_b_from_a`` (D, 3, 3) through the fronto-parallel planes ``z = depth`` of camera a (``plane_in="a"``, the
    plane sweep) or of camera b (``plane_in="b"``, rendering an MPI of b at a).

    With ``X_a = lam * K_a^-1 u_a`` on the plane ``n^T X_p = z`` (frame p = a or b, n = e_z), ``X_b = lam * M r`` with
    ``M = R_ba + t_ba n^T R_pa / c`` and ``c = z - n^T t_pa``; so ``H = K_b M K_a^-1`` and ``w = z_b / lam``, positive
    exactly where the intersection is in front of both cameras (for the plane's own camera that always holds).
    """
    R_ba, t_ba = relative_pose(b_from_world, a_from_world)
    depths = np.asarray(depths, dtype=np.float64).reshape(-1)
    n = np.array([0.0, 0.0, 1.0])
    if plane_in == "a":
        R_pa, t_pa = np.eye(3), np.zeros(3)
    elif plane_in == "b":
        R_pa, t_pa = R_ba, t_ba
    else:
        raise ValueError("plane_in must be 'a' or 'b'")
    c = depths - n @ t_pa  # (D,)
    c = np.where(np.abs(c) < 1e-12, 1e-12, c)
    nR = n @ R_pa  # (3,)
    M = R_ba[None] + (t_ba[None, :, None] * nR[None, None, :]) / c[:, None, None]
    K_a_inv = np.linalg.inv(np.asarray(K_a, dtype=np.float64))
    return np.asarray(K_b, dtype=np.float64)[None] @ M @ K_a_inv[None]


def _shift(H: np.ndarray) -> np.ndarray:
    """The same homography in OpenCV's pixel convention (pixel centres at integers)."""
    T_plus = np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1.0]])
    T_minus = np.array([[1.0, 0, -0.5], [0, 1.0, -0.5], [0, 0, 1.0]])
    return T_minus @ H @ T_plus


def corner_w(H_src_from_dst: np.ndarray, width: int, height: int) -> np.ndarray:
    """Third homogeneous coordinate at the four outer pixel centres of the destination; (..., 4)."""
    xs = np.array([0.5, width - 0.5, 0.5, width - 0.5])
    ys = np.array([0.5, 0.5, height - 0.5, height - 0.5])
    H = np.asarray(H_src_from_dst)
    return H[..., 2, 0, None] * xs + H[..., 2, 1, None] * ys + H[..., 2, 2, None]


def warp_cv2(image: np.ndarray, H_src_from_dst: np.ndarray, width: int, height: int) -> np.ndarray:
    """Sample ``image`` (h, w, C<=4; uint8 or float32) at ``H_src_from_dst @ [u, v, 1]`` for every destination pixel
    centre (bilinear, zeros outside); pixels whose w <= 0 (behind a camera) come out zero."""
    H = np.asarray(H_src_from_dst, dtype=np.float64)
    w = corner_w(H, width, height)
    shape = (height, width) + image.shape[2:]
    if np.all(w <= W_EPS):
        return np.zeros(shape, image.dtype)
    out = cv2.warpPerspective(
        image,
        _shift(H),
        (width, height),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    out = out.reshape(shape)
    if not np.all(w > W_EPS):
        u = np.arange(width) + 0.5
        v = np.arange(height) + 0.5
        wmap = H[2, 0] * u[None, :] + H[2, 1] * v[:, None] + H[2, 2]
        out[wmap <= W_EPS] = 0
    return out


def pixel_grid(width: int, height: int, device=None) -> torch.Tensor:
    """Homogeneous pixel centres (H*W, 3), row-major."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=torch.float32) + 0.5,
        torch.arange(width, device=device, dtype=torch.float32) + 0.5,
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)], dim=1)


def warp_torch(images: torch.Tensor, H_src_from_dst: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """Batched warp with ``grid_sample``: images (B, C, h, w), homographies (B, 3, 3) -> (B, C, height, width);
    bilinear, zeros outside the source and where w <= 0."""
    B, _, h_src, w_src = images.shape
    grid = pixel_grid(width, height, images.device)  # (P, 3)
    H = H_src_from_dst.to(device=images.device, dtype=torch.float32)
    p = torch.einsum("bij,pj->bpi", H, grid)  # (B, P, 3)
    wz = p[..., 2]
    valid = wz > W_EPS
    wz = torch.where(valid, wz, torch.ones_like(wz))
    x = p[..., 0] / wz
    y = p[..., 1] / wz
    far = torch.full_like(x, -10.0)
    gx = torch.where(valid, 2.0 * x / w_src - 1.0, far)
    gy = torch.where(valid, 2.0 * y / h_src - 1.0, far)
    g = torch.stack([gx, gy], dim=-1).reshape(B, height, width, 2)
    return F.grid_sample(images, g, mode="bilinear", padding_mode="zeros", align_corners=False)


def use_torch_warps(device: torch.device) -> bool:
    """OpenCV on the CPU, ``grid_sample`` on an accelerator (``VANTAGE_WARP=torch`` forces the torch path on the CPU,
    so the accelerator code is tested where there is none)."""
    return torch.device(device).type != "cpu" or os.environ.get("VANTAGE_WARP") == "torch"


def resolve_device(device=None) -> torch.device:
    """``device`` as a torch device; None picks CUDA when available."""
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)
