"""Test-time object pose fit: refine the network's pose against the object mask and the hands.

Not learned and not part of the paper: an optional step after the iterative refinement
(`evaluate --fit-pose`). Starting from the network's last pose (R, centroid o), it minimises,
over a rotation increment w (axis-angle, `R = exp(w) R_0`) and the centroid, by Adam:

- *inside*: points sampled on the object surface must project into the visible object mask
  or onto the hands (the hands may hide the object): mean squared distance in pixels to that
  region (a distance transform, bilinearly sampled);
- *cover*: every mask pixel must have a projected surface point near it: mean squared
  distance in pixels to the nearest one, capped at `cover_cap_px`;
- *contact*: hand vertices the network marks in contact (probability >= `contact_threshold`)
  must lie on the object surface: robust `d^2 / (d^2 + s^2)` of the point-to-plane distance
  to the nearest surface point's face, `s = contact_scale_m`, times `contact_weight`.

Only local: from one start, so it keeps the network's choice among symmetric poses. Each
term is in its own unit (px^2, px^2, unitless); the weights are those measured on the synth
benchmark (RESULTS.md). The learning rates decay by a cosine to 5 %. Everything runs in
float64 on the CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.ndimage import binary_dilation, distance_transform_edt


@dataclass(frozen=True)
class FitConfig:
    """Settings of `fit_pose` (defaults: the ones measured in RESULTS.md)."""

    iterations: int = 250
    surface_points: int = 1500
    mask_pixels: int = 600
    contact_threshold: float = 0.5
    contact_weight: float = 10.0
    contact_scale_m: float = 0.01
    cover_cap_px: float = 10.0
    hand_dilate_px: int = 2
    lr_rotation: float = 0.02
    lr_centroid_m: float = 0.003
    seed: int = 0


@dataclass
class FitResult:
    """The fitted pose (`verts = template R^T + t`) and the final energy terms."""

    R: np.ndarray
    t: np.ndarray
    verts: np.ndarray
    energy: dict[str, float]


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """(...,3) axis-angle -> (...,3,3) rotation, `I + A [w]x + B [w]x^2` (Rodrigues) with
    `A = sin(t)/t`, `B = (1 - cos t)/t^2` and their Taylor series below t = 1e-3, so the
    gradient is exact at w = 0 as well."""
    t2 = (w * w).sum(-1, keepdim=True)[..., None]
    t = t2.clamp_min(1e-12).sqrt()
    small = t2 < 1e-6
    A = torch.where(small, 1.0 - t2 / 6.0, torch.sin(t) / t)
    B = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(t)) / t2.clamp_min(1e-12))
    zero = torch.zeros_like(w[..., 0])
    W = torch.stack([zero, -w[..., 2], w[..., 1], w[..., 2], zero, -w[..., 0],
                     -w[..., 1], w[..., 0], zero], dim=-1).reshape(*w.shape[:-1], 3, 3)
    return torch.eye(3, dtype=w.dtype) + A * W + B * (W @ W)


def _project(x: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    z = x[..., 2].clamp_min(1e-3)
    return torch.stack([K[0, 0] * x[..., 0] / z + K[0, 1] * x[..., 1] / z + K[0, 2],
                        K[1, 1] * x[..., 1] / z + K[1, 2]], dim=-1)


def surface_samples(template: np.ndarray, faces: np.ndarray, n: int,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(n,3) points drawn uniformly by area on the mesh (degenerate faces get none) and the
    (n,3) unit normals of their faces."""
    tri = np.asarray(template, np.float64)[np.asarray(faces)]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    if not area.sum() > 0:
        raise ValueError("object mesh has no area")
    idx = rng.choice(len(tri), n, p=area / area.sum())
    normals = cross[idx] / (2.0 * area[idx, None])
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    t = tri[idx]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0]), normals


def _hand_region(hands: list[np.ndarray], K: torch.Tensor, shape: tuple[int, int],
                 dilate: int) -> np.ndarray:
    """(H,W) pixels under a hand: projected hand vertices, dilated by `dilate` pixels."""
    region = np.zeros(shape, bool)
    for h in hands:
        uv = np.rint(_project(torch.as_tensor(h, dtype=torch.float64), K).numpy()).astype(int)
        ok = (uv >= 0).all(1) & (uv[:, 0] < shape[1]) & (uv[:, 1] < shape[0])
        region[uv[ok, 1], uv[ok, 0]] = True
    return binary_dilation(region, iterations=dilate) if dilate > 0 else region


def fit_pose(template: np.ndarray, faces: np.ndarray, K: np.ndarray, mask: np.ndarray,
             hands: list[np.ndarray], hand_contact: list[np.ndarray], R0: np.ndarray,
             centroid0: np.ndarray, cfg: FitConfig = FitConfig()) -> FitResult:
    """Refine one frame's object pose (see the module docstring).

    Args:
      template: (V,3) object vertices at the frame's articulation, metres.
      faces: (F,3) object faces.
      K: (3,3) intrinsics in the pixels of `mask`.
      mask: (H,W) bool visible-object mask; must not be empty.
      hands: the valid hands' (V_h,3) vertices, camera frame.
      hand_contact: their (V_h,) predicted contact probabilities.
      R0, centroid0: start rotation (3,3) and object centroid (3,), camera frame.

    Returns:
      FitResult with R, t (`verts = template R^T + t`), the posed vertices and the energies.
    """
    mask = np.asarray(mask, bool)
    if not mask.any():
        raise ValueError("empty object mask")
    rng = np.random.default_rng(cfg.seed)
    Kt = torch.as_tensor(K, dtype=torch.float64)
    H, W = mask.shape
    allowed = mask | _hand_region(hands, Kt, mask.shape, cfg.hand_dilate_px)
    outside = torch.as_tensor(distance_transform_edt(~allowed), dtype=torch.float64)[None, None]
    pix = np.argwhere(mask)[:, ::-1].astype(np.float64)
    if len(pix) > cfg.mask_pixels:
        pix = pix[rng.choice(len(pix), cfg.mask_pixels, replace=False)]
    pix = torch.as_tensor(pix)
    T = np.asarray(template, np.float64)
    c = T.mean(0)
    P, N = (torch.as_tensor(a) for a in surface_samples(T, faces, cfg.surface_points, rng))
    P = P - torch.as_tensor(c)
    touching = [h[np.asarray(p) >= cfg.contact_threshold] for h, p in zip(hands, hand_contact, strict=True)]
    touching = torch.as_tensor(np.concatenate(touching) if touching else np.zeros((0, 3)),
                               dtype=torch.float64)
    R0t = torch.as_tensor(R0, dtype=torch.float64)
    w = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    o = torch.tensor(np.asarray(centroid0, np.float64), requires_grad=True)
    opt = torch.optim.Adam([{"params": [w], "lr": cfg.lr_rotation},
                            {"params": [o], "lr": cfg.lr_centroid_m}])
    scale = torch.tensor([2.0 / W, 2.0 / H], dtype=torch.float64)

    def energy() -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        R = so3_exp(w) @ R0t
        X = P @ R.T + o
        uv = _project(X, Kt)
        grid = ((uv + 0.5) * scale - 1.0)[None, None]
        d_out = F.grid_sample(outside, grid, mode="bilinear", padding_mode="border",
                              align_corners=False)[0, 0, 0]
        terms = {"inside": (d_out**2).mean(),
                 "cover": torch.cdist(pix, uv).min(dim=1).values.pow(2)
                 .clamp_max(cfg.cover_cap_px**2).mean()}
        if len(touching):  # point-to-plane distance to the nearest sample's face
            near = torch.cdist(touching, X).argmin(dim=1)
            d2 = ((touching - X[near]) * (N[near] @ R.T)).sum(-1).pow(2)
            terms["contact"] = cfg.contact_weight * (d2 / (d2 + cfg.contact_scale_m**2)).mean()
        else:
            terms["contact"] = torch.zeros((), dtype=torch.float64)
        return sum(terms.values()), terms

    sched = torch.optim.lr_scheduler.LambdaLR(  # cosine decay to 5 %: no Adam jitter at the end
        opt, lambda k: 0.05 + 0.95 * 0.5 * (1.0 + np.cos(np.pi * min(k / max(cfg.iterations, 1), 1.0))))
    with torch.enable_grad():  # callers may run under no_grad (inference)
        for _ in range(cfg.iterations):
            opt.zero_grad()
            total, _ = energy()
            total.backward()
            opt.step()
            sched.step()
    with torch.no_grad():
        total, terms = energy()
        R = (so3_exp(w) @ R0t).numpy()
        centroid = o.numpy().copy()
    t = centroid - R @ c
    return FitResult(R=R, t=t, verts=T @ R.T + t,
                     energy={"total": float(total), **{k: float(v) for k, v in terms.items()}})
