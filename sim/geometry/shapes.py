"""Procedural closed meshes: rounded boxes, surfaces of revolution, extruded 2D outlines.

Every part is generated as a closed, consistently wound, outward-facing triangle mesh with
roughly uniform edges (per-vertex labels live on vertices, so no giant triangles):

- `rounded_box`: a box with edges and corners rounded by one radius (a box-surface grid pushed
  onto the rounded surface, with the rounded bands sampled uniformly in angle);
- `revolve`: a surface of revolution of an (r, z) profile, rings with as many vertices as their
  circumference needs, stitched pairwise, poles closed by fans;
- `extrude_outline`: a 2D region given by a signed distance function (negative inside), meshed
  with boundary samples plus an interior lattice under a conforming Delaunay triangulation, then
  extruded (used for the scissor blades with their finger rings).

The built-in objects are made of these (`egophi.sim.objects.builtin`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

GAP = 0.0008  # m, clearance between the parts of a closed object (>= 0.5 mm asked)


# ----------------------------------------------------------------------------- rounded box
def _axis_nodes(half: float, radius: float, max_edge: float) -> np.ndarray:
    """1D node positions on [-half, half]: uniform in the flat middle, uniform in angle in the bands."""
    core = half - radius
    n_flat = max(1, math.ceil(2 * core / max_edge)) if core > 1e-12 else 0
    flat = np.linspace(-core, core, n_flat + 1) if n_flat else np.zeros(1)
    if radius <= 0:
        return flat
    n_band = max(1, math.ceil((math.pi * radius / 4) / max_edge))
    phi = np.linspace(0.0, math.pi / 4, n_band + 1)[1:]
    band = core + radius * np.tan(phi)
    band[-1] = half  # tan(pi/4) rounding
    return np.concatenate([-band[::-1], flat, band])


def rounded_box(size: Sequence[float], radius: float, max_edge: float,
                center: Sequence[float] = (0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Closed box mesh with edges and corners rounded by `radius`.

    Args:
      size: (3,) full extents, m.
      radius: rounding radius, m; 0 <= radius <= min(size) / 2.
      max_edge: target longest edge on the flat faces, m.
      center: (3,) box centre, m.

    Returns:
      verts (V,3) float64 and faces (T,3) int64, outward wound.
    """
    half = np.asarray(size, float) / 2
    if not 0 <= radius <= half.min() + 1e-12:
        raise ValueError(f"radius {radius} does not fit a box of size {tuple(size)}")
    nodes = [_axis_nodes(h, radius, max_edge) for h in half]
    points, quads = [], []
    offset = 0
    for k in range(3):  # face normal axis
        a, b = [i for i in range(3) if i != k]
        for sign in (-1.0, 1.0):
            ua, ub = np.meshgrid(nodes[a], nodes[b], indexing="ij")
            p = np.zeros(ua.shape + (3,))
            p[..., a], p[..., b], p[..., k] = ua, ub, sign * half[k]
            na, nb = ua.shape
            idx = offset + np.arange(na * nb).reshape(na, nb)
            q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
            # (a, b, k) is right-handed for k = 0, 2 and left-handed for k = 1.
            flip = (sign < 0) != (k == 1)
            quads.append(q[:, ::-1] if flip else q)
            points.append(p.reshape(-1, 3))
            offset += na * nb
    points = np.concatenate(points)
    quads = np.concatenate(quads)
    # Shared edges carry bit-identical nodes (same 1D arrays), so exact dedupe is safe.
    uniq, inverse = np.unique(points, axis=0, return_inverse=True)
    quads = inverse.reshape(-1)[quads]
    core = half - radius
    q = np.clip(uniq, -core, core)
    d = uniq - q
    verts = q + radius * d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    if radius <= 0:
        verts = uniq
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    return verts + np.asarray(center, float), faces.astype(np.int64)


# ----------------------------------------------------------------------------- revolution
def line(p0: Sequence[float], p1: Sequence[float]) -> np.ndarray:
    """Profile piece: straight segment from p0 to p1, as (2,2) points (r, z)."""
    return np.array([p0, p1], float)


def arc(center: Sequence[float], radius: float, a0: float, a1: float, n: int = 64) -> np.ndarray:
    """Profile piece: circular arc in the (r, z) plane from angle a0 to a1 (radians, dense)."""
    t = np.linspace(a0, a1, n)
    return np.stack([center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)], -1)


def smooth(p0: Sequence[float], p1: Sequence[float], n: int = 64) -> np.ndarray:
    """Profile piece: cosine blend in r from p0 to p1 (horizontal tangents at both ends)."""
    t = np.linspace(0.0, 1.0, n)
    w = (1 - np.cos(math.pi * t)) / 2
    return np.stack([p0[0] + (p1[0] - p0[0]) * w, p0[1] + (p1[1] - p0[1]) * t], -1)


def _resample(poly: np.ndarray, max_edge: float) -> np.ndarray:
    """Points along a polyline at uniform arc length, segment length <= max_edge, ends kept."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(1, math.ceil(s[-1] / max_edge))
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, poly[:, i]) for i in range(poly.shape[1])], -1)


def _stitch(a: np.ndarray, ta: np.ndarray, b: np.ndarray, tb: np.ndarray) -> list[tuple[int, int, int]]:
    """Triangles between two closed rings (vertex ids `a`, `b`, increasing angles `ta`, `tb`)."""
    na, nb = len(a), len(b)
    ta = np.append(ta, ta[0] + 2 * math.pi)
    tb = np.append(tb, tb[0] + 2 * math.pi)
    tris, i, j = [], 0, 0
    while i < na or j < nb:
        if j == nb or (i < na and ta[i + 1] <= tb[j + 1]):
            tris.append((a[i], a[(i + 1) % na], b[j % nb]))
            i += 1
        else:
            tris.append((a[i % na], b[(j + 1) % nb], b[j]))
            j += 1
    return tris


def revolve(pieces: Sequence[np.ndarray], max_edge: float, z_offset: float = 0.0,
            center_xy: Sequence[float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface of revolution about the z axis.

    Args:
      pieces: profile pieces in the (r, z) half plane, joined end to start, running
        counter-clockwise (from the bottom pole at r = 0 outwards, up, and back to the top pole
        at r = 0). Each piece is resampled on its own, so its end points (corners) are kept.
      max_edge: target longest edge, m.
      z_offset: added to z.
      center_xy: (2,) position of the axis.

    Returns:
      verts (V,3) float64, faces (T,3) int64, outward wound.
    """
    prof = [pieces[0][:1]]
    for piece in pieces:
        prof.append(_resample(piece, max_edge)[1:])
    prof = np.concatenate(prof)
    if abs(prof[0, 0]) > 1e-12 or abs(prof[-1, 0]) > 1e-12 or (prof[1:-1, 0] <= 0).any():
        raise ValueError("profile must start and end on the axis (r = 0) and stay at r > 0")
    verts = [[center_xy[0], center_xy[1], prof[0, 1] + z_offset]]
    rings = []
    for k, (r, z) in enumerate(prof[1:-1]):
        n = max(6, math.ceil(2 * math.pi * r / max_edge))
        t = 2 * math.pi * (np.arange(n) + 0.5 * (k % 2)) / n
        ids = len(verts) + np.arange(n)
        verts.extend(np.stack([center_xy[0] + r * np.cos(t), center_xy[1] + r * np.sin(t),
                               np.full(n, z + z_offset)], -1).tolist())
        rings.append((ids, t))
    top = len(verts)
    verts.append([center_xy[0], center_xy[1], prof[-1, 1] + z_offset])
    tris = []
    ids, _ = rings[0]
    tris += [(0, ids[(j + 1) % len(ids)], ids[j]) for j in range(len(ids))]
    for (ia, ta), (ib, tb) in zip(rings[:-1], rings[1:]):
        tris += _stitch(ia, ta, ib, tb)
    ids, _ = rings[-1]
    tris += [(ids[i], ids[(i + 1) % len(ids)], top) for i in range(len(ids))]
    return np.asarray(verts, float), np.asarray(tris, np.int64)


def capped_cylinder(radius: float, height: float, fillet: float, max_edge: float,
                    z0: float = 0.0, top_fillet: float | None = None,
                    center_xy: Sequence[float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Cylinder with flat caps whose rims are rounded (bottom `fillet`, top `top_fillet`)."""
    f0, f1 = fillet, fillet if top_fillet is None else top_fillet
    pieces = [line((0, 0), (radius - f0, 0)),
              arc((radius - f0, f0), f0, -math.pi / 2, 0),
              line((radius, f0), (radius, height - f1)),
              arc((radius - f1, height - f1), f1, 0, math.pi / 2),
              line((radius - f1, height), (0, height))]
    return revolve(pieces, max_edge, z_offset=z0, center_xy=center_xy)


# ----------------------------------------------------------------------------- extrusion
Sdf2d = Callable[[np.ndarray, np.ndarray], np.ndarray]


def sdf_segment(x, y, p0, p1, half_width):
    """2D signed distance to a capsule (segment p0-p1 thickened by half_width)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    t = np.clip(((x - p0[0]) * d[0] + (y - p0[1]) * d[1]) / (d @ d), 0, 1)
    return np.hypot(x - p0[0] - t * d[0], y - p0[1] - t * d[1]) - half_width


def sdf_ellipse_ring(x, y, center, semi_axes, band):
    """Approximate 2D signed distance to an elliptical ring of width `band` (outer semi-axes)."""
    ax, ay = semi_axes[0] - band / 2, semi_axes[1] - band / 2
    u, v = (x - center[0]) / ax, (y - center[1]) / ay
    rho = np.hypot(u, v)
    # distance to the mid ellipse, scaled by the local gradient norm (first order)
    g = np.hypot(u / ax, v / ay) / np.maximum(rho, 1e-12)
    return np.abs(rho - 1) / np.maximum(g, 1e-12) - band / 2


def sdf_polygon(x, y, poly):
    """Exact 2D signed distance to a simple polygon (N,2), negative inside."""
    poly = np.asarray(poly, float)
    d = np.full(np.shape(x), np.inf)
    inside = np.zeros(np.shape(x), bool)
    for p0, p1 in zip(poly, np.roll(poly, -1, axis=0)):
        e = p1 - p0
        t = np.clip(((x - p0[0]) * e[0] + (y - p0[1]) * e[1]) / (e @ e), 0, 1)
        d = np.minimum(d, np.hypot(x - p0[0] - t * e[0], y - p0[1] - t * e[1]))
        cross = ((p0[1] > y) != (p1[1] > y)) & (
            x < (p1[0] - p0[0]) * (y - p0[1]) / (p1[1] - p0[1] + 1e-300) + p0[0])
        inside ^= cross
    return np.where(inside, -d, d)


def mesh_outline(sdf: Sdf2d, bounds: Sequence[float], max_edge: float,
                 resolution: float = 2e-4) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Triangulate the 2D region {sdf < 0} with near-uniform triangles.

    Args:
      sdf: vectorized 2D signed distance (x, y) -> value, negative inside.
      bounds: (xmin, ymin, xmax, ymax) enclosing the region with margin, m.
      max_edge: target edge length, m.
      resolution: grid step of the contour extraction, m.

    Returns:
      points (N,2), triangles (T,3) counter-clockwise, and the boundary loops (index arrays,
      the region on their left).
    """
    import contourpy
    from matplotlib.path import Path as MplPath
    from scipy.spatial import Delaunay

    xs = np.arange(bounds[0], bounds[2] + resolution, resolution)
    ys = np.arange(bounds[1], bounds[3] + resolution, resolution)
    gx, gy = np.meshgrid(xs, ys)
    lines = contourpy.contour_generator(xs, ys, sdf(gx, gy)).lines(0.0)
    loops = []
    for ln in lines:
        ln = np.asarray(ln)
        if np.linalg.norm(ln[0] - ln[-1]) > 1e-12:
            ln = np.concatenate([ln, ln[:1]])
        pts = _resample(ln, max_edge)[:-1]  # closed: drop the repeated start
        mid, tangent = (pts[0] + pts[1]) / 2, pts[1] - pts[0]
        probe = mid + 1e-4 * np.array([-tangent[1], tangent[0]]) / np.linalg.norm(tangent)
        loops.append(pts if sdf(probe[:1], probe[1:])[0] < 0 else pts[::-1])
    h = max_edge
    rows = []
    for k, yy in enumerate(np.arange(bounds[1], bounds[3], h * math.sqrt(3) / 2)):
        xx = np.arange(bounds[0] + (k % 2) * h / 2, bounds[2], h)  # triangular lattice
        rows.append(np.column_stack([xx, np.full(len(xx), yy)]))
    lattice = np.concatenate(rows)
    lattice = lattice[sdf(lattice[:, 0], lattice[:, 1]) < -0.6 * h]
    for _ in range(12):
        sizes = np.cumsum([0] + [len(lp) for lp in loops])
        points = np.concatenate(loops + [lattice])
        tri = Delaunay(points).simplices
        edges = {tuple(sorted(e)) for t in tri for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
        missing = []
        for k, lp in enumerate(loops):
            ids = sizes[k] + np.arange(len(lp))
            miss = [i for i in range(len(lp)) if tuple(sorted((ids[i], ids[(i + 1) % len(lp)]))) not in edges]
            missing.append(miss)
        if not any(missing):
            break
        for k, miss in enumerate(missing):  # split the segments Delaunay did not keep
            lp = loops[k]
            mids = (lp[miss] + lp[(np.asarray(miss) + 1) % len(lp)]) / 2
            loops[k] = np.insert(lp, np.asarray(miss, int) + 1, mids, axis=0)
    else:
        raise RuntimeError("outline triangulation did not conform to its boundary")
    cent = points[tri].mean(axis=1)
    parity = np.zeros(len(cent), bool)
    for lp in loops:
        parity ^= MplPath(lp).contains_points(cent)
    tri = tri[parity]
    a, b, c = (points[tri[:, i]] for i in range(3))
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    tri = np.where((area < 0)[:, None], tri[:, ::-1], tri)
    used = np.unique(tri)
    remap = np.full(len(points), -1)
    remap[used] = np.arange(len(used))
    loop_ids = [remap[sizes[k] + np.arange(len(lp))] for k, lp in enumerate(loops)]
    if any((ids < 0).any() for ids in loop_ids):
        raise RuntimeError("outline triangulation left boundary points unused")
    return points[used], remap[tri].astype(np.int64), loop_ids


def extrude(points: np.ndarray, tris: np.ndarray, loops: list[np.ndarray], z0: float, z1: float,
            max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Prism over a triangulated 2D region from z0 to z1 (walls split into layers <= max_edge)."""
    n_layers = max(1, math.ceil((z1 - z0) / max_edge))
    n = len(points)
    levels = np.linspace(z0, z1, n_layers + 1)
    verts = np.concatenate([np.column_stack([points, np.full(n, z)]) for z in levels])
    faces = [tris[:, ::-1], tris + n_layers * n]
    for lp in loops:
        a, b = lp, np.roll(lp, -1)
        for k in range(n_layers):
            a0, b0, a1, b1 = a + k * n, b + k * n, a + (k + 1) * n, b + (k + 1) * n
            faces += [np.stack([a0, b0, b1], -1), np.stack([a0, b1, a1], -1)]
    faces = np.concatenate(faces)
    used = np.unique(faces)
    remap = np.full(len(verts), -1)
    remap[used] = np.arange(len(used))
    return verts[used], remap[faces].astype(np.int64)


# ----------------------------------------------------------------------------- checks
def mesh_stats(verts: np.ndarray, faces: np.ndarray) -> dict[str, float | bool | int]:
    """Watertightness, winding, volume, Euler number and edge lengths of one closed part."""
    import trimesh

    m = trimesh.Trimesh(verts, faces, process=False)
    edges = np.linalg.norm(verts[faces] - verts[np.roll(faces, 1, axis=1)], axis=-1)
    return {"watertight": bool(m.is_watertight), "winding_consistent": bool(m.is_winding_consistent),
            "volume": float(m.volume), "euler": int(m.euler_number),
            "max_edge": float(edges.max()), "mean_edge": float(edges.mean())}
