"""Adversarial test objects generated in code: meshes that no built-in resembles.

The built-ins (`egophi.sim.geometry.shapes`) are closed, consistently wound and uniformly tessellated.
Third-party meshes are not. Each zoo object reproduces one way in which they differ:

| name | what it is | property |
|---|---|---|
| `cad_link` | finger-link extrusion (two end radii), caps as fans from one rim vertex | edges 0.8 mm to 98 mm, slivers |
| `cad_rod` | 30 cm rod, 64 sides, each side one quad, caps as rim-vertex fans | edges 0.8 mm to 300 mm |
| `mixed_box` | box, bottom 50 x 50 grid, top 2 triangles, sides fans onto the grid | welded, conforming |
| `mixed_box_tjunction` | box, each face meshed alone (2 triangles or 50 x 50), as a per-face CAD export | T-junctions: open edges |
| `open_cup` | thick-walled cup whose outer bottom disc is missing | open edges |
| `two_shells` | box and a cylinder from inside it out through its top, two closed shells | overlapping shells |
| `self_intersecting` | tube swept along a figure-eight, crossing itself | self-intersections |
| `thin_plate` | 15 x 10 cm plate, 1 mm thick | thin part |
| `concave_handle` | U-shaped tube (drawer pull), straight legs one quad long | concave, long triangles |
| `scan_blob` | noisy blob of 99,372 triangles (cube-sphere grid, 0.2 mm radial noise) | scan-like |

`zoo_names()` lists them, `zoo_object(name)` builds one as a rigid `ArticulatedObject` (metres,
`source` = `zoo:NAME`, resting on z = 0). `surface_queries` places hand-sized patches of query
points at nominal signed distances (default -10 ... +25 mm) from the surface, for tests and
benchmarks. Pure numpy/scipy; deterministic; no downloads.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from egophi.sim.objects.model import ArticulatedObject

ZOO_PREFIX = "zoo:"
MM = 1e-3


# ----------------------------------------------------------------------------- primitives
def _signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    tri = verts[faces]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def _outward(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces flipped if the (closed) mesh encloses negative volume."""
    return faces[:, ::-1].copy() if _signed_volume(verts, faces) < 0 else faces


def _facing(verts: np.ndarray, faces: np.ndarray, direction) -> np.ndarray:
    """Faces of a planar patch wound so that their normals point along `direction`."""
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return np.where((n @ np.asarray(direction, float) < 0)[:, None], faces[:, ::-1], faces)


def _rim_fan(loop: np.ndarray) -> np.ndarray:
    """Triangles (loop[0], loop[k], loop[k+1]) covering a convex polygon (CAD-style fan)."""
    k = np.arange(1, len(loop) - 1)
    return np.stack([np.full(len(k), loop[0]), loop[k], loop[k + 1]], -1)


def _circle(center, radius: float, chord: float, n: int | None = None) -> np.ndarray:
    """(n,2) counter-clockwise points on a circle (default n: chord length <= `chord`)."""
    n = max(8, math.ceil(2 * math.pi * radius / chord)) if n is None else n
    t = 2 * math.pi * np.arange(n) / n
    return np.stack([center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)], -1)


def prism(outline: np.ndarray, height: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed prism over a convex counter-clockwise 2D outline, z from 0 to `height`.

    Walls are one quad per outline edge (full height); both caps are fans from outline
    vertex 0, as CAD exporters triangulate planar faces.
    """
    n = len(outline)
    verts = np.concatenate([np.column_stack([outline, np.zeros(n)]),
                            np.column_stack([outline, np.full(n, height)])])
    a, b = np.arange(n), np.roll(np.arange(n), -1)
    walls = np.concatenate([np.stack([a, b, b + n], -1), np.stack([a, b + n, a + n], -1)])
    loop = np.arange(n)
    faces = np.concatenate([_rim_fan(loop)[:, ::-1], _rim_fan(loop) + n, walls])
    return verts, _outward(verts, faces)


def lathe(profile: np.ndarray, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """Surface of revolution about z with a fixed number of `segments` per ring.

    Args:
      profile: (m,2) points (r, z); an end with r = 0 is a pole (closed by a fan), any other
        end is left open.
      segments: vertices per ring.

    Returns:
      verts, faces; oriented outward as the profile's closed version would be (profile
      running from the bottom, outwards, up and back to the axis).
    """
    t = 2 * math.pi * np.arange(segments) / segments
    rows, verts = [], []
    for r, z in profile:
        if r <= 0:
            rows.append(np.full(segments, len(verts)))
            verts.append([0.0, 0.0, z])
        else:
            rows.append(len(verts) + np.arange(segments))
            verts.extend(np.stack([r * np.cos(t), r * np.sin(t), np.full(segments, z)], -1))
    faces = []
    for lo, hi in zip(rows[:-1], rows[1:]):
        lo1, hi1 = np.roll(lo, -1), np.roll(hi, -1)
        quads = [np.stack([lo, lo1, hi1], -1), np.stack([lo, hi1, hi], -1)]
        faces += [q[(q[:, 0] != q[:, 1]) & (q[:, 1] != q[:, 2]) & (q[:, 0] != q[:, 2])]
                  for q in quads]
    return np.asarray(verts, np.float64), np.concatenate(faces).astype(np.int64)


def sweep(path: np.ndarray, radius: float, segments: int, closed: bool,
          binormal=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Tube of circular cross-section along a planar polyline (plane normal `binormal`).

    Open paths get flat end caps, fans from one rim vertex. Orientation is fixed by volume
    (for a self-crossing path the volume counts the overlap twice; still positive outward).
    """
    path = np.asarray(path, np.float64)
    b = np.asarray(binormal, np.float64)
    d = np.roll(path, -1, 0) - np.roll(path, 1, 0) if closed else np.gradient(path, axis=0)
    tangent = d / np.linalg.norm(d, axis=1, keepdims=True)
    normal = np.cross(b, tangent)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    phi = 2 * math.pi * np.arange(segments) / segments
    ring = (np.cos(phi)[None, :, None] * normal[:, None] + np.sin(phi)[None, :, None] * b)
    verts = (path[:, None] + radius * ring).reshape(-1, 3)
    m = len(path)
    idx = np.arange(m * segments).reshape(m, segments)
    pairs = range(m) if closed else range(m - 1)
    faces = []
    for i in pairs:
        lo, hi = idx[i], idx[(i + 1) % m]
        lo1, hi1 = np.roll(lo, -1), np.roll(hi, -1)
        faces += [np.stack([lo, lo1, hi1], -1), np.stack([lo, hi1, hi], -1)]
    if not closed:  # rings run counter-clockwise about the tangent: the walls face outward
        faces += [_rim_fan(idx[0])[:, ::-1], _rim_fan(idx[-1])]
    faces = np.concatenate(faces).astype(np.int64)
    return verts, _outward(verts, faces)


def grid_face(origin, u, v, nu: int, nv: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Parallelogram origin + [0,1]u + [0,1]v as an nu x nv grid (2 nu nv triangles, normal u x v)."""
    nv = nu if nv is None else nv
    a, b = np.meshgrid(np.linspace(0.0, 1.0, nu + 1), np.linspace(0.0, 1.0, nv + 1), indexing="ij")
    verts = (np.asarray(origin, float) + a[..., None] * np.asarray(u, float)
             + b[..., None] * np.asarray(v, float)).reshape(-1, 3)
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    q0, q1, q2, q3 = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([q0, q1, q2], -1).reshape(-1, 3),
                            np.stack([q0, q2, q3], -1).reshape(-1, 3)])
    return verts, faces


def merge(meshes, weld: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate meshes; with `weld`, vertices at the same position (to 1e-12 m) become one."""
    verts, faces, offset = [], [], 0
    for v, f in meshes:
        verts.append(np.asarray(v, np.float64))
        faces.append(np.asarray(f, np.int64) + offset)
        offset += len(v)
    verts, faces = np.concatenate(verts), np.concatenate(faces)
    if weld:  # positions rounded to 1e-12 m: shared edges computed two ways still meet
        verts, inverse = np.unique(np.round(verts, 12), axis=0, return_inverse=True)
        faces = inverse.reshape(-1)[faces]
    return verts, faces


def _box_faces(size):
    """The six faces of an axis-aligned box [0, size] as (origin, u, v) with u x v outward."""
    x, y, z = size
    ex, ey, ez = np.array([x, 0, 0.0]), np.array([0, y, 0.0]), np.array([0, 0, z + 0.0])
    o = np.zeros(3)
    return {"-z": (o, ey, ex), "+z": (ez, ex, ey), "-y": (o, ex, ez), "+y": (ey, ez, ex),
            "-x": (o, ez, ey), "+x": (ex, ey, ez)}


# ----------------------------------------------------------------------------- zoo meshes
def _cad_link():
    """Convex hull of two circles (r 10 and 7 mm, 90 mm apart), 16 mm thick, chord 0.8 mm."""
    from scipy.spatial import ConvexHull

    pts = np.concatenate([_circle((-0.045, 0.0), 0.010, 0.8 * MM),
                          _circle((0.045, 0.0), 0.007, 0.8 * MM)])
    outline = pts[ConvexHull(pts).vertices]  # counter-clockwise in 2D
    return prism(outline, 0.016)


def _cad_rod():
    """Rod 300 mm long, radius 8 mm, 64 sides (chord 0.79 mm), lying along x."""
    v, f = prism(_circle((0.0, 0.0), 0.008, 0.0, n=64), 0.30)
    return v[:, [2, 0, 1]] - np.array([0.15, 0.0, 0.0]), f  # axis z -> x


def _mixed_box(tjunction: bool):
    size, fine = (0.12, 0.09, 0.06), 50
    faces = _box_faces(size)
    if tjunction:  # every face meshed on its own; fine and coarse faces alternate
        grids = [grid_face(*faces[k], fine if k.startswith("-") else 1) for k in faces]
        return merge(grids)
    bottom = grid_face(*faces["-z"], fine)
    top = grid_face(*faces["+z"], 1)
    sides = []
    corners = {"-y": [(0, 0), (1, 0)], "+x": [(1, 0), (1, 1)], "+y": [(1, 1), (0, 1)],
               "-x": [(0, 1), (0, 0)]}
    for (i0, j0), (i1, j1) in corners.values():  # polygon: 51 bottom nodes + 2 top corners
        s = np.linspace(0.0, 1.0, fine + 1)[:, None]
        p0, p1 = np.array([i0 * size[0], j0 * size[1], 0.0]), np.array([i1 * size[0], j1 * size[1], 0.0])
        base = p0 + s * (p1 - p0)
        top2 = np.array([p1, p0]) + np.array([0.0, 0.0, size[2]])
        verts = np.concatenate([base, top2])
        apex = fine + 2  # top corner above p0: fan over the bottom nodes, then one triangle
        tris = np.asarray([(apex, k + 1, k) for k in range(fine)] + [(apex, fine + 1, fine)])
        sides.append((verts, _facing(verts, tris, verts.mean(0) - np.asarray(size) / 2)))
    return merge([bottom, top, *sides])


def _open_cup():
    """Cup 8 cm across, 9.5 cm tall, 3 mm walls, 6 mm floor; the outer bottom disc is missing."""
    R, t, H, floor = 0.040, 0.003, 0.095, 0.006
    rim = [(R - t / 2 + t / 2 * math.cos(a), H + t / 2 * math.sin(a))
           for a in np.linspace(0.0, math.pi, 9)]
    wall_out = [(R, z) for z in np.linspace(0.0, H, 24, endpoint=False)]
    wall_in = [(R - t, z) for z in np.linspace(H, floor, 23, endpoint=False)[1:]]
    floor_pts = [(r, floor) for r in np.linspace(R - t, 0.0, 10)]
    profile = np.array([(0.0, 0.0)] + wall_out + rim + wall_in + floor_pts)
    v, f = lathe(profile, 96)
    f = _outward(v, f)
    keep = ~(f == 0).any(1)  # drop the bottom fan around the pole (vertex 0)
    used = np.unique(f[keep])
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    return v[used], remap[f[keep]]


def _two_shells():
    """Box 10 x 6 x 5 cm and a cylinder (r 2 cm, 12 cm tall) from inside it up through its top."""
    box = merge([grid_face(*face, 12) for face in _box_faces((0.10, 0.06, 0.05)).values()])
    box = (box[0] - np.array([0.05, 0.03, 0.0]), _outward(*box))
    z = np.linspace(0.005, 0.125, 24)  # no ring in the box's top plane: a generic crossing
    profile = np.array([(0.0, z[0])] + [(0.02, h) for h in z] + [(0.0, z[-1])])
    cyl = lathe(profile, 72)
    cyl = (cyl[0] + np.array([0.025, 0.0, 0.0]), _outward(*cyl))
    return merge([box, cyl], weld=False)


def _self_intersecting():
    """Tube (r 12 mm) along a lemniscate of Gerono 20 x 10 cm: it crosses itself at the centre."""
    t = 2 * math.pi * np.arange(240) / 240
    a = 0.10
    path = np.stack([a * np.sin(t), a * np.sin(t) * np.cos(t), np.full_like(t, 0.012)], -1)
    return sweep(path, 0.012, 32, closed=True)


def _thin_plate():
    """Plate 15 x 10 cm, 1 mm thick: faces on a 5 mm grid, rims one cell across (welded)."""
    size = np.array([0.15, 0.10, 0.001])

    def cells(vec):
        return max(1, round(float(np.linalg.norm(vec)) / 0.005)) if vec[2] == 0 else 1

    v, f = merge([grid_face(o, u, w, cells(u), cells(w)) for o, u, w in _box_faces(size).values()])
    return v - np.array([0.075, 0.05, 0.0]), f


def _concave_handle():
    """U-shaped drawer pull: 7 mm tube, legs 5 cm (one quad long), 4 cm bend radius."""
    a, legs, r = 0.040, 0.050, 0.007
    arc = np.linspace(math.pi, 0.0, 49)
    path = np.concatenate([[[-a, 0.0, 0.0]],
                           np.stack([a * np.cos(arc), np.zeros_like(arc), legs + a * np.sin(arc)], -1),
                           [[a, 0.0, 0.0]]])
    return sweep(path, r, 28, closed=False, binormal=(0.0, 1.0, 0.0))


def _scan_blob():
    """Blob ~15 cm across: cube-sphere grid (91 x 91 per face), smooth lobes + 0.2 mm noise."""
    n = 91
    v, f = merge([grid_face(*face, n) for face in _box_faces((2.0, 2.0, 2.0)).values()])
    f = _outward(v, f)
    d = v - 1.0
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rng = np.random.default_rng(20261216)
    lobes = rng.normal(size=(5, 3))
    lobes /= np.linalg.norm(lobes, axis=1, keepdims=True)
    shape = 1.0 + 0.12 * np.cos(2.5 * np.arccos(np.clip(d @ lobes.T, -1, 1))).mean(1)
    r = 0.07 * shape + rng.normal(0.0, 0.0002, len(d))
    return d * r[:, None], f


@dataclass(frozen=True)
class ZooMesh:
    """One zoo entry.

    Attributes:
      name: object name.
      description: one line.
      build: () -> (verts (V,3) m, faces (T,3)).
      rule: sign rule `egophi.sim.geometry.mesh_check` must choose ("pseudonormal" | "winding").
      problem: text that its report must contain ("" for a clean mesh).
      mass: kg.
    """

    name: str
    description: str
    build: Callable[[], tuple[np.ndarray, np.ndarray]]
    rule: str
    problem: str
    mass: float


ZOO = {z.name: z for z in (
    ZooMesh("cad_link", "finger-link extrusion 10.7 x 2 x 1.6 cm, rim-vertex fan caps, 0.8 mm arcs",
            _cad_link, "pseudonormal", "", 0.03),
    ZooMesh("cad_rod", "rod 30 cm x 16 mm, 64 full-length side quads, rim-vertex fan caps",
            _cad_rod, "pseudonormal", "", 0.16),
    ZooMesh("mixed_box", "box 12 x 9 x 6 cm: bottom 50 x 50 grid, top 2 triangles, fan sides (welded)",
            lambda: _mixed_box(False), "pseudonormal", "", 0.4),
    ZooMesh("mixed_box_tjunction", "box 12 x 9 x 6 cm, faces meshed alone (2 or 5000 triangles): "
            "T-junctions", lambda: _mixed_box(True), "winding", "open edges", 0.4),
    ZooMesh("open_cup", "cup 8 x 9.5 cm, 3 mm walls, outer bottom disc missing",
            _open_cup, "winding", "open edges", 0.2),
    ZooMesh("two_shells", "box 10 x 6 x 5 cm, a cylinder (r 2 cm, 12 cm) from inside it out through its top",
            _two_shells, "winding", "overlapping shell", 0.4),
    ZooMesh("self_intersecting", "12 mm tube along a 20 x 10 cm figure-eight, crossing itself",
            _self_intersecting, "winding", "self-intersecting", 0.2),
    ZooMesh("thin_plate", "plate 15 x 10 cm, 1 mm thick", _thin_plate, "pseudonormal", "", 0.04),
    ZooMesh("concave_handle", "U-shaped drawer pull, 7 mm tube, 9.4 x 9.7 cm",
            _concave_handle, "pseudonormal", "", 0.05),
    ZooMesh("scan_blob", "noisy scan-like blob ~15 cm, 99,372 triangles", _scan_blob,
            "pseudonormal", "", 0.6),
)}


def zoo_names() -> list[str]:
    """Names of the zoo objects, in table order."""
    return list(ZOO)


def zoo_object(name: str) -> ArticulatedObject:
    """Build a zoo object (rigid; metres; `source` = `zoo:NAME`).

    Args:
      name: a name of `zoo_names()`, with or without the `zoo:` prefix.

    Raises:
      KeyError: unknown name (the message lists the zoo).
    """
    key = name.removeprefix(ZOO_PREFIX)
    if key not in ZOO:
        raise KeyError(f"unknown zoo object {name!r}; available: {', '.join(ZOO)}")
    z = ZOO[key]
    verts, faces = z.build()
    verts = np.asarray(verts, np.float64)
    verts = verts - np.array([0.0, 0.0, verts[:, 2].min()])  # resting on z = 0
    return ArticulatedObject(name=key, verts=verts, faces=np.asarray(faces, np.int64),
                             parts=np.zeros(len(verts), np.int64), axis=(0.0, 0.0, 1.0),
                             pivot=(0.0, 0.0, 0.0), arti_range=(0.0, 0.0), mass=z.mass,
                             source=ZOO_PREFIX + key, description=z.description)


# ----------------------------------------------------------------------------- queries
@dataclass(frozen=True)
class SurfaceQueries:
    """Query points placed off the surface along the true face normal (F frames, V points).

    Attributes:
      points: (F,V,3) query positions, m (object frame).
      offsets: (F,V) nominal signed distance, m (negative inside): `points = feet + offsets *
        normals`. It is the true signed distance only where no other surface is closer (thin
        parts, concave regions, open or overlapping meshes differ); compare against an exact
        reference, not against `offsets`.
      feet: (F,V,3) surface points the queries were offset from.
      normals: (F,V,3) unit outward normals of the faces holding the feet.
      face_ids: (F,V) int64 those faces.
    """

    points: np.ndarray
    offsets: np.ndarray
    feet: np.ndarray
    normals: np.ndarray
    face_ids: np.ndarray


def surface_queries(obj, frames: int = 4, verts_per_frame: int = 778, lo: float = -0.010,
                    hi: float = 0.025, patch_radius: float = 0.06, seed: int = 0) -> SurfaceQueries:
    """Hand-like query points: per frame, a patch of `verts_per_frame` points near one spot.

    The feet are area-uniform surface samples; a frame keeps the samples nearest a random one
    of them (a patch about hand-sized, within `patch_radius` when the surface has room), each
    offset along its face's normal by a uniform random distance in [lo, hi].

    Args:
      obj: anything with `verts` (V,3) and `faces` (T,3) (an `ArticulatedObject`), rest pose.
      frames: F.
      verts_per_frame: V (778 = a MANO hand).
      lo, hi: offset range, m (negative: inside).
      patch_radius: patch size, m.
      seed: RNG seed.

    Returns:
      `SurfaceQueries` (float64).
    """
    from scipy.spatial import cKDTree

    if not lo <= hi:
        raise ValueError(f"lo must be <= hi, got {lo}, {hi}")
    verts = np.asarray(obj.verts, np.float64)
    faces = np.asarray(obj.faces, np.int64)
    tri = verts[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cross, axis=1)
    if not area.sum() > 0:
        raise ValueError("mesh has zero surface area")
    rng = np.random.default_rng(seed)
    pool = max(20 * verts_per_frame, 20_000)
    fid = rng.choice(len(faces), size=pool, p=area / area.sum())
    u, w = rng.random(pool), rng.random(pool)
    flip = u + w > 1
    u, w = np.where(flip, 1 - u, u), np.where(flip, 1 - w, w)
    feet = tri[fid, 0] + u[:, None] * (tri[fid, 1] - tri[fid, 0]) + w[:, None] * (tri[fid, 2] - tri[fid, 0])
    normal = cross[fid] / area[fid, None]
    tree = cKDTree(feet)
    k = min(verts_per_frame, pool)
    out = {key: [] for key in ("points", "offsets", "feet", "normals", "face_ids")}
    for _ in range(frames):
        centre = feet[rng.integers(pool)]
        dist, idx = tree.query(centre, k=k)
        idx = np.atleast_1d(idx)
        near = idx[np.atleast_1d(dist) <= patch_radius]
        idx = near if len(near) == k else idx  # fewer samples within the radius: nearest k
        off = rng.uniform(lo, hi, len(idx))
        out["points"].append(feet[idx] + off[:, None] * normal[idx])
        out["offsets"].append(off)
        out["feet"].append(feet[idx])
        out["normals"].append(normal[idx])
        out["face_ids"].append(fid[idx])
    return SurfaceQueries(**{key: np.stack(v) for key, v in out.items()})
