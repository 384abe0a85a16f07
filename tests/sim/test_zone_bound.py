"""Trying to break the host bound of the `mjx` zone (`label.inputs.zone_row_counts`), and the
promise it buys: a fresh executor compiles its labeller once, with no zone rerun.

The bound rests on `geometry.tri_grid.active_cover` (voxels of the grids' active leaves) and
`cover_hits` (a point counts if a voxel within `eps` of it is marked). Points are put where
float32 rounding decides the device's leaf: on voxel faces, edges and corners, a few ulps to
a micrometre off them, inside and outside the grid box. The device's own leaf test
(`geometry.tri_grid_jax.active`, float32) must never find a point active that the host bound
leaves out.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from egophi.sim.formats.label_schema import ARRAY_KEYS
from egophi.sim.geometry import tri_grid_build
from egophi.sim.geometry.tri_grid import ACTIVE, active_cover, cover_hits, leaf_rows
from egophi.sim.geometry.tri_grid_jax import active, put_grid
from egophi.sim.label import zones
from egophi.sim.label.backends import mjx as bm
from egophi.sim.label.driver import drive
from egophi.sim.objects.load import load_object
from egophi.sim.physics.contact import ContactParams

PARAMS = ContactParams()


def _host_active(g, p):
    row = leaf_rows(np, g.lo, g.cell, g.shape, g.top, g.children, g.depth, p)
    return (g.flags[row] & ACTIVE) > 0


def _hard_points(g, cov, rng, n=20000):
    """Points on and next to voxel faces / edges / corners, over the grid box and beyond."""
    span = np.asarray(g.shape) * g.cell
    p = g.lo - 0.1 * span + rng.random((n, 3)) * 1.2 * span
    snap = rng.random((n, 3)) < 0.6  # snap some coordinates onto a voxel boundary ...
    grid_pt = cov.lo + np.round((p - cov.lo) / cov.h) * cov.h
    p = np.where(snap, grid_pt, p)
    off = rng.choice([0.0, 1e-9, 1e-8, 6e-8, 2e-7, 1e-6, 3e-6], size=(n, 3))
    return p + np.where(snap, off * rng.choice([-1.0, 1.0], size=(n, 3)), 0.0)  # ... or off it


@pytest.mark.parametrize("name", ["box_lid", "scissors"])
def test_cover_holds_every_point_the_device_finds_active(name):
    obj = load_object(name)
    grids, _ = tri_grid_build.build_object_grids(obj, PARAMS.delta, "pseudonormal")
    rng = np.random.default_rng(0)
    for g in grids:
        cov = active_cover(g)
        # the voxel map is the leaf test itself (eps = 0, points off voxel boundaries)
        u = g.lo + rng.random((20000, 3)) * np.asarray(g.shape) * g.cell
        frac = (u - cov.lo) / cov.h % 1.0
        inner = np.all((frac > 1e-6) & (frac < 1 - 1e-6), 1)
        assert np.array_equal(cover_hits(cov, u[inner], 0.0), _host_active(g, u[inner]))
        # float32 points on the device against the host bound with the labeller's eps
        p32 = _hard_points(g, cov, rng).astype(np.float32)
        dev = np.asarray(jax.jit(active)(put_grid(g), jnp.asarray(p32)))
        p = p32.astype(np.float64)
        eps = 1e-5 * (1.0 + np.abs(p).max())
        host = cover_hits(cov, p, eps)
        assert not np.any(dev & ~host), f"{int(np.sum(dev & ~host))} active points missed"
        assert 0.05 < dev.mean() and host.mean() < 0.95  # neither side is trivial
        # and the bound is tight: random points within eps of a voxel boundary are rare
        over = cover_hits(cov, u, 1e-5 * (1.0 + np.abs(u).max())) & ~_host_active(g, u)
        assert over.sum() <= 0.01 * _host_active(g, u).sum()


def test_the_marked_box_skips_only_points_that_hit_nothing():
    """`cover_hits` tests only points whose eps-cube reaches the marked voxels' box (one voxel
    of slack): the same answer as the voxel test of every point, on hard points around the
    box's faces and far outside it, at several eps."""
    from egophi.sim.geometry.tri_grid import _cover_hits_near

    obj = load_object("box_lid")
    rng = np.random.default_rng(1)
    for g in tri_grid_build.build_object_grids(obj, PARAMS.delta, "pseudonormal")[0]:
        cov = active_cover(g)
        first, last = cov.marked_box
        # hard points on and next to the marked box's voxel planes, and far beyond them
        lo, hi = cov.lo + (first - 2) * cov.h, cov.lo + (last + 3) * cov.h
        p = lo - 0.5 * (hi - lo) + rng.random((20000, 3)) * 2.0 * (hi - lo)
        p = np.concatenate([p, _hard_points(g, cov, rng)])
        for eps in (0.0, 1e-7, 1e-5 * (1.0 + np.abs(p).max()), 0.3 * cov.h):
            e = np.full(len(p), eps / cov.h)
            every = _cover_hits_near(cov, [(p[:, k] - cov.lo[k]) / cov.h for k in range(3)], e)
            got = cover_hits(cov, p, eps)
            assert np.array_equal(got, every) and 0 < got.sum() < len(p)


def test_cover_with_a_large_eps_counts_everything():
    obj = load_object("cube")
    g = tri_grid_build.build_object_grids(obj, PARAMS.delta, "pseudonormal")[0][0]
    cov = active_cover(g)
    far = np.full((4, 3), 10.0)
    assert not cover_hits(cov, far, 1e-5).any()
    assert cover_hits(cov, far, cov.h).all()  # eps of half a voxel or more: no finer test


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    from egophi.sim.bench.frames import make_frames
    from egophi.sim.scene.build import build_scene

    obj = load_object("box_lid")
    seq = make_frames(obj, 8, seed=0).sequence  # adversarial: hands sunk into the box
    scene = build_scene(seq.object, tmp_path_factory.mktemp("zone_bound"), progress=False)
    return seq, scene


def _counting(monkeypatch):
    """Clear the labeller caches; count the labellers compiled from here on."""
    bm._COMPILED.clear()
    zones._ZONE_SEEN.clear()
    calls = []
    real = bm.jitted_labeller

    def counted(zone, device=None):
        calls.append(tuple(zone))
        return real(zone, device)

    monkeypatch.setattr(bm, "jitted_labeller", counted)
    return calls


def test_a_fresh_executor_compiles_once(bench, monkeypatch):
    """Bench frames (hands sunk into the box): one compile, no rerun; the host bound holds
    every frame's zone and is tight; a shorter sequence on the same scene reuses the compile."""
    seq, scene = bench
    calls = _counting(monkeypatch)
    ex = bm.MjxExecutor(seq, scene, PARAMS, batch=4, device="cpu")
    labels, meta = drive(ex, False)
    assert len(calls) == 1 and meta["zone_reruns"] == 0
    num_zone = np.concatenate([jax.device_get(ex.dispatch(lo, lo + 4, ex.zone))["num_zone"]
                               for lo in (0, 4)])
    bound = ex.zone_counts
    assert np.all(num_zone <= bound), (num_zone, bound)
    assert np.all(bound - num_zone <= 0.02 * num_zone + 2)
    assert num_zone.max() > 0.3 * ex.sa.num_slots  # a real zone, far above a quarter
    assert ex.zone[0] == min(ex.sa.num_slots, zones.bucket(bound.max()))
    assert len(calls) == 1
    # a shorter sequence (3 frames, batch 4: padded to 4) on the same scene: no compile
    short = bm.MjxExecutor(seq.slice(0, 3), scene, PARAMS, batch=4, device="cpu")
    part, meta_short = drive(short, False)
    assert short.batch == 4 and len(calls) == 1 and meta_short["zone_reruns"] == 0
    assert part["object_contact"].tobytes() == labels["object_contact"][:3].tobytes()


@pytest.mark.slow
def test_the_grow_path_still_gives_the_same_labels(bench, monkeypatch):
    """The safety net (the bound cannot be exceeded, so only a start forced too small reaches
    it): started at 16 zone rows, the driver grows and reruns; the labels are those of the
    bounded start, bitwise."""
    seq, scene = bench
    _counting(monkeypatch)
    ex = bm.MjxExecutor(seq, scene, PARAMS, batch=4, device="cpu")
    labels, _ = drive(ex, False)
    zones._ZONE_SEEN.clear()
    monkeypatch.setattr(bm, "start_zone", lambda sa, *a, **k: (16, ex.zone[1]))
    small, meta = drive(bm.MjxExecutor(seq, scene, PARAMS, batch=4, device="cpu"), False)
    assert meta["zone_reruns"] >= 1 and meta["max_zone"] >= meta["max_zone_vertices"] > 16
    for key in ARRAY_KEYS:
        assert small[key].tobytes() == labels[key].tobytes(), key
