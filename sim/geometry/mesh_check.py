"""Which sign rule a mesh allows: closed-manifold checks, overlapping shells, self-intersections.

The signed distance of the labels is negative inside the object. Two rules decide "inside":

* `pseudonormal`: the sign of `(p - c) . n` with `n` the angle-weighted pseudo-normal of the
  closest feature (Baerentzen & Aanaes 2005). Exact when every part is a closed, consistently
  oriented 2-manifold whose shells neither intersect nor contain one another (parts may overlap
  each other: a point is inside the object when it is inside any part).
* `winding`: the generalized winding number `w(p) = sum_t Omega_t(p) / 4 pi` over every
  triangle (Jacobson et al. 2013), inside iff `w > 1/2`. Defined for any triangle soup: open
  meshes, overlapping shells, self-intersecting meshes. Where `|w - 1/2| < AMBIGUOUS_BAND` the
  mesh does not say clearly which side a point is on; such points are counted and reported.

`analyze_object` finds the problems that rule out the pseudo-normal rule (open or non-manifold
edges, inconsistent orientation, faces spanning two parts, overlapping shells, self-intersecting
triangles) and picks the rule. Topology is taken after welding vertices at identical positions
(texture seams and STL soups are not open edges) and without degenerate (zero-area) triangles.
Pure numpy/scipy; no I/O.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

RULES = ("pseudonormal", "winding")
# |w - 1/2| below this: the winding number does not decide the side clearly (reported).
AMBIGUOUS_BAND = 0.3
# vertices of a shell tested for lying inside another shell (nesting / overlap without crossing)
NEST_PROBES = 64


def weld_map(verts: np.ndarray) -> np.ndarray:
    """(V,) index of the first vertex at each vertex's exact position (rows of any width: a
    fourth column keeps copies of a mesh apart)."""
    v = np.ascontiguousarray(verts, np.float64)
    rep = np.arange(len(v))
    if len(v) < 2:
        return rep
    # only rows whose first coordinate repeats can share a position: sort those fully
    by_x = np.argsort(v[:, 0], kind="stable")
    same = v[by_x[1:], 0] == v[by_x[:-1], 0]
    cand = np.unique(np.concatenate([by_x[1:][same], by_x[:-1][same]]))
    if not len(cand):
        return rep
    w = v[cand]
    order = np.lexsort(w.T[::-1])  # stable: equal rows in index order
    sw = w[order]
    start = np.r_[True, np.any(sw[1:] != sw[:-1], axis=1)]
    rep[cand[order]] = cand[order[np.flatnonzero(start)[np.cumsum(start) - 1]]]
    return rep


def weld(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces re-indexed so that vertices at identical positions share the first one's index.

    Face order and corner order are kept, so face ids, barycentrics and geometry are unchanged.
    """
    faces = np.asarray(faces, np.int64)
    if len(verts) == 0:
        return faces
    return weld_map(verts)[faces]


def _good_faces(verts, faces) -> np.ndarray:
    from egophi.sim.geometry.triangles import face_geometry

    if len(faces) == 0:
        return np.zeros(0, bool)
    return ~face_geometry(np, verts, faces)[2]


def _edge_counts(faces: np.ndarray):
    """(undirected edge ids (T,3), uses (E,), forward uses (E,)) of welded faces."""
    start = faces.reshape(-1)
    end = np.roll(faces, -1, axis=1).reshape(-1)
    key = np.minimum(start, end) * (int(faces.max()) + 1) + np.maximum(start, end)
    _, inv = np.unique(key, return_inverse=True)
    uses = np.bincount(inv)
    forward = np.bincount(inv, weights=(start < end).astype(np.float64))
    return inv.reshape(-1, 3), uses, forward


def shells(faces: np.ndarray, num_verts: int) -> np.ndarray:
    """(T,) connected component of each face (faces sharing a vertex are connected)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    t = len(faces)
    if t == 0:
        return np.zeros(0, np.int64)
    rows = np.repeat(np.arange(t), 3)
    graph = coo_matrix((np.ones(3 * t), (rows, faces.reshape(-1))), shape=(t, num_verts)).tocsr()
    # face-vertex incidence: components of the bipartite graph restricted to faces
    n, labels = connected_components(graph @ graph.T, directed=False)
    return labels.astype(np.int64)


def _signed_volume(verts, faces) -> float:
    tri = verts[faces]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


# ------------------------------------------------------------------------- triangle pairs

def _segment_hits(p0, p1, a, b, c, eps):
    """(P,) bool: segment p0-p1 crosses the interior of triangle abc (strictly, up to eps)."""
    n = np.cross(b - a, c - a)
    scale = np.linalg.norm(n, axis=1) + 1e-300
    d0 = np.einsum("ij,ij->i", p0 - a, n) / scale
    d1 = np.einsum("ij,ij->i", p1 - a, n) / scale
    tol = eps * np.linalg.norm(p1 - p0, axis=1)
    cross = ((d0 > tol) & (d1 < -tol)) | ((d0 < -tol) & (d1 > tol))
    t = d0 / np.where(cross, d0 - d1, 1.0)
    x = p0 + t[:, None] * (p1 - p0)
    # barycentric inside test with a relative margin
    def side(u, v):
        return np.einsum("ij,ij->i", np.cross(v - u, x - u), n) / (scale * scale)
    s0, s1, s2 = side(a, b), side(b, c), side(c, a)
    m = eps
    return cross & (s0 > m) & (s1 > m) & (s2 > m)


def triangle_pairs_intersect(verts, faces, ia, ib, eps: float = 1e-7) -> np.ndarray:
    """(P,) bool: triangles faces[ia] and faces[ib] intersect (an edge of one pierces the other).

    Touching within `eps` (relative) does not count, nor do coplanar overlaps.
    """
    hit = np.zeros(len(ia), bool)
    A, B = verts[faces[ia]], verts[faces[ib]]
    for X, Y in ((A, B), (B, A)):
        for j in range(3):
            hit |= _segment_hits(X[:, j], X[:, (j + 1) % 3], Y[:, 0], Y[:, 1], Y[:, 2], eps)
    return hit


def _near_pairs(verts, faces, ids_a, ids_b=None):
    """Candidate pairs (i, j) of faces whose bounding spheres overlap (i from ids_a, j from
    ids_b or ids_a with i < j).

    The faces of `ids_b` are grouped by radius (classes a factor 2 apart) and each class is
    queried with its own largest radius: a few long triangles (CAD fans) do not make every
    query ball as large as theirs.
    """
    from itertools import chain

    from scipy.spatial import cKDTree

    tri = verts[faces]
    cen = tri.mean(1)
    rad = np.linalg.norm(tri - cen[:, None], axis=-1).max(1)
    same = ids_b is None
    ids_a = np.asarray(ids_a, np.int64)
    ids_b = ids_a if same else np.asarray(ids_b, np.int64)
    empty = np.zeros(0, np.int64)
    if len(ids_a) == 0 or len(ids_b) == 0:
        return empty, empty
    size = np.log2(np.maximum(rad[ids_b], 1e-300))
    cls = np.floor(size).astype(np.int64)
    out_i, out_j = [empty], [empty]
    for c in np.unique(cls):
        members = ids_b[cls == c]
        tree = cKDTree(cen[members])
        res = tree.query_ball_point(cen[ids_a], rad[ids_a] + float(rad[members].max()) + 1e-12,
                                    return_sorted=False)
        lens = np.fromiter(map(len, res), np.int64, len(res))
        i = np.repeat(ids_a, lens)
        j = members[np.fromiter(chain.from_iterable(res), np.int64, int(lens.sum()))]
        keep = np.linalg.norm(cen[i] - cen[j], axis=1) <= rad[i] + rad[j] + 1e-12
        if same:
            keep &= i < j
        out_i.append(i[keep])
        out_j.append(j[keep])
    return np.concatenate(out_i), np.concatenate(out_j)


def _share_vertex(faces, i, j):
    fi, fj = faces[i], faces[j]
    return (fi[:, :, None] == fj[:, None, :]).any(axis=(1, 2))


def count_self_intersections(verts, faces, ids, chunk: int = 1 << 18) -> int:
    """Pairs of triangles (among `ids`, sharing no vertex) that intersect."""
    i, j = _near_pairs(verts, faces, ids)
    total = 0
    for s in range(0, len(i), chunk):
        a, b = i[s:s + chunk], j[s:s + chunk]
        ok = ~_share_vertex(faces, a, b)
        total += int(triangle_pairs_intersect(verts, faces, a[ok], b[ok]).sum())
    return total


# ------------------------------------------------------------------------- report

@dataclass(frozen=True)
class PartReport:
    """Problems found in one part (welded, degenerate triangles dropped).

    Attributes:
      part: part id.
      num_faces: faces of the part; degenerate: zero-area ones among them.
      open_edges, nonmanifold_edges, inconsistent_edges: edge counts (used once; more than
        twice; twice in the same direction).
      shells: connected components; overlapping_shells: pairs of shells that intersect or nest.
      self_intersections: pairs of triangles of one shell that cross.
      negative_shells: closed shells with negative volume (inward normals).
    """

    part: int
    num_faces: int
    degenerate: int
    open_edges: int
    nonmanifold_edges: int
    inconsistent_edges: int
    shells: int
    overlapping_shells: int
    self_intersections: int
    negative_shells: int


@dataclass(frozen=True)
class MeshReport:
    """Sign rule of an object and the reasons for it.

    Attributes:
      rule: "pseudonormal" or "winding".
      problems: human-readable problems (empty: closed, consistent, no overlaps).
      parts: per-part `PartReport`.
      spanning_faces: faces whose vertices lie in both parts (they stretch when articulated).
    """

    rule: str
    problems: list = field(default_factory=list)
    parts: list = field(default_factory=list)
    spanning_faces: int = 0

    def line(self) -> str:
        """One line for build-scene: the problems found and the rule chosen."""
        what = "; ".join(self.problems) if self.problems else "closed, consistently oriented"
        why = ("pseudo-normal sign" if self.rule == "pseudonormal" else
               "generalized winding number sign (inside iff w > 1/2; "
               f"|w - 1/2| < {AMBIGUOUS_BAND} is reported as ambiguous)")
        return f"mesh check: {what} -> {why}"

    def to_json(self) -> dict:
        import dataclasses

        return {"rule": self.rule, "problems": list(self.problems),
                "spanning_faces": int(self.spanning_faces),
                "parts": [dataclasses.asdict(p) for p in self.parts]}


def _shell_overlaps(verts, faces, shell_of_face, closed) -> int:
    """Pairs of shells whose surfaces cross, or one of which holds a vertex of the other."""
    from egophi.sim.geometry.winding import inside_mesh

    k = int(shell_of_face.max()) + 1 if len(shell_of_face) else 0
    if k < 2:
        return 0
    lo = np.stack([verts[faces[shell_of_face == s]].reshape(-1, 3).min(0) for s in range(k)])
    hi = np.stack([verts[faces[shell_of_face == s]].reshape(-1, 3).max(0) for s in range(k)])
    count = 0
    for s in range(k):
        for r in range(s + 1, k):
            if np.any(lo[s] > hi[r]) or np.any(lo[r] > hi[s]):
                continue
            fs, fr = np.flatnonzero(shell_of_face == s), np.flatnonzero(shell_of_face == r)
            i, j = _near_pairs(verts, faces, fs, fr)
            crossing = bool(triangle_pairs_intersect(verts, faces, i, j).any()) if len(i) else False
            nested = False
            for a, b in ((s, r), (r, s)):
                if crossing or nested:
                    break
                fa, fb = faces[shell_of_face == a], faces[shell_of_face == b]
                # several probes: a single vertex may lie exactly on the other shell's surface
                used = np.unique(fa)
                probe = verts[used[np.linspace(0, len(used) - 1, min(len(used), NEST_PROBES)).astype(np.int64)]]
                nested |= bool(inside_mesh(probe, verts, fb, balanced=bool(closed[b])).any())
            count += int(crossing or nested)
    return count


def analyze_part(verts: np.ndarray, faces: np.ndarray, part: int = 0,
                 check_intersections: bool = True) -> PartReport:
    """`PartReport` of one part mesh (faces index `verts`)."""
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    good = _good_faces(verts, faces)
    wf = weld(verts, faces)[good]
    if len(wf) == 0:
        return PartReport(part, len(faces), int((~good).sum()), 0, 0, 0, 0, 0, 0, 0)
    eid, uses, forward = _edge_counts(wf)
    open_edges = int((uses == 1).sum())
    nonmanifold = int((uses > 2).sum())
    inconsistent = int(((uses == 2) & (forward != 1)).sum())
    shell = shells(wf, len(verts))
    k = int(shell.max()) + 1
    closed = np.ones(k, bool)
    bad_edge = (uses != 2) | (forward != 1)
    closed[np.unique(shell[bad_edge[eid].any(1)])] = False
    negative = sum(1 for s in range(k) if closed[s] and _signed_volume(verts, wf[shell == s]) <= 0)
    overlaps = self_x = 0
    if check_intersections:
        overlaps = _shell_overlaps(verts, wf, shell, closed)
        self_x = sum(count_self_intersections(verts, wf, np.flatnonzero(shell == s))
                     for s in range(k))
    return PartReport(part, len(faces), int((~good).sum()), open_edges, nonmanifold, inconsistent,
                      k, overlaps, self_x, negative)


def _problems(rep: PartReport, label: str) -> list[str]:
    out = []
    for n, what in ((rep.open_edges, "open edges"), (rep.nonmanifold_edges, "non-manifold edges"),
                    (rep.inconsistent_edges, "inconsistently oriented edges"),
                    (rep.overlapping_shells, "overlapping shell pairs"),
                    (rep.self_intersections, "self-intersecting triangle pairs"),
                    (rep.negative_shells, "inward-facing closed shells")):
        if n:
            out.append(f"{label}{n} {what}")
    return out


def analyze_mesh(verts, faces, part_of_face=None, check_intersections: bool = True) -> MeshReport:
    """Sign rule of a mesh whose faces belong to rigid parts (`part_of_face`, default one part).

    Faces that use vertices of two parts count as spanning faces (winding rule).
    """
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    pf = np.zeros(len(faces), np.int64) if part_of_face is None else np.asarray(part_of_face)
    parts = [int(p) for p in np.unique(pf)]
    reports, problems = [], []
    for p in parts:
        sel = faces[pf == p]
        rep = analyze_part(verts, sel, p, check_intersections)
        reports.append(rep)
        problems += _problems(rep, f"part {p}: " if len(parts) > 1 else "")
    return _report(reports, problems, 0)


def _report(reports, problems, spanning) -> MeshReport:
    if spanning:
        problems = problems + [f"{spanning} faces span both parts"]
    clean = not any(r.open_edges or r.nonmanifold_edges or r.inconsistent_edges
                    or r.overlapping_shells or r.self_intersections for r in reports)
    rule = "pseudonormal" if clean and not spanning else "winding"
    return MeshReport(rule=rule, problems=problems, parts=reports, spanning_faces=int(spanning))


def analyze_object(obj, check_intersections: bool = True) -> MeshReport:
    """`MeshReport` of an `ArticulatedObject` (parts by `face_parts`; cached by content)."""
    h = hashlib.blake2b(digest_size=16)
    for a in (np.asarray(obj.verts, np.float64), np.asarray(obj.faces, np.int64),
              np.asarray(obj.parts, np.int64)):
        h.update(str(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    key = (h.hexdigest(), bool(check_intersections))
    if key not in _CACHE:
        if len(_CACHE) >= 16:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = _analyze(obj, bool(check_intersections))
    return _CACHE[key]


_CACHE: dict = {}


def _analyze(obj, check_intersections: bool) -> MeshReport:
    verts = np.asarray(obj.verts, np.float64)
    faces = np.asarray(obj.faces, np.int64)
    parts = np.asarray(obj.parts)
    span = parts[faces].min(1) != parts[faces].max(1)
    fp = (parts[faces].sum(1) >= 2).astype(np.int64)
    reports, problems = [], []
    labels = [int(p) for p in np.unique(fp)]
    for p in labels:
        rep = analyze_part(verts, faces[(fp == p) & ~span], p, check_intersections)
        reports.append(rep)
        problems += _problems(rep, f"part {p}: " if len(labels) > 1 else "")
    return _report(reports, problems, int(span.sum()))
