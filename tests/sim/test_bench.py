"""`egophi-sim bench`: frame generator, error metrics, Pareto front and the quick CLI path."""

from __future__ import annotations

import dataclasses
import functools
import json

import numpy as np
import pytest
import trimesh

from egophi.sim import bench
from egophi.sim.bench.frames import (
    MANO_VERTS,
    edge_split,
    make_frames,
    midpoint_subdivide,
    upsample_object,
)
from egophi.sim.objects.load import load_object
from egophi.sim.physics.contact import ContactParams
from egophi.sim.physics.reference import reference_query

PARAMS = ContactParams()
SURFACE_TOL = 1e-12  # m: midpoint subdivision keeps every new vertex on the old surface


def test_midpoint_subdivide_keeps_the_surface_closed_and_in_place():
    obj = load_object("cube")
    v, f, (parts,) = midpoint_subdivide(obj.verts, obj.faces, [obj.parts])
    assert len(f) == 4 * len(obj.faces)
    assert len(v) == obj.num_verts + len(obj.faces) * 3 // 2  # closed mesh: E = 3T/2
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    old = trimesh.Trimesh(obj.verts, obj.faces, process=False)
    assert mesh.volume == pytest.approx(old.volume, rel=1e-12)
    q = reference_query(v[obj.num_verts:], obj.verts, obj.faces)
    assert np.max(np.abs(q.dist)) < SURFACE_TOL
    assert parts.shape == (len(v),)


def test_upsample_object_reaches_about_the_target():
    obj = upsample_object(load_object("waffle_iron"), 8000)
    assert 6000 < obj.num_verts < 10000
    assert obj.name.startswith("waffle_iron_v")
    assert obj.parts.shape == (obj.num_verts,) and set(np.unique(obj.parts)) == {0, 1}
    assert upsample_object(load_object("cube"), 10).num_verts == load_object("cube").num_verts


def test_edge_split_makes_a_closed_mano_sized_hand():
    from egophi.sim.hands.load import builtin_hand

    hand = builtin_hand("right")
    split = edge_split(np.asarray(hand.v_template), hand.faces, MANO_VERTS - hand.num_verts)
    assert split.num_verts == MANO_VERTS
    assert len(split.faces) == len(hand.faces) + 2 * (MANO_VERTS - hand.num_verts)
    verts = split.apply(np.asarray(hand.v_template)[None])[0]
    mesh = trimesh.Trimesh(verts, split.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    old = trimesh.Trimesh(hand.v_template, hand.faces, process=False)
    assert mesh.volume == pytest.approx(old.volume, rel=1e-9)


def test_frames_are_seeded_and_contact_rich():
    obj = load_object("box_lid")
    a = make_frames(obj, 24, seed=3)
    b = make_frames(obj, 24, seed=3)
    c = make_frames(obj, 24, seed=4)
    np.testing.assert_array_equal(a.sequence.right_verts, b.sequence.right_verts)
    assert not np.allclose(a.sequence.right_verts, c.sequence.right_verts)
    assert a.sequence.left_verts.shape == (24, 634, 3)
    ref = bench.run_reference(a, PARAMS)
    dist = np.concatenate([ref["left_dist"], ref["right_dist"]])
    # a mix: penetrating, touching/in-zone and far vertex-frames all occur
    assert np.sum(dist < -0.002) > 100
    assert np.sum((dist > 0) & np.isfinite(dist)) > 100
    assert np.mean(~np.isfinite(dist)) > 0.3
    cats = np.concatenate([a.category["left"], a.category["right"]])
    assert len(np.unique(cats)) >= 3
    assert ref["object_contact"].any()


def test_label_errors_zero_against_itself_and_counts_a_known_shift():
    obj = load_object("cube")
    frames = make_frames(obj, 6, seed=1)
    ref = bench.run_reference(frames, PARAMS)
    k = PARAMS.spring_constant
    same = bench.label_errors(ref, ref, PARAMS.delta, PARAMS.tau, k)
    assert same.depth_p99_mm == 0 and same.depth_max_mm == 0 and same.force_rel_p99 == 0
    assert same.hand_f1 == 1 and same.object_f1 == 1 and same.num_zone > 0
    shifted = dict(ref)
    shifted["right_dist"] = np.where(np.isfinite(ref["right_dist"]), ref["right_dist"] + 1e-3,
                                     np.inf).astype(np.float32)
    err = bench.label_errors(shifted, ref, PARAMS.delta, PARAMS.tau, k)
    # every right-hand zone vertex (except those pushed past delta) is off by exactly 1 mm
    assert err.depth_max_mm == pytest.approx(1.0, abs=1e-3)
    missing = dict(ref)
    missing["left_contact"] = np.zeros_like(ref["left_contact"])
    assert bench.label_errors(missing, ref, PARAMS.delta, PARAMS.tau, k).hand_f1 < 1


def test_f1_and_pareto_front():
    t = np.array([1, 1, 0, 0], bool)
    assert bench.f1_score(np.array([1, 0, 0, 0], bool), t) == pytest.approx(2 / 3)
    assert bench.f1_score(np.zeros(3, bool), np.zeros(3, bool)) == 1.0
    speed = np.array([10.0, 100.0, 50.0, 1000.0, np.nan])
    error = np.array([0.0, 0.1, 0.2, 5.0, 0.0])
    assert bench.pareto_front(speed, error).tolist() == [0, 1, 3]


def test_grid_varies_one_axis_at_a_time():
    grid = bench.make_grid(["mjx-cpu", "cpu", "reference"], [64, 256], quick=False)
    assert grid[0].backend == "reference"
    defaults = [g for g in grid if g.varied == "default"]
    assert {g.backend for g in defaults} == {"mjx-cpu", "cpu", "reference"}
    for g in grid:
        if g.varied not in ("default",):
            base = bench.BenchSetting(g.backend, batch=64)
            diff = [f for f in ("coacd_threshold", "max_hull_verts", "refine", "cull", "max_pairs",
                                "num_near_verts", "batch", "dtype") if getattr(g, f) != getattr(base, f)]
            assert diff == [g.varied]
    assert not any(g.backend != "mjx-cpu" and g.varied != "default" for g in grid)  # host: no axes


def _run_cli(tmp_path, *extra):
    from egophi.sim.cli import main

    out = tmp_path / "bench"
    rc = main(["bench", "--quick", "--objects", "cube", "--frames", "8", "--no-progress",
               "--out", str(out), *extra])
    assert rc == 0
    return out, json.loads((out / "bench.json").read_text())


def test_quick_cli_writes_json_table_and_plot(tmp_path, capsys):
    """The C MuJoCo peer (`--peers mujoco`, on the bench's scene) beside the reference."""
    out, doc = _run_cli(tmp_path, "--backends", "reference", "--peers", "mujoco")
    assert doc["schema"] == "egophi-bench/1"
    assert doc["machine"]["cpu_count"] >= 1 and doc["config"]["frames"] == 8
    by = {p["setting"]["backend"]: p for p in doc["points"]}
    assert set(by) == {"mujoco", "reference"}
    ref = by["reference"]["errors"]
    assert ref["depth_p50_mm"] == 0 and ref["depth_p99_mm"] == 0 and ref["force_rel_p99"] == 0
    assert ref["hand_f1"] == 1 and ref["object_f1"] == 1
    c = by["mujoco"]
    for key in ("frames_per_s", "frames_per_s_with_write", "scene_build_s", "write_s",
                "host_rss_mb", "num_pieces", "kept_vertices"):
        assert c[key] is not None, key
    assert c["frames_per_s"] > 0
    # the cube is convex: C MuJoCo's broad phase + exact refinement is the reference
    assert c["errors"]["depth_p99_mm"] < 0.01 and c["errors"]["hand_f1"] > 0.99
    assert (out / "speed_vs_error.png").stat().st_size > 10_000
    assert (out / "table.txt").read_text().startswith("object")
    assert "mujoco" in capsys.readouterr().out


def test_mujoco_is_a_peer_now(tmp_path, capsys):
    """`--backends ... mujoco` (BENCHMARKS.md's older commands): one line naming `--peers
    mujoco`, exit 2, nothing written."""
    from egophi.sim.cli import main

    out = tmp_path / "moved"
    assert main(["bench", "--backends", "reference", "mujoco", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--peers mujoco" in err[0]
    assert main(["bench", "--backends", "nope", "--out", str(out)]) == 2
    assert "unknown 'nope'" in capsys.readouterr().err
    assert not out.exists()


def test_bad_input_is_an_input_error(tmp_path):
    from egophi.sim.cli import main

    assert main(["bench", "--objects", "no_such_object", "--out", str(tmp_path / "x"),
                 "--backends", "reference", "--no-progress"]) == 2
    assert not (tmp_path / "x").exists()
    assert main(["bench", "--axes", "bogus", "--out", str(tmp_path / "y")]) == 2


def test_bench_takes_every_object_spelling(tmp_path):
    """`--objects` takes what `--help` lists (`load_object`'s specs), not only built-ins: a zoo
    mesh labels, and the run-level check names a bad spec in one line."""
    from egophi.sim.bench.core import BenchConfig, run_bench
    from egophi.sim.core.errors import InputError

    cfg = BenchConfig(objects=("zoo:open_cup",), frames=2, backends=("reference",),
                      batches=(2,), repeats=1, quick=True, error_frames=2, axes={})
    points = run_bench(cfg, progress=False)
    assert [p.object for p in points] == ["open_cup"] and points[0].frames_per_s > 0
    with pytest.raises(InputError, match="--objects: .*zoo"):
        run_bench(dataclasses.replace(cfg, objects=("zoo:no_such_mesh",)), progress=False)


@pytest.mark.slow
def test_quick_cli_with_mjx_cpu(tmp_path):
    out, doc = _run_cli(tmp_path, "--backends", "mjx-cpu", "reference", "--axes", "refine",
                        "--batches", "8")
    pts = {(p["setting"]["backend"], p["label"]): p for p in doc["points"]}
    exact = pts[("mjx-cpu", "default")]
    raw = pts[("mjx-cpu", "refine=False")]
    assert exact["frames_per_s"] > 0 and exact["compile_s"] is not None
    assert exact["errors"]["depth_p99_mm"] < 0.5
    assert raw["errors"]["object_f1"] is None


def test_breakdown_times_the_stages_the_labeller_composes(tmp_path, monkeypatch):
    """`bench --breakdown` times the functions of `label.stages.STAGES`, the same functions the
    labeller of `compute_labels` (`label_frames_jax` -> `label_batch`) composes, in order."""
    import jax

    from egophi.sim.bench.report import format_breakdown, stage_breakdown
    from egophi.sim.bench.settings import BenchSetting
    from egophi.sim.label import stages as frame_stages
    from egophi.sim.label.backends.mjx import label_frames_jax
    from egophi.sim.label.backends.mjx_arrays import make_scene_arrays
    from egophi.sim.scene.build import build_scene

    calls = []

    def recording(fn):
        @functools.wraps(fn)  # keeps `on_batch` (the object mask runs on the whole batch)
        def stage(sa, st):
            calls.append(fn.__name__)
            return fn(sa, st)

        return stage

    names = [fn.__name__ for fn in frame_stages.STAGES]
    assert names == ["broad_phase", "candidates", "settle", "exact_query", "penalty", "reactions",
                     "object_mask_stage"]
    monkeypatch.setattr(frame_stages, "STAGES", tuple(map(recording, frame_stages.STAGES)))
    frames = make_frames(load_object("cube"), 2, seed=0)
    seq = frames.sequence
    scene = build_scene("cube", tmp_path / "scene", sequence=seq, progress=False)
    sa = make_scene_arrays(scene, seq.left_faces, seq.right_faces, seq.left_verts.shape[1],
                           seq.right_verts.shape[1], device=jax.devices("cpu")[0])
    f32 = np.float32
    jax.make_jaxpr(lambda *a: label_frames_jax(sa, *a))(
        seq.left_verts.astype(f32), seq.right_verts.astype(f32), seq.object_arti.astype(f32),
        seq.object_rot.astype(f32), seq.object_trans.astype(f32), PARAMS.resolved())
    assert calls == names  # the labeller: every stage once, in order
    calls.clear()
    row = stage_breakdown(frames, BenchSetting("mjx", batch=2), PARAMS, jax.devices("cpu")[0], 2,
                          tmp_path / "bench")
    assert list(row["stages"]) == [*names, "scatter"]
    assert calls[-len(names):] == names  # each stage timed alone, the patched functions
    assert all(s > 0 for s in row["stages"].values()) and row["full_s"] > 0
    assert row["stages_sum_s"] == sum(row["stages"].values())
    assert "exact_query" in format_breakdown([row])


def test_bench_reference_uses_the_objects_sign_rule():
    """On an open mesh (the winding-number rule) the bench's reference is the `reference`
    backend's labels, not the pseudo-normal rule's (which flips sides inside the open cup)."""
    from egophi.sim.bench.core import run_reference
    from egophi.sim.bench.frames import make_frames
    from egophi.sim.geometry.mesh_check import analyze_object
    from egophi.sim.label.backends.reference import reference_frames
    from egophi.sim.objects.load import load_object
    from egophi.sim.physics.contact import ContactParams

    obj = load_object("zoo:open_cup")
    assert analyze_object(obj).rule == "winding"
    frames = make_frames(obj, 3, seed=0, hand_verts=634)
    params = ContactParams()
    got = run_reference(frames, params)
    want = reference_frames(frames.sequence, obj, params, np.arange(3), "winding")
    for key in ("left_dist", "right_dist", "left_contact", "right_contact", "object_contact"):
        np.testing.assert_array_equal(np.asarray(got[key]), np.asarray(want[key]), err_msg=key)


@pytest.mark.parametrize("change", [{"dtype": "float64"}, {"refine": False}])
def test_direct_mjx_rows_label(tmp_path, change):
    """The bench rows that bypass `label_sequence` (`_direct_mjx`) label: float64 (x64 mode,
    the scene arrays' indices widened to int64: the loops' carries keep their int32 face ids)
    and refine off (MJX's raw sphere contacts: the scene arrays carry MJX's model)."""
    import jax

    from egophi.sim.bench.core import _direct_mjx, run_reference
    from egophi.sim.bench.settings import BenchSetting
    from egophi.sim.scene.build import build_scene

    frames = make_frames(load_object("cube"), 2, seed=0)
    scene = build_scene("cube", tmp_path / "scene", sequence=frames.sequence, progress=False)
    setting = BenchSetting("mjx-cpu", batch=2, **change)
    out, first, secs, _ = _direct_mjx(frames, scene, PARAMS, setting, jax.devices("cpu")[0], 1)
    V = frames.sequence.left_verts.shape[1]
    assert out["left_contact"].shape == (2, V) and first > 0 and len(secs) == 1
    if setting.refine:  # exact in float64 too
        ref = run_reference(frames, PARAMS)
        for key in ("left_contact", "right_contact", "object_contact"):
            np.testing.assert_array_equal(out[key], ref[key])
