"""Procedural meshes of the built-in objects, and the writer of `assets/objects/`.

Every part is generated as a closed, consistently wound, outward-facing triangle mesh with
roughly uniform edges (per-vertex labels live on vertices, so no giant triangles):

- `rounded_box`: a box with edges and corners rounded by one radius (a box-surface grid pushed
  onto the rounded surface, with the rounded bands sampled uniformly in angle);
- `revolve`: a surface of revolution of an (r, z) profile, rings with as many vertices as their
  circumference needs, stitched pairwise, poles closed by fans;
- `extrude_outline`: a 2D region given by a signed distance function (negative inside), meshed
  with boundary samples plus an interior lattice under a conforming Delaunay triangulation, then
  extruded (used for the scissor blades with their finger rings).

`python -m egophi.sim.shapes [--out DIR] [NAME ...]` (re)writes the built-in templates in the
ARCTIC layout (`mesh.obj`, `parts.json`, `object.json`; see `egophi.sim.objects`).
Object frame of every built-in: metres, z up, the closed object resting on the z = 0 plane and
centred in x and y (scissors: centred on the pivot). Positive articulation opens the object.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egophi.sim.fileio import atomic_dir
from egophi.sim.objects import builtin_objects_dir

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


# ----------------------------------------------------------------------------- built-ins
@dataclass(frozen=True)
class BuiltinSpec:
    """A generated built-in object.

    Attributes:
      name: template name (directory under assets/objects/).
      description: one line.
      parts: list of (verts (V_p,3) m, faces (T_p,3)) closed meshes; the list index is the raw
        part id written to parts.json.
      mass: kg, whole object.
      moving_part: raw id of the part that rotates, or None (rigid).
      axis: (3,) unit hinge axis; positive articulation opens the object.
      pivot: (3,) point on the hinge, m.
      arti_range: (2,) radians.
      nominal_volume: m^3, analytic volume of the nominal dimensions (checked by the tests).
      nominal_size: (3,) m, nominal bounding box extents.
    """

    name: str
    description: str
    parts: list
    mass: float
    moving_part: int | None
    axis: tuple[float, float, float]
    pivot: tuple[float, float, float]
    arti_range: tuple[float, float]
    nominal_volume: float
    nominal_size: tuple[float, float, float]
    extra: dict = field(default_factory=dict)


def _hinged_slabs(name, description, base_size, base_r, top_size, top_r, max_edge, mass,
                  arti_max, volume) -> BuiltinSpec:
    """Base slab with a lid/screen/cover slab above it, hinged along the back (-y) top edge."""
    bx, by, bz = base_size
    tx, ty, tz = top_size
    base = rounded_box(base_size, base_r, max_edge, (0, 0, bz / 2))
    z_top = bz + GAP
    top = rounded_box(top_size, top_r, max_edge, (0, -by / 2 + ty / 2, z_top + tz / 2))
    # Lid points have y >= -by/2 and z >= bz: rotating about +x through the back edge lifts
    # the front edge (positive arti opens).
    return BuiltinSpec(name, description, [base, top], mass, 1, (1.0, 0.0, 0.0),
                       (0.0, -by / 2, bz + GAP / 2), (0.0, arti_max), volume,
                       (max(bx, tx), max(by, ty), bz + GAP + tz))


def make_box_lid() -> BuiltinSpec:
    size, lid = (0.12, 0.09, 0.058), (0.12, 0.09, 0.012)
    return _hinged_slabs("box_lid", "box 12 x 9 x 7 cm with a lid hinged at the back top edge",
                         size, 0.004, lid, 0.003, 0.008, 0.25, 1.8,
                         0.12 * 0.09 * 0.07)


def make_laptop() -> BuiltinSpec:
    return _hinged_slabs("laptop", "laptop: 30 x 21 x 1.8 cm base, 5 mm screen hinged at the back",
                         (0.30, 0.21, 0.018), 0.005, (0.30, 0.21, 0.005), 0.002, 0.0105, 1.6,
                         2.3, 0.30 * 0.21 * 0.023)


def make_notebook() -> BuiltinSpec:
    # Laid out with the spine along x at the back (-y) edge: the same hinge as a lid; it opens
    # flat at arti = pi.
    return _hinged_slabs("notebook", "notebook 21 x 15 cm of two 8 mm halves hinged at the spine",
                         (0.21, 0.15, 0.008), 0.002, (0.21, 0.15, 0.008), 0.002, 0.01, 0.45,
                         math.pi, 0.21 * 0.15 * 0.016)


def make_waffle_iron() -> BuiltinSpec:
    radius, half, fillet = 0.10, 0.04, 0.012
    bottom = capped_cylinder(radius, half, fillet, 0.0095)
    top = capped_cylinder(radius, half, fillet, 0.0095, z0=half + GAP)
    nominal = 2 * (math.pi * radius**2 * half - (2 * math.pi * radius) * (1 - math.pi / 4) * fillet**2 * 2)
    return BuiltinSpec("waffle_iron", "round clamshell waffle iron, two 4 cm halves, 20 cm across",
                       [bottom, top], 2.2, 1, (1.0, 0.0, 0.0), (0.0, -radius, half + GAP / 2),
                       (0.0, 1.75), nominal, (2 * radius, 2 * radius, 2 * half + GAP))


def make_bottle() -> BuiltinSpec:
    radius, neck_r, cap_r, height = 0.035, 0.014, 0.015, 0.20
    z_sh0, z_sh1, z_neck = 0.135, 0.165, 0.178
    e = 0.005
    body = revolve([line((0, 0), (radius - 0.006, 0)),
                    arc((radius - 0.006, 0.006), 0.006, -math.pi / 2, 0),
                    line((radius, 0.006), (radius, z_sh0)),
                    smooth((radius, z_sh0), (neck_r, z_sh1)),
                    line((neck_r, z_sh1), (neck_r, z_neck - 0.0015)),
                    arc((neck_r - 0.0015, z_neck - 0.0015), 0.0015, 0, math.pi / 2),
                    line((neck_r - 0.0015, z_neck), (0, z_neck))], e)
    z_cap = z_neck + GAP
    cap = capped_cylinder(cap_r, height - z_cap, 0.0015, e, z0=z_cap, top_fillet=0.004)
    shoulder = math.pi * (z_sh1 - z_sh0) * (radius**2 + neck_r**2) / 2  # cosine blend, ~mean r^2
    nominal = (math.pi * radius**2 * z_sh0 + shoulder + math.pi * neck_r**2 * (z_neck - z_sh1)
               + math.pi * cap_r**2 * (height - z_cap))
    # Cap hinged at its back (-y) bottom rim: rotating about +x lifts the front of the cap.
    return BuiltinSpec("bottle", "bottle 7 cm across, 20 cm tall, flip cap hinged at the rim",
                       [body, cap], 0.55, 1, (1.0, 0.0, 0.0), (0.0, -cap_r, z_neck + GAP / 2),
                       (0.0, 1.9), nominal, (2 * radius, 2 * radius, height))


def _scissor_half_sdf(x, y):
    """Outline of one scissor half (blade to +x, finger ring at -x, -y side), m."""
    blade = sdf_polygon(x, y, [(-0.004, -0.009), (0.02, -0.0085), (0.07, -0.0045), (0.089, -0.0012),
                               (0.09, 0.0), (0.088, 0.0012), (0.05, 0.004), (0.0, 0.006),
                               (-0.004, 0.005)]) - 0.0005
    hub = np.hypot(x, y) - 0.009
    shank = sdf_segment(x, y, (0.0, -0.002), (-0.045, -0.016), 0.0042)
    ring = sdf_ellipse_ring(x, y, (-0.062, -0.02), (0.019, 0.014), 0.0048)
    return np.minimum(np.minimum(blade, hub), np.minimum(shank, ring))


def make_scissors() -> BuiltinSpec:
    thick, h = 0.0025, 0.003
    pts, tris, loops = mesh_outline(_scissor_half_sdf, (-0.085, -0.038, 0.095, 0.012), h)
    lower = extrude(pts, tris, loops, 0.0, thick, h)
    mirrored = pts * np.array([1.0, -1.0])
    upper = extrude(mirrored, tris[:, ::-1], [lp[::-1] for lp in loops], thick + GAP,
                    2 * thick + GAP, h)
    e1, e2 = pts[tris[:, 1]] - pts[tris[:, 0]], pts[tris[:, 2]] - pts[tris[:, 0]]
    area = float(np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum() / 2)
    # The upper half's ring sits at +y: opening spreads the rings, i.e. the upper half turns
    # clockwise seen from above (about -z), sending its blade tip to -y.
    return BuiltinSpec("scissors", "scissors 17 cm long, two 2.5 mm halves on a central pivot",
                       [lower, upper], 0.08, 1, (0.0, 0.0, -1.0), (0.0, 0.0, thick + GAP / 2),
                       (0.0, 1.0), 2 * area * thick, (0.17, 0.07, 2 * thick + GAP),
                       extra={"outline_area_m2": area})


def make_cube() -> BuiltinSpec:
    cube = rounded_box((0.08, 0.08, 0.08), 0.003, 0.0105, (0, 0, 0.04))
    return BuiltinSpec("cube", "rigid 8 cm cube with 3 mm rounded edges", [cube], 0.3, None,
                       (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0), 0.08**3, (0.08, 0.08, 0.08))


def make_cylinder() -> BuiltinSpec:
    can = capped_cylinder(0.035, 0.12, 0.002, 0.009)
    return BuiltinSpec("cylinder", "rigid cylinder (can) 7 cm across, 12 cm tall", [can], 0.35,
                       None, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0),
                       math.pi * 0.035**2 * 0.12, (0.07, 0.07, 0.12))


BUILDERS: dict[str, Callable[[], BuiltinSpec]] = {
    "box_lid": make_box_lid,
    "laptop": make_laptop,
    "waffle_iron": make_waffle_iron,
    "scissors": make_scissors,
    "bottle": make_bottle,
    "notebook": make_notebook,
    "cube": make_cube,
    "cylinder": make_cylinder,
}


def merge_parts(parts: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate part meshes into one: verts (V,3), faces (T,3), raw part id per vertex (V,)."""
    verts, faces, ids, offset = [], [], [], 0
    for k, (v, f) in enumerate(parts):
        verts.append(v)
        faces.append(f + offset)
        ids.append(np.full(len(v), k, np.int64))
        offset += len(v)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(ids)


def write_template(directory: str | Path, spec: BuiltinSpec) -> None:
    """Write `spec` as an ARCTIC-layout template directory (atomically), units metres."""
    verts, faces, ids = merge_parts(spec.parts)
    with atomic_dir(directory) as tmp:
        tmp.chmod(0o755)  # mkdtemp makes it private; templates are package data
        with open(tmp / "mesh.obj", "w") as f:
            f.write(f"# egophi built-in object '{spec.name}': {spec.description}\n# units: m\n")
            f.write("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in verts))
            f.write("".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces))
        (tmp / "parts.json").write_text(json.dumps(ids.tolist()) + "\n")
        meta = {"units": "m", "mass": spec.mass, "moving_part": spec.moving_part,
                "axis": list(spec.axis), "pivot": [round(p, 7) for p in spec.pivot],
                "arti_range": list(spec.arti_range), "description": spec.description,
                "nominal_volume": float(f"{spec.nominal_volume:.6g}"),
                "nominal_size": [round(x, 6) for x in spec.nominal_size],
                "generator": "egophi.sim.shapes"}
        (tmp / "object.json").write_text(json.dumps(meta, indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    """Command line: regenerate the built-in object templates."""
    from tqdm import tqdm

    parser = argparse.ArgumentParser(prog="python -m egophi.sim.shapes", description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", metavar="NAME",
                        help=f"objects to write (default: all of {', '.join(BUILDERS)})")
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default: the installed egophi/assets/objects)")
    args = parser.parse_args(argv)
    unknown = [n for n in args.names if n not in BUILDERS]
    if unknown:
        parser.error(f"unknown object(s) {', '.join(unknown)}; choose from {', '.join(BUILDERS)}")
    out = args.out or builtin_objects_dir()
    for name in tqdm(args.names or list(BUILDERS), desc="objects", unit="obj"):
        spec = BUILDERS[name]()
        for k, (v, f) in enumerate(spec.parts):
            s = mesh_stats(v, f)
            if not (s["watertight"] and s["winding_consistent"] and s["volume"] > 0):
                raise RuntimeError(f"{name} part {k} is not a closed outward mesh: {s}")
        write_template(out / name, spec)
        n = sum(len(v) for v, _ in spec.parts)
        tqdm.write(f"{name}: {n} vertices, {sum(len(f) for _, f in spec.parts)} faces")
    return 0


if __name__ == "__main__":
    sys.exit(main())
