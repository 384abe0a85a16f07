"""Issue 15: labels exact on meshes no built-in resembles (the generated zoo), on every backend.

Each zoo object gets both built-in hands (778 vertices, `bench.frames.make_frames`) placed at
penetrating, touching, near and far distances, plus hand-like patches of points at -10...+25 mm
from the surface (`objects.zoo.surface_queries`). The `cpu` (float64, host) and `mjx` (float32,
JAX on the CPU here) backends, whose default candidate search is the exact triangle grid, are
compared with the brute-force float64 reference:

- no vertex the reference puts in the zone is missed (and none is added);
- depth error p99 <= 0.05 mm (float32 rounding only);
- the sign agrees with the reference's rule (pseudo-normal, or the winding number on open and
  overlapping meshes) wherever |w - 1/2| >= 0.3, and ambiguous vertices are reported;
- Newton's third law: hand forces and object forces sum to zero per frame.

The scene uses one convex hull per part (no CoACD): the exact path does not rely on the
pieces, so a loose hull must not matter. The fast subset runs by default; the rest is slow.
"""

from __future__ import annotations

import numpy as np
import pytest

from egophi.sim.bench.frames import make_frames
from egophi.sim.formats.sequence import SIDES, Sequence
from egophi.sim.geometry.mesh_check import analyze_object
from egophi.sim.label.compute import compute_labels
from egophi.sim.objects.zoo import surface_queries, zoo_names, zoo_object
from egophi.sim.physics.contact import ContactParams
from egophi.sim.scene.build import build_scene
from egophi.sim.scene.decompose import DecompositionSettings

P99_DEPTH_TOL = 0.05e-3  # m (the figure)
FAST = ("cad_link", "two_shells")  # long slivers and fans; overlapping shells (winding rule)
PARAMS = ContactParams()


def _sequence(obj, frames: int, seed: int, patches: int = 2) -> Sequence:
    """Hands against the object (frames) and a patch of surface queries as a third 'frame set'.

    The surface queries ride on the left hand's vertex slots of extra frames (no faces are
    needed for the hand labels; the object mask uses the hands' faces where they exist)."""
    seq = make_frames(obj, frames, seed=seed, hand_verts=778).sequence
    q = surface_queries(obj, frames=patches, verts_per_frame=778, seed=seed).points  # (P,778,3)
    # the queries are in the object frame: append frames with the object at rest
    F = seq.left_verts.shape[0]
    arti = np.concatenate([seq.object_arti, np.zeros(patches)])
    rot = np.concatenate([seq.object_rot, np.zeros((patches, 3))])
    trans = np.concatenate([seq.object_trans, np.zeros((patches, 3))])
    left = np.concatenate([seq.left_verts, q])
    right = np.concatenate([seq.right_verts, np.repeat(seq.right_verts[-1:], patches, 0)])
    right_valid = np.concatenate([np.ones(F, bool), np.zeros(patches, bool)])
    return Sequence(object=obj.name, object_arti=arti, object_rot=rot, object_trans=trans,
                    left_verts=left, right_verts=right, left_faces=seq.left_faces,
                    right_faces=seq.right_faces, right_valid=right_valid,
                    name=f"zoo_{obj.name}_{seed}")


def _depth_errors(test, ref):
    """|delta - s| differences over vertices either puts in the zone (a miss counts in full)."""
    out = []
    for side in SIDES:
        st = np.asarray(test.hand(side)[2], np.float64)
        sr = np.asarray(ref.hand(side)[2], np.float64)
        dt = np.where(np.isfinite(st), PARAMS.delta - st, 0.0)
        dr = np.where(np.isfinite(sr), PARAMS.delta - sr, 0.0)
        zone = np.isfinite(st) | np.isfinite(sr)
        out.append(np.abs(dt - dr)[zone])
    return np.concatenate(out)


def _check(name, tmp_path, backends=("cpu", "mjx"), frames=6, patches=2):
    obj = zoo_object(name)
    seq = _sequence(obj, frames, seed=3, patches=patches)
    scene = build_scene(obj, tmp_path / name, sequence=seq, cull=False, progress=False,
                        decomposition=DecompositionSettings(single_hull_below=10.0),
                        quality_samples=200)
    ref = compute_labels(seq, scene, backend="reference", progress=False)
    assert ref.meta["sign_rule"] == analyze_object(obj).rule
    zone = sum(int(np.isfinite(ref.hand(s)[2]).sum()) for s in SIDES)
    inside = sum(int((ref.hand(s)[2] < 0).sum()) for s in SIDES)
    assert zone > 500 and inside > 50  # the frames test something
    for backend in backends:
        lab = compute_labels(seq, scene, backend=backend, progress=False)
        for s in SIDES:
            st, sr = lab.hand(s)[2], ref.hand(s)[2]
            missed = np.isfinite(sr) & ~np.isfinite(st)
            added = ~np.isfinite(sr) & np.isfinite(st)
            assert not missed.any(), (backend, s, int(missed.sum()))
            assert not added.any(), (backend, s, int(added.sum()))
            both = np.isfinite(sr) & np.isfinite(st) & (np.abs(sr) > 1e-6)
            sign_ok = np.sign(st[both]) == np.sign(sr[both])
            assert sign_ok.all(), (backend, s, int((~sign_ok).sum()))
        e = _depth_errors(lab, ref)
        assert np.percentile(e, 99) <= P99_DEPTH_TOL, (backend, np.percentile(e, 99))
        if backend == "cpu":  # float64: exact up to rounding everywhere
            assert e.max() <= 1e-7, (backend, e.max())
        # Newton's third law per frame
        hand = sum(np.asarray(lab.hand(s)[0], np.float64).sum(1) for s in SIDES)
        obj_f = np.asarray(lab.object_force, np.float64).sum(1)
        np.testing.assert_allclose(hand + obj_f, 0.0, atol=1e-3 * max(1.0, np.abs(hand).max()))
        assert lab.meta.get("sign_rule") == ref.meta["sign_rule"]


@pytest.mark.parametrize("name", FAST)
def test_zoo_labels_exact_host(name, tmp_path):
    """The float64 host path (`cpu` backend) on the fast subset."""
    _check(name, tmp_path, backends=("cpu",))


def test_zoo_labels_exact_device(tmp_path):
    """The float32 JAX path (`mjx` backend; one compile) on the CAD link."""
    _check("cad_link", tmp_path, backends=("mjx",), frames=2, patches=1)


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in zoo_names() if n not in FAST])
def test_zoo_labels_exact_slow(name, tmp_path):
    _check(name, tmp_path)


def test_float32_closest_point_on_a_long_sliver():
    """The device kernel on a 300 mm x 0.8 mm sliver 0.1-0.4 m from the origin: float32 within
    0.01 um of float64 (the Gram-determinant form sent such slivers to their edges, 0.27 mm off;
    float64 agrees with the branch-based closest point to rounding)."""
    import jax.numpy as jnp

    from egophi.sim.geometry import triangles as tg

    rng = np.random.default_rng(0)
    a = np.array([0.1, 0.05, 0.02])
    b, c = a + np.array([0.3, 0.0, 0.0]), a + np.array([0.15, 0.0008, 0.0])
    p = a + rng.uniform(-0.01, 0.3, (4000, 3)) * np.array([1, 0.004, 0.05])
    q64, _ = tg.closest_point_project_xp(np, p, a, b, c)
    f32 = [jnp.asarray(x, jnp.float32) for x in (p, a, b, c)]
    q32, _ = tg.closest_point_project_xp(jnp, *f32)
    d64 = np.linalg.norm(p - q64, axis=1)
    d32 = np.linalg.norm(np.asarray(f32[0]) - np.asarray(q32), axis=1)
    assert np.abs(d32 - d64).max() < 1e-8
    q_branch = tg.closest_point_xp(np, p, a, b, c)[0]
    np.testing.assert_allclose(np.linalg.norm(p - q_branch, axis=1), d64, atol=1e-15)
