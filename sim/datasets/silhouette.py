"""Object masks of converted datasets: lens distortion of vertices, and a mesh silhouette.

Pure numpy kernels, no I/O: `distort_points` moves camera-frame points so that a pinhole
projection lands where OpenCV's rational distortion model puts them; `rasterize_silhouette`
draws the binary silhouette of a triangle mesh seen by a pinhole camera.
"""

from __future__ import annotations

import numpy as np


def distort_points(points_cam: np.ndarray, dist8: np.ndarray) -> np.ndarray:
    """Move camera-frame points so that a pinhole projection lands on the distorted pixel.

    OpenCV's rational model (ARCTIC `distort_pts3d_all`): with `x = X/Z`, `y = Y/Z`, `r² = x²+y²`,
    `x' = x (1 + k1 r² + k2 r⁴ + k3 r⁶)/(1 + k4 r² + k5 r⁴ + k6 r⁶) + 2 p1 x y + p2 (r² + 2x²)`
    (y likewise), returned as `(x' Z, y' Z, Z)`.

    Args:
      points_cam: (..., 3) camera-frame points, Z > 0.
      dist8: (8,) (k1, k2, p1, p2, k3, k4, k5, k6).

    Returns:
      (..., 3) displaced points.
    """
    k1, k2, p1, p2, k3, k4, k5, k6 = np.asarray(dist8, np.float64).reshape(8)
    z = points_cam[..., 2]
    x, y = points_cam[..., 0] / z, points_cam[..., 1] / z
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3) / (1 + k4 * r2 + k5 * r2 ** 2 + k6 * r2 ** 3)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd * z, yd * z, z], axis=-1)


def rasterize_silhouette(points_cam: np.ndarray, faces: np.ndarray, K: np.ndarray,
                         image_size: tuple[int, int], near: float = 1e-3,
                         budget: int = 4_000_000) -> np.ndarray:
    """Binary silhouette of a triangle mesh seen by a pinhole camera (no shading, no depth).

    A pixel is set when its centre (integer coordinates, OpenCV) lies inside or on the edge of
    a projected triangle. Triangles with a vertex closer than `near` are skipped (the object is
    in front of an egocentric camera; no clipping is attempted). Triangles are bucketed by
    bounding-box size so each bucket is tested on a padded pixel grid at numpy speed.

    Args:
      points_cam: (V,3) camera-frame vertices, metres.
      faces: (T,3) triangles.
      K: (3,3) intrinsics in pixels of `image_size`.
      image_size: (W, H).
      near: smallest vertex depth drawn, metres.
      budget: most pixel tests per numpy batch (memory bound).

    Returns:
      (H, W) bool mask.
    """
    W, H = int(image_size[0]), int(image_size[1])
    mask = np.zeros((H, W), bool)
    points_cam, faces = np.asarray(points_cam, np.float64), np.asarray(faces, np.int64)
    z = points_cam[:, 2]
    faces = faces[(z[faces] > near).all(axis=1)]
    if len(faces) == 0:
        return mask
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = points_cam[:, :2] / z[:, None] @ np.asarray(K)[:2, :2].T + np.asarray(K)[:2, 2]
    tri = uv[faces]  # (T,3,2)
    lo = np.maximum(np.ceil(tri.min(axis=1)).astype(np.int64), 0)
    hi = np.minimum(np.floor(tri.max(axis=1)).astype(np.int64), [W - 1, H - 1])
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    keep = (hi >= lo).all(axis=1) & (np.abs(area) > 1e-12) & np.isfinite(area)
    tri, lo, hi, area = tri[keep], lo[keep], hi[keep], area[keep]
    if len(tri) == 0:
        return mask
    size = (hi - lo + 1).max(axis=1)
    cap = 1 << np.ceil(np.log2(size)).astype(np.int64)  # bucket: next power of two
    for c_ in np.unique(cap):
        idx = np.flatnonzero(cap == c_)
        step = max(1, budget // int(c_ * c_))
        offs = np.arange(int(c_))
        for s in range(0, len(idx), step):
            j = idx[s:s + step]
            xs = lo[j, 0, None] + offs  # (n,c)
            ys = lo[j, 1, None] + offs
            px, py = xs[:, None, :].astype(np.float64), ys[:, :, None].astype(np.float64)  # (n,1,c), (n,c,1)
            inside = np.ones((len(j), int(c_), int(c_)), bool)
            sign, t = np.sign(area[j]), tri[j]
            for k in range(3):  # edge function A y - B x + C >= 0, oriented by the area's sign
                p0, p1 = t[:, k], t[:, (k + 1) % 3]
                A, B = (p1[:, 0] - p0[:, 0]) * sign, (p1[:, 1] - p0[:, 1]) * sign
                C = B * p0[:, 0] - A * p0[:, 1]
                inside &= (A[:, None, None] * py + C[:, None, None]) >= B[:, None, None] * px
            inside &= (xs <= hi[j, 0, None])[:, None, :] & (ys <= hi[j, 1, None])[:, :, None]
            n_, r, q = np.nonzero(inside)
            mask[ys[n_, r], xs[n_, q]] = True
    return mask
