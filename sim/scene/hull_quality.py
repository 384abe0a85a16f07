"""How well convex pieces approximate a part's true surface (`decomposition_quality`).

Per part: piece count, one-sided Hausdorff distances true→hulls and hulls→true (sampled surface
points, mm) and hull-union volume over the true volume (Monte Carlo).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from egophi.sim.scene.convex_hull import CLEAN_TOLERANCE, ConvexPiece, signed_volume


@dataclasses.dataclass(frozen=True)
class DecompositionQuality:
    """How well the pieces of one part approximate its true surface.

    Attributes:
      num_pieces: number of convex pieces.
      hausdorff_true_to_hulls_mm: max distance of sampled true-surface points to the hull union
        (material the hulls miss), mm.
      hausdorff_hulls_to_true_mm: max distance of sampled hull-union surface points to the true
        surface ("phantom" material the hulls add), mm.
      mean_hulls_to_true_mm: mean of the latter, mm.
      volume_ratio: hull-union volume / true volume (Monte Carlo; > 1 means added material).
    """

    num_pieces: int
    hausdorff_true_to_hulls_mm: float
    hausdorff_hulls_to_true_mm: float
    mean_hulls_to_true_mm: float
    volume_ratio: float


def _sample_surface(verts: np.ndarray, faces: np.ndarray, n: int,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(n,3) area-uniform surface points of a mesh and the (n,) face each lies on."""
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(faces), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    swap = u + v > 1
    u[swap], v[swap] = 1 - u[swap], 1 - v[swap]
    t = tri[pick]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0]), pick


def _inside_any(points: np.ndarray, pieces: list[ConvexPiece], skip: np.ndarray | None = None,
                tol: float = 0.0) -> np.ndarray:
    """(N,) True where a point is inside some hull (other than `skip[i]`) by more than `tol`.

    A negative `tol` also counts points up to `-tol` outside a hull.
    """
    inside = np.zeros(len(points), dtype=bool)
    for j, p in enumerate(pieces):
        depth = (points @ p.equations[:, :3].T + p.equations[:, 3]).max(1)
        hit = depth < -tol
        if skip is not None:
            hit &= skip != j
        inside |= hit
    return inside


def _signed_distance(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact signed distance to a mesh (`egophi.sim.physics.contact.reference_query`), m."""
    from egophi.sim.physics.reference import reference_query

    if not len(points):
        return np.zeros(0)
    return np.asarray(reference_query(points, verts, faces).dist, np.float64)


def decomposition_quality(verts: np.ndarray, faces: np.ndarray, pieces: list[ConvexPiece],
                          num_samples: int = 4000, seed: int = 0) -> DecompositionQuality:
    """Measure how well `pieces` approximate the closed part surface (verts, faces).

    Args:
      verts: (V, 3) true part vertices, metres.
      faces: (T, 3) true part triangles.
      pieces: its convex pieces.
      num_samples: surface samples per direction (and x20 volume samples).
      seed: sampling seed.

    Returns:
      Piece count, both one-sided Hausdorff distances (mm), mean phantom distance (mm) and the
      hull-union / true volume ratio.
    """
    rng = np.random.default_rng(seed)
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    # true -> hulls: 0 inside a hull, else distance to the nearest hull surface.
    true_points, _ = _sample_surface(verts, faces, num_samples, rng)
    hull_v = np.concatenate([p.verts for p in pieces])
    offsets = np.cumsum([0] + [len(p.verts) for p in pieces[:-1]])
    hull_f = np.concatenate([p.faces.astype(np.int64) + o for p, o in zip(pieces, offsets)])
    # (the union of overlapping hulls is not a manifold: use |distance| and the hull test)
    d_true = np.abs(_signed_distance(true_points, hull_v, hull_f))
    d_true[_inside_any(true_points, pieces)] = 0.0
    # hulls -> true: points of the union's boundary (hull surface not inside another hull).
    owner = np.repeat(np.arange(len(pieces)), [len(p.faces) for p in pieces])
    hull_points, pick = _sample_surface(hull_v, hull_f, num_samples, rng)
    # Cut faces shared by neighbouring pieces lie on both hulls; cleaning may have moved them by
    # up to CLEAN_TOLERANCE, so "inside another hull" allows that much slack.
    boundary = ~_inside_any(hull_points, pieces, skip=owner[pick], tol=-2 * CLEAN_TOLERANCE)
    # Phantom material is what lies outside the true surface; boundary points inside it are cut
    # faces between pieces (or missed material, which true->hulls measures).
    d_hull = _signed_distance(hull_points[boundary], verts, faces)
    d_hull = d_hull[d_hull > 0]
    # volume: Monte Carlo in the hulls' box, against the exact enclosed volume.
    lo, hi = hull_v.min(0), hull_v.max(0)
    n_vol = 20 * num_samples
    box_points = lo + (hi - lo) * rng.random((n_vol, 3))
    union = float(np.prod(hi - lo)) * _inside_any(box_points, pieces).mean()
    true_volume = abs(signed_volume(verts, faces))
    return DecompositionQuality(
        num_pieces=len(pieces),
        hausdorff_true_to_hulls_mm=1e3 * float(d_true.max()),
        hausdorff_hulls_to_true_mm=1e3 * float(d_hull.max()) if d_hull.size else 0.0,
        mean_hulls_to_true_mm=1e3 * float(d_hull.mean()) if d_hull.size else 0.0,
        volume_ratio=union / true_volume,
    )
