"""Geometric training augmentation: a random roll of the camera about its optical axis.

Rolling the camera by an angle theta about its z axis changes nothing in the scene; in camera
coordinates every point, direction and force is rotated by `Rz(theta)`, and the image is the
old image resampled through the homography `K Rz^T K^-1` (a rotation about the principal point
when fx = fy). Labels stay per vertex, so contact is unchanged and forces rotate with the
frame. The object box is recomputed from the rolled mask (or from the rolled object vertices
where there is no mask), so it is the box the rolled image shows.

Why: the camera-frame object rotation is what the pose stage has to read from the image, and a
few dozen training sequences show only a few dozen of them; the network memorises those (on
36 train sequences: train RMS vertex error ~40 mm while val MPV rises from 93 to 124 mm,
RESULTS.md issue 17). A roll makes each frame a family of consistent frames with new
camera-frame rotations and translations.

Pure numpy; `EgoPHIDataset(..., roll_deg=...)` draws the angle per sample from torch's RNG (so
DataLoader workers and `fit --seed` give independent, reproducible angles).
"""

from __future__ import annotations

import numpy as np


def roll_matrix(theta: float) -> np.ndarray:
    """(3,3) rotation by `theta` (radians) about the camera's z (optical) axis."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def roll_homography(K: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(3,3) map from a pixel of the rolled image to the pixel of the original image that sees
    the same ray (pixel-centre coordinates, as `K`): `K R^T K^-1`."""
    K = np.asarray(K, np.float64)
    return K @ np.asarray(R, np.float64).T @ np.linalg.inv(K)


def warp_image(img: np.ndarray, H: np.ndarray, fill: float = 0.0) -> np.ndarray:
    """Resample an (h, w[, c]) image at `H @ (u, v, 1)` for every output pixel (u, v) (bilinear;
    samples outside the image get `fill`). The dtype is kept (rounded for integer images)."""
    h, w = img.shape[:2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    q = np.stack([u, v, np.ones_like(u)], -1) @ np.asarray(H, np.float64).T
    x, y = q[..., 0] / q[..., 2], q[..., 1] / q[..., 2]
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    src = np.asarray(img, np.float64)
    if src.ndim == 2:
        src = src[..., None]
    out = np.zeros((h, w, src.shape[2]), np.float64)
    weight_in = np.zeros((h, w), np.float64)
    for dy, dx, wgt in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)),
                        (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        xi, yi = x0 + dx, y0 + dy
        ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        out += np.where(ok[..., None], src[np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)], 0.0) * wgt[..., None]
        weight_in += np.where(ok, wgt, 0.0)
    out += (1.0 - weight_in)[..., None] * fill
    out = out.reshape(img.shape)
    if np.issubdtype(img.dtype, np.integer):
        info = np.iinfo(img.dtype)
        return np.clip(np.rint(out), info.min, info.max).astype(img.dtype)
    return out.astype(img.dtype)


def roll_vectors(x: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(..., 3) camera-frame points or vectors rotated by R (dtype kept)."""
    return (np.asarray(x) @ np.asarray(R, np.float64).T).astype(np.asarray(x).dtype)
