"""Dense vs grid K-nearest search in the MJX labeller: frames/s, XLA memory, label agreement.

Usage (CPU or GPU; prints one short table):
  python scripts/mjx_knn_bench.py --object box_lid --frames 96 --batch 32 [--object-verts 8000]
  python scripts/mjx_knn_bench.py --object waffle_iron --object-verts 8000 --frames 2048 --batch 1024

Columns: knn (dense = (M, V_O) distance matrix per frame, grid = per-part candidate grid),
frames/s of the compiled call (median of --repeats after a warm-up), frames/s through
`label_sequence` (pipelined batches, remembered max_zone), XLA `memory_analysis` footprint
(temp + output bytes) per 1000 frames of batch, the argument bytes (scene arrays and inputs,
once per call), and the largest |dist| difference
against the dense run over finite entries (same in-zone vertex set required).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--object", default="box_lid", help="built-in object (default box_lid)")
    ap.add_argument("--object-verts", type=int, default=None, help="subdivide to ~this many verts")
    ap.add_argument("--frames", type=int, default=96, help="frames (default 96)")
    ap.add_argument("--batch", type=int, default=32, help="frames per call (default 32)")
    ap.add_argument("--hand-verts", type=int, default=778, help="vertices per hand (default 778)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls (default 3)")
    ap.add_argument("--device", default="auto", help="cpu | gpu | auto (default auto)")
    a = ap.parse_args()

    import jax

    from egophi.sim.bench.frames import make_frames, upsample_object
    from egophi.sim.label.backends import mjx as bm
    from egophi.sim.objects.load import load_object
    from egophi.sim.physics.contact import ContactParams
    from egophi.sim.scene.build import build_scene

    obj = load_object(a.object)
    if a.object_verts:
        obj = upsample_object(obj, a.object_verts)
    fr = make_frames(obj, a.frames, seed=0, hand_verts=a.hand_verts)
    seq = fr.sequence
    dev = bm.pick_device(a.device)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        scene = build_scene(fr.object, Path(tmp) / "scene", sequence=seq, progress=False)
        t_build = time.perf_counter() - t0
    params = ContactParams()
    print(f"device {dev.device_kind}  object {obj.name} V_O={len(obj.verts)}  frames {a.frames}  "
          f"batch {a.batch}  build {t_build:.1f}s")
    hdr = (f"{'knn':6} {'put_s':>6} {'compile_s':>9} {'call f/s':>9} {'seq f/s':>8} "
           f"{'GB/1k frames':>12} {'args MB':>8} {'max|dd| mm':>10}")
    print(hdr)
    print("-" * len(hdr))
    ref = None
    for knn in ("dense", "grid"):
        t0 = time.perf_counter()
        sa = bm.make_scene_arrays(scene, seq.left_faces, seq.right_faces,
                                  seq.left_verts.shape[1], seq.right_verts.shape[1],
                                  device=dev, knn=knn)
        jax.block_until_ready(sa)
        t_put = time.perf_counter() - t0
        out, meta = _label(bm, seq, scene, params, sa, a.batch, dev)
        zone = meta["max_zone"]
        B = a.batch
        f32 = np.float32
        args = tuple(jax.device_put(x, dev) for x in (
            seq.left_verts[:B].astype(f32), seq.right_verts[:B].astype(f32),
            np.ones(B, bool), np.ones(B, bool), seq.object_arti[:B].astype(f32),
            seq.object_rot[:B].astype(f32), seq.object_trans[:B].astype(f32),
            params.resolved(f32)))
        t0 = time.perf_counter()
        exe = bm.jitted_labeller(zone, dev).lower(sa, *args).compile()
        t_comp = time.perf_counter() - t0
        mem = exe.memory_analysis()
        gb = (mem.temp_size_in_bytes + mem.output_size_in_bytes) / B * 1000 / 1e9
        arg_mb = mem.argument_size_in_bytes / 1e6
        jax.block_until_ready(exe(sa, *args))
        ts = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(exe(sa, *args))
            ts.append(time.perf_counter() - t0)
        call_fps = B / statistics.median(ts)
        t0 = time.perf_counter()
        out, meta = _label(bm, seq, scene, params, sa, a.batch, dev)
        seq_fps = a.frames / (time.perf_counter() - t0)
        dd = float("nan")
        if ref is None:
            ref = out
        else:
            diffs = []
            for s in ("left", "right"):
                x, y = ref[f"{s}_dist"], out[f"{s}_dist"]
                same = np.isfinite(x) == np.isfinite(y)
                if not same.all():
                    diffs.append(np.inf)
                fin = np.isfinite(x) & np.isfinite(y)
                diffs.append(float(np.max(np.abs(x[fin] - y[fin]), initial=0.0)))
            dd = 1e3 * max(diffs)
        print(f"{knn:6} {t_put:6.1f} {t_comp:9.1f} {call_fps:9.1f} {seq_fps:8.1f} {gb:12.2f} {arg_mb:8.1f} "
              f"{dd:10.4f}")


def _label(bm, seq, scene, params, sa, batch, dev):
    """`label_sequence` on the given scene arrays (seeds the scene cache with them)."""
    orig = bm.cached_scene_arrays
    bm.cached_scene_arrays = lambda *args, **kw: sa
    try:
        return bm.label_sequence(seq, scene, params, batch=batch, device=dev.platform,
                                 progress=False)
    finally:
        bm.cached_scene_arrays = orig


if __name__ == "__main__":
    main()
