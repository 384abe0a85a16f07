"""Trying to break the dense exact object mask (`label.hand_mask`, packed by `label.object_mask`).

Object vertices are put where the mask is easiest to get wrong: exactly on hand corners and
edges, just inside and outside `tau` of them, deep inside the hand, at an open wrist (the
winding number decides there), next to a sliver, between two interpenetrating copies of the
hand (the closest sheet's outside wins), in two frames posed differently. The device
mask (float32) must equal the float64 reference's (`physics.contact.object_contact_reference`)
on every point.
"""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from egophi.sim.core.rotation import axis_angle_to_matrix
from egophi.sim.hands.load import builtin_hand
from egophi.sim.label.exact import _hand_arrays
from egophi.sim.label.hand_mask import TILE
from egophi.sim.label.object_mask import _one_hand, num_tiles
from egophi.sim.physics.contact import ContactParams, object_contact_reference

TAU = ContactParams().tau


def _normals(verts, faces):
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    n = np.zeros_like(verts)
    for j in range(3):
        np.add.at(n, faces[:, j], fn)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def _sliver(verts, faces):
    """Split a long edge next to one end: two needle triangles (closed, manifold)."""
    e = np.sort(faces[:, [0, 1]], 1)
    lens = np.linalg.norm(verts[e[:, 0]] - verts[e[:, 1]], axis=1)
    a, b = (int(x) for x in e[np.argmax(lens)])
    pair = [i for i, f in enumerate(faces) if a in f and b in f]
    m = len(verts)
    verts = np.concatenate([verts, (verts[a] + 1e-4 * (verts[b] - verts[a]))[None]])
    new = []
    for i in pair:
        f = list(faces[i])
        j = f.index(a)
        if f[(j + 1) % 3] == b:  # a -> b in this face's order
            c = f[(j + 2) % 3]
            new += [[a, m, c], [m, b, c]]
        else:
            c = f[(j + 1) % 3]
            new += [[b, m, c], [m, a, c]]
    faces = np.concatenate([np.delete(faces, pair, 0), np.array(new)])
    return verts, faces


def _hand(kind: str):
    h = builtin_hand("right")
    v, f = np.asarray(h.v_template, np.float64), np.asarray(h.faces, np.int64)
    if kind == "open":  # cut the wrist end off: an open rim, as MANO's
        cut = np.all(v[f][:, :, 0] > v[:, 0].max() - 0.012, 1)
        f = f[~cut]
    elif kind == "sliver":
        v, f = _sliver(v, f)
    elif kind == "overlap":  # a second copy 3 mm away: interpenetrating sheets (closest decides)
        v, f = np.concatenate([v, v + [0.003, 0.0, 0.001]]), np.concatenate([f, f + len(v)])
    return v, f


def _probes(v, f, rng):
    """Object vertices where the mask is hard, for one posed hand (V, 3)."""
    n = _normals(v, f)
    edges = f[:, [0, 1]]
    mid = 0.5 * (v[edges[:, 0]] + v[edges[:, 1]])
    cen = v[f].mean(1)
    lo, hi = v.min(0) - TAU, v.max(0) + TAU
    rim = v[np.unique(f)][v[np.unique(f), 0] > v[:, 0].max() - 0.02]
    axis = np.array([1.0, 0.0, 0.0])
    wrist = rim.mean(0)
    pts = [v, mid[:200], cen[:200],  # exactly on corners, edges, faces
           v[:300] + 0.99 * TAU * n[:300], v[:300] + 1.01 * TAU * n[:300],  # either side of tau
           v[:300] - 1.5 * TAU * n[:300], v[:300] - 4 * TAU * n[:300],  # inside, deeper than tau
           v.mean(0)[None] + 0.004 * rng.standard_normal((40, 3)),  # deep in the palm
           wrist + np.outer(np.linspace(-0.006, 0.006, 13), axis),  # through the wrist opening
           rim + 1.5 * TAU * axis, rim - 1.5 * TAU * axis,  # beyond / before the rim
           rng.uniform(lo, hi, (400, 3))]
    return np.concatenate(pts)


@pytest.mark.parametrize("kind", ["closed", "open", "sliver", "overlap"])
def test_dense_mask_equals_the_float64_reference(kind):
    rng = np.random.default_rng(7)
    v0, f = _hand(kind)
    R = axis_angle_to_matrix(np.array([0.3, -1.1, 0.4]))
    frames = [v0, v0 @ R.T + np.array([0.02, -0.01, 0.03])]  # two poses, one face set
    hv = np.stack(frames).astype(np.float32)
    probes = [_probes(h.astype(np.float64), f, rng) for h in hv]
    P = max(len(p) for p in probes)
    ov = np.stack([np.concatenate([p, np.full((P - len(p), 3), 9.0)]) for p in probes])
    ov = ov.astype(np.float32)
    edge_bad, vert_bad = _hand_arrays(f, len(v0))
    assert (kind == "open") == bool(edge_bad.any())  # the open case really has an open rim
    ex = SimpleNamespace(hand_edge_bad=(jnp.asarray(edge_bad),),
                         hand_vert_bad=(jnp.asarray(vert_bad),))
    B = len(hv)
    tau = jnp.full((B,), TAU, jnp.float32)
    run = jax.jit(lambda h, o: _one_hand(ex, 0, h, jnp.ones((B,), bool), f, o, tau, P))
    hit, slots, overflow = jax.device_get(run(jnp.asarray(hv), jnp.asarray(ov)))
    assert not overflow.any()
    hit = hit.reshape(B, P)
    for b in range(B):
        want = object_contact_reference(ov[b].astype(np.float64), np.zeros(P, bool),
                                        [(hv[b].astype(np.float64), f)], TAU)
        assert 0 < want.sum() < P  # both answers occur
        bad = np.flatnonzero(hit[b] != want)
        assert len(bad) == 0, (kind, b, bad[:10], ov[b][bad[:3]])
        box = np.all((ov[b] >= hv[b].min(0) - TAU) & (ov[b] <= hv[b].max(0) + TAU), -1)
        assert slots[b] == -(-box.sum() // TILE) * TILE


def test_num_tiles_holds_every_vertex_at_full_size():
    for V in (1, 31, 32, 33, 602, 1564):
        assert num_tiles(5, V, V) * TILE >= 5 * -(-V // TILE) * TILE
        assert num_tiles(5, V, 10 * V) == num_tiles(5, V, V)
    assert num_tiles(64, 1564, 256) == 64 * 256 // TILE


def test_component_distance_matches_the_projection_form():
    """`closest_dist2_terms` (the dense kernels', triangle terms computed once, in a separate
    call as the mask does per frame) against `closest_point_project_xp` in float32 and in
    float64: random, sliver, degenerate and point triangles, points on corners, edges and
    inside (distance 0, where float32 rounding is all there is)."""
    from egophi.sim.geometry import triangles as tg
    from egophi.sim.geometry.tri_grid_jax import closest_dist2_terms, triangle_terms

    rng = np.random.default_rng(0)
    n = 20000
    t = (rng.standard_normal((n, 3, 3)) * 0.05).astype(np.float32)
    t[:1000, 2] = t[:1000, 0] + 1e-4 * (t[:1000, 1] - t[:1000, 0])  # slivers
    t[1000:1500, 1] = t[1000:1500, 0]  # a zero-length edge
    t[1500:1600] = t[1500:1600, :1]  # a point
    p = (rng.standard_normal((n, 3)) * 0.05).astype(np.float32)
    p[2000:3000] = t[2000:3000].mean(1)
    p[3000:4000] = t[3000:4000, 0]
    p[4000:5000] = 0.5 * (t[4000:5000, 0] + t[4000:5000, 1])
    c = lambda x: tuple(x[:, i] for i in range(3))  # noqa: E731

    def proj(xp, p, t):
        q, _ = tg.closest_point_project_xp(xp, p, t[:, 0], t[:, 1], t[:, 2])
        return tg._dot(xp, p - q, p - q)

    terms = jax.jit(lambda t: triangle_terms(c(t[:, 0]), c(t[:, 1]), c(t[:, 2])))(t)
    got = np.sqrt(np.asarray(jax.jit(lambda p, k: closest_dist2_terms(c(p), k))(p, terms),
                             np.float64))
    want32 = np.sqrt(np.asarray(jax.jit(lambda p, t: proj(jnp, p, t))(p, t), np.float64))
    exact = np.sqrt(proj(np, p.astype(np.float64), t.astype(np.float64)))
    np.testing.assert_allclose(got, want32, rtol=4e-6, atol=5e-8)  # a few ulps of 5 cm
    np.testing.assert_allclose(got, exact, rtol=4e-6, atol=3e-8)
    assert np.abs(got - exact).max() <= np.abs(want32 - exact).max()  # no worse than before
