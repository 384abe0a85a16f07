"""The device rescue pass of `MjxExecutor`: uncertified frames brute-forced on the device.

The batch pass runs with no brute-force budget (`label.stages.BRUTE_ROWS` = 0), so every frame
with a hand deep inside the cube (rows the grid cannot certify) is flagged. The rescue pass
must settle each of them on the device, with the float64 reference's labels, and send none to
the host; with the rescue off the same frames go to the host reference.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from egophi.sim.formats.label_schema import ARRAY_KEYS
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


def _run(seq, scene, rescue: bool, monkeypatch):
    monkeypatch.setattr(frame_stages, "BRUTE_ROWS", 0)  # read when the labeller is traced
    ex = MjxExecutor(seq, scene, ContactParams(), batch=6, device="cpu", rescue=rescue)
    return drive(ex, progress=False)


def test_rescue_settles_deep_frames_on_the_device(setup, monkeypatch):
    seq, scene, ref = setup
    out, meta = _run(seq, scene, True, monkeypatch)
    assert meta["fallback_frames"] >= 3  # the deep frames at least: not vacuous
    assert meta["rescued_frames"] == meta["fallback_frames"]
    assert meta["reference_frames"] == 0
    assert np.array_equal(out["left_contact"], ref.left_contact)
    assert np.array_equal(out["right_contact"], ref.right_contact)
    assert np.array_equal(out["object_contact"], ref.object_contact)
    assert out["left_contact"][0::2].all()  # every vertex of a sunk blob is in contact
    for key in ("left_dist", "right_dist"):
        a, b = out[key], getattr(ref, key)
        assert np.array_equal(np.isfinite(a), np.isfinite(b)), key
        fin = np.isfinite(b)
        assert np.max(np.abs(a[fin] - b[fin])) < 2e-6, key  # float32 on the device
    for key in ("left_force", "right_force", "object_force"):  # forces of up to ~1 kN, float32
        assert np.allclose(out[key], getattr(ref, key), rtol=1e-4, atol=1e-3), key


def test_without_rescue_the_host_reference_takes_them(setup, monkeypatch):
    seq, scene, ref = setup
    out, meta = _run(seq, scene, False, monkeypatch)
    assert meta["fallback_frames"] >= 3
    assert "rescued_frames" not in meta or meta["rescued_frames"] == 0
    flagged = np.zeros(len(seq.object_arti), bool)
    flagged[0::2] = True  # the deep frames are flagged, and get the reference's labels bitwise
    for key in ARRAY_KEYS:
        assert out[key][flagged].tobytes() == np.asarray(getattr(ref, key))[flagged].tobytes(), key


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
                               progress=False, rescue=False)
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
