"""Try to break `tri_grid`'s guarantee on the zoo's hard meshes (issue 15).

Random points in the zone (surface samples pushed along the normal by -r_cap...+r_cap, plus
uniform points in the grid box) against an exact float64 nearest-triangle search that does not
use the grid (`geometry.triangles.MeshSearch`, ball queries + plane bounds, checked against brute force
on a subset): every point within r_cap gets its exact distance or is reported uncertain (zero
misses), every such point lies in an active leaf, and every point farther than r_cap is
reported farther, or uncertain. The builds exercise the grouped (L > 1, certified k_eval)
path, the children's pre-filter and the inherited inside side.
"""

from __future__ import annotations

import numpy as np
import pytest

from egophi.sim.geometry import tri_grid, tri_grid_build
from egophi.sim.geometry import triangles as tg
from egophi.sim.geometry.mesh_check import analyze_object
from egophi.sim.objects.zoo import zoo_object

R_CAP = 0.02


def _points(obj, grid, n: int, seed: int):
    rng = np.random.default_rng(seed)
    tri = obj.verts[obj.faces]
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cr, axis=1)
    t = rng.choice(len(tri), n, p=area / area.sum())
    u = rng.uniform(size=(n, 2))
    u = np.where(u.sum(1, keepdims=True) > 1, 1 - u, u)
    x = tri[t, 0] + u[:, :1] * (tri[t, 1] - tri[t, 0]) + u[:, 1:] * (tri[t, 2] - tri[t, 0])
    x = x + (cr[t] / area[t, None]) * rng.uniform(-R_CAP * 1.1, R_CAP * 1.1, (n, 1))
    box = grid.lo + rng.uniform(size=(n, 3)) * (grid.shape * grid.cell)
    return np.concatenate([x, box])


def _exact(obj, points):
    faces = np.asarray(obj.faces, np.int64)
    topo = tg.mesh_topology(faces, len(obj.verts))
    search = tg.MeshSearch(obj.verts, faces, np.ones(len(faces), bool), topo)
    return search.nearest(points, search.upper_bound(points))[0]


def _brute(obj, points):
    tri = obj.verts[obj.faces]
    q, _ = tg.closest_point_xp(np, points[:, None], tri[None, :, 0], tri[None, :, 1],
                               tri[None, :, 2])
    return np.sqrt(((points[:, None] - q) ** 2).sum(-1).min(1))


def _check(name, n: int, tmp_path, **options):
    obj = zoo_object(name)
    rule = analyze_object(obj).rule
    grids, stats = tri_grid_build.build_object_grids(obj, R_CAP, rule, cache_dir=tmp_path,
                                                     **options)
    grid = grids[0]
    p = _points(obj, grid, n, seed=1)
    ref = _exact(obj, p)
    np.testing.assert_allclose(ref[:300], _brute(obj, p[:300]), rtol=0, atol=1e-12)
    res = tri_grid.query(grid, obj.verts, obj.faces, p)
    near = ref <= R_CAP
    assert near.sum() > n // 2
    assert res.active[near].all(), int((~res.active[near]).sum())  # the zone test
    ok = res.uncertain | (np.abs(res.dist - ref) <= 1e-12)
    assert ok[near].all(), (name, int((~ok[near]).sum()))  # zero misses
    far = ~near
    assert (res.uncertain[far] | (res.dist[far] > R_CAP)).all()
    return stats[0], float(res.uncertain[near].mean())


@pytest.mark.parametrize(("name", "options"), [
    ("open_cup", {}),  # thin open walls: L = 4, certified grouped query, winding rule
    ("mixed_box", {}),  # dense bottom against 2 big triangles, closed: inherited sides
    ("two_shells", {"group_size": 4, "max_list": 64}),  # overlapping shells, forced groups
])
def test_grid_has_no_miss_on_hard_meshes(name, options, tmp_path):
    _, unc = _check(name, 20_000, tmp_path, **options)
    assert unc < 0.02, unc  # brute force (certificate, OVERFLOW, deep) for few zone points


def test_chunked_two_best_is_the_sequential_scan():
    """`_scan_min`'s per-chunk top 2 merged across chunks equals a sequential two-best scan
    over the candidates, on rows full of equal distances, infs (padding) and NaNs: the same
    best and runner-up values and faces (ties keep the earlier candidate)."""
    import jax
    import jax.numpy as jnp

    from egophi.sim.geometry import tri_grid_jax as tgj

    rng = np.random.default_rng(0)
    M, K = 2000, 4 * tgj.CHUNK
    d = rng.integers(0, 6, (M, K)).astype(np.float32)
    d[rng.random((M, K)) < 0.2] = np.inf
    d[rng.random((M, K)) < 0.05] = np.nan
    ids = (rng.permutation(M * K).reshape(M, K) % 500).astype(np.int32)
    ids[np.isinf(d) & (rng.random((M, K)) < 0.5)] = -1
    best, face = np.full(M, np.inf, np.float32), np.full(M, -1)
    second, face2 = best.copy(), face.copy()
    for j in range(K):
        dj, fj = d[:, j], ids[:, j]
        better = dj < best
        runner = ~better & (dj < second)
        second, face2 = np.where(better, best, np.where(runner, dj, second)), np.where(
            better, face, np.where(runner, fj, face2))
        best, face = np.where(better, dj, best), np.where(better, fj, face)

    def chunked(d, ids):
        st = (jnp.full(M, jnp.inf), jnp.full(M, -1, jnp.int32), jnp.full(M, jnp.inf),
              jnp.full(M, -1, jnp.int32))
        for c in range(0, K, tgj.CHUNK):
            x = d[:, c:c + tgj.CHUNK]
            st = tgj._merge_earlier_first(
                st, tgj._chunk_top2(jnp.where(jnp.isnan(x), jnp.inf, x), ids[:, c:c + tgj.CHUNK]))
        return st

    got = jax.jit(chunked)(jnp.asarray(d), jnp.asarray(ids))
    for want, have in zip((best, face, second, face2), got):
        assert np.array_equal(want, np.asarray(have))
