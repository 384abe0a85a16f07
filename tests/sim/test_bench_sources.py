"""`bench --frames-from` / `--arctic-fixture`: realistic frame sets (sequences concatenated per
object, cut or repeated to --frames, absent hands moved away) and their rows in the report."""

from __future__ import annotations

import json

import numpy as np
import pytest

from egophi.sim.bench.frames import make_frames
from egophi.sim.bench.sources import AWAY_M, load_frame_sets
from egophi.sim.core.errors import InputError
from egophi.sim.formats.sequence import write_sequence
from egophi.sim.objects.load import load_object


def _write(path, frames, seed, absent=()):
    seq = make_frames(load_object("cube"), frames, seed=seed).sequence
    valid = np.ones(frames, bool)
    valid[list(absent)] = False
    write_sequence(path, seq.replace(left_valid=valid))
    return seq


def test_sets_concatenate_cut_and_repeat(tmp_path):
    d = tmp_path / "seqs"
    d.mkdir()
    a = _write(d / "a.npz", 3, 0, absent=[1])
    b = _write(d / "b.npz", 4, 1)
    (one,) = load_frame_sets([d], 5)
    assert (one.source, one.distinct, one.sequences) == ("seq:seqs", 5, ["a", "b"])
    got = one.frames.sequence
    assert got.num_frames == 5 and np.all(got.left_valid)  # every hand present
    np.testing.assert_array_equal(got.right_verts[:3], a.right_verts)
    np.testing.assert_array_equal(got.right_verts[3:], b.right_verts[:2])
    np.testing.assert_allclose(got.left_verts[1], a.left_verts[1] + [0, 0, AWAY_M])  # absent
    np.testing.assert_array_equal(got.left_verts[0], a.left_verts[0])
    (rep,) = load_frame_sets([d / "a.npz"], 8)  # 3 distinct frames repeated to 8
    assert rep.distinct == 3 and rep.frames.sequence.num_frames == 8
    np.testing.assert_array_equal(rep.frames.sequence.right_verts[6], a.right_verts[0])
    with pytest.raises(InputError, match="no such"):
        load_frame_sets([tmp_path / "nope"], 4)


def test_bench_realistic_rows(tmp_path, capsys):
    """One process: a sequence file and the ARCTIC fixture, scored against the reference."""
    from egophi.sim.cli import main

    _write(tmp_path / "s.npz", 3, 2, absent=[0])
    out = tmp_path / "b"
    rc = main(["bench", "--backends", "reference", "cpu", "--frames", "4", "--axes", "none",
               "--frames-from", str(tmp_path / "s.npz"), "--arctic-fixture", "--no-progress",
               "--out", str(out)])
    assert rc == 0
    doc = json.loads((out / "bench.json").read_text())
    rows = {(p["frames_source"], p["setting"]["backend"]): p for p in doc["points"]}
    assert set(rows) == {(s, b) for s in ("seq:s", "arctic-fixture") for b in ("reference", "cpu")}
    # the C backends label the distinct frames only (the error frames)
    assert rows["seq:s", "cpu"]["distinct_frames"] == 3 and rows["seq:s", "cpu"]["frames"] == 3
    fix = rows["arctic-fixture", "cpu"]
    assert fix["object"] == "box" and fix["num_hand_verts"] == 778
    assert fix["errors"]["hand_f1"] == 1.0 and fix["errors"]["num_zone"] > 0
    table = (out / "table.txt").read_text()
    assert "seq:s " in table and "arctic-fixture" in table
    assert "device: cpu (" in capsys.readouterr().out


def test_repeated_frames_are_labelled_as_such():
    import dataclasses

    from egophi.sim.bench.core import BenchPoint
    from egophi.sim.bench.report import format_table
    from egophi.sim.bench.settings import BenchSetting

    p = BenchPoint(object="box_lid", num_object_verts=1, num_hand_verts=1,
                   setting=BenchSetting("mjx-gpu"), frames=4096, frames_per_s=1.0,
                   frames_source="synth:ds", distinct_frames=128)
    assert "synth:ds 128/4096" in format_table([p])
    assert "synth:ds " in format_table([dataclasses.replace(p, distinct_frames=4096)])
    assert "128/" not in format_table([dataclasses.replace(p, distinct_frames=4096)])
