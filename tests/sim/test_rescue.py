"""Rows the grids cannot certify are settled on the device, in the batch call.

A hand sunk deep inside the cube (every row deeper than the grid certifies) and parts welded at
a seam (sides decided by the winding number) must give the float64 reference's labels with no
frame sent to the host reference.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from egophi.sim.formats.sequence import Sequence
from egophi.sim.label import stages as frame_stages
from egophi.sim.label.backends.mjx import MjxExecutor
from egophi.sim.label.compute import compute_labels
from egophi.sim.label.driver import drive
from egophi.sim.objects.load import load_object
from egophi.sim.physics.contact import ContactParams
from egophi.sim.scene.build import build_scene


def deep_sequence(num_frames: int = 6) -> Sequence:
    """`test_shard.touching_sequence` with the left blob sunk to the cube's centre in the even
    frames (every vertex deep inside) and kept on a cube vertex in the odd ones."""
    from test_shard import touching_sequence

    seq = touching_sequence(num_frames, seed=3, name="deep")
    obj = load_object("cube")
    centre = obj.pose(seq.object_arti, seq.object_rot, seq.object_trans).mean(1)
    left = seq.left_verts.copy()
    left[0::2] += (centre - left.mean(1))[0::2, None]  # the blob is centred on its mean
    return dataclasses.replace(seq, left_verts=left, left_valid=np.ones(num_frames, bool))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    seq = deep_sequence()
    scene = build_scene("cube", tmp_path_factory.mktemp("rescue"), sequence=seq,
                        progress=False)
    ref = compute_labels(seq, scene, backend="reference", progress=False)
    return seq, scene, ref


def test_deep_frames_are_settled_in_the_batch_call(setup):
    """Every row of a sunk blob is deeper than the grid certifies; the batch call brute-forces
    them all (`stages.settle`), with the float64 reference's labels, and no frame goes to the
    host."""
    seq, scene, ref = setup
    ex = MjxExecutor(seq, scene, ContactParams(), batch=6, device="cpu")
    out, meta = drive(ex, progress=False)
    assert meta["fallback_frames"] == 0
    assert out["left_contact"][0::2].all()  # every vertex of a sunk blob is in contact
    assert np.array_equal(out["left_contact"], ref.left_contact)
    assert np.array_equal(out["right_contact"], ref.right_contact)
    assert np.array_equal(out["object_contact"], ref.object_contact)
    for key in ("left_dist", "right_dist"):
        a, b = out[key], getattr(ref, key)
        assert np.array_equal(np.isfinite(a), np.isfinite(b)), key
        fin = np.isfinite(b)
        assert np.max(np.abs(a[fin] - b[fin])) < 2e-6, key  # float32 on the device
    for key in ("left_force", "right_force", "object_force"):  # forces of up to ~1 kN, float32
        assert np.allclose(out[key], getattr(ref, key), rtol=1e-4, atol=1e-3), key


def test_the_grid_leaves_the_deep_rows_uncertain(setup):
    """Not vacuous: before `settle`, the sunk blob's rows are uncertain (deeper than the grid
    certifies), in every deep frame."""
    import jax.numpy as jnp

    seq, scene, _ = setup
    ex = MjxExecutor(seq, scene, ContactParams(), batch=6, device="cpu")
    lv, rv, lval, rval, arti, rot, trans, params = ex.args(0, 6, 6)
    st = frame_stages.initial_state(*(jnp.asarray(a) for a in (lv, rv, lval, rval, arti, rot,
                                                               trans)), params, ex.zone[0],
                                    ex.zone[1])
    for stage in frame_stages.STAGES[:2]:
        st = frame_stages.batched(stage)(ex.sa, st)
    n = np.asarray(st.candidates.brute).sum(1)
    assert (n[0::2] >= 32).all(), n  # the whole sunk blob (42 rows in a frame)


def test_mask_candidate_bound_covers_the_device_count(setup):
    """The host counts that size the object mask (`mask_candidate_counts`, in whole tiles) are
    at least the device's slots in every frame, and the bound they give at the batch fits the packed list,
    so the first batch needs no rerun."""
    import jax

    from egophi.sim.label.backends.mjx import compiled_labeller
    from egophi.sim.label.hand_mask import TILE
    from egophi.sim.label.inputs import mask_candidate_bound, mask_candidate_counts
    from egophi.sim.label.scene_tables import scene_object

    seq, scene, _ = setup
    B = 3
    ex = MjxExecutor(seq, scene, ContactParams(), batch=B, device="cpu")
    assert ex.num_object_verts > 512  # the cube takes the bounded path
    counts = mask_candidate_counts(scene_object(scene), seq, ContactParams().tau)
    bound = mask_candidate_bound(scene_object(scene), seq, ContactParams().tau, B)
    slots = -(-counts // TILE) * TILE  # each frame's candidates fill whole tiles
    assert bound == max(-(-int(slots[lo:lo + B].sum(0).max()) // B) for lo in (0, 3))
    assert 0 < bound <= ex.zone[1]
    for lo in (0, 3):
        call = jax.device_put(ex.args(lo, lo + B, B), ex.dev)
        out = jax.device_get(compiled_labeller(ex.sa, call, ex.zone, ex.dev)(ex.sa, *call))
        assert np.all(out["num_obj"] <= slots[lo:lo + B].sum(1))
        assert out["num_obj"].sum() > 0 and not out["overflow"].any()
    far = dataclasses.replace(seq, left_verts=seq.left_verts + 1.0, right_verts=seq.right_verts + 1.0)
    assert mask_candidate_bound(scene_object(scene), far, ContactParams().tau) == 0


def test_parts_welded_at_a_seam_are_settled_on_the_device(tmp_path):
    """The ARCTIC fixture's box: two closed boxes (base, lid) touching along a plane, so the
    seam's edges weld into non-manifold ones whose pseudo-normal sums both boxes' faces. A hand
    vertex just inside the lid's side plane, below the seam, then has an equally close triangle
    that disagrees on the side; the winding number must decide it on the device (no frame to
    the host), with the reference's labels."""
    from egophi.sim.bench.core import run_reference
    from egophi.sim.bench.sources import arctic_fixture_sets
    from egophi.sim.label.backends.mjx import label_sequence

    frames = arctic_fixture_sets(24, tmp_path / "fixture")[0].frames
    seq = frames.sequence.slice(0, 24)
    frames = dataclasses.replace(frames, sequence=seq)
    scene = build_scene(frames.object, tmp_path / "scene", sequence=seq, progress=False)
    ref = run_reference(frames, ContactParams())
    out, meta = label_sequence(seq, scene, ContactParams(), batch=24, device="cpu",
                               progress=False)
    assert meta["fallback_frames"] == 0
    assert int(out["right_contact"].sum()) > 0 and int(out["object_contact"].sum()) > 0
    for key in ("left_contact", "right_contact", "object_contact"):
        assert np.array_equal(out[key], ref[key]), key
    for key in ("left_dist", "right_dist"):
        a, b = out[key], ref[key]
        assert np.array_equal(np.isfinite(a), np.isfinite(b)), key
        fin = np.isfinite(b)
        assert np.max(np.abs(a[fin] - b[fin])) < 2e-6, key  # float32 on the device
    for key in ("left_force", "right_force", "object_force"):  # up to ~1 kN, float32
        assert np.allclose(out[key], ref[key], rtol=1e-4, atol=1e-3), key
