"""The `cpu` backend (exact part grids batched over frames, threads) against the float64 reference.

The contract (docs/DESIGN.md, "Exactness contract"): the same labels as `reference` up to float64
rounding: no vertex missed or added in the zone or in contact, depth equal to 1 nm, the object
mask identical, forces equal (direction too, except at exact ties between coincident faces,
the documented ambiguity). Cases: every built-in object, zoo meshes (slivers and fans, a 1 mm
plate, an open cup (winding rule), overlapping shells), deep penetration beyond the grid radius,
the ARCTIC fixture box (lid resting on its base: coincident faces), several threads and chunks.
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


def test_deep_penetration_and_threads():
    """Hands pushed 25-45 mm into box_lid (beyond the grid radius delta = 20 mm: the exact
    per-part search), several threads and chunk sizes: the labels do not change."""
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
    for threads, chunk in ((1, 1), (2, 3)):
        ex = cpu.CpuExecutor(deep, obj, PARAMS, workers=threads, chunk=chunk)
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
