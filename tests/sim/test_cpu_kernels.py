"""The compiled (numba) kernels of the `cpu` backend against the numpy code they replace.

* `geometry.triangles_nb`: the barycentrics of `triangles.closest_point_xp` and the squared
  distances to its closest points (summed x, y, z in order), bit for bit, in every Voronoi region and on degenerate
  triangles (collinear, repeated corners, a point triangle, slivers).
* `geometry.triangles_nb.says_inside`: the pseudo-normal sign of the numpy expression;
  `apply_rigid`: its summation order.
* `geometry.tri_grid_prune.query_pruned`: the nearest triangle of `geometry.tri_grid.query`
  (the same face, the distance to float64 rounding) on points around and inside a part, near and far.
* `label.backends.cpu_mask.object_contact` (its cell bounds must be conservative): the mask of
  `physics.contact.object_contact_reference`, frame by frame, on adversarial points: on hand
  vertices, edges and faces, at tau +- 1e-9 along face normals, deep inside, rays through
  hand vertices (grazes), a hand with zero-area triangles, an open hand (faces removed), a
  1 mm thin closed slab as the "hand", a hand deep in the object; every outcome occurs.
"""

from __future__ import annotations

import numpy as np
import pytest

from egophi.sim.bench.frames import make_frames
from egophi.sim.geometry import triangles as tg
from egophi.sim.objects.load import load_object
from egophi.sim.physics.contact import ContactParams, object_contact_reference

TAU = ContactParams().tau


def _triangles(rng):
    """(p, a, b, c) (N, 3) each: random triangles and points, and adversarial ones."""
    n = 4000
    a, b, c = rng.normal(size=(3, n, 3))
    p = rng.normal(size=(n, 3)) * 2
    k = np.arange(n)
    c[k % 7 == 1] = (a + 0.5 * (b - a))[k % 7 == 1]  # collinear
    b[k % 7 == 2] = a[k % 7 == 2]  # a repeated corner
    b[k % 7 == 3] = c[k % 7 == 3] = a[k % 7 == 3]  # a point
    c[k % 7 == 4] = (a + 1e-9 * rng.normal(size=(n, 3)) + 0.3 * (b - a))[k % 7 == 4]  # sliver
    w = rng.dirichlet(np.ones(3), n)
    on = k % 7 == 5  # on the triangle, and on its edges and corners
    p[on] = (w[:, :1] * a + w[:, 1:2] * b + w[:, 2:] * c)[on]
    p[k % 21 == 6] = a[k % 21 == 6]
    p[k % 21 == 13] = (0.5 * (b + c))[k % 21 == 13]
    return p, a, b, c


def test_triangles_nb_bit_for_bit():
    from egophi.sim.geometry.triangles_nb import closest_bary, dist2

    p, a, b, c = _triangles(np.random.default_rng(0))
    q, bary = tg.closest_point_xp(np, p, a, b, c)
    d = p - q
    want = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]
    verts = np.ascontiguousarray(np.concatenate([a, b, c]))
    n = len(p)
    got_b = np.array([closest_bary(*p[i], *a[i], *b[i], *c[i]) for i in range(n)])
    got_d = np.array([dist2(*p[i], verts, i, n + i, 2 * n + i) for i in range(n)])
    assert np.array_equal(got_b, bary)
    assert np.array_equal(got_d, want)
    regions = {tuple(r) for r in (bary == 0)}
    assert len(regions) == 7  # the face, three edges and three corners all occur


def test_says_inside_equals_the_numpy_sign():
    """`triangles_nb.says_inside` against the numpy expression it replaces, on points on,
    near and around box_lid's triangles (face, edge and corner features of both signs)."""
    from egophi.sim.geometry.triangles_nb import says_inside
    from egophi.sim.physics import surface_query as sq

    obj = load_object("box_lid")
    verts, faces = np.array(obj.verts, np.float64), np.array(obj.faces, np.int64)
    pn = sq.mesh_pseudonormals(verts, faces)
    rng = np.random.default_rng(6)
    n = 20000
    face = rng.integers(0, len(faces), n)
    tri = verts[faces[face]]
    w = rng.dirichlet(np.ones(3), n) * rng.choice([0.0, 1.0], (n, 3), p=[0.3, 0.7])
    w[w.sum(1) == 0] = 1.0
    w /= w.sum(1, keepdims=True)
    p = np.einsum("ki,kij->kj", w, tri) + rng.normal(0, 3e-3, (n, 3)) * rng.choice(
        [0.0, 1e-7, 1.0], (n, 1))
    q, bary = tg.closest_point_xp(np, p, tri[:, 0], tri[:, 1], tri[:, 2])
    u = p - q
    want = (np.linalg.norm(u, axis=-1) > sq.ON_SURFACE_EPS) & (
        np.sum(u * sq._feature_pseudonormal(np, bary, face, pn, faces), -1) < 0)
    got = says_inside(p, face, verts, faces, np.ascontiguousarray(pn.face),
                      np.ascontiguousarray(pn.edge), np.ascontiguousarray(pn.vert),
                      sq.ON_SURFACE_EPS)
    assert np.array_equal(got, want)
    assert 0.1 < want.mean() < 0.9 and (bary == 0).any(1).mean() > 0.2


def test_apply_rigid():
    """`triangles_nb.apply_rigid`: its stated summation order exactly, numpy's einsum to
    rounding (and bit for bit where einsum sums in that order, as on this project's machines)."""
    from egophi.sim.geometry.triangles_nb import apply_rigid

    rng = np.random.default_rng(7)
    T = rng.normal(size=(5, 4, 4))
    frame = rng.integers(0, 5, 3000)
    p = rng.normal(size=(3000, 3))
    R, t = T[frame, :3, :3], T[frame, :3, 3]
    a = R * p[:, None, :]
    want = (a[..., 0] + a[..., 2]) + a[..., 1]
    assert np.array_equal(apply_rigid(T, frame, p, False), want)
    assert np.array_equal(apply_rigid(T, frame, p, True), want + t)
    np.testing.assert_allclose(apply_rigid(T, frame, p, True),
                               np.einsum("mij,mj->mi", R, p) + t, rtol=0, atol=1e-14)


def test_query_pruned_equals_full_query():
    from egophi.sim.geometry import tri_grid, tri_grid_build
    from egophi.sim.geometry.tri_grid_prune import prune_grid, query_pruned

    obj = load_object("box_lid")
    verts, faces = np.asarray(obj.verts, np.float64), np.asarray(obj.faces, np.int64)
    rng = np.random.default_rng(1)
    for g in tri_grid_build.build_object_grids(obj, 0.02, "pseudonormal")[0]:
        own = verts[np.unique(faces[np.asarray(obj.face_parts) == g.part])]
        lo, hi = own.min(0), own.max(0)
        pts = np.concatenate([rng.uniform(lo - 0.03, hi + 0.03, (3000, 3)),
                              own[rng.integers(0, len(own), 500)],  # on vertices
                              own[rng.integers(0, len(own), 500)] + rng.normal(0, 1e-3, (500, 3))])
        want = tri_grid.query(g, verts, faces, pts)
        got = query_pruned(prune_grid(g, verts, faces), pts)
        ok = ~want.uncertain & ~got.uncertain
        assert ok.mean() > 0.8
        np.testing.assert_allclose(got.dist[ok], want.dist[ok], rtol=1e-14, atol=0)
        assert np.array_equal(got.face[ok], want.face[ok])


def _hand(hand_verts=778):
    obj = load_object("box_lid")
    seq = make_frames(obj, 4, seed=11, hand_verts=hand_verts).sequence
    return np.asarray(seq.left_verts, np.float64), np.asarray(seq.left_faces, np.int64)


def _adversarial_points(hv, hf, rng):
    """(B, M, 3) points of B = len(hv) frames against hand copies hv (B, N, 3) (faces hf)."""
    out = []
    for v in hv:
        tri = v[hf]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        ok = np.linalg.norm(n, axis=1) > 0
        n[ok] /= np.linalg.norm(n[ok], axis=1, keepdims=True)
        cen = tri.mean(1)
        t = rng.integers(0, len(hf), 300)
        s = rng.choice([TAU - 1e-9, TAU + 1e-9, -TAU - 1e-9, 0.0, -0.004, -0.008, 0.01], 300)
        lo, hi = v.min(0), v.max(0)
        ray = v[rng.integers(0, len(v), 200)].copy()
        ray[:, 0] -= rng.uniform(0, 0.05, 200)  # the ray p + t e_x passes through a vertex
        out.append(np.concatenate([
            cen[t] + s[:, None] * n[t],  # along face normals: at tau +- 1e-9, inside, deep
            v[rng.integers(0, len(v), 100)],  # on vertices
            (0.5 * (tri[:, 0] + tri[:, 1]))[rng.integers(0, len(hf), 100)],  # on edges
            ray,
            rng.uniform(lo - TAU, hi + TAU, (600, 3)),  # anywhere in the box
        ]))
    return np.stack(out)


def _check(hv, hf, ov, closed):
    from egophi.sim.label.backends.cpu_mask import _mask_pass, object_contact

    B = len(hv)
    got = np.zeros(ov.shape[:2], bool)
    object_contact(ov, got, [(np.arange(B), hv, hf, closed)], TAU)
    for f in range(B):
        want = object_contact_reference(ov[f], np.zeros(ov.shape[1], bool), [(hv[f], hf)], TAU)
        assert np.array_equal(got[f], want), f
    n = hv.shape[1]
    how = _mask_pass(np.ascontiguousarray(ov), np.zeros(ov.shape[:2], bool), np.arange(B),
                     np.ascontiguousarray(hv.reshape(-1, 3)),
                     (hf[None] + n * np.arange(B)[:, None, None]).reshape(-1, 3),
                     np.arange(B + 1) * n, np.arange(B + 1) * len(hf), np.full(B, closed),
                     TAU)[2]
    return got, np.bincount(how, minlength=4)


def test_mask_adversarial_points_closed_hand():
    from egophi.sim.label.backends.cpu_mask import SHEET, hand_closed

    hv, hf = _hand()
    assert hand_closed(hf, hv.shape[1])
    got, how = _check(hv, hf, _adversarial_points(hv, hf, np.random.default_rng(2)), True)
    assert got.mean() > 0.2 and how[SHEET] > 100


def _split_at_corner(hv, hf, every=40):
    """Every `every`-th face's first edge (i, j) split by a new vertex at i's position: the
    surface is unchanged and closed, two of the four new faces have zero area."""
    from egophi.sim.geometry import triangles as tg

    topo = tg.mesh_topology(hf, hv.shape[1])
    faces = [f for f in hf]
    verts = list(np.moveaxis(hv, 1, 0))
    done = set()
    for t in range(0, len(hf), every):
        i, j, k = hf[t]
        e = topo.edge_id[t, 0]
        other = [u for u in np.flatnonzero((topo.edge_id == e).any(1)) if u != t]
        if len(other) != 1 or t in done or other[0] in done:
            continue
        u = other[0]
        ring = list(hf[u])
        l = ring[(ring.index(j) + 2) % 3]  # face u is (j, i, l) up to rotation
        m = len(verts)
        verts.append(verts[i].copy())
        faces[t] = np.array([i, m, k])
        faces.append(np.array([m, j, k]))
        faces[u] = np.array([j, m, l])
        faces.append(np.array([m, i, l]))
        done |= {t, u}
    return np.ascontiguousarray(np.moveaxis(np.array(verts), 0, 1)), np.array(faces, np.int64)


def test_mask_zero_area_triangles_and_thin_slab():
    """Zero-area triangles on a closed hand (edges split at a corner), and a closed slab 1 mm
    thick as the hand (both of its faces within tau of points between and beside them).

    (Not covered, as before the compiled pass: a closed hand folded over itself, whose regions
    of winding number -1 let a ray count of 0 hide a closest sheet that says inside.)"""
    from egophi.sim.label.backends.cpu_mask import hand_closed
    from egophi.sim.objects.zoo import zoo_object

    hv, hf = _split_at_corner(*_hand())
    assert hand_closed(hf, hv.shape[1])
    area = np.linalg.norm(np.cross(hv[0][hf[:, 1]] - hv[0][hf[:, 0]],
                                   hv[0][hf[:, 2]] - hv[0][hf[:, 0]]), axis=1)
    assert (area == 0).sum() >= 20
    _check(hv, hf, _adversarial_points(hv, hf, np.random.default_rng(3)), True)
    slab = zoo_object("thin_plate")
    sv, sf = np.asarray(slab.verts, np.float64), np.asarray(slab.faces, np.int64)
    assert hand_closed(sf, len(sv))
    sv = np.stack([sv, sv + 0.0004, sv[:, [1, 0, 2]] * [1, 1, -1]])  # the last one turned
    got, _ = _check(sv, sf, _adversarial_points(sv, sf, np.random.default_rng(4)), True)
    assert got.any()


def test_mask_open_hand():
    """Faces removed (an open boundary, as MANO's wrist): no ray shortcut, the reference decides
    every vertex that no triangle within tau marks."""
    from egophi.sim.label.backends.cpu_mask import REFERENCE, hand_closed

    hv, hf = _hand()
    hf = hf[40:]
    assert not hand_closed(hf, hv.shape[1])
    got, how = _check(hv, hf, _adversarial_points(hv, hf, np.random.default_rng(5)), False)
    assert how[REFERENCE] > 100 and got.any()


@pytest.mark.parametrize("seed", [0, 1])
def test_mask_hand_deep_in_the_object(seed):
    """A whole hand pushed through box_lid: many object vertices deep inside it."""
    obj = load_object("box_lid")
    seq = make_frames(obj, 3, seed=seed, hand_verts=778).sequence
    ov = obj.pose(seq.object_arti, seq.object_rot, seq.object_trans)
    hv = np.asarray(seq.right_verts, np.float64)
    hv = hv + (ov.mean(1) - hv.mean(1))[:, None]
    _check(hv, np.asarray(seq.right_faces, np.int64), np.ascontiguousarray(ov), True)
