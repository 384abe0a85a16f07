"""`egophi-sim label`: outputs, resume, and bad input (exit 2, one stderr line, no file)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from egophi.sim import cli
from egophi.sim.formats.labels import read_labels
from egophi.sim.formats.sequence import Sequence, write_sequence
from egophi.sim.objects.load import load_object


def _small_sequence(num_frames=3, seed=0, name="cube") -> Sequence:
    """A 42-vertex blob touching the cube's top face (left) and a far right hand."""
    obj = load_object(name)
    lo, hi = obj.verts.min(0), obj.verts.max(0)
    ico = trimesh.creation.icosphere(subdivisions=1)
    v = np.asarray(ico.vertices) * 0.01
    f = np.asarray(ico.faces, np.int64)
    rng = np.random.default_rng(seed)
    centre = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), hi[2]])
    left = np.stack([v + centre + [0, 0, rng.uniform(-0.004, 0.004)] for _ in range(num_frames)])
    return Sequence(object=name, object_arti=np.zeros(num_frames),
                    object_rot=np.zeros((num_frames, 3)), object_trans=np.zeros((num_frames, 3)),
                    left_verts=left, right_verts=left + 3.0, left_faces=f, right_faces=f)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    from egophi.sim.scene.build import build_scene

    root = tmp_path_factory.mktemp("label_cli")
    seqs = root / "sequences"
    for i in range(2):
        write_sequence(seqs / f"seq{i}.npz", _small_sequence(seed=i))
    # the scene keeps every vertex (no culling), so other sequences of this hand fit it
    build_scene("cube", root / "scene", sequence=_small_sequence(), cull=False, progress=False)
    build_scene("box_lid", root / "scene_box", sequence=_small_sequence(name="box_lid"),
                cull=False, progress=False)
    return root


def _label(ws, *extra, out="out", seq=None):
    argv = ["label", "--scene", str(ws / "scene"), "--sequence", str(seq or ws / "sequences"),
            "--out", str(ws / out), "--no-progress", *extra]
    return cli.main(argv)


@pytest.mark.slow
def test_mjx_cli_matches_reference(workspace):
    """The default backend through the CLI (one MJX compile, ~20 s on CPU)."""
    assert _label(workspace, "--backend", "mjx", "--device", "cpu", "--batch", "2",
                  out="out_mjx") == 0
    assert _label(workspace, "--backend", "reference", out="ref_mjx") == 0
    for seq in ("seq0", "seq1"):
        lab = read_labels(workspace / "out_mjx" / "labels" / f"{seq}.npz")
        ref = read_labels(workspace / "ref_mjx" / "labels" / f"{seq}.npz")
        assert lab.meta["backend"] == "mjx" and lab.meta["device"] == "cpu"
        np.testing.assert_allclose(lab.left_dist, ref.left_dist, atol=1e-5)
        np.testing.assert_array_equal(lab.left_contact, ref.left_contact)


@pytest.mark.parametrize("gpu, device, want", [(False, "auto", "cpu"), (True, "cpu", "cpu")])
def test_default_backend_is_auto(workspace, capsys, monkeypatch, gpu, device, want):
    """No --backend: `auto`, resolved once (registry.resolve) to cpu where JAX sees no GPU or
    --device cpu is asked; the device line says so, the label file names the backend that ran,
    and no scene is needed for it."""
    from egophi.sim.core import devices
    from egophi.sim.label.backends import registry

    monkeypatch.setattr(devices, "jax_sees_gpu", lambda: gpu)
    parser = cli.build_parser()
    assert parser.parse_args(["label", "--sequence", "s", "--out", "o"]).backend == registry.AUTO
    seq = workspace / "sequences" / "seq0.npz"
    out = workspace / f"auto_{gpu}"
    assert cli.main(["label", "--sequence", str(seq), "--out", str(out), "--no-progress",
                     "--device", device]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("device:"))
    assert line.startswith("device: cpu (") and f"[--backend {want} (auto:" in line
    assert read_labels(out / "labels" / "seq0.npz").meta["backend"] == want


def test_knn_needs_mjx(workspace, capsys):
    assert _label(workspace, "--backend", "cpu", "--candidates", "knn", out="knn") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--candidates knn needs --backend mjx" in err[0]
    assert not (workspace / "knn").exists()


def test_labels_a_directory_and_resume_skips(workspace, capsys):
    assert _label(workspace, "--backend", "cpu") == 0
    files = sorted((workspace / "out" / "labels").iterdir())
    assert [f.name for f in files] == ["seq0.npz", "seq1.npz"]
    lab = read_labels(files[0])
    assert lab.left_force.shape == (3, 42, 3) and lab.object_force.shape[1] == 602
    assert lab.left_contact.any() and not lab.right_contact.any()
    assert lab.meta["backend"] == "cpu" and lab.meta["sequence"] == "seq0"
    assert lab.meta["k"] == 5000.0 and lab.meta["delta"] == 0.02 and lab.meta["tau"] == 0.0025
    # matches the reference backend
    assert _label(workspace, "--backend", "reference", out="ref") == 0
    ref = read_labels(workspace / "ref" / "labels" / "seq0.npz")
    np.testing.assert_allclose(lab.left_dist, ref.left_dist, atol=1e-5)
    np.testing.assert_array_equal(lab.left_contact, ref.left_contact)
    # resume: finished sequences are skipped (files untouched) unless --overwrite
    stamp = [f.stat().st_mtime_ns for f in files]
    os.utime(files[0], ns=(1, 1))
    assert _label(workspace, "--backend", "cpu") == 0
    assert files[0].stat().st_mtime_ns == 1 and files[1].stat().st_mtime_ns == stamp[1]
    assert _label(workspace, "--backend", "reference", "--overwrite") == 0
    assert files[0].stat().st_mtime_ns > 1
    assert read_labels(files[0]).meta["backend"] == "reference"
    assert not [p for p in (workspace / "out" / "labels").iterdir() if p.name.startswith(".")]


def _bad_sequences(ws):
    good = _small_sequence()
    nan = good.left_verts.copy()
    nan[1, 3] = np.nan
    arrays = good.arrays()
    bad = ws / "bad"
    bad.mkdir(exist_ok=True)
    np.savez(bad / "nan.npz", **{**arrays, "left_verts": nan})
    np.savez(bad / "count.npz", **{**arrays, "left_verts": good.left_verts[:, :20],
                                   "left_faces": good.left_faces[good.left_faces.max(1) < 20]})
    np.savez(bad / "other.npz", **{**arrays, "object": np.array("box_lid")})
    return bad


@pytest.mark.parametrize("case, needle", [("nan", "not finite"), ("count", "vertices"),
                                          ("other", "scene's object"), ("missing", "not found")])
def test_bad_input_exits_2_with_one_line(workspace, case, needle):
    bad = _bad_sequences(workspace)
    path = bad / f"{case}.npz"
    out = workspace / f"out_{case}"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    r = subprocess.run([sys.executable, "-m", "egophi.sim.cli", "label", "--scene",
                        str(workspace / "scene"), "--sequence", str(path), "--out", str(out),
                        "--backend", "cpu", "--no-progress"],
                       capture_output=True, text=True, env=env, timeout=300)
    # MJX's optional warp import and PyOpenGL's accelerate notice are third-party chatter
    # printed at import time, not ours
    lines = [ln for ln in r.stderr.splitlines()
             if ln.strip() and "warp" not in ln and "OpenGL_accelerate" not in ln]
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1, lines
    assert lines[0].startswith("egophi-sim: error: ") and needle in lines[0]
    assert str(path) in lines[0] or path.name in lines[0]
    assert not (out / "labels" / f"{case}.npz").exists()


def test_directory_with_bad_sequences_continues_and_fails_at_the_end(workspace, capsys):
    bad = _bad_sequences(workspace)
    write_sequence(bad / "good.npz", _small_sequence(seed=5))
    rc = _label(workspace, "--backend", "cpu", seq=bad, out="out_mixed")
    err = capsys.readouterr().err
    assert rc == 2
    assert (workspace / "out_mixed" / "labels" / "good.npz").is_file()
    for name in ("nan", "count", "other"):
        assert not (workspace / "out_mixed" / "labels" / f"{name}.npz").exists()
        assert f"{name}.npz" in err
    assert "3 of 4 sequence(s) failed" in err


def test_scene_required_and_bad_options(workspace, capsys):
    seq = workspace / "sequences" / "seq0.npz"
    assert cli.main(["label", "--sequence", str(seq), "--out", str(workspace / "x"),
                     "--backend", "mjx"]) == 2
    assert "--scene is required" in capsys.readouterr().err
    assert _label(workspace, "--batch", "0", seq=seq, out="y") == 2
    assert "--batch" in capsys.readouterr().err
    assert cli.main(["label", "--sequence", str(workspace / "empty_dir_missing"), "--out",
                     str(workspace / "z"), "--backend", "reference"]) == 2
    # a scene built for another object
    assert cli.main(["label", "--scene", str(workspace / "scene_box"), "--sequence", str(seq),
                     "--out", str(workspace / "w"), "--backend", "cpu"]) == 2
    assert "does not match the scene" in capsys.readouterr().err
    assert not (workspace / "w").exists() or not any((workspace / "w").rglob("*.npz"))
