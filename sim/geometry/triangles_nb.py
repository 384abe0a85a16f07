"""Compiled (numba) scalar point-triangle kernels for the host's per-point loops.

`closest_bary` is `triangles.closest_point_xp` for one point and one triangle, operation for
operation in the same order (Ericson's regions, the first matching one wins; a zero-area
triangle takes the nearest of its three edges), so its barycentrics and the point
q = b0 a + b1 b + b2 c are bit for bit those of the numpy kernel (numba keeps IEEE semantics:
no fast-math, no contraction); `dist2` sums the squared offsets x, y, z in that order (numpy's
einsum may round that last sum differently by an ulp). The numpy kernel stays the one of
the vectorised and JAX paths; these are the inner step of `tri_grid_prune.query_pruned` and
`label.backends.cpu_mask`. Compiled once and cached on disk (`cache=True`).
"""

from __future__ import annotations

import numba
import numpy as np

DEGENERATE_RTOL = 64.0 * float(np.finfo(np.float64).eps)  # `triangles.degenerate_rtol(float64)`

_F3 = "UniTuple(float64, 3)"


@numba.njit(f"{_F3}(float64, float64, float64, float64, float64, float64, float64, float64, "
            "float64)", cache=True, nogil=True)
def _segment(px, py, pz, x0, y0, z0, x1, y1, z1):
    """(squared distance to the closest point, t) on the segment x0 + t (x1 - x0), t in [0, 1]
    (`triangles._closest_on_segment`), and 0 (padding)."""
    ex, ey, ez = x1 - x0, y1 - y0, z1 - z0
    num = (px - x0) * ex + (py - y0) * ey + (pz - z0) * ez
    den = ex * ex + ey * ey + ez * ez
    t = num / den if den != 0 else 0.0
    t = min(max(t, 0.0), 1.0)
    dx, dy, dz = px - (x0 + t * ex), py - (y0 + t * ey), pz - (z0 + t * ez)
    return dx * dx + dy * dy + dz * dz, t, 0.0


@numba.njit(f"{_F3}(float64, float64, float64, float64, float64, float64, float64, float64, "
            "float64, float64, float64, float64)", cache=True, nogil=True)
def closest_bary(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """Barycentrics (b0, b1, b2) of the closest point of triangle (a, b, c) to p."""
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    bpx, bpy, bpz = px - bx, py - by, pz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    cpx, cpy, cpz = px - cx, py - cy, pz - cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    nx = aby * acz - abz * acy
    ny = abz * acx - abx * acz
    nz = abx * acy - aby * acx
    denom = nx * nx + ny * ny + nz * nz
    bcx, bcy, bcz = cx - bx, cy - by, cz - bz
    lmax = max(max(abx * abx + aby * aby + abz * abz, acx * acx + acy * acy + acz * acz),
               bcx * bcx + bcy * bcy + bcz * bcz)
    if denom <= DEGENERATE_RTOL * lmax * lmax:  # zero area: the nearest of the three edges
        e_ab, s_ab, _ = _segment(px, py, pz, ax, ay, az, bx, by, bz)
        e_bc, s_bc, _ = _segment(px, py, pz, bx, by, bz, cx, cy, cz)
        e_ca, s_ca, _ = _segment(px, py, pz, cx, cy, cz, ax, ay, az)
        u, v, w = 1 - s_ab, s_ab, 0.0
        best = e_ab
        if e_bc < best:
            u, v, w = 0.0, 1 - s_bc, s_bc
            best = e_bc
        if e_ca < best:
            u, v, w = s_ca, 0.0, 1 - s_ca
        return u, v, w
    if d1 <= 0 and d2 <= 0:
        return 1.0, 0.0, 0.0
    if d3 >= 0 and d4 <= d3:
        return 0.0, 1.0, 0.0
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        t = d1 / (d1 - d3) if d1 - d3 != 0 else 0.0
        t = min(max(t, 0.0), 1.0)
        return 1 - t, t, 0.0
    if d6 >= 0 and d5 <= d6:
        return 0.0, 0.0, 1.0
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        t = d2 / (d2 - d6) if d2 - d6 != 0 else 0.0
        t = min(max(t, 0.0), 1.0)
        return 1 - t, 0.0, t
    if va <= 0 and d4 - d3 >= 0 and d5 - d6 >= 0:
        den = (d4 - d3) + (d5 - d6)
        t = (d4 - d3) / den if den != 0 else 0.0
        t = min(max(t, 0.0), 1.0)
        return 0.0, 1 - t, t
    v = vb / denom if denom != 0 else 0.0
    w = vc / denom if denom != 0 else 0.0
    return 1 - v - w, v, w


@numba.njit("float64(float64, float64, float64, float64[:, ::1], int64, int64, int64)",
            cache=True, nogil=True)
def dist2(px, py, pz, verts, i, j, k):
    """Squared distance from p to the triangle (verts[i], verts[j], verts[k]) (the closest
    point of `closest_bary`, as `closest_point_xp` computes it)."""
    ax, ay, az = verts[i, 0], verts[i, 1], verts[i, 2]
    bx, by, bz = verts[j, 0], verts[j, 1], verts[j, 2]
    cx, cy, cz = verts[k, 0], verts[k, 1], verts[k, 2]
    u, v, w = closest_bary(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz)
    dx = px - (u * ax + v * bx + w * cx)
    dy = py - (u * ay + v * by + w * cy)
    dz = pz - (u * az + v * bz + w * cz)
    return dx * dx + dy * dy + dz * dz
