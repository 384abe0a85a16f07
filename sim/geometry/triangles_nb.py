"""Compiled (numba) scalar point-triangle kernels (and a rigid transform) for the host's
per-point loops.

`closest_bary` is `triangles.closest_point_xp` for one point and one triangle, operation for
operation in the same order (Ericson's regions, the first matching one wins; a zero-area
triangle takes the nearest of its three edges), so its barycentrics and the point
q = b0 a + b1 b + b2 c are bit for bit those of the numpy kernel (numba keeps IEEE semantics:
no fast-math, no contraction); `dist2` sums the squared offsets x, y, z in that order (numpy's
einsum may round that last sum differently by an ulp). The numpy kernel stays the one of
the vectorised and JAX paths; these are the inner steps of `tri_grid_prune.query_pruned`,
`label.backends.cpu_mask` and `label.backends.cpu`. Compiled once and cached on disk (`cache=True`).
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


@numba.njit(cache=True, nogil=True)
def closest_offset(px, py, pz, verts, i, j, k):
    """(p - q, the barycentrics of q) for q the closest point of the triangle (verts[i],
    verts[j], verts[k]) to p (`closest_bary`, q as `closest_point_xp` computes it)."""
    ax, ay, az = verts[i, 0], verts[i, 1], verts[i, 2]
    bx, by, bz = verts[j, 0], verts[j, 1], verts[j, 2]
    cx, cy, cz = verts[k, 0], verts[k, 1], verts[k, 2]
    u, v, w = closest_bary(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz)
    return (px - (u * ax + v * bx + w * cx), py - (u * ay + v * by + w * cy),
            pz - (u * az + v * bz + w * cz), u, v, w)


@numba.njit("float64(float64, float64, float64, float64[:, ::1], int64, int64, int64)",
            cache=True, nogil=True)
def dist2(px, py, pz, verts, i, j, k):
    """Squared distance from p to the triangle (verts[i], verts[j], verts[k])."""
    dx, dy, dz = closest_offset(px, py, pz, verts, i, j, k)[:3]
    return dx * dx + dy * dy + dz * dz


@numba.njit("boolean[::1](float64[:, ::1], int64[::1], float64[:, ::1], int64[:, ::1], "
            "float64[:, ::1], float64[:, :, ::1], float64[:, ::1], float64)", cache=True,
            nogil=True)
def says_inside(points, face, verts, faces, pn_face, pn_edge, pn_vert, eps):
    """(N,) the pseudo-normal of each point's closest feature on its triangle `face` says
    inside: |u| > eps and u . n < 0 with u = p - q (the feature read from the exact zeros of
    the barycentrics, as `surface_query._feature_pseudonormal`; sums in numpy's order, so the
    same booleans as the numpy expression bit for bit). pn_*: `PseudoNormals` face (T, 3),
    edge (T, 3, 3), vert (V, 3)."""
    out = np.zeros(len(points), np.bool_)
    for n in range(len(points)):
        t = face[n]
        i, j, k = faces[t, 0], faces[t, 1], faces[t, 2]
        ux, uy, uz, w0, w1, w2 = closest_offset(points[n, 0], points[n, 1], points[n, 2], verts,
                                                i, j, k)
        nz = (w0 == 0) + (w1 == 0) + (w2 == 0)
        if nz == 0:
            nx, ny, nzz = pn_face[t, 0], pn_face[t, 1], pn_face[t, 2]
        elif nz == 1:  # the edge opposite the zero weight's corner z: local edge (z + 1) % 3
            e = 1 if w0 == 0 else (2 if w1 == 0 else 0)
            nx, ny, nzz = pn_edge[t, e, 0], pn_edge[t, e, 1], pn_edge[t, e, 2]
        else:  # the corner of the first non-zero weight
            v = i if w0 != 0 else (j if w1 != 0 else k)
            nx, ny, nzz = pn_vert[v, 0], pn_vert[v, 1], pn_vert[v, 2]
        r = np.sqrt(ux * ux + uy * uy + uz * uz)
        out[n] = r > eps and ux * nx + uy * ny + uz * nzz < 0
    return out


@numba.njit("float64[:, ::1](float64[:, :, ::1], int64[::1], float64[:, ::1], boolean)",
            cache=True, nogil=True)
def apply_rigid(T, frame, p, translate):
    """(M, 3) R p[m] (+ t if `translate`) with [[R, t], [0, 1]] = T[frame[m]] (4, 4); each
    coordinate summed as (R[i, 0] x + R[i, 2] z) + R[i, 1] y, the order numpy's
    `einsum("mij,mj->mi", R, p)` takes on this project's machines, so the backend's points are
    those of the einsum code before it, bit for bit."""
    out = np.empty((len(p), 3))
    for m in range(len(p)):
        f = frame[m]
        x, y, z = p[m, 0], p[m, 1], p[m, 2]
        for i in range(3):
            v = (T[f, i, 0] * x + T[f, i, 2] * z) + T[f, i, 1] * y
            out[m, i] = v + T[f, i, 3] if translate else v
    return out
