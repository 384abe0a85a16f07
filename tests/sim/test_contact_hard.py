"""Contact kernels on hard inputs: points on features, degenerate and coincident triangles, thin
parts, open meshes, empty contact, dtypes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from egophi.sim.physics import contact as C
from egophi.sim.physics import surface_query

HX, HY, HZ = 0.05, 0.04, 0.03


def box(half=(HX, HY, HZ), center=(0.0, 0.0, 0.0), subdiv=1):
    m = trimesh.creation.box(extents=2 * np.asarray(half))
    for _ in range(subdiv):
        m = m.subdivide()
    return np.asarray(m.vertices) + center, np.asarray(m.faces)


def check_finite(q: surface_query.SurfaceQuery):
    for name in ("closest", "normal", "bary"):
        assert np.isfinite(getattr(q, name)).all(), name
    assert not np.isnan(q.dist).any()


def test_points_exactly_on_face_edge_corner():
    v, f = box(subdiv=0)  # 12 triangles: face diagonals are edges too
    pts = np.array([
        [0.01, 0.013, HZ],  # on the +z face, inside a triangle
        [0.0, 0.0, HZ],  # on the +z face diagonal (an edge between coplanar triangles)
        [HX, 0.01, HZ],  # on the box edge between +x and +z
        [HX, HY, HZ],  # on a corner
        [-HX, -HY, -HZ],  # another corner
    ])
    q = C.reference_query(pts, v, f, max_dist=0.02)
    check_finite(q)
    np.testing.assert_allclose(q.dist, 0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(q.normal, axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(q.normal[0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(q.normal[1], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(q.normal[2], [np.sqrt(0.5), 0, np.sqrt(0.5)], atol=1e-12)
    # Corner pseudo-normal: equal angles pi/2 on three orthogonal faces -> (1, 1, 1)/sqrt(3).
    np.testing.assert_allclose(q.normal[3], np.ones(3) / np.sqrt(3), atol=1e-12)
    np.testing.assert_allclose(q.normal[4], -np.ones(3) / np.sqrt(3), atol=1e-12)
    params = C.ContactParams()
    force, contact, dist = C.penalty_forces(q.dist, q.normal, np.ones(5, bool), params)
    assert contact.all()
    np.testing.assert_allclose(np.linalg.norm(force, axis=1),
                               params.spring_constant * params.delta, rtol=1e-12)
    np.testing.assert_array_equal(dist, 0)
    # Same through the candidate kernels.
    pseudo = surface_query.mesh_pseudonormals(v, f)
    cand = np.tile(np.arange(len(f)), (5, 1))
    qc = surface_query.query_candidates(pts, v, f, cand, pseudo)
    np.testing.assert_allclose(qc.normal, q.normal, atol=1e-12)
    np.testing.assert_allclose(qc.dist, 0, atol=1e-15)


def test_degenerate_triangles_are_ignored():
    v, f = box(subdiv=1)
    rng = np.random.default_rng(2)
    pts = rng.uniform(-1.5, 1.5, (300, 3)) * [HX, HY, HZ]
    clean = C.reference_query(pts, v, f, max_dist=0.02)
    # Duplicated-vertex triangle and a zero-area sliver over an existing edge (new midpoint).
    a, b = f[0, 0], f[0, 1]
    mid = len(v)
    v2 = np.vstack([v, (v[a] + v[b]) / 2])
    f2 = np.vstack([f, [[a, a, b], [a, mid, b], [b, b, b]]])
    dirty = C.reference_query(pts, v2, f2, max_dist=0.02)
    check_finite(dirty)
    np.testing.assert_allclose(dirty.dist, clean.dist, atol=1e-12)
    fin = np.isfinite(clean.dist)
    np.testing.assert_allclose(dirty.normal[fin], clean.normal[fin], atol=1e-9)
    assert np.all(dirty.face[fin] < len(f))  # never the degenerate ones
    pn = surface_query.mesh_pseudonormals(v2, f2)
    assert np.all(pn.face[len(f):] == 0) and np.isfinite(pn.vert).all()
    # Candidates that are only degenerate triangles count as no candidate.
    qc = surface_query.query_candidates(pts[:4], v2, f2, np.full((4, 2), len(f)), pn)
    assert np.all(np.isinf(qc.dist)) and np.all(qc.face == -1)


@pytest.mark.parametrize("case", ["collinear", "repeated", "point"])
def test_closest_point_degenerate_triangle(case):
    import jax

    a = np.array([0.0, 0.0, 0.0])
    b = np.array([1.0, 0.0, 0.0])
    c = {"collinear": np.array([3.0, 0.0, 0.0]), "repeated": b.copy(), "point": a.copy()}[case]
    if case == "point":
        b = a.copy()
    p = np.array([[2.0, 1.0, 0.0], [-1.0, 0.5, 0.2], [5.0, 0.0, -1.0], [0.5, 0.0, 0.0]])
    q, bary = surface_query.closest_point_on_triangle(p, a, b, c)
    seg_end = {"collinear": 3.0, "repeated": 1.0, "point": 0.0}[case]
    expect = np.stack([np.clip(p[:, 0], 0, seg_end), 0 * p[:, 0], 0 * p[:, 0]], axis=1)
    np.testing.assert_allclose(q, expect, atol=1e-12)
    np.testing.assert_allclose(bary.sum(-1), 1, atol=1e-12)
    np.testing.assert_allclose(bary @ np.stack([a, b, c]), q, atol=1e-12)
    g = jax.grad(lambda x: jax.numpy.sum(surface_query.closest_point_on_triangle_jax(x, a, b, c)[0] ** 2))(
        jax.numpy.asarray(p, jax.numpy.float32))
    assert np.isfinite(np.asarray(g)).all()


def test_coincident_surfaces():
    # Duplicated triangles: identical result.
    v, f = box(subdiv=1)
    pts = np.array([[0.0, 0.0, HZ + 0.004], [0.0, 0.0, HZ - 0.003], [0.01, 0.0, 0.0]])
    q1 = C.reference_query(pts, v, f, max_dist=0.02)
    q2 = C.reference_query(pts, v, np.vstack([f, f[:20]]), max_dist=0.02)
    np.testing.assert_allclose(q2.dist, q1.dist, atol=1e-15)
    # Two boxes touching along the plane x = 0: coincident faces of opposite orientation there.
    va, fa = box((0.02, 0.02, 0.02), (-0.02, 0, 0))
    vb, fb = box((0.02, 0.02, 0.02), (0.02, 0, 0))
    v = np.vstack([va, vb])
    f = np.vstack([fa, fb + len(va)])
    pts = np.array([[0.001, 0.0, 0.0], [-0.0005, 0.01, 0.005], [0.0, 0.0, 0.025],
                    [0.003, 0.0, 0.019], [0.0, 0.0, 0.0]])
    q = C.reference_query(pts, v, f, max_dist=0.02)
    check_finite(q)
    # Inside the union, next to the interface: negative, at the distance to the interface faces.
    np.testing.assert_allclose(q.dist[:2], [-0.001, -0.0005], atol=1e-12)
    np.testing.assert_allclose(q.dist[2:4], [0.005, -0.001], atol=1e-12)
    assert q.dist[4] == 0.0


@pytest.mark.parametrize("union", [True, False])
@pytest.mark.parametrize("shift", [-1e-9, 0.0, 1e-9])
def test_nearly_equal_sheets_of_opposite_sign_do_not_flip_with_rounding(shift, union):
    """A point between an outward box (5 cm away) and an inside-out box (5 cm + shift away):
    it is outside both (winding number 0). The nearest sheet's pseudo-normal says "inside" when
    the inverted box is nearer by a few parts in 1e8, which float32 cannot even resolve; the
    sign must not depend on that: equally close sheets (the float32 engines' tie window) that
    disagree leave the decision to the inside test, in the reference as on the device."""
    va, fa = box((0.05, 0.05, 0.05), (0.1, 0.0, 0.0))
    vb, fb = box((0.05, 0.05, 0.05), (-0.1 - shift, 0.0, 0.0))
    v = np.vstack([va, vb])
    f = np.vstack([fa, fb[:, ::-1] + len(va)])  # the second box inside out
    q = C.reference_query(np.zeros((1, 3)), v, f, union=union)
    np.testing.assert_allclose(q.dist, [0.05 + min(shift, 0.0)], rtol=0, atol=1e-15)


def test_thin_part_between_parallel_faces():
    v, f = box((0.03, 0.03, 0.001), subdiv=2)  # a 2 mm plate
    pts = np.array([[0.0, 0.0, 0.0005], [0.01, -0.005, -0.0008], [0.0, 0.0, 0.0],
                    [0.0, 0.0, 0.0015], [0.0, 0.0, -0.003]])
    q = C.reference_query(pts, v, f, max_dist=0.02)
    np.testing.assert_allclose(q.dist, [-0.0005, -0.0002, -0.001, 0.0005, 0.002], atol=1e-12)
    np.testing.assert_allclose(q.normal[[0, 1, 3, 4]], [[0, 0, 1], [0, 0, -1], [0, 0, 1],
                                                        [0, 0, -1]], atol=1e-9)
    assert abs(q.normal[2, 2]) == pytest.approx(1.0)  # medial point: either face
    force, contact, _ = C.penalty_forces(q.dist, q.normal, np.ones(5, bool), C.ContactParams())
    np.testing.assert_array_equal(contact, [True, True, True, True, True])
    assert force[0, 2] > 0 and force[1, 2] < 0


def test_open_mesh_sign_from_winding_number():
    v, f = box(subdiv=2)
    keep = ~np.all(v[f][:, :, 2] > HZ - 1e-9, axis=1)  # remove the +z face: an open box
    f_open = f[keep]
    pts = np.array([[0.0, 0.0, -HZ + 0.005], [0.0, 0.0, -HZ - 0.005], [HX + 0.002, 0.0, 0.0],
                    [HX - 0.002, 0.0, 0.0]])
    q = C.reference_query(pts, v, f_open, max_dist=0.02)
    np.testing.assert_allclose(q.dist, [-0.005, 0.005, 0.002, -0.002], atol=1e-12)


def test_empty_contact_all_far():
    v, f = box()
    pts = np.random.default_rng(4).uniform(0.2, 0.3, (50, 3))
    q = C.reference_query(pts, v, f, max_dist=0.02)
    assert np.all(np.isinf(q.dist)) and np.all(q.face == -1) and not q.normal.any()
    force, contact, dist = C.penalty_forces(q.dist, q.normal, np.ones(50, bool), C.ContactParams())
    assert not force.any() and not contact.any() and np.all(np.isinf(dist))
    obj = C.spread_reaction(force[None], q.face[None], q.bary[None], f, len(v))
    assert not obj.any()
    assert not C.object_contact_reference(v, obj[0], [(pts, f[:10] % 50)], 0.0025).any()
    # Empty point sets and invalid vertices.
    assert C.reference_query(np.zeros((0, 3)), v, f).dist.shape == (0,)
    force, contact, dist = C.penalty_forces(np.array([-0.01]), np.array([[0, 0, 1.0]]),
                                            np.array([False]), C.ContactParams())
    assert not force.any() and not contact.any() and np.isinf(dist).all()


def test_float32_inputs_match_float64():
    v, f = box()
    pts = np.random.default_rng(6).uniform(-1.3, 1.3, (200, 3)) * [HX, HY, HZ]
    q64 = C.reference_query(pts, v, f, max_dist=0.02)
    q32 = C.reference_query(pts.astype(np.float32), v.astype(np.float32), f.astype(np.int32),
                            max_dist=0.02)
    assert q32.dist.dtype == np.float64
    fin = np.isfinite(q64.dist)
    np.testing.assert_array_equal(np.isfinite(q32.dist), fin)
    np.testing.assert_allclose(q32.dist[fin], q64.dist[fin], atol=1e-8)  # float32 input rounding


def test_object_contact_reference_inside_and_near_hand():
    v_obj = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0125], [0.0, 0.0, 0.014], [0.0, 0.0, 0.02],
                      [0.1, 0.0, 0.0]])
    hand = trimesh.creation.icosphere(subdivisions=3, radius=0.012)
    force = np.zeros((5, 3))
    force[4] = [0, 0, 1e-3]
    got = C.object_contact_reference(v_obj, force, [(hand.vertices, hand.faces)], 0.0025)
    np.testing.assert_array_equal(got, [True, True, True, False, True])
    # An open hand (a hole in the sphere) still contains its centre.
    keep = hand.triangles_center[:, 2] > -0.011
    got = C.object_contact_reference(v_obj[:1], force[:1], [(hand.vertices, hand.faces[keep])],
                                     0.0025)
    assert got[0]


def test_bad_inputs_raise_value_error():
    v, f = box()
    with pytest.raises(ValueError, match="points"):
        C.reference_query(np.zeros((3, 2)), v, f)
    with pytest.raises(ValueError, match="faces"):
        C.reference_query(np.zeros((3, 3)), v, f + len(v))
    with pytest.raises(ValueError, match="finite"):
        C.reference_query(np.full((1, 3), np.nan), v, f)
    with pytest.raises(ValueError, match="max_dist"):
        C.reference_query(np.zeros((1, 3)), v, f, max_dist=-1)


def test_inside_test_rays_through_edges_and_vertices():
    from egophi.sim.geometry import winding as wd

    v, f = box(subdiv=0)  # face diagonals pass through the face centres
    pts = np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [-0.2, 0.0, 0.0], [0.0, HY, 0.0],
                    [-HX - 0.01, -HY, -HZ], [0.01, -HY + 0.002, HZ - 0.001]])
    count, unsure = wd.ray_crossings(pts, v[f[:, 0]], v[f[:, 1]], v[f[:, 2]], 0)
    assert unsure[0] and unsure[2] and not unsure[5]
    np.testing.assert_array_equal(wd.inside_mesh(pts, v, f, balanced=True),
                                  [True, False, False, False, False, True])
    # Random points, closed and open meshes, against the exact winding number.
    rng = np.random.default_rng(8)
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    vs = np.asarray(m.vertices) * (1 + 0.2 * rng.standard_normal((len(m.vertices), 1)))
    fs = np.asarray(m.faces)
    p = rng.uniform(-0.08, 0.08, (500, 3))
    a, b, c = vs[fs[:, 0]], vs[fs[:, 1]], vs[fs[:, 2]]
    exact = wd._winding_exact(p, a, b, c, 1 << 20)
    assert np.all(np.abs(exact - np.round(exact)) < 1e-9)  # closed: integers
    np.testing.assert_array_equal(wd.inside_mesh(p, vs, fs, balanced=True), exact > 0.5)
    fast = wd.winding_numbers(p, vs, fs, leaf=16)
    np.testing.assert_allclose(fast, exact, atol=0.05)
    np.testing.assert_array_equal(fast > 0.5, exact > 0.5)


def test_overlapping_components_count_as_union():
    # Two closed boxes interpenetrating by 1 cm (like template parts overlapping at a hinge).
    va, fa = box((0.02, 0.02, 0.02), (-0.015, 0, 0))
    vb, fb = box((0.02, 0.02, 0.02), (0.015, 0, 0))
    v = np.vstack([va, vb])
    f = np.vstack([fa, fb + len(va)])
    # Inside A only, 1 mm from B's -x face (which lies inside A): inside the union.
    pts = np.array([[-0.006, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.021], [0.04, 0.0, 0.0]])
    q = C.reference_query(pts, v, f, max_dist=0.02)
    np.testing.assert_allclose(q.dist, [-0.001, -0.005, 0.001, 0.005], atol=1e-12)
    np.testing.assert_allclose(q.normal[2:], [[0, 0, 1], [1, 0, 0]], atol=1e-12)


@pytest.mark.slow
def test_builtin_objects_match_brute_force():
    objects = pytest.importorskip("egophi.sim.objects.load")
    from test_contact import brute_force

    rng = np.random.default_rng(0)
    for name in objects.list_builtin_objects():
        obj = objects.load_object(name)
        v = obj.pose(np.array([0.3]), np.zeros((1, 3)), np.zeros((1, 3)))[0]
        mesh = trimesh.Trimesh(v, obj.faces, process=False)
        pts, fid = trimesh.sample.sample_surface(mesh, 600, seed=1)
        pts = pts + rng.uniform(-0.01, 0.03, (600, 1)) * mesh.face_normals[fid]
        ref = brute_force(pts, v, obj.faces)
        q = C.reference_query(pts, v, obj.faces, max_dist=0.02)
        keep = ref <= 0.02
        np.testing.assert_allclose(q.dist[keep], ref[keep], atol=1e-12, err_msg=name)
        assert np.all(np.isinf(q.dist[~keep])), name


def _mask_by_every_engine(ov, hv, hf, tau):
    """Object contact mask of points `ov` (V_O, 3) against one closed hand (hv, hf): the float64
    reference's, the cpu backend's (`cpu_mask.object_contact`) and the device's (float32)."""
    from types import SimpleNamespace

    import jax
    import jax.numpy as jnp

    from egophi.sim.label.backends import cpu_mask
    from egophi.sim.label.exact import _hand_arrays
    from egophi.sim.label.object_mask import _one_hand

    ref = C.object_contact_reference(ov, np.zeros(len(ov), bool), [(hv, hf)], tau)
    cpu = np.zeros((1, len(ov)), bool)
    cpu_mask.object_contact(ov[None], cpu, [(np.zeros(1, np.int64), hv[None], hf,
                                             cpu_mask.hand_closed(hf, len(hv)))], tau)
    edge_bad, vert_bad = _hand_arrays(hf, len(hv))
    ex = SimpleNamespace(hand_edge_bad=(jnp.asarray(edge_bad),),
                         hand_vert_bad=(jnp.asarray(vert_bad),))
    run = jax.jit(lambda h, o: _one_hand(ex, 0, h, jnp.ones((1,), bool), hf, o,
                                         jnp.full((1,), tau, jnp.float32), len(ov)))
    hit, _, overflow = jax.device_get(run(jnp.asarray(hv[None], jnp.float32),
                                          jnp.asarray(ov[None], jnp.float32)))
    assert not overflow.any()
    return ref, cpu[0], np.asarray(hit).reshape(-1)


def test_object_mask_behind_an_inside_out_fold_is_outside():
    """A closed "hand": an outward box and an inside-out one (a fold that went through the
    surface, as the ARCTIC fixture's MANO hands have). Behind the inverted box's sheets (its
    face, its corner) the closest sheet says inside while the winding number is 0: outside,
    not in contact, in every engine, inside the hand's box as beyond it (where every engine's
    candidate box skips the point: the rule must agree with that). Inside the inverted box
    (winding -1) is outside too; inside the outward box, and within tau, in contact."""
    from egophi.sim.geometry import winding as wd

    tau = 0.0025
    va, fa = box((0.02, 0.02, 0.02), (0.05, 0.0, 0.0))
    vb, fb = box((0.01, 0.01, 0.01), (-0.05, 0.0, 0.0))
    hv = np.vstack([va, vb])
    hf = np.vstack([fa, fb[:, ::-1] + len(va)]).astype(np.int64)
    ov = np.array([[-0.034, 0.0, 0.0],  # 6 mm from the inverted box's +x face
                   [-0.036, 0.014, 0.014],  # 4 mm along the diagonal of its corner
                   [-0.05, 0.0, 0.0],  # inside it (winding -1)
                   [-0.066, 0.0, 0.0],  # 6 mm beyond its -x face: outside the hand's box
                   [0.05, 0.0, 0.0],  # 2 cm deep in the outward box
                   [0.028, 0.0, 0.0]])  # 2 mm from the outward box
    w = wd._winding_exact(ov, *(hv[hf[:, k]] for k in range(3)), 1 << 18)
    np.testing.assert_allclose(w, [0, 0, -1, 0, 1, 0], atol=1e-9)
    q = C.reference_query(ov, hv, hf, union=False)
    np.testing.assert_allclose(q.dist, [0.006, 0.004 * np.sqrt(3), 0.01, 0.006, -0.02, 0.002],
                               atol=1e-12)
    want = [False, False, False, False, True, True]
    for name, got in zip(("reference", "cpu", "device"), _mask_by_every_engine(ov, hv, hf, tau)):
        np.testing.assert_array_equal(got, want, err_msg=name)
