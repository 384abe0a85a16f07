"""The `cpu` backend (exact part grids batched over frames, worker processes) against the float64 reference.

The contract (docs/DESIGN.md, "Exactness contract"): the same labels as `reference` up to float64
rounding: no vertex missed or added in the zone or in contact, depth equal to 1 nm, the object
mask identical, forces equal (direction too, except at exact ties between coincident faces,
the documented ambiguity). Cases: every built-in object, zoo meshes (slivers and fans, a 1 mm
plate, an open cup (winding rule), overlapping shells), deep penetration beyond the grid radius,
the ARCTIC fixture box (lid resting on its base: coincident faces), several workers and chunks; the chunk-wise object mask on hand copies that coincide in space.
"""

from __future__ import annotations

import numpy as np
import pytest

from egophi.sim.bench.frames import make_frames
from egophi.sim.formats.sequence import SIDES, Sequence
from egophi.sim.label.backends import cpu
from egophi.sim.label.compute import compute_labels
from egophi.sim.objects.load import list_builtin_objects, load_object
from egophi.sim.objects.zoo import zoo_object
from egophi.sim.physics.contact import ContactParams

PARAMS = ContactParams()


def _labels(seq, obj, **kw):
    out, meta = cpu.label_sequence(seq, PARAMS, obj=obj, progress=False, **kw)
    return out, meta


def _reference(seq, obj):
    from egophi.sim.label.backends.reference import label_sequence_reference

    return label_sequence_reference(seq, PARAMS, progress=False, obj=obj)[0]


def _assert_same(out, ref, ties_ok: bool = False):
    for s in SIDES:
        dt, dr = out[f"{s}_dist"], ref[f"{s}_dist"]
        assert np.array_equal(np.isfinite(dt), np.isfinite(dr)), f"{s}: zone differs"
        fin = np.isfinite(dr)
        assert np.max(np.abs(dt[fin] - dr[fin]), initial=0.0) <= 1e-9, f"{s}: depth differs"
        assert np.array_equal(out[f"{s}_contact"], ref[f"{s}_contact"]), f"{s}: contact differs"
        ft, fr = out[f"{s}_force"], ref[f"{s}_force"]
        mag = np.abs(np.linalg.norm(ft, axis=-1) - np.linalg.norm(fr, axis=-1))
        assert mag.max(initial=0.0) <= 1e-3, f"{s}: force magnitude differs"
        if not ties_ok:
            assert np.abs(ft - fr).max(initial=0.0) <= 1e-3, f"{s}: force differs"
    differ = out["object_contact"] != ref["object_contact"]
    if ties_ok:  # a tie may move a reaction to the other face's corners, and so its receivers
        receivers = np.any(out["object_force"] != 0, -1) != np.any(ref["object_force"] != 0, -1)
        differ &= ~receivers
    assert not differ.any(), "object mask differs"
    # Newton's third law per frame
    hand = sum(out[f"{s}_force"].astype(np.float64).sum(1) for s in SIDES)
    np.testing.assert_allclose(out["object_force"].astype(np.float64).sum(1), -hand, atol=1e-2)
    if not ties_ok:
        assert np.abs(out["object_force"] - ref["object_force"]).max(initial=0.0) <= 1e-2


@pytest.mark.parametrize("name", list_builtin_objects())
def test_builtins_equal_reference(name):
    obj = load_object(name)
    seq = make_frames(obj, 3, seed=5).sequence
    out, meta = _labels(seq, obj)
    _assert_same(out, _reference(seq, obj))
    assert meta["sign_rule"] == "pseudonormal"


@pytest.mark.parametrize("name", ["cad_link", "thin_plate", "open_cup", "two_shells"])
def test_zoo_equal_reference(name):
    obj = zoo_object(name)
    seq = make_frames(obj, 3, seed=2, hand_verts=778).sequence
    out, _ = _labels(seq, obj)
    _assert_same(out, _reference(seq, obj))


def test_deep_penetration_and_workers():
    """Hands pushed 25-45 mm into box_lid (beyond the grid radius delta = 20 mm: the exact
    per-part search), several worker processes and chunk sizes: the labels do not change."""
    obj = load_object("box_lid")
    frames = make_frames(obj, 4, seed=7, hand_verts=778)
    seq = frames.sequence
    centre = obj.pose(seq.object_arti, seq.object_rot, seq.object_trans).mean(1)  # (F, 3)
    lv = seq.left_verts + (centre[:, None] - seq.left_verts.mean(1, keepdims=True))
    deep = Sequence(object=obj.name, object_arti=seq.object_arti, object_rot=seq.object_rot,
                    object_trans=seq.object_trans, left_verts=lv, right_verts=seq.right_verts,
                    left_faces=seq.left_faces, right_faces=seq.right_faces, name="deep")
    ref = _reference(deep, obj)
    assert np.nanmin(np.where(np.isfinite(ref["left_dist"]), ref["left_dist"], 0)) < -0.025
    for workers, chunk in ((1, 1), (2, 3)):
        ex = cpu.CpuExecutor(deep, obj, PARAMS, workers=workers, chunk=chunk)
        from egophi.sim.label.driver import drive

        out, _ = drive(ex, progress=False)
        _assert_same(out, ref)


def test_coincident_faces_arctic_box(tmp_path):
    """The ARCTIC fixture box (lid resting on its base, coincident faces, millimetres): masks
    and depths exact; at exact ties only the force direction may be the other face's."""
    from egophi.sim.datasets.fixtures.arctic import write_box_template

    obj = load_object(str(write_box_template(tmp_path / "box")))
    seq = make_frames(obj, 4, seed=1, hand_verts=778).sequence
    out, _ = _labels(seq, obj)
    _assert_same(out, _reference(seq, obj), ties_ok=True)


def test_label_command_cpu_without_scene(tmp_path):
    """`egophi-sim label --backend cpu` needs no scene and writes the reference's labels."""
    from egophi.sim.cli import main
    from egophi.sim.formats.labels import read_labels
    from egophi.sim.formats.sequence import write_sequence

    obj = load_object("cube")
    seq = make_frames(obj, 2, seed=3).sequence
    write_sequence(tmp_path / "s.npz", seq)
    assert main(["label", "--sequence", str(tmp_path / "s.npz"), "--out", str(tmp_path / "o"),
                 "--backend", "cpu", "--no-progress"]) in (0, None)
    got = read_labels(tmp_path / "o" / "labels" / "s.npz")
    ref = compute_labels(seq, None, backend="reference", progress=False)
    assert got.meta["backend"] == "cpu"
    for s in SIDES:
        assert np.array_equal(got.hand(s)[1], ref.hand(s)[1])
    assert np.array_equal(got.object_contact, ref.object_contact)


def test_invalid_frames_equal_reference():
    """A hand marked invalid in some frames (vertices there are garbage): same labels."""
    obj = load_object("box_lid")
    seq = make_frames(obj, 4, seed=9).sequence
    rv = seq.right_verts.copy()
    rv[1] = np.nan  # never read
    valid = np.array([True, False, True, False])
    bad = Sequence(object=obj.name, object_arti=seq.object_arti, object_rot=seq.object_rot,
                   object_trans=seq.object_trans, left_verts=seq.left_verts, right_verts=rv,
                   left_faces=seq.left_faces, right_faces=seq.right_faces, right_valid=valid,
                   name="invalid")
    out, _ = _labels(bad, obj)
    _assert_same(out, _reference(bad, obj))
    assert not out["right_contact"][~valid].any()


def test_chunk_mask_keeps_coinciding_hand_copies_apart():
    """`cpu_mask.object_contact` labels every hand of a chunk at once: copies of one hand posed
    at the same place in several frames (and the other hand over it) must not see each other:
    each frame's mask equals `object_contact_reference` of that frame alone."""
    from egophi.sim.label.backends.cpu_mask import hand_closed, object_contact
    from egophi.sim.physics.contact import object_contact_reference

    obj = load_object("box_lid")
    seq = make_frames(obj, 6, seed=5, hand_verts=778).sequence
    posed = obj.pose(seq.object_arti, seq.object_rot, seq.object_trans)
    order = np.array([0, 0, 1, 0, 2, 2])  # frames 0, 1, 3 hold the same object pose and hand
    ov = posed[order]
    lv = np.asarray(seq.left_verts, np.float64)[order]
    rv = np.asarray(seq.right_verts, np.float64)[order].copy()
    rv[1] += lv[1].mean(0) - rv[1].mean(0)  # the right hand of frame 1 over its left hand
    lf, rf = np.asarray(seq.left_faces), np.asarray(seq.right_faces)
    got = np.zeros(ov.shape[:2], bool)
    object_contact(ov, got, [(np.arange(6), lv, lf, hand_closed(lf, lv.shape[1])),
                             (np.arange(6), rv, rf, hand_closed(rf, rv.shape[1]))], PARAMS.tau)
    for f in range(6):
        want = object_contact_reference(ov[f], np.zeros(len(ov[f]), bool),
                                        [(lv[f], lf), (rv[f], rf)], PARAMS.tau)
        assert np.array_equal(got[f], want), f
    assert got.any(1).sum() >= 3  # the frames touch
