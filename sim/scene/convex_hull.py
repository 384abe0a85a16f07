"""Convex pieces for MuJoCo/MJX collision: cleaned hulls of point clouds, split until they fit.

MJX's face-normal SAT (`mjx/_src/collision_convex.py`, polygons from
`mjx/_src/mesh.py:_merge_coplanar`) is wrong for hulls with (nearly) collinear or coplanar extra
points, so `clean_hull` keeps only extreme points and drops vertices that move the hull surface by
less than `CLEAN_TOLERANCE`; a piece has at most `max_verts` vertices, chosen greedily from
inside, and each flat facet at most `MAX_FACET_VERTS` corners (MJX subsamples larger polygons).
Flat pieces are thickened to `MIN_THICKNESS`. `fit_pieces` cuts a piece in two and refits it
where the vertex cap still misses more than `max_miss` of it. Pure numpy/scipy, no I/O.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Vertices whose removal moves the hull surface by less than this are dropped (m): they are
# collinear/coplanar with their neighbours up to noise. 50 µm is far below the contact zone.
CLEAN_TOLERANCE = 5e-5
# MJX subsamples coplanar hull facets with more corners than this (mjx/_src/mesh.py).
MAX_FACET_VERTS = 20
# Pieces thinner than this are thickened symmetrically (m), so that a flat piece of a thin part
# (a 2 mm scissor blade) still has volume and a hull.
MIN_THICKNESS = 5e-4


@dataclasses.dataclass(frozen=True)
class ConvexPiece:
    """One cleaned convex piece of a part, in the part's template frame.

    Attributes:
      verts: (N, 3) float64 hull vertices, metres; every vertex is extreme, N <= max_hull_verts.
      faces: (M, 3) int32 outward-oriented hull triangles into `verts`.
      equations: (M, 4) float64 facet planes `n·x + b <= 0` inside, unit outward normals `n`.
    """

    verts: np.ndarray
    faces: np.ndarray
    equations: np.ndarray

    @property
    def volume(self) -> float:
        """Enclosed volume, m³."""
        return float(signed_volume(self.verts, self.faces))

    @property
    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """(centre (3,), radius) of a sphere holding every vertex (centre of the bounding box)."""
        centre = 0.5 * (self.verts.min(0) + self.verts.max(0))
        return centre, float(np.linalg.norm(self.verts - centre, axis=1).max())


def signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume of a closed triangle mesh, m³ (positive for outward-oriented faces)."""
    tri = verts[faces]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def _hull(points: np.ndarray):
    from scipy.spatial import ConvexHull

    return ConvexHull(points)


def _thicken(points: np.ndarray, min_thickness: float) -> np.ndarray:
    """Offset a (nearly) flat point set along its thin direction to `min_thickness`."""
    centred = points - points.mean(0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    normal = vt[-1]
    heights = centred @ normal
    extent = float(heights.max() - heights.min())
    if extent >= min_thickness:
        return points
    pad = 0.5 * (min_thickness - extent)
    return np.concatenate([points + pad * normal, points - pad * normal])


def _cap_height(points: np.ndarray, i: int) -> float:
    """How far vertex i sticks out of the hull of the other points (m, >= 0)."""
    from scipy.spatial import QhullError

    rest = np.delete(points, i, axis=0)
    try:
        eq = _hull(rest).equations
    except QhullError:
        return np.inf  # the others are flat: vertex i carries all the volume
    return max(0.0, float((eq[:, :3] @ points[i] + eq[:, 3]).max()))


def _greedy_subset(points: np.ndarray, max_verts: int, tolerance: float) -> np.ndarray:
    """Up to `max_verts` of the (extreme) `points` whose hull approximates theirs from inside.

    Starts from a large tetrahedron and repeatedly adds the point farthest outside the current
    hull (the quickhull order), so the missed material shrinks as fast as the greedy order
    allows; stops early once every point is within `tolerance`.
    """
    from scipy.spatial import QhullError

    centred = points - points.mean(0)
    first = [int(np.argmax(centred @ np.linalg.svd(centred, full_matrices=False)[2][0]))]
    first.append(int(np.argmax(np.linalg.norm(points - points[first[0]], axis=1))))
    line = points[first[1]] - points[first[0]]
    off = np.cross(points - points[first[0]], line)
    first.append(int(np.argmax(np.linalg.norm(off, axis=1))))
    normal = np.cross(line, points[first[2]] - points[first[0]])
    first.append(int(np.argmax(np.abs((points - points[first[0]]) @ normal))))
    chosen = list(dict.fromkeys(first))
    while len(chosen) < max_verts:
        try:
            eq = _hull(points[chosen]).equations
        except QhullError:  # not yet full-dimensional: add the point farthest from the set
            far = np.linalg.norm(points[:, None] - points[chosen][None], axis=-1).min(1)
            chosen.append(int(np.argmax(far)))
            continue
        outside = (points @ eq[:, :3].T + eq[:, 3]).max(1)
        best = int(np.argmax(outside))
        if outside[best] < tolerance:
            break
        chosen.append(best)
    return points[chosen]


def _largest_facet(verts: np.ndarray) -> np.ndarray | None:
    """Vertex indices of the hull's coplanar facet with the most corners (trimesh's facets,
    as MJX groups them), or None when every facet is a triangle."""
    import trimesh

    hull = _hull(verts)
    mesh = trimesh.Trimesh(verts, hull.simplices, process=False)
    facets = [np.unique(mesh.faces[f]) for f in mesh.facets]
    return max(facets, key=len) if facets else None


def clean_hull(points: np.ndarray, max_verts: int = 64, tolerance: float = CLEAN_TOLERANCE,
               min_thickness: float = MIN_THICKNESS) -> ConvexPiece:
    """Convex hull of `points` with only extreme, non-redundant vertices.

    Hulls with more than `max_verts` extreme points are first reduced greedily from inside
    (`_greedy_subset`). Then the vertex whose removal moves the hull surface least is dropped
    while that is below `tolerance` (it is collinear/coplanar with its neighbours), and flat
    facets keep at most `MAX_FACET_VERTS` corners (MJX's polygon limit).

    Args:
      points: (N, 3) points, metres.
      max_verts: most hull vertices kept.
      tolerance: removal threshold, m.
      min_thickness: flatter point sets are first thickened to this, m.

    Returns:
      The cleaned piece.

    Raises:
      ValueError: fewer than 4 affinely independent points.
    """
    from scipy.spatial import QhullError

    points = np.asarray(points, dtype=np.float64)
    if len(points) < 4:
        raise ValueError(f"need at least 4 points for a hull, got {len(points)}")
    points = _thicken(points, min_thickness)
    try:
        verts = points[_hull(points).vertices]
    except QhullError as e:
        raise ValueError(f"degenerate point set: {e}") from None
    if len(verts) > max_verts:
        verts = _greedy_subset(verts, max_verts, tolerance)
    while len(verts) > 4:
        heights = np.array([_cap_height(verts, i) for i in range(len(verts))])
        i = int(np.argmin(heights))
        if heights[i] >= tolerance and len(verts) <= max_verts:
            break
        candidate = np.delete(verts, i, axis=0)
        verts = candidate[_hull(candidate).vertices]
    # MJX turns each coplanar facet into one polygon and subsamples polygons with more than
    # MAX_FACET_VERTS corners (mjx/_src/mesh.py:_merge_coplanar), which makes it inexact:
    # drop the least important corners of such facets (e.g. a cylinder's flat caps).
    while (facet := _largest_facet(verts)) is not None and len(facet) > MAX_FACET_VERTS:
        heights = np.array([_cap_height(verts, i) for i in facet])
        candidate = np.delete(verts, facet[int(np.argmin(heights))], axis=0)
        verts = candidate[_hull(candidate).vertices]
    hull = _hull(verts)
    verts = hull.points[hull.vertices]
    remap = np.full(len(hull.points), -1, dtype=np.int64)
    remap[hull.vertices] = np.arange(len(hull.vertices))
    faces = remap[hull.simplices]
    eq = hull.equations
    # qhull's simplices are not oriented: flip those whose normal disagrees with the facet's.
    tri = verts[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", normal, eq[:, :3]) < 0
    faces[flip] = faces[flip][:, ::-1]
    return ConvexPiece(verts=verts, faces=faces.astype(np.int32), equations=eq.copy())


def _clip(points: np.ndarray, normal: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Split the convex hull of `points` by the plane `normal . x = offset`.

    Returns the point sets whose hulls are the two halves: the points on each side plus the
    points where hull edges cross the plane (so the halves meet without a gap).
    """
    hull = _hull(points)
    height = points @ normal - offset
    edges = np.concatenate([hull.simplices[:, [0, 1]], hull.simplices[:, [1, 2]],
                            hull.simplices[:, [2, 0]]])
    a, b = edges[:, 0], edges[:, 1]
    cross = (height[a] < 0) != (height[b] < 0)
    a, b = a[cross], b[cross]
    w = height[a] / (height[a] - height[b])
    cut = points[a] + w[:, None] * (points[b] - points[a])
    return (np.concatenate([points[height < 0], cut]), np.concatenate([points[height >= 0], cut]))


def _miss(points: np.ndarray, piece: ConvexPiece) -> float:
    """Largest distance of a point outside `piece` (m, >= 0; a lower bound per point)."""
    return max(0.0, float((points @ piece.equations[:, :3].T + piece.equations[:, 3]).max(1).max()))


def fit_pieces(points: np.ndarray, max_verts: int = 64, max_miss: float = 1e-3,
               max_depth: int = 3) -> list[ConvexPiece]:
    """Cleaned hull(s) of `points` leaving no point more than `max_miss` outside.

    A vertex cap (`clean_hull`) approximates a round hull from inside; where that misses more
    than `max_miss` (a 64-vertex hull of a rounded box misses ~3 mm), the hull is cut in two
    through its centre across its longest axis and each half is fitted again, as long as the
    cut reduces the miss by a fifth (cutting a cylinder along its axis would not).

    Args:
      points: (N, 3) points of one convex piece, metres.
      max_verts: most vertices per hull.
      max_miss: tolerated distance of a point outside the fitted hull(s), m.
      max_depth: most recursive cuts.

    Returns:
      One or more pieces.
    """
    piece = clean_hull(points, max_verts)
    extreme = points[_hull(points).vertices] if len(points) > 4 else points
    miss = _miss(extreme, piece)
    if max_depth <= 0 or miss <= max_miss:
        return [piece]
    centred = extreme - extreme.mean(0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0]
    halves = []
    for half in _clip(extreme, axis, float(extreme.mean(0) @ axis)):
        try:
            halves.append((half, clean_hull(half, max_verts)))
        except ValueError:
            continue  # a sliver: the other half covers it
    if not halves or max(_miss(h, p) for h, p in halves) > 0.8 * miss:
        return [piece]
    out = []
    for half, half_piece in halves:
        if _miss(half, half_piece) <= max_miss:
            out.append(half_piece)
        else:
            out += fit_pieces(half, max_verts, max_miss, max_depth - 1)
    return out
