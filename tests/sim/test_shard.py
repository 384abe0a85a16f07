"""Sharded labelling: frames over 2 XLA host devices and sequences over Ray workers.

Both must reproduce single-process labelling exactly (bitwise): frames are independent, and
each device / worker runs the same program on its share.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import trimesh

from egophi.sim.core.errors import InputError
from egophi.sim.formats.label_schema import ARRAY_KEYS
from egophi.sim.formats.labels import read_labels
from egophi.sim.formats.sequence import Sequence, write_sequence
from egophi.sim.label.backends.sharded import plan_frames, resolve_devices
from egophi.sim.label.compute import compute_labels
from egophi.sim.label.ray import label_shard, label_with_ray, shard_sequences, summarize

OBJECT = "cube"  # one convex piece: the cheapest scene to build and compile


def touching_sequence(num_frames: int = 5, seed: int = 0, name: str = "seq") -> Sequence:
    """Two 42-vertex blobs centred on random cube vertices (half inside); left absent in frame 1."""
    from egophi.sim.objects.load import load_object

    obj = load_object(OBJECT)
    rng = np.random.default_rng(seed)
    ico = trimesh.creation.icosphere(subdivisions=1)
    bv, bf = np.asarray(ico.vertices) * 0.012, np.asarray(ico.faces, np.int64)
    arti = np.zeros(num_frames)
    rot = rng.normal(0, 0.5, (num_frames, 3))
    trans = rng.normal(0, 0.1, (num_frames, 3))
    posed = obj.pose(arti, rot, trans)
    left = np.stack([bv + posed[f, rng.integers(obj.num_verts)] for f in range(num_frames)])
    right = np.stack([bv + posed[f, rng.integers(obj.num_verts)] for f in range(num_frames)])
    left_valid = np.ones(num_frames, bool)
    left_valid[1] = False
    return Sequence(object=OBJECT, object_arti=arti, object_rot=rot, object_trans=trans,
                    left_verts=left, right_verts=right, left_faces=bf, right_faces=bf,
                    left_valid=left_valid, right_valid=np.ones(num_frames, bool), name=name)


def assert_labels_equal(a, b):
    for key in ARRAY_KEYS:
        x, y = np.asarray(getattr(a, key)), np.asarray(getattr(b, key))
        assert x.shape == y.shape and x.dtype == y.dtype, key
        assert x.tobytes() == y.tobytes(), f"{key} differs (max |d| "\
            f"{np.max(np.abs(x.astype(float) - y.astype(float)), initial=0)})"


# ---------------------------------------------------------------------------------------------
# Pure pieces
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("F, D, b", [(5, 2, 2), (8, 2, 4), (1, 4, 16), (100, 3, 7), (0, 2, 4)])
def test_plan_frames_covers_every_frame_once(F, D, b):
    plan = plan_frames(F, D, b)
    covered = np.concatenate([np.arange(*plan.call_range(i)) for i in range(plan.num_calls)]
                             or [np.zeros(0, int)])
    np.testing.assert_array_equal(covered, np.arange(F))
    assert plan.call_frames == plan.per_device_batch * D
    assert plan.num_calls * plan.call_frames - F == plan.padded_frames
    assert 0 <= plan.padded_frames < plan.call_frames
    assert plan.per_device_batch <= b


def test_plan_frames_rejects_bad_counts():
    with pytest.raises(ValueError, match="positive"):
        plan_frames(4, 0, 2)


def test_shard_sequences_balances_sizes(tmp_path):
    sizes = [900, 100, 500, 500, 300, 200, 100]
    paths = []
    for i, s in enumerate(sizes):
        p = tmp_path / f"s{i}.npz"
        p.write_bytes(b"x" * s)
        paths.append(p)
    shards = shard_sequences(paths, 3)
    assert sorted(p for s in shards for p in s) == sorted(paths)  # each exactly once
    loads = [sum(p.stat().st_size for p in s) for s in shards]
    assert max(loads) - min(loads) <= 100
    assert shards == shard_sequences(paths, 3)  # deterministic
    assert len(shard_sequences(paths[:2], 8)) == 2 and shard_sequences([], 3) == []


def test_resolve_devices_rejects_what_is_not_there():
    import jax

    assert resolve_devices("auto") == list(jax.local_devices())
    assert resolve_devices(1) == list(jax.local_devices())[:1]
    with pytest.raises(InputError, match="asked for 99 devices"):
        resolve_devices(99)
    with pytest.raises(InputError, match="expected auto"):
        resolve_devices("tpu-ish")


# ---------------------------------------------------------------------------------------------
# Frames over 2 host devices (subprocess: XLA_FLAGS must be set before JAX starts)
# ---------------------------------------------------------------------------------------------

_TWO_DEVICE_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    import jax
    sys.path.insert(0, {tests!r})
    from test_shard import touching_sequence
    from egophi.sim.label.compute import ARRAY_KEYS, compute_labels
    from egophi.sim.scene.build import build_scene

    assert len(jax.devices()) == 2, jax.devices()
    seq = touching_sequence()
    scene = build_scene("cube", {scene!r}, sequence=seq, progress=False)
    # single device: 3 frames a call; sharded: 2 frames on each of 2 devices (3 padded frames)
    single = compute_labels(seq, scene, backend="mjx", batch=3, device="cpu", progress=False)
    sharded = compute_labels(seq, scene, backend="mjx", devices="auto", batch=2, progress=False)
    np.savez({out!r}, **{{"single_" + k: getattr(single, k) for k in ARRAY_KEYS}},
             **{{"sharded_" + k: getattr(sharded, k) for k in ARRAY_KEYS}})
    print(json.dumps({{k: sharded.meta[k] for k in ("num_devices", "per_device_batch",
                                                   "padded_frames", "backend")}}))
""")


# The test pays two MJX compiles (one-device jit, 2-device shard_map): ~25 s with LLVM at -O0,
# ~50 s (up to 2 min on busy cores) at the default level. Both paths get the same flags, so
# the bitwise argument holds at either level; the default level runs with --runslow.
FAST_COMPILE = "--xla_backend_optimization_level=0"


def run_on_two_devices(script: str, tmp_path, xla_opt: str = FAST_COMPILE, timeout: int = 300):
    """Run a script template on 2 XLA host devices: (its last stdout line as JSON, its npz)."""
    out = tmp_path / "out.npz"
    code = script.format(tests=os.path.dirname(__file__), scene=str(tmp_path / "scene"),
                         out=str(out))
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count=2 {xla_opt}",
           "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), np.load(out)


@pytest.mark.parametrize("xla_opt", [FAST_COMPILE, pytest.param("", marks=pytest.mark.slow)],
                         ids=["O0", "default"])
def test_sharded_labels_equal_single_device_bitwise(tmp_path, xla_opt):
    meta, z = run_on_two_devices(_TWO_DEVICE_SCRIPT, tmp_path, xla_opt)
    assert meta == {"num_devices": 2, "per_device_batch": 2, "padded_frames": 3, "backend": "mjx"}
    for key in ARRAY_KEYS:
        a, b = z[f"single_{key}"], z[f"sharded_{key}"]
        assert a.shape == b.shape and a.dtype == b.dtype, key
        assert a.tobytes() == b.tobytes(), key  # bitwise
    # the case is not vacuous: both hands touch, the invalid frame carries nothing
    assert z["single_left_contact"].any() and z["single_right_contact"].any()
    assert np.abs(z["single_object_force"]).sum() > 0
    assert not z["single_left_contact"][1].any()


_FALLBACK_SCRIPT = textwrap.dedent("""
    import dataclasses, json, sys
    import numpy as np
    import jax
    import jax.numpy as jnp
    sys.path.insert(0, {tests!r})
    from test_shard import touching_sequence
    from egophi.sim.label import stages as frame_stages
    from egophi.sim.label.compute import ARRAY_KEYS, compute_labels
    from egophi.sim.scene.build import build_scene

    def flag_frames(sa, st):
        # test seam: a frame whose object sits at x > 0 is "not certified" by the grid stages
        q = st.query
        return dataclasses.replace(st, query=dataclasses.replace(
            q, unresolved=q.unresolved | (st.inputs.trans[0] > 0)))

    s = frame_stages.STAGES
    at = s.index(frame_stages.exact_query) + 1
    frame_stages.STAGES = s[:at] + (flag_frames,) + s[at:]  # before any trace of the labeller
    seq = touching_sequence()
    scene = build_scene("cube", {scene!r}, sequence=seq, progress=False)
    single = compute_labels(seq, scene, backend="mjx", batch=3, device="cpu", progress=False)
    sharded = compute_labels(seq, scene, backend="mjx", devices=2, batch=2, progress=False)
    ref = compute_labels(seq, scene, backend="reference", progress=False)
    np.savez({out!r}, **{{f"{{n}}_{{k}}": getattr(lab, k) for k in ARRAY_KEYS
                         for n, lab in (("single", single), ("sharded", sharded), ("ref", ref))}})
    print(json.dumps({{n: {{k: lab.meta[k] for k in ("fallback_frames", "candidates", "max_zone",
                                                   "max_obj")}}
                      for n, lab in (("single", single), ("sharded", sharded))}}))
""")


def test_sharded_grid_fallback_frames_equal_single_device(tmp_path):
    """Grid mode: frames the stages flag are recomputed by the reference on both paths (the
    flag is forced by a stage inserted into `label.stages.STAGES`, the seam both paths use)."""
    meta, z = run_on_two_devices(_FALLBACK_SCRIPT, tmp_path)
    assert meta["single"] == meta["sharded"] and meta["single"]["candidates"] == "grid"
    flagged = touching_sequence().object_trans[:, 0] > 0
    assert meta["single"]["fallback_frames"] == int(flagged.sum())
    assert 0 < flagged.sum() < len(flagged)  # some frames from the stages, some from the reference
    for key in ARRAY_KEYS:
        a, b, r = z[f"single_{key}"], z[f"sharded_{key}"], z[f"ref_{key}"]
        assert a.tobytes() == b.tobytes(), key  # sharded == single device, bitwise
        assert a[flagged].tobytes() == r[flagged].tobytes(), key  # flagged frames: the reference
    assert z["single_right_contact"][flagged].any()


# ---------------------------------------------------------------------------------------------
# Sequences over workers
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def two_sequences(tmp_path_factory):
    root = tmp_path_factory.mktemp("ray")
    paths = []
    for i in range(2):
        seq = touching_sequence(num_frames=4, seed=10 + i, name=f"s{i}")
        paths.append(write_sequence(root / "sequences" / f"s{i}.npz", seq))
    return root, paths


def test_label_shard_writes_skips_and_reports_failures(two_sequences, tmp_path):
    root, paths = two_sequences
    bad = tmp_path / "broken.npz"
    bad.write_bytes(b"not a zip")
    out = tmp_path / "labels"
    res = label_shard([paths[0], bad, paths[1]], None, out, backend="reference")
    assert [r.status for r in res] == ["labelled", "failed", "labelled"]
    assert "broken.npz" in res[1].message
    assert sorted(p.name for p in out.iterdir()) == ["s0.npz", "s1.npz"]  # no temporaries
    first = (out / "s0.npz").stat().st_mtime_ns
    again = label_shard(paths, None, out, backend="reference")
    assert [r.status for r in again] == ["skipped", "skipped"]
    assert (out / "s0.npz").stat().st_mtime_ns == first
    assert summarize(res) | {"worker_seconds": 0} == {"labelled": 2, "skipped": 0, "failed": 1,
                                                      "frames": 8, "worker_seconds": 0, "workers": 1}
    lab = read_labels(out / "s1.npz")
    assert lab.meta["sequence"] == "s1" and lab.meta["backend"] == "reference"


@pytest.mark.parametrize("backend", ["cpu", pytest.param("mjx", marks=pytest.mark.slow)])
def test_ray_labels_equal_direct_labels(two_sequences, tmp_path, backend):
    """Two sequences, one Ray task each on a local 2-CPU cluster (mjx: a compile per worker)."""
    ray = pytest.importorskip("ray")
    from egophi.sim.formats.sequence import read_sequence
    from egophi.sim.scene.build import build_scene

    root, paths = two_sequences
    seqs = [read_sequence(p) for p in paths]
    scene_dir = tmp_path / "scene"
    # one scene for both sequences: build it for their frames together
    both = Sequence(**{f: (np.concatenate([getattr(s, f) for s in seqs])
                           if f.endswith(("_verts", "_valid", "arti", "rot", "trans"))
                           else getattr(seqs[0], f))
                       for f in ("object", "object_arti", "object_rot", "object_trans",
                                 "left_verts", "right_verts", "left_faces", "right_faces",
                                 "left_valid", "right_valid")})
    scene = build_scene(OBJECT, scene_dir, sequence=both, progress=False)
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    except Exception as e:  # sandboxes without shared memory / sockets
        pytest.skip(f"Ray does not start here: {type(e).__name__}: {e}")
    try:
        out = tmp_path / "labels"
        res = label_with_ray(paths, scene_dir, out, backend=backend, num_workers=2,
                             num_shards=2, batch=4, device="cpu", progress=False)
        assert [r.status for r in res] == ["labelled", "labelled"], [r.message for r in res]
        assert len({r.worker for r in res}) >= 1 and all(r.worker for r in res)
        for p, seq in zip(paths, seqs):
            direct = compute_labels(seq, scene, backend=backend, batch=4, device="cpu",
                                    progress=False)
            assert_labels_equal(read_labels(out / f"{p.stem}.npz"), direct)
            assert direct.left_contact.any() or direct.right_contact.any()
        # resumable: a second run submits nothing
        again = label_with_ray(paths, scene_dir, out, backend=backend, num_workers=2,
                               progress=False)
        assert [r.status for r in again] == ["skipped", "skipped"]
    finally:
        ray.shutdown()
