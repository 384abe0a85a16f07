"""Frames/s of the compiled `mjx` labeller at several object-mask sizes (`max_obj`), CPU.

  python3 scripts/mask_size_bench.py DATA [--object box_lid] [--sequences 4] [--sizes 1564 640 512]

Concatenates the first `--sequences` sequences of one object of a `synth` dataset (DATA), labels
them in one call of the labeller compiled at each mask size (the zone rows as the executor
chooses them), prints frames/s, overflow frames and whether the labels are bitwise equal to
those at the first size, and the sequence's host bound at that batch
(`label.inputs.mask_candidate_bound`). A mask size is the tests per frame and hand on average
over the batch (the mask packs the candidates across frames).
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import tempfile
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="synth dataset directory")
    ap.add_argument("--object", default="box_lid")
    ap.add_argument("--sequences", type=int, default=4)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1564, 640, 512])
    args = ap.parse_args()

    import jax

    from egophi.sim.formats.sequence import Sequence, read_sequence
    from egophi.sim.label.backends import mjx as backend_mjx
    from egophi.sim.label.inputs import mask_candidate_bound
    from egophi.sim.label.scene_tables import scene_object
    from egophi.sim.physics.contact import ContactParams
    from egophi.sim.scene.build import build_scene

    paths = sorted(glob.glob(f"{args.data}/sequences/{args.object}_*.npz"))[:args.sequences]
    if not paths:
        raise SystemExit(f"{args.data}: no sequences of {args.object}")
    seqs = [read_sequence(p) for p in paths]
    skip = {"name", "object", "meta", "extra", "fps", "left_faces", "right_faces"}
    cat = {f.name: np.concatenate([getattr(s, f.name) for s in seqs])
           for f in dataclasses.fields(Sequence)
           if f.name not in skip and getattr(seqs[0], f.name) is not None
           and np.ndim(getattr(seqs[0], f.name))}
    seq = dataclasses.replace(seqs[0], **cat)
    scene = build_scene(seq.object, tempfile.mkdtemp(), progress=False)
    params = ContactParams()
    ex = backend_mjx.MjxExecutor(seq, scene, params, batch=seq.num_frames, device="cpu")
    B = seq.num_frames
    bound = mask_candidate_bound(scene_object(scene), seq, params.tau, B)
    print(f"{args.object}: {B} frames of {len(seqs)} sequences, {ex.num_object_verts} object "
          f"vertices, host bound {bound}, executor's mask size {ex.zone[1]}")
    call = jax.device_put(ex.args(0, B, B), ex.dev)
    first = None
    for size in args.sizes:
        zone = (ex.zone[0], int(size))
        lab = backend_mjx.compiled_labeller(ex.sa, call, zone, ex.dev)
        out = jax.device_get(lab(ex.sa, *call))
        secs = []
        for _ in range(2):
            t0 = time.perf_counter()
            jax.block_until_ready(lab(ex.sa, *call))
            secs.append(time.perf_counter() - t0)
        keys = [k for k in out if k.startswith(("left", "right", "object"))]
        first = first or out
        same = all(np.asarray(out[k]).tobytes() == np.asarray(first[k]).tobytes() for k in keys)
        print(f"  mask size {size:5d}: {B / min(secs):7.1f} frames/s, overflow frames "
              f"{int(np.sum(out['overflow']))}, labels bitwise equal to the first size: {same}")


if __name__ == "__main__":
    main()
