#!/usr/bin/env python
"""Exact candidate grid against the approximate knn mode, end to end on one device.

Per object: seeded contact-rich frames (both built-in hands resampled to 778 vertices,
`bench.frames.make_frames`), a scene (default CoACD pieces; the knn mode's broad phase needs
them), then `compute_labels(backend="mjx", candidates=...)` over all frames at each batch size:
frames/s after the first (compiling) batch, the first batch's seconds, frames that fell back to
the host reference, and the error of the first `--check` frames against the float64 reference.

    python scripts/gpu_exact.py --out DIR [--objects box_lid zoo:cad_link] [--frames 16384]
                                [--batches 1024 4096] [--check 64] [--device gpu]

Writes DIR/exact.json (after every point) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--objects", nargs="+", default=["box_lid", "zoo:cad_link"])
    p.add_argument("--frames", type=int, default=16384)
    p.add_argument("--batches", type=int, nargs="+", default=[1024, 4096])
    p.add_argument("--modes", nargs="+", default=["grid", "knn"], choices=("grid", "knn"))
    p.add_argument("--check", type=int, default=64, help="frames compared with the reference")
    p.add_argument("--device", default="auto")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)

    import numpy as np

    from egophi.sim.bench import label_errors
    from egophi.sim.bench.frames import make_frames
    from egophi.sim.formats.label_schema import ARRAY_KEYS
    from egophi.sim.label.compute import compute_labels
    from egophi.sim.objects.load import load_object
    from egophi.sim.scene.build import build_scene

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in args.objects:
        obj = load_object(name)
        seq = make_frames(obj, args.frames, seed=0, hand_verts=778).sequence
        t = time.perf_counter()
        scene = build_scene(obj, Path(tempfile.mkdtemp()) / "scene", sequence=seq, cull=False,
                            progress=False)
        build_s = time.perf_counter() - t
        sub = seq.select(np.arange(min(args.check, args.frames)))
        ref = compute_labels(sub, scene, backend="reference", progress=False)
        R = {k: np.asarray(getattr(ref, k)) for k in ARRAY_KEYS}
        for mode in args.modes:
            for batch in args.batches:
                t = time.perf_counter()
                lab = compute_labels(seq, scene, backend="mjx", candidates=mode, batch=batch,
                                     device=args.device, progress=False)
                total = time.perf_counter() - t
                n = len(sub.object_arti)
                T = {k: np.asarray(getattr(lab, k))[:n] for k in ARRAY_KEYS}
                e = label_errors(T, R, scene.params.delta, scene.params.tau,
                                 scene.params.spring_constant)
                missed = sum(int(np.sum(np.isfinite(R[f"{s}_dist"]) & ~np.isfinite(T[f"{s}_dist"])))
                             for s in ("left", "right"))
                tm = lab.meta.get("timing", {})
                rows.append({"object": name, "mode": mode, "batch": batch, "frames": args.frames,
                             "frames_per_s": tm.get("frames_per_s_after_compile"),
                             "first_batch_s": tm.get("first_call_s"), "total_s": round(total, 2),
                             "fallback_frames": lab.meta.get("fallback_frames"),
                             "device": lab.meta.get("device"), "scene_build_s": round(build_s, 1),
                             "missed": missed, "depth_p99_mm": e.depth_p99_mm,
                             "depth_max_mm": e.depth_max_mm, "hand_f1": e.hand_f1,
                             "object_f1": e.object_f1})
                (out / "exact.json").write_text(json.dumps(rows, indent=1))
                r = rows[-1]
                print(f"{name:16s} {mode:4s} B={batch:6d} {r['frames_per_s']} frames/s, first "
                      f"{r['first_batch_s']} s, fallback {r['fallback_frames']}, missed {missed}, "
                      f"p99 {e.depth_p99_mm:.4f} mm, max {e.depth_max_mm:.4f} mm, "
                      f"objF1 {e.object_f1:.4f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
