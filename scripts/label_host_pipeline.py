"""The host side of `label` alone: executor set-up and the per-batch driver + sparse writer.

  python3 scripts/label_host_pipeline.py [--object box_lid] [--frames 8192] [--batch 256]

On a GPU the device labels a batch of box_lid bench frames in ~27 ms per 1024 frames
(BENCHMARKS.md); what the host does around it bounds the end-to-end rate. This script times,
on any machine (the labeller runs once on the CPU to get real label arrays):

1. `MjxExecutor` construction for `--frames` bench frames (the host bound of the object mask's
   candidates, scene arrays, start zone), twice;
2. `label.driver.drive` into a `SparseLabelWriter` with the device step replaced by a batch
   of labels already computed (the same batch for every call): fetch, tally, invalid-frame
   clearing and the sparse reduction and write, i.e. the host's own frames/s.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--object", default="box_lid")
    ap.add_argument("--frames", type=int, default=8192)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--hand-verts", type=int, default=778)
    args = ap.parse_args()

    import jax

    from egophi.sim.bench.frames import make_frames
    from egophi.sim.formats.labels import SparseLabelWriter
    from egophi.sim.label.backends import mjx as backend_mjx
    from egophi.sim.label.driver import drive
    from egophi.sim.objects.load import load_object
    from egophi.sim.physics.contact import ContactParams
    from egophi.sim.scene.build import build_scene

    B, params = int(args.batch), ContactParams()
    F = max(B, args.frames // B * B)
    obj = load_object(args.object)
    seq = make_frames(obj, F, seed=0, hand_verts=args.hand_verts).sequence
    scene = build_scene(seq.object, tempfile.mkdtemp(), progress=False)
    for i in range(2):
        t0 = time.perf_counter()
        ex = backend_mjx.MjxExecutor(seq, scene, params, batch=B, device="cpu")
        print(f"executor set-up {i + 1}, {F} frames: {time.perf_counter() - t0:.2f} s "
              f"(start zone {ex.zone})")
    zone = ex.zone
    res = jax.device_get(ex.dispatch(0, B, zone))
    while res["overflow"].any():
        zone = ex.grow(zone, res, B)
        res = jax.device_get(ex.dispatch(0, B, zone))
    res = {k: np.array(v) for k, v in res.items()}
    res["fallback"][:] = False  # the host pipeline alone: no frame goes to the reference
    cached = jax.device_put(res)
    ex.zone = zone
    ex.dispatch = lambda lo, hi, z: cached
    ex.grow = lambda z, r, n: z
    path = os.path.join(tempfile.mkdtemp(), "labels.npz")
    writer = SparseLabelWriter(path, ex.num_frames, ex.nv, ex.num_object_verts)
    t0 = time.perf_counter()
    drive(ex, progress=False, sink=writer)
    run = time.perf_counter() - t0
    t0 = time.perf_counter()
    writer.close({})
    close = time.perf_counter() - t0
    print(f"driver + sparse writer, batches of {B}: {F} frames in {run:.2f} s = "
          f"{F / run:,.0f} frames/s (close {close:.2f} s, {os.path.getsize(path) / 2**20:.0f} MB)")


if __name__ == "__main__":
    main()
