"""The object mask's packed candidate list (`object_mask`): per-frame budgets, overflow, reruns."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from egophi.sim.formats.label_schema import ARRAY_KEYS
from egophi.sim.label import zones as zone_sizes
from egophi.sim.label.backends import mjx as backend_mjx
from egophi.sim.label.backends.mjx import MjxExecutor, compiled_labeller
from egophi.sim.label.driver import drive
from egophi.sim.physics.contact import ContactParams
from egophi.sim.scene.build import build_scene


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from test_rescue import deep_sequence

    seq = deep_sequence()
    scene = build_scene("cube", tmp_path_factory.mktemp("mask"), sequence=seq, progress=False)
    return seq, scene


def test_a_full_list_flags_the_frames_it_cuts(setup):
    """With too few slots, the frames whose candidates come after the list is full are flagged
    (`overflow`); the frames before them get the same masks as with room for all."""
    seq, scene = setup
    ex = MjxExecutor(seq, scene, ContactParams(), batch=6, device="cpu")
    call = jax.device_put(ex.args(0, 6, 6), ex.dev)
    full = jax.device_get(compiled_labeller(ex.sa, call, (ex.zone[0], ex.num_object_verts),
                                            ex.dev)(ex.sa, *call))
    assert not full["overflow"].any()
    # slots for a sixth of the batch's tests: the list fills up within the first few frames
    small = max(1, int(full["num_obj"].sum()) // 6 // 6)
    cut = jax.device_get(compiled_labeller(ex.sa, call, (ex.zone[0], small), ex.dev)(ex.sa, *call))
    assert cut["overflow"].any() and not cut["overflow"].all()
    first = int(np.argmax(cut["overflow"]))
    assert cut["overflow"][first:].all()  # frame-major packing: every later frame is cut too
    ok = ~cut["overflow"]
    assert np.array_equal(cut["object_contact"][ok], full["object_contact"][ok])
    assert np.array_equal(cut["num_obj"], full["num_obj"])


def test_the_driver_reruns_an_overflowing_batch(setup, monkeypatch):
    """Started far too small, the driver grows `max_obj` and reruns: the labels are those of a
    start that fits, bitwise."""
    seq, scene = setup
    params = ContactParams()
    fits, meta_fits = drive(MjxExecutor(seq, scene, params, batch=6, device="cpu"), False)
    zone_sizes._ZONE_SEEN.clear()
    monkeypatch.setattr(backend_mjx, "start_zone",
                        lambda sa, *a, **k: (zone_sizes.remembered_zone(sa)[0], 4))
    small, meta = drive(MjxExecutor(seq, scene, params, batch=6, device="cpu"), False)
    assert meta["zone_reruns"] > meta_fits["zone_reruns"]
    assert meta["max_obj"] > 4
    for key in ARRAY_KEYS:
        assert small[key].tobytes() == fits[key].tobytes(), key


def test_host_candidate_counts_are_the_boxes_by_definition():
    """`mask_candidate_counts` (vectorised per axis, the executor's set-up cost) counts, per
    frame and hand, the object vertices in the valid hand's box grown by tau, in the object frame:
    the definition written out frame by frame."""
    from egophi.sim.bench.frames import make_frames
    from egophi.sim.core.rotation import axis_angle_to_matrix
    from egophi.sim.label.inputs import hand_sets, mask_candidate_counts, object_pose_inputs
    from egophi.sim.objects.load import load_object

    obj = load_object("box_lid")
    seq = make_frames(obj, 12, seed=3, hand_verts=778).sequence
    seq.right_valid[::3] = False
    tau = 0.0025
    got = mask_candidate_counts(obj, seq, tau, chunk=5)
    arti, rot, trans = object_pose_inputs(seq)
    hands, _ = hand_sets(seq)
    for f in range(seq.num_frames):
        ov = obj.pose(arti[f:f + 1], np.zeros((1, 3)), np.zeros((1, 3)))[0]
        R = axis_angle_to_matrix(rot[f:f + 1])[0]
        for i, side in enumerate(("left", "right")):
            verts, _, valid = hands[side]
            h = (verts[f] - trans[f]) @ R
            box = np.all((ov >= h.min(0) - tau) & (ov <= h.max(0) + tau), 1)
            assert got[f, i] == (box.sum() if valid[f] else 0), (f, side)
    assert got[:, 1].max() > 0 and (got[::3, 1] == 0).all()
