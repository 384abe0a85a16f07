"""Exact object contact mask of a chunk of frames on the host (the `cpu` backend's).

`physics.contact.object_contact_reference` decides each object vertex in a hand's box grown by
`tau` with a full `reference_query` against the hand (`s < tau`, `union=False`: the hand's rule).
`object_contact` gives the same answer for every (frame, hand) of a chunk at once, deciding most
vertices without it, in one compiled pass (`_mask_pass`, numba) over the K hand copies of the
chunk (a uniform grid of each copy's triangle boxes):

  * a hand triangle closer than `tau` (exact point-triangle distances): `s < tau`;
  * closed hands (every edge used once in each direction), no triangle within `tau`: outside
    where the closest sheet's pseudo-normal says so with certainty (every equally close
    triangle says outside through a manifold, non-tangent feature; `_outside_by_sheet`, numpy,
    over the triangles within the nearest hand vertex's distance that the pass lists); every
    other such point (the closest sheet says inside, or is uncertain) has the side of the
    reference's inside test (`physics.reference.inside_test`, exact ray crossings), as
    `reference_query(..., union=False)` decides it (`physics.contact.object_contact_reference`).

Open hands (MANO's wrist) get `reference_query`, hand by hand.
"""

from __future__ import annotations

import numba
import numpy as np

from egophi.sim.geometry.triangles_nb import dist2
from egophi.sim.physics import contact as _contact
from egophi.sim.physics import surface_query
from egophi.sim.physics.reference import inside_test


def hand_closed(faces: np.ndarray, num_verts: int) -> bool:
    """The hand's faces form a surface without boundary (the closest sheet's "outside" is then
    certain away from ambiguous features, and ray crossings are exact winding numbers)."""
    from egophi.sim.geometry import triangles as tg

    topo = tg.mesh_topology(faces, num_verts)
    return tg.ambiguous_features(faces, topo, np.ones(len(faces), bool))[2]


def _outside_by_sheet(points, gp, hv, gv, faces, pi, ti) -> np.ndarray:
    """(N,) bool: the closest sheet of the point's hand (copy `gp` of the hands `hv` (V, 3),
    vertex copies `gv`, `faces` (T, 3) into `hv`) says outside (pseudo-normal of the closest
    feature, as `reference_query(..., union=False)`), and that is certain: every equally close
    triangle (the reference's tie window, `triangles.ties`) agrees through a manifold,
    non-tangent feature. False elsewhere (inside, which only the inside test can confirm, or
    not certain: open or non-manifold feature, nearly tangent approach, equally close triangles
    voting differently): the caller asks the reference for those.

    `pi`, `ti`: (point, face) pairs grouped by point: for each point every face of its copy
    within the distance to its nearest hand vertex (an upper bound of the distance; widened
    for rounding), so its nearest face and all faces tied with it."""
    from egophi.sim.geometry import triangles as tg
    from egophi.sim.geometry.mesh_check import weld_map
    from egophi.sim.physics.reference import _signs

    outside = np.zeros(len(points), bool)
    if not len(pi):
        return outside
    # the searched faces and every face around their (welded) corners: their pseudo-normals
    # and open / non-manifold features are those of the whole mesh
    welded = weld_map(np.column_stack([hv, gv]))[faces]  # welded within each copy only
    near = np.zeros(len(hv), bool)
    near[welded[np.unique(ti)]] = True
    ring = np.flatnonzero(near[welded].any(1))
    used, wf = np.unique(welded[ring], return_inverse=True)
    wf = wf.reshape(-1, 3)
    hv = hv[used]
    ti = np.searchsorted(ring, ti)
    topo = tg.mesh_topology(wf, len(hv))
    fn, en, vn, degenerate = tg.pseudonormals_xp(np, hv, topo)
    pseudo = surface_query.PseudoNormals(face=fn, edge=en, vert=vn)
    edge_bad, vert_bad, _ = tg.ambiguous_features(wf, topo, ~degenerate)
    good = ~degenerate[ti]  # by point, then by face id (the reference's order)
    pi, ti = pi[good], ti[good]
    if not len(pi):
        return outside
    x = points[pi]
    t = hv[wf[ti]]
    q, bary = tg.closest_point_xp(np, x, t[:, 0], t[:, 1], t[:, 2])
    d = np.sqrt(np.einsum("kj,kj->k", x - q, x - q))
    seg = np.flatnonzero(np.r_[True, pi[1:] != pi[:-1]])
    best = np.full(len(points), np.inf)
    best[pi[seg]] = np.minimum.reduceat(d, seg)
    sign, _, amb = _signs(x, q, bary, ti, pseudo, wf, edge_bad, vert_bad)
    tie = tg.ties(best[pi] * best[pi], d * d)  # the reference's window
    pos = np.ones(len(points), bool)
    np.logical_and.at(pos, pi[tie], (sign[tie] > 0) & ~amb[tie])
    has = np.unique(pi)
    outside[has] = pos[has]
    return outside




# -- the compiled pass: per (hand copy, candidate object vertex) ------------------------------

MARKED, SHEET, REFERENCE = 0, 2, 3  # `_mask_pass` outcomes
MAX_CELLS = 48  # per axis of a copy's grid
SLACK = 1e-9  # relative (and 1e-12 m absolute) widening of the cell ranges (rounding)

_I64 = "int64[::1]"


@numba.njit("int64(float64, float64, int64)", cache=True, nogil=True)
def _cell(x, h, n):
    """Cell of offset x on an axis of n cells of size h, clipped to [0, n)."""
    i = np.floor(x / h)
    if i < 0:
        return 0
    if i >= n:
        return n - 1
    return int(i)


@numba.njit(f"Tuple((float64, int64[::1], int64[:, ::1], {_I64}, {_I64}))(float64[:, ::1], "
            "int64[:, ::1], int64, int64, float64[::1], float64[::1])", cache=True, nogil=True)
def _copy_grid(hv, hf, t0, t1, lo, hi):
    """A uniform grid of about one cell per triangle over a copy's box (lo, hi) holding its
    triangles hf[t0:t1] by their boxes: (cell size h, dims (3,), each triangle's cell range
    (T, 6) (first x, y, z, last x, y, z), CSR start of each cell (C + 1,), triangle ids)."""
    nt = t1 - t0
    span = max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2], 1e-12)
    vol = 1.0
    for j in range(3):
        vol *= max(hi[j] - lo[j], span * 1e-3)
    h = max((vol / nt) ** (1.0 / 3.0), span / MAX_CELLS)
    dims = np.empty(3, np.int64)
    for j in range(3):
        dims[j] = min(int((hi[j] - lo[j]) / h) + 1, MAX_CELLS)
    ny, nz = dims[1], dims[2]
    tb = np.empty((nt, 6), np.int64)
    start = np.zeros(dims[0] * ny * nz + 1, np.int64)
    for t in range(nt):
        f = hf[t0 + t]
        for j in range(3):
            a, b, c = hv[f[0], j], hv[f[1], j], hv[f[2], j]
            tb[t, j] = _cell(min(a, b, c) - lo[j], h, dims[j])
            tb[t, 3 + j] = _cell(max(a, b, c) - lo[j], h, dims[j])
        for x in range(tb[t, 0], tb[t, 3] + 1):
            for y in range(tb[t, 1], tb[t, 4] + 1):
                for z in range(tb[t, 2], tb[t, 5] + 1):
                    start[(x * ny + y) * nz + z + 1] += 1
    for c in range(1, len(start)):
        start[c] += start[c - 1]
    fill = start[:-1].copy()
    ids = np.empty(start[-1], np.int64)
    for t in range(nt):
        for x in range(tb[t, 0], tb[t, 3] + 1):
            for y in range(tb[t, 1], tb[t, 4] + 1):
                for z in range(tb[t, 2], tb[t, 5] + 1):
                    c = (x * ny + y) * nz + z
                    ids[fill[c]] = t
                    fill[c] += 1
    return h, dims, tb, start, ids


@numba.njit("boolean(float64, float64, float64, float64, float64[:, ::1], int64[:, ::1], int64, "
            "float64[::1], float64, int64[::1], int64[::1], int64[::1])", cache=True, nogil=True)
def _near(px, py, pz, tau, hv, hf, t0, lo, h, dims, start, ids):
    """Some triangle of the copy (grid `_copy_grid`) lies closer than tau to p."""
    r = tau * (1 + SLACK) + 1e-12
    ny, nz = dims[1], dims[2]
    r2 = tau * tau
    for x in range(_cell(px - r - lo[0], h, dims[0]), _cell(px + r - lo[0], h, dims[0]) + 1):
        for y in range(_cell(py - r - lo[1], h, ny), _cell(py + r - lo[1], h, ny) + 1):
            for z in range(_cell(pz - r - lo[2], h, nz), _cell(pz + r - lo[2], h, nz) + 1):
                c = (x * ny + y) * nz + z
                for e in range(start[c], start[c + 1]):
                    f = hf[t0 + ids[e]]
                    if dist2(px, py, pz, hv, f[0], f[1], f[2]) < r2:
                        return True
    return False


@numba.njit("int64(float64, float64, float64, float64[:, ::1], int64[:, ::1], int64, int64, "
            "int64, float64[::1], float64, int64[::1], int64[::1], int64[::1], int64[::1], int64, "
            "int64[::1], int64[::1], int64)", cache=True, nogil=True)
def _sheet_faces(px, py, pz, hv, hf, v0, v1, t0, lo, h, dims, start, ids, seen, row, pr, pf,
                 n):
    """Append to (pr, pf)[n:] the (row, face) pairs of every triangle of the copy within the
    distance to its nearest vertex hv[v0:v1] (widened by 2 `SLACK`); returns the new n (the
    arrays must have room for every triangle of the copy)."""
    best = np.inf
    for j in range(v0, v1):
        dx, dy, dz = hv[j, 0] - px, hv[j, 1] - py, hv[j, 2] - pz
        best = min(best, dx * dx + dy * dy + dz * dz)
    r = np.sqrt(best) * (1 + 2 * SLACK) + 2e-12
    ny, nz = dims[1], dims[2]
    for x in range(_cell(px - r - lo[0], h, dims[0]), _cell(px + r - lo[0], h, dims[0]) + 1):
        for y in range(_cell(py - r - lo[1], h, ny), _cell(py + r - lo[1], h, ny) + 1):
            for z in range(_cell(pz - r - lo[2], h, nz), _cell(pz + r - lo[2], h, nz) + 1):
                c = (x * ny + y) * nz + z
                for e in range(start[c], start[c + 1]):
                    t = ids[e]
                    if seen[t] == row:
                        continue
                    seen[t] = row
                    f = hf[t0 + t]
                    if dist2(px, py, pz, hv, f[0], f[1], f[2]) <= r * r:
                        pr[n], pf[n] = row, t0 + t
                        n += 1
    return n


@numba.njit(f"Tuple(({_I64}, {_I64}, {_I64}, {_I64}, {_I64}))(float64[:, :, ::1], "
            f"boolean[:, ::1], {_I64}, float64[:, ::1], int64[:, ::1], {_I64}, {_I64}, "
            "boolean[::1], float64)", cache=True, nogil=True)
def _mask_pass(ov, contact, cf, hv, hf, vptr, tptr, closed, tau):
    """Every object vertex of frame cf[k] in hand copy k's box grown by tau and not yet marked,
    for every copy k (vertices hv[vptr[k]:vptr[k+1]], triangles hf[tptr[k]:tptr[k+1]]):

      MARKED (set in `contact`): a triangle of the copy lies closer than tau (`_near`);
      SHEET: the copy is closed, none within tau (the caller's closest-sheet test);
      REFERENCE: an open copy, none within tau.

    Conservative cells (the grid of `_copy_grid`): a triangle within tau of p has a point q
    with |q - p| < tau in its box, and the cell of a coordinate (floor((x - lo) / h), clipped) is
    monotone in x, so their cells are searched (ranges widened by `SLACK` for the rounding of
    p +- tau).

    Returns:
      (copy, vertex, outcome) of every candidate not MARKED (rows, by copy then vertex), and
      (row, face) pairs of the SHEET rows: every face of the copy within the distance to its
      nearest vertex (widened by 2 `SLACK`), a superset of the faces `_outside_by_sheet` needs.
    """
    K, V = len(cf), ov.shape[1]
    rk, rv, ro = np.empty(K * V, np.int64), np.empty(K * V, np.int64), np.empty(K * V, np.int64)
    pr, pf = np.empty(1024, np.int64), np.empty(1024, np.int64)
    m = npair = 0
    for k in range(K):
        v0, v1, t0, t1 = vptr[k], vptr[k + 1], tptr[k], tptr[k + 1]
        if v1 == v0 or t1 == t0:
            continue
        lo, hi = np.empty(3), np.empty(3)
        for j in range(3):
            lo[j], hi[j] = hv[v0:v1, j].min(), hv[v0:v1, j].max()
        f = cf[k]
        cand = np.empty(V, np.int64)
        nc = 0
        for i in range(V):
            if not contact[f, i] and (lo[0] - tau <= ov[f, i, 0] <= hi[0] + tau
                                      and lo[1] - tau <= ov[f, i, 1] <= hi[1] + tau
                                      and lo[2] - tau <= ov[f, i, 2] <= hi[2] + tau):
                cand[nc] = i
                nc += 1
        if nc == 0:
            continue
        h, dims, tb, start, ids = _copy_grid(hv, hf, t0, t1, lo, hi)
        seen = np.full(t1 - t0, -1, np.int64)
        for ci in range(nc):
            i = cand[ci]
            px, py, pz = ov[f, i, 0], ov[f, i, 1], ov[f, i, 2]
            if _near(px, py, pz, tau, hv, hf, t0, lo, h, dims, start, ids):
                contact[f, i] = True
                continue
            rk[m], rv[m], ro[m] = k, i, REFERENCE
            if closed[k]:
                ro[m] = SHEET
            if ro[m] == SHEET:
                while len(pr) - npair < t1 - t0:
                    pr = np.concatenate((pr, np.empty(len(pr), np.int64)))
                    pf = np.concatenate((pf, np.empty(len(pf), np.int64)))
                npair = _sheet_faces(px, py, pz, hv, hf, v0, v1, t0, lo, h, dims, start, ids,
                                     seen, m, pr, pf, npair)
            m += 1
    return rk[:m], rv[:m], ro[:m], pr[:npair], pf[:npair]


def object_contact(ov: np.ndarray, contact: np.ndarray, hands: list, tau: float) -> None:
    """Mark in `contact` (B, V_O) the object vertices `ov` (B, V_O, 3) of a chunk of B frames
    with signed distance below `tau` to some hand; vertices already marked are skipped.

    Args:
      ov: posed object vertices; contact: the mask so far (e.g. the vertices receiving force).
      hands: one (frames (k,), verts (k, N, 3), faces (T, 3), closed) per hand mesh (side):
        the frame (row of `ov`) of each of its k posed copies; `closed`:
        `hand_closed(faces, N)` (enables the closest-sheet test in the pass).
    """
    cf, hv, hf, closed, vn, tn = ([] for _ in range(6))
    v0 = 0
    for frames, verts, faces, is_closed in hands:
        k, n = verts.shape[:2]
        if not k or not n:
            continue
        cf.append(np.asarray(frames, np.int64))
        hv.append(np.asarray(verts, np.float64).reshape(-1, 3))
        hf.append((np.asarray(faces, np.int64)[None] + v0 + n * np.arange(k)[:, None, None])
                  .reshape(-1, 3))
        closed.append(np.full(k, bool(is_closed)))
        vn.append(np.full(k, n))
        tn.append(np.full(k, len(faces)))
        v0 += k * n
    if not cf:
        return
    cf, hv, hf, closed, vn, tn = map(np.concatenate, (cf, hv, hf, closed, vn, tn))
    vptr = np.concatenate([[0], np.cumsum(vn)]).astype(np.int64)
    tptr = np.concatenate([[0], np.cumsum(tn)]).astype(np.int64)
    ov = np.ascontiguousarray(ov, np.float64)
    c = np.ascontiguousarray(contact)  # the compiled pass takes C-ordered arrays only
    cf, hv, hf, vptr, tptr, closed = map(np.ascontiguousarray, (cf, hv, hf, vptr, tptr, closed))
    gp, vi, how, pi, ti = _mask_pass(ov, c, cf, hv, hf, vptr, tptr, closed, float(tau))
    if c is not contact:
        contact[...] = c
    x = ov[cf[gp], vi]
    mark = np.zeros(len(gp), bool)
    rest = np.flatnonzero(how == SHEET)
    if len(rest):  # farther than tau: outside where the closest sheet says so with certainty
        gv = np.repeat(np.arange(len(cf)), vn)
        order = np.lexsort((ti, pi))  # by point, then face id (the reference's order)
        pi, ti = np.searchsorted(rest, pi[order]), ti[order]
        rest = rest[~_outside_by_sheet(x[rest], gp[rest], hv, gv, hf, pi, ti)]
    ref = np.flatnonzero(how == REFERENCE)
    for k in np.unique(gp[np.concatenate([rest, ref])]):  # hand by hand
        vk = hv[vptr[k]:vptr[k + 1]]
        fk = hf[tptr[k]:tptr[k + 1]] - vptr[k]
        sel = rest[gp[rest] == k]  # closed, beyond tau, not certainly outside
        if len(sel):
            mark[sel] = inside_test(x[sel], vk, fk)
        sel = ref[gp[ref] == k]
        if len(sel):
            mark[sel] = _contact.reference_query(x[sel], vk, fk, union=False).dist < tau
    contact[cf[gp[mark]], vi[mark]] = True
