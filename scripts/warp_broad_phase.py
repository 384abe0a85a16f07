#!/usr/bin/env python
"""MuJoCo Warp against MJX-JAX as the knn mode's broad phase: frames/s and misses.

The knn mode (`--candidates knn`, approximate) finds its zone with MJX: one sphere per kept hand
vertex (radius delta + pad) collided with the scene's convex pieces (`label.backends.mjx_knn._broad_phase`).
This script runs that same collision on the same scene and frames twice:
- `jax`:  `mjx.kinematics` + `mjx.collision` (MJX's JAX implementation, what the knn mode uses);
- `warp`: MJX's Warp implementation (`mjx.put_model(..., impl="warp")`, MuJoCo Warp vendored in
  mujoco-mjx; needs `warp-lang` and, for speed, a CUDA GPU), its kinematics + collision.
Per batch size it reports frames/s (median of `--repeats` timed calls after a compiling one)
and, against the exact float64 reference on the first `--check` frames, the *misses*: hand
vertices within delta of the true surface that the broad phase does not flag. `jax_vs_warp`
counts the (frame, vertex) flags on which the two disagree. Warp's contact list is shared by
the batch (`naconmax`); one that fills up (`nacon >= naconmax`) may have dropped contacts and is
reported as `warp_overflow`, never silently trusted. The default allocation, one contact per
sphere-piece pair of every frame, cannot fill (a sphere-convex pair gives at most one).
Under vmap every world returns its own copy of that shared list, so Warp's outputs grow as
B^2 x per-frame x 8 bytes (389 GiB for box_lid at B = 4096, measured on an H200): a batch whose
copies exceed the device's memory is a `skipped` row, not a run.

    python scripts/warp_broad_phase.py --out DIR [--object box_lid] [--frames 4096]
                                       [--batches 256 1024 4096] [--check 64] [--impls jax warp]

Writes DIR/warp_broad_phase.json after every point and prints one line per point.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def object_frame_points(sa, seq, lo: int, hi: int):
    """(B,N,3) kept hand vertices of frames [lo, hi) in the object frame, and (B,) hinge."""
    from egophi.sim.core.rotation import axis_angle_to_matrix

    kl, kr = np.asarray(sa.kept_left), np.asarray(sa.kept_right)
    pts = []
    for f in range(lo, hi):
        R = axis_angle_to_matrix(np.asarray(seq.object_rot[f], np.float64))
        t = np.asarray(seq.object_trans[f], np.float64)
        lv = (np.asarray(seq.left_verts[f], np.float64) - t) @ R
        rv = (np.asarray(seq.right_verts[f], np.float64) - t) @ R
        pts.append(np.concatenate([lv[kl], rv[kr]]))
    return np.stack(pts).astype(np.float32), np.asarray(seq.object_arti[lo:hi], np.float32)


def jax_broad_phase(sa):
    """jit(vmap) of the knn mode's own broad phase: (B,N,3), (B,) -> (B,N) bool."""
    import jax
    import jax.numpy as jnp

    from egophi.sim.label.backends.mjx_knn import _broad_phase

    ones = jnp.ones((sa.num_slots,), bool)
    return jax.jit(jax.vmap(lambda p, a: _broad_phase(sa, p, ones, a)))


def warp_broad_phase(sa, model, batch: int, per_frame: int):
    """The same collision through MJX's Warp implementation: (B,N,3), (B,) -> (B,N) bool and
    the overflow flag. `per_frame` contacts per frame are allocated (`naconmax`)."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx
    from mujoco.mjx.warp import collision_driver, smooth

    m = mjx.put_model(model, impl="warp")
    d0 = mjx.make_data(model, impl="warp", naconmax=batch * per_frame, njmax=batch * per_frame)
    N = sa.num_slots
    qpos0, dq = jnp.asarray(sa.qpos0), jnp.asarray(sa.qpos_arti)
    slot_of, piece_of = jnp.asarray(sa.sphere_of_geom), jnp.asarray(sa.piece_of_geom)

    def one(p, a):
        d = d0.replace(qpos=(qpos0 + a * dq).astype(d0.qpos.dtype),
                       mocap_pos=d0.mocap_pos.at[sa.mocap_of_slot].set(p.astype(d0.mocap_pos.dtype)))
        d = collision_driver.collision(m, smooth.kinematics(m, d))
        c = d._impl
        return c.contact__dist, c.contact__geom, c.contact__worldid, c.nacon

    run = jax.jit(jax.vmap(one))

    def hits(p, a):
        dist, geom, world, nacon = run(p, a)
        dist, geom, world = dist[0], geom[0], world[0]  # every world sees the whole list
        n = jnp.reshape(nacon[0], ())
        B = p.shape[0]
        slot = jnp.maximum(slot_of[geom[:, 0]], slot_of[geom[:, 1]])
        piece = jnp.maximum(piece_of[geom[:, 0]], piece_of[geom[:, 1]])
        ok = (jnp.arange(dist.shape[0]) < n) & (dist < 0) & (slot >= 0) & (piece >= 0)
        at = jnp.where(ok, world * N + slot, B * N)
        flags = jnp.zeros((B * N + 1,), bool).at[at].set(True)[:B * N].reshape(B, N)
        return flags, n >= dist.shape[0]  # a full list may have dropped contacts

    return hits


def zone_truth(sa, ref: dict, n: int) -> np.ndarray:
    """(n, N) bool: kept vertices within delta of the true surface (the reference's finite dist)."""
    kl, kr = np.asarray(sa.kept_left), np.asarray(sa.kept_right)
    return np.concatenate([np.isfinite(ref["left_dist"][:n])[:, kl],
                           np.isfinite(ref["right_dist"][:n])[:, kr]], 1)


def _write(out: Path, info: dict, rows: list) -> None:
    """DIR/warp_broad_phase.json, atomically (temp file, then rename)."""
    tmp = out / ".warp_broad_phase.json.tmp"
    tmp.write_text(json.dumps({"info": info, "rows": rows}, indent=1))
    tmp.replace(out / "warp_broad_phase.json")


def _warp_skip(B: int, per_frame: int) -> str | None:
    """Why a Warp batch cannot fit (its vmapped outputs, B^2 x per_frame x 8 bytes), or None."""
    import jax

    need = B * B * per_frame * 8
    stats = jax.devices()[0].memory_stats() or {}
    limit = stats.get("bytes_limit")
    if limit and need > limit:
        return (f"the vmapped contact list needs {need / 2**30:.1f} GiB (B^2 x {per_frame} x 8 B) "
                f"> {limit / 2**30:.1f} GiB on the device")
    return None


def _timed(fn, args, repeats: int) -> tuple[float, list[float], object]:
    """Seconds of the first (compiling) call, of `repeats` calls after it, and the result."""
    from egophi.sim.bench.metrics import device_call_seconds

    (first,), _ = device_call_seconds(lambda: fn(*args), 1)
    secs, out = device_call_seconds(lambda: fn(*args), repeats)
    return first, secs, out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--object", default="box_lid")
    p.add_argument("--frames", type=int, default=4096)
    p.add_argument("--batches", type=int, nargs="+", default=[256, 1024, 4096])
    p.add_argument("--impls", nargs="+", default=["jax", "warp"], choices=("jax", "warp"))
    p.add_argument("--check", type=int, default=64, help="frames compared with the reference")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--per-frame", type=int, default=0,
                   help="warp contacts allocated per frame (naconmax = batch x this; "
                        "default 0: spheres x pieces, which cannot fill)")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)

    import jax

    from egophi.sim.bench import run_reference
    from egophi.sim.bench.frames import BenchFrames, make_frames
    from egophi.sim.core.errors import InputError
    from egophi.sim.label.backends.mjx_arrays import make_scene_arrays
    from egophi.sim.objects.load import load_object
    from egophi.sim.scene.build import build_scene

    try:
        obj = load_object(args.object)
    except InputError as e:  # one line, nothing written
        print(f"warp_broad_phase.py: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    frames = make_frames(obj, args.frames, seed=0, hand_verts=778)
    seq = frames.sequence
    t = time.perf_counter()
    scene = build_scene(obj, Path(tempfile.mkdtemp()) / "scene", sequence=seq, cull=False,
                        progress=False)
    build_s = time.perf_counter() - t
    sa = make_scene_arrays(scene, seq.left_faces, seq.right_faces, seq.left_verts.shape[1],
                           seq.right_verts.shape[1], candidates="knn")
    n = min(args.check, args.frames)
    first_frames = BenchFrames(frames.object, seq.select(np.arange(n)), {})
    ref = run_reference(first_frames, scene.params)
    truth = zone_truth(sa, ref, n)
    per_frame = args.per_frame or int(sa.num_slots) * len(scene.piece_geom_ids)
    info = {"object": args.object, "frames": args.frames, "slots": int(sa.num_slots),
            "pieces": int(len(scene.piece_geom_ids)), "scene_build_s": round(build_s, 1),
            "device": str(jax.devices()[0]), "zone_vertices_checked": int(truth.sum()),
            "warp_contacts_per_frame": per_frame}
    print(json.dumps(info), flush=True)
    rows = []
    for B in args.batches:
        B = min(B, args.frames)
        pts, arti = object_frame_points(sa, seq, 0, B)
        flags = {}
        for impl in args.impls:
            why = _warp_skip(B, per_frame) if impl == "warp" else None
            if why:
                rows.append({"impl": impl, "batch": B, "skipped": why})
                print(rows[-1], flush=True)
                continue
            try:
                fn = jax_broad_phase(sa) if impl == "jax" else warp_broad_phase(
                    sa, scene.model, B, per_frame)
                first, secs, res = _timed(fn, (pts, arti), args.repeats)
            except Exception as e:  # noqa: BLE001 - a failed implementation is a row, not a crash
                rows.append({"impl": impl, "batch": B, "error": f"{type(e).__name__}: {e}"[:400]})
                print(rows[-1], flush=True)
                continue
            hit, overflow = (res, False) if impl == "jax" else (res[0], bool(res[1]))
            hit = np.asarray(hit)
            flags[impl] = hit
            k = min(n, B)
            missed = int(np.sum(truth[:k] & ~hit[:k]))
            rows.append({"impl": impl, "batch": B, "frames_per_s": round(B / float(np.median(secs)), 1),
                         "first_call_s": round(first, 2), "missed": missed,
                         "zone_checked": int(truth[:k].sum()), "flagged_per_frame": round(float(hit.sum(1).mean()), 1),
                         "warp_overflow": overflow})
            print(rows[-1], flush=True)
            _write(out, info, rows)
        if len(flags) == 2:
            rows.append({"batch": B, "jax_vs_warp": int(np.sum(flags["jax"] != flags["warp"]))})
            print(rows[-1], flush=True)
        _write(out, info, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
