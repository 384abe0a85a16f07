"""Contact kernels: analytic distances and forces, conservation, numpy/JAX parity, gradients.

Tolerances are named at the top; references are analytic (box, cylinder) or brute force over
every triangle (float64).
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from egophi.sim.physics import contact as C
from egophi.sim.physics import surface_query

REL_FORCE = 1e-4  # analytic force law, relative
REL_SUM = 1e-6  # Newton's third law, relative to the total hand force
TOL_F64 = 1e-6  # numpy vs JAX in float64
TOL_F32 = 1e-4  # numpy vs JAX in float32, relative to the mesh scale
REL_GRAD = 1e-3  # autodiff vs central finite differences

HX, HY, HZ = 0.05, 0.04, 0.03


def box_mesh(subdiv: int = 2):
    """Closed axis-aligned box (half extents HX, HY, HZ), outward, subdivided `subdiv` times."""
    m = trimesh.creation.box(extents=[2 * HX, 2 * HY, 2 * HZ])
    for _ in range(subdiv):
        m = m.subdivide()
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def brute_force(points, verts, faces):
    """Exact unsigned distance over every triangle, sign by the exact winding number."""
    from egophi.sim.geometry import winding as wd

    tri = verts[faces]
    q, _ = surface_query.closest_point_on_triangle(points[:, None], tri[None, :, 0], tri[None, :, 1],
                                       tri[None, :, 2])
    d = np.linalg.norm(points[:, None] - q, axis=-1).min(axis=1)
    w = wd._winding_exact(points, tri[:, 0], tri[:, 1], tri[:, 2], 1 << 20)
    return np.where(w > 0.5, -d, d)


# ----------------------------------------------------------------------------- params


def test_params_default_spring_constant_and_validation():
    p = C.ContactParams()
    assert p.spring_constant == pytest.approx(5000.0)
    assert C.ContactParams(k=123.0).spring_constant == 123.0
    assert C.ContactParams(stiffness=20.0, delta=0.01).spring_constant == pytest.approx(40000.0)
    for bad in ({"delta": 0.0}, {"tau": -1e-3}, {"stiffness": float("nan")}, {"k": 0.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            C.ContactParams(**bad).validate()
    with pytest.raises(ValueError):
        C.penalty_forces(np.zeros(1), np.zeros((1, 3)), np.ones(1, bool), C.ContactParams(delta=-1))


def test_params_resolved_is_the_float32_pytree_the_kernels_take():
    """`resolved()` casts exactly as the device path always did (np.float32 of k, delta, tau)
    and the result is one pytree: it enters jit whole and comes back the same numbers."""
    import jax

    for p in (C.ContactParams(), C.ContactParams(k=1234.5678, delta=0.0173, tau=0.0011)):
        r = p.resolved()
        assert r.k == np.float32(p.spring_constant) and r.delta == np.float32(p.delta)
        assert r.tau == np.float32(p.tau) and all(
            type(v) is np.float32 for v in (r.k, r.delta, r.tau, r.stiffness))
        leaves = jax.tree_util.tree_leaves(r)
        assert len(leaves) == 4
        back = jax.jit(lambda q: q)(r)
        assert isinstance(back, C.ContactParams)
        assert [np.float32(v) for v in (back.k, back.delta, back.tau)] == [r.k, r.delta, r.tau]
    assert C.ContactParams().resolved(np.float64).k == 5000.0


# ----------------------------------------------------------------------------- analytic


def _box_face_points(s_values):
    """Points over the interior of the +z, -x and +y faces at signed distances s; normals."""
    rng = np.random.default_rng(1)
    pts, normals, s_all = [], [], []
    for s in s_values:
        x, y = rng.uniform(-0.6, 0.6, 2) * [HX, HY]
        pts.append([x, y, HZ + s])
        normals.append([0, 0, 1])
        y, z = rng.uniform(-0.6, 0.6, 2) * [HY, HZ]
        pts.append([-HX - s, y, z])
        normals.append([-1, 0, 0])
        x, z = rng.uniform(-0.6, 0.6, 2) * [HX, HZ]
        pts.append([x, HY + s, z])
        normals.append([0, 1, 0])
        s_all += [s, s, s]
    return np.array(pts), np.array(normals, float), np.array(s_all)


S_VALUES = [-0.01, -0.005, -0.0001, 0.0, 1e-4, 0.0024, 0.0026, 0.005, 0.0199, 0.0201, 0.05]


@pytest.mark.parametrize("max_dist", [0.02, np.inf])
def test_box_analytic_distances_forces_masks(max_dist):
    v, f = box_mesh()
    pts, n_true, s_true = _box_face_points(S_VALUES)
    q = C.reference_query(pts, v, f, max_dist=max_dist)
    inzone = s_true <= max_dist
    np.testing.assert_allclose(q.dist[inzone], s_true[inzone], atol=1e-12)
    assert np.all(np.isinf(q.dist[~inzone])) and np.all(q.face[~inzone] == -1)
    np.testing.assert_allclose(q.normal[inzone], n_true[inzone], atol=1e-9)

    params = C.ContactParams()
    k, delta, tau = params.spring_constant, params.delta, params.tau
    force, contact, dist = C.penalty_forces(q.dist, q.normal, np.ones(len(pts), bool), params)
    np.testing.assert_array_equal(contact, s_true < tau)
    expect = np.where((s_true < tau)[:, None], k * np.maximum(delta - s_true, 0)[:, None] * n_true, 0)
    np.testing.assert_allclose(force, expect, rtol=REL_FORCE, atol=1e-9)
    np.testing.assert_array_equal(np.isinf(dist), s_true >= delta)
    np.testing.assert_allclose(dist[s_true < delta], s_true[s_true < delta], atol=1e-12)
    # Unmasked law (tau = delta): f = k (delta - s) n in the whole zone, zero beyond it.
    raw, _, _ = C.penalty_forces(q.dist, q.normal, np.ones(len(pts), bool),
                                 C.ContactParams(tau=delta))
    expect = k * np.maximum(delta - s_true, 0)[:, None] * n_true
    np.testing.assert_allclose(raw, expect, rtol=REL_FORCE, atol=1e-9)
    assert np.all(raw[s_true >= delta] == 0)
    assert np.linalg.norm(raw[s_true < delta], axis=1).min() > 0


def test_box_deep_inside_exact_even_beyond_max_dist():
    v, f = box_mesh()
    pts = np.array([[0, 0, HZ - 0.01], [0, 0, 0], [0.01, -0.005, 0.002], [HX - 0.025, 0, 0]])
    expect = -np.array([0.01, HZ, HZ - 0.002, 0.025])
    for md in (0.0, 0.005, 0.02, np.inf):
        q = C.reference_query(pts, v, f, max_dist=md)
        np.testing.assert_allclose(q.dist, expect, atol=1e-12)
        assert np.all(q.face >= 0)
        np.testing.assert_allclose(np.linalg.norm(q.normal, axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(q.normal[0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(q.normal[3], [1, 0, 0], atol=1e-12)


def test_cylinder_analytic():
    radius, height, sections = 0.035, 0.12, 64
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    apothem = radius * np.cos(np.pi / sections)  # flat side faces of the polygonal prism
    ang0 = np.arctan2(v[:, 1], v[:, 0])
    theta_v = np.sort(np.unique(np.round(ang0[np.abs(v[:, 0]) + np.abs(v[:, 1]) > 1e-9], 12)))
    mids = (theta_v[:8] + theta_v[1:9]) / 2  # face-centre directions
    s_values = np.array([-0.008, -0.001, 0.0, 0.001, 0.0024, 0.0026, 0.012, 0.0199])
    pts, normals, s_all = [], [], []
    for i, s in enumerate(s_values):
        th = mids[i % len(mids)]
        z = (i - 4) * 0.01
        pts.append([(apothem + s) * np.cos(th), (apothem + s) * np.sin(th), z])
        normals.append([np.cos(th), np.sin(th), 0.0])
        pts.append([0.3 * apothem * np.cos(th), 0.3 * apothem * np.sin(th), height / 2 + s])
        normals.append([0, 0, 1.0])
        s_all += [s, s]
    pts, normals, s_all = np.array(pts), np.array(normals), np.array(s_all)
    q = C.reference_query(pts, v, f, max_dist=0.02)
    np.testing.assert_allclose(q.dist, s_all, atol=1e-12)
    np.testing.assert_allclose(q.normal, normals, atol=1e-9)
    params = C.ContactParams(tau=0.02)  # unmasked law over the whole zone
    force, contact, _ = C.penalty_forces(q.dist, q.normal, np.ones(len(pts), bool), params)
    expect = params.spring_constant * (params.delta - s_all)[:, None] * normals
    np.testing.assert_allclose(force, expect, rtol=REL_FORCE, atol=1e-9)
    assert contact.all()


def test_reference_query_matches_brute_force():
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    rng = np.random.default_rng(3)
    v = np.asarray(m.vertices) * (1 + 0.1 * rng.standard_normal((len(m.vertices), 1)))
    f = np.asarray(m.faces)
    d = rng.standard_normal((400, 3))
    pts = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.0, 0.09, (400, 1))
    ref = brute_force(pts, v, f)
    q = C.reference_query(pts, v, f)
    np.testing.assert_allclose(q.dist, ref, atol=1e-12)
    q2 = C.reference_query(pts, v, f, max_dist=0.01)
    keep = ref <= 0.01
    np.testing.assert_allclose(q2.dist[keep], ref[keep], atol=1e-12)
    assert np.all(np.isinf(q2.dist[~keep]))
    # The closest point lies on the reported triangle at the reported barycentrics.
    tri = v[f[q.face]]
    np.testing.assert_allclose(np.einsum("ni,nij->nj", q.bary, tri), q.closest, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(pts - q.closest, axis=1), np.abs(q.dist), atol=1e-12)


# ----------------------------------------------------------------------------- Newton's 3rd law


def _random_frame(rng, v, f, n=600):
    """Hand-like points around the mesh: surface samples pushed along the normal by -1..3 cm."""
    mesh = trimesh.Trimesh(v, f, process=False)
    pts, fid = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(1 << 30)))
    return pts + rng.uniform(-0.01, 0.03, (n, 1)) * mesh.face_normals[fid]


def test_spread_reaction_conserves_force():
    v, f = box_mesh()
    rng = np.random.default_rng(5)
    frames = [_random_frame(rng, v, f) for _ in range(3)]
    queries = [C.reference_query(p, v, f, max_dist=0.02) for p in frames]
    params = C.ContactParams()
    stack = lambda name: np.stack([getattr(q, name) for q in queries])  # noqa: E731
    force, contact, _ = C.penalty_forces(stack("dist"), stack("normal"),
                                         np.ones(stack("dist").shape, bool), params)
    assert contact.sum() > 50
    obj = C.spread_reaction(force, stack("face"), stack("bary"), f, len(v))
    assert obj.shape == (3, len(v), 3)
    for i in range(3):
        total = force[i].sum(0)
        np.testing.assert_allclose(obj[i].sum(0), -total, rtol=REL_SUM,
                                   atol=REL_SUM * np.abs(force[i]).sum())
    # Forces land only on vertices of in-contact triangles.
    loaded = np.zeros(len(v), bool)
    loaded[f[stack("face")[0][contact[0]]].ravel()] = True
    assert not np.any(obj[0][~loaded])


def test_reference_labels_two_hands():
    v, f = box_mesh(1)
    hand = trimesh.creation.icosphere(subdivisions=2, radius=0.02)
    hv0, hf = np.asarray(hand.vertices), np.asarray(hand.faces)
    nf = 3
    left = np.stack([hv0 + [0, 0, HZ + 0.015 + 0.004 * i] for i in range(nf)])  # resting on top
    right = np.stack([hv0 + [HX + 0.05, 0, 0] for _ in range(nf)])  # 3 cm away from +x face
    right[1] = hv0 + [HX + 0.018, 0, 0]  # pressed into +x in frame 1
    params = C.ContactParams()
    out = C.reference_labels({"left": (left, hf, np.array([True, True, False])),
                              "right": (right, hf, None)}, np.stack([v] * nf), f, params)
    assert out["left_force"].dtype == np.float32 and out["object_force"].shape == (nf, len(v), 3)
    assert out["left_contact"][0].any() and not out["left_contact"][2].any()
    assert np.all(np.isinf(out["left_dist"][2])) and not out["left_force"][2].any()
    assert not out["right_contact"][0].any() and out["right_contact"][1].any()
    for i in range(nf):
        hand_total = out["left_force"][i].sum(0) + out["right_force"][i].sum(0)
        np.testing.assert_allclose(out["object_force"][i].sum(0), -hand_total, rtol=1e-5,
                                   atol=1e-4)
    # Left sphere bottom is 5 mm into the top face in frame 0: contact on both sides.
    assert out["object_contact"][0].any() and out["object_contact"][1].any()
    assert not out["object_contact"][2].any()
    np.testing.assert_allclose(out["left_force"][0].sum(0)[:2], 0, atol=1e-3)
    assert out["left_force"][0].sum(0)[2] > 0  # pushes the hand up, out of the object


# ----------------------------------------------------------------------------- numpy vs JAX


def _random_triangles(rng, n):
    p = rng.normal(size=(n, 3))
    a, b, c = rng.normal(size=(3, n, 3)) * 0.5
    # A few degenerate triangles: repeated vertex, collinear, all equal.
    b[:5] = a[:5]
    c[5:10] = a[5:10] + 0.3 * (b[5:10] - a[5:10])
    b[10:12] = a[10:12]
    c[10:12] = a[10:12]
    return p, a, b, c


def test_closest_point_numpy_vs_jax_and_brute_force():
    import jax

    rng = np.random.default_rng(11)
    p, a, b, c = _random_triangles(rng, 2000)
    q, bary = surface_query.closest_point_on_triangle(p, a, b, c)
    assert np.isfinite(q).all() and np.isfinite(bary).all()
    np.testing.assert_allclose(bary.sum(-1), 1, atol=1e-12)
    assert (bary >= -1e-12).all()
    # Brute force: dense barycentric sampling never beats the closest point.
    s = np.linspace(0, 1, 41)
    u, w = np.meshgrid(s, s)
    keep = (u + w) <= 1
    u, w = u[keep], w[keep]
    samples = a[:, None] + u[None, :, None] * (b - a)[:, None] + w[None, :, None] * (c - a)[:, None]
    d_samp = np.linalg.norm(samples - p[:, None], axis=-1).min(1)
    assert np.all(np.linalg.norm(p - q, axis=-1) <= d_samp + 1e-12)
    with jax.enable_x64(True):
        qj, bj = jax.jit(surface_query.closest_point_on_triangle_jax)(p, a, b, c)
        np.testing.assert_allclose(np.asarray(qj), q, atol=TOL_F64)
        np.testing.assert_allclose(np.asarray(bj), bary, atol=TOL_F64)
    qj, _ = jax.jit(surface_query.closest_point_on_triangle_jax)(*(x.astype(np.float32) for x in (p, a, b, c)))
    assert qj.dtype == np.float32
    np.testing.assert_allclose(np.asarray(qj), q, atol=TOL_F32)


def _candidates(rng, v, f, pts, n_cand=24):
    """Candidate sets: the true nearest triangles plus random others and padding."""
    tri = v[f]
    q, _ = surface_query.closest_point_on_triangle(pts[:, None], tri[None, :, 0], tri[None, :, 1],
                                       tri[None, :, 2])
    order = np.argsort(np.linalg.norm(pts[:, None] - q, axis=-1), axis=1)
    cand = np.concatenate([order[:, :8], rng.integers(0, len(f), (len(pts), n_cand - 12)),
                           np.full((len(pts), 4), -1)], axis=1)
    cand[-3:] = -1  # points without candidates
    return rng.permuted(cand, axis=1).astype(np.int32)


def test_query_candidates_numpy_vs_jax_vs_reference():
    import jax

    v, f = box_mesh()
    rng = np.random.default_rng(13)
    pts = _random_frame(rng, v, f, 300)
    cand = _candidates(rng, v, f, pts)
    pseudo = surface_query.mesh_pseudonormals(v, f)
    qn = surface_query.query_candidates(pts, v, f, cand, pseudo)
    ref = C.reference_query(pts, v, f)
    np.testing.assert_allclose(qn.dist[:-3], ref.dist[:-3], atol=1e-12)
    np.testing.assert_allclose(qn.normal[:-3], ref.normal[:-3], atol=1e-9)
    assert np.all(np.isinf(qn.dist[-3:])) and np.all(qn.face[-3:] == -1)
    assert not qn.normal[-3:].any()
    with jax.enable_x64(True):
        qj = jax.jit(surface_query.query_candidates_jax)(pts, v, f, cand, pseudo)
        for name in ("dist", "closest", "normal", "bary"):
            np.testing.assert_allclose(np.asarray(getattr(qj, name)), getattr(qn, name),
                                       atol=TOL_F64, err_msg=name)
        np.testing.assert_array_equal(np.asarray(qj.face), qn.face)
        pj = jax.jit(lambda x: surface_query.mesh_pseudonormals(x, f, xp=jax.numpy))(v)
        for got, want in zip(pj, pseudo, strict=True):
            np.testing.assert_allclose(np.asarray(got), want, atol=TOL_F64)
    p32 = surface_query.PseudoNormals(*(np.asarray(x, np.float32) for x in pseudo))
    qj = jax.jit(surface_query.query_candidates_jax)(pts.astype(np.float32), v.astype(np.float32), f, cand, p32)
    assert qj.dist.dtype == np.float32
    np.testing.assert_allclose(np.asarray(qj.dist), qn.dist, atol=TOL_F32 * 0.1)
    np.testing.assert_allclose(np.asarray(qj.normal), qn.normal, atol=TOL_F32 * 10)
    # penalty_forces and spread_reaction under jax.numpy agree with numpy.
    import jax.numpy as jnp

    params = C.ContactParams()
    valid = np.isfinite(qn.dist)
    fn, cn, dn = C.penalty_forces(qn.dist, qn.normal, valid, params)
    fj, cj, dj = C.penalty_forces(jnp.asarray(qn.dist), jnp.asarray(qn.normal), valid, params,
                                  xp=jnp)
    np.testing.assert_allclose(np.asarray(fj), fn, rtol=TOL_F32, atol=1e-3)
    np.testing.assert_array_equal(np.asarray(cj), cn)
    on = C.spread_reaction(fn[None], qn.face[None], qn.bary[None], f, len(v))
    oj = C.spread_reaction(jnp.asarray(fn[None]), jnp.asarray(qn.face[None]),
                           jnp.asarray(qn.bary[None]), f, len(v), xp=jnp)
    np.testing.assert_allclose(np.asarray(oj), on, rtol=TOL_F32, atol=1e-3)


# ----------------------------------------------------------------------------- gradients


def test_gradients_translation_and_k_vs_finite_differences():
    import jax
    import jax.numpy as jnp

    m = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    rng = np.random.default_rng(17)
    # Points near face centres (smooth: closest points in face interiors), -5..+15 mm.
    fid = rng.choice(len(f), 60, replace=False)
    centre = v[f[fid]].mean(1)
    normal = np.cross(v[f[fid, 1]] - v[f[fid, 0]], v[f[fid, 2]] - v[f[fid, 0]])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    pts = centre + rng.uniform(-0.005, 0.015, (60, 1)) * normal
    cand = _candidates(rng, v, f, pts)[:, :20]
    cand[-3:] = np.argsort(np.linalg.norm(v[f].mean(1)[None] - pts[-3:, None], axis=-1))[:, :20]
    pseudo = surface_query.mesh_pseudonormals(v, f)
    weights = np.array([0.3, -0.5, 0.8])

    cand[:5] = -1  # points without candidates: no force, zero (finite) gradient

    with jax.enable_x64(True):
        def total(t, k, p):
            q = surface_query.query_candidates_jax(p, jnp.asarray(v) + t, f, cand, pseudo)
            force, _, _ = C.penalty_forces(q.dist, q.normal, jnp.isfinite(q.dist),
                                           C.ContactParams(k=k, tau=0.02), xp=jnp)
            return jnp.sum(force.sum(0) * weights)

        fn = jax.jit(jax.value_and_grad(total, argnums=(0, 1, 2)))
        t0 = np.array([0.001, -0.002, 0.0015])
        k0 = 5000.0
        _, (g_t, g_k, g_p) = fn(jnp.asarray(t0), k0, jnp.asarray(pts))
        h = 1e-7
        value = lambda t, k: float(fn(jnp.asarray(t), k, jnp.asarray(pts))[0])  # noqa: E731
        fd_t = np.array([(value(t0 + h * e, k0) - value(t0 - h * e, k0)) / (2 * h)
                         for e in np.eye(3)])
        fd_k = (value(t0, k0 + 1.0) - value(t0, k0 - 1.0)) / 2.0
        assert np.isfinite(np.asarray(g_t)).all()
        np.testing.assert_allclose(np.asarray(g_t), fd_t, rtol=REL_GRAD,
                                   atol=REL_GRAD * np.abs(fd_t).max())
        np.testing.assert_allclose(float(g_k), float(fd_k), rtol=REL_GRAD)
        # Point gradients: finite everywhere, zero without candidates, and the sum over points
        # of a rigid shift equals minus the mesh-translation gradient.
        g_p = np.asarray(g_p)
        assert np.isfinite(g_p).all() and not g_p[:5].any()
        np.testing.assert_allclose(g_p.sum(0), -np.asarray(g_t), rtol=1e-6,
                                   atol=1e-9 * np.abs(g_p).sum())
