#!/usr/bin/env python
"""Label a few thousand synthetic frames with the `mjx` backend and check them (GPU box).

Builds a scene for one built-in object (default `box_lid`) from a synthetic sequence (two
built-in hands in their rest pose, pressed up to 1 cm into the surface at random places, random
object pose and lid angle), labels every frame with `mjx` on the chosen device, compares a
subset with the exact `reference` backend and prints a short table:

    frames/s after compile, compile s, put_model s, p50/p99 depth error (mm), hand contact F1,
    object contact F1, and the same timings for the C MuJoCo bench peer (`bench.c_mujoco`) and
    `reference` on the subset.

Usage (on the H100 box):  python scripts/gpu_label_check.py [--frames 4096] [--subset 64]
                          [--object box_lid] [--batch N] [--device gpu]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


def synthetic_sequence(name: str, num_frames: int, seed: int = 0):
    """Two rest-pose built-in hands pressed 0..10 mm into random surface points."""
    from egophi.sim.core.rotation import axis_angle_to_matrix
    from egophi.sim.formats.sequence import Sequence
    from egophi.sim.hands.load import builtin_hand
    from egophi.sim.objects.load import load_object
    from egophi.sim.physics.surface_query import mesh_pseudonormals

    obj = load_object(name)
    rng = np.random.default_rng(seed)
    lo, hi = obj.arti_range
    arti = rng.uniform(lo, hi, num_frames)
    rot = rng.normal(0, 0.5, (num_frames, 3))
    trans = rng.normal(0, 0.3, (num_frames, 3))
    vert_n = mesh_pseudonormals(obj.verts, obj.faces).vert
    posed = obj.pose(arti, rot, trans)
    part_tf = obj.part_transforms(arti, rot, trans)  # (F,P,4,4) world <- template
    hands, faces = {}, {}
    for side in ("left", "right"):
        h = builtin_hand(side)
        tmpl = np.asarray(h.v_template, np.float64)
        tmpl = tmpl - tmpl.mean(0)
        faces[side] = np.asarray(h.faces, np.int64)
        out = np.empty((num_frames, len(tmpl), 3))
        Rh = axis_angle_to_matrix(rng.normal(0, 1.5, (num_frames, 3)))
        idx = rng.integers(obj.num_verts, size=num_frames)
        depth = rng.uniform(0.0, 0.01, num_frames)
        for f in range(num_frames):
            n = part_tf[f, min(int(obj.parts[idx[f]]), part_tf.shape[1] - 1), :3, :3] @ vert_n[idx[f]]
            hv = tmpl @ Rh[f].T
            tip = hv[np.argmin(hv @ n)]  # the hand vertex facing the object goes to the contact
            out[f] = hv - tip + posed[f, idx[f]] - depth[f] * n
        hands[side] = out
    return Sequence(object=name, object_arti=arti, object_rot=rot, object_trans=trans,
                    left_verts=hands["left"], right_verts=hands["right"],
                    left_faces=faces["left"], right_faces=faces["right"], name=f"synth_{name}")


def _f1(a, b):
    tp = np.sum(a & b)
    return 2 * tp / max(1, a.sum() + b.sum())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--object", default="box_lid", help="built-in object (default box_lid)")
    ap.add_argument("--frames", type=int, default=4096, help="frames labelled with mjx")
    ap.add_argument("--subset", type=int, default=64, help="frames also labelled exactly")
    ap.add_argument("--batch", type=int, default=None, help="mjx frames per call (default auto)")
    ap.add_argument("--device", default="gpu", choices=("cpu", "gpu", "auto"))
    ap.add_argument("--no-mujoco", action="store_true", help="skip the C MuJoCo timing")
    args = ap.parse_args(argv)

    import jax

    from egophi.sim.label.compute import compute_labels
    from egophi.sim.scene.build import build_scene

    print(f"jax {jax.__version__} devices: {jax.devices()}", flush=True)
    t = time.perf_counter()
    seq = synthetic_sequence(args.object, args.frames)
    t_seq = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        scene = build_scene(args.object, Path(tmp) / "scene", sequence=seq, progress=False)
        t_scene = time.perf_counter() - t
    kept = {s: len(v) for s, v in scene.kept_verts.items()}
    print(f"sequence {t_seq:.1f} s, scene {t_scene:.1f} s: {len(scene.piece_geom_ids)} pieces, "
          f"kept vertices {kept}", flush=True)

    t = time.perf_counter()
    first = compute_labels(seq, scene, backend="mjx", batch=args.batch, device=args.device,
                           progress=True)
    t_first = time.perf_counter() - t
    t = time.perf_counter()
    lab = compute_labels(seq, scene, backend="mjx", batch=first.meta["batch"],
                         device=args.device, progress=True)  # compiled and on the device
    t_second = time.perf_counter() - t
    first_meta = first.meta
    del first
    fps = args.frames / t_second
    m = lab.meta

    sub = seq.select(np.arange(min(args.subset, args.frames)))
    t = time.perf_counter()
    ref = compute_labels(sub, None, backend="reference", progress=False)
    t_ref = time.perf_counter() - t
    cpu_fps = None
    if not args.no_mujoco:
        t = time.perf_counter()
        from egophi.sim.bench.c_mujoco import label_sequence

        label_sequence(sub, scene, scene.params, progress=False)
        cpu_fps = sub.num_frames / (time.perf_counter() - t)
    n = sub.num_frames
    errs, hc_pred, hc_ref = [], [], []
    delta = float(m["delta"])
    for side in ("left", "right"):
        r = ref.hand(side)[2].astype(np.float64)
        x = lab.hand(side)[2][:n].astype(np.float64)
        fr, fx = np.isfinite(r), np.isfinite(x)
        e = np.where(fr & fx, np.abs(np.where(fr, r, 0) - np.where(fx, x, 0)), 0.0)
        e = np.where(fr & ~fx, delta - np.where(fr, r, 0), e)
        e = np.where(fx & ~fr, delta - np.where(fx, x, 0), e)
        errs.append(e[fr | fx])
        hc_pred.append(lab.hand(side)[1][:n].ravel())
        hc_ref.append(ref.hand(side)[1].ravel())
    e = np.concatenate(errs) * 1e3
    rows = [
        ("device", m.get("device")),
        ("frames (mjx)", args.frames),
        ("batch", m.get("batch")),
        ("kept vertices / zone cap", f"{m.get('kept_vertices')} / {m.get('max_zone')}"),
        ("put_model s", first_meta["timing"].get("put_model_s")),
        ("compile s (batch choice + first call)", f"{compile_seconds(first_meta):.1f}"),
        ("first run s (all frames, incl. compile)", f"{t_first:.1f}"),
        ("mjx frames/s after compile", f"{fps:,.0f}"),
        ("mjx frames/s (first run, incl. compile)", f"{args.frames / t_first:,.1f}"),
        ("zone vertices per frame (max)", m.get("max_zone_vertices")),
        ("reference frames/s (CPU, subset)", f"{n / t_ref:,.2f}"),
        ("mujoco frames/s (CPU, subset)", "-" if cpu_fps is None else f"{cpu_fps:,.2f}"),
        ("depth error p50 mm", f"{np.percentile(e, 50):.5f}"),
        ("depth error p99 mm", f"{np.percentile(e, 99):.5f}"),
        ("depth error max mm", f"{e.max():.5f}"),
        ("zone vertices compared", len(e)),
        ("hand contact F1", f"{_f1(np.concatenate(hc_pred), np.concatenate(hc_ref)):.4f}"),
        ("object contact F1", f"{_f1(lab.object_contact[:n], ref.object_contact):.4f}"),
    ]
    w = max(len(k) for k, _ in rows)
    print()
    for k, v in rows:
        print(f"{k:<{w}}  {v}")
    return 0


def compile_seconds(meta: dict) -> float:
    """Batch choice (compiles when --batch is not given) + first call (compiles otherwise)."""
    timing = meta.get("timing", {})
    return float(timing.get("batch_choice_s") or 0.0) + float(timing.get("first_call_s") or 0.0)


if __name__ == "__main__":
    sys.exit(main())
