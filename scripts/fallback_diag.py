"""Why `mjx` frames fall back to the float64 reference: per-frame counts from the device labeller.

  python3 scripts/fallback_diag.py --object box_lid --frames 64 [--hand-verts 778] [--device cpu]

Labels `bench`'s frames (`sim.bench.frames.make_frames`, seed 0) with the driver's compiled
labeller at the driver's zone sizes (grown until nothing overflows) and prints, for the frames
flagged `fallback`, the zone rows left unresolved on the device (`unresolved_rows`: grid rows
past the device brute-force budget `frame_stages.BRUTE_ROWS`, side conflicts between parts,
nearest faces spanning the hinge) and the object vertices left uncertain (`unresolved_object`).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--object", default="box_lid", help="built-in object name or directory")
    ap.add_argument("--frames", type=int, default=64, help="frames (one batch)")
    ap.add_argument("--hand-verts", type=int, default=778, help="hand vertices (634 = built-in)")
    ap.add_argument("--device", default="cpu", choices=["cpu", "gpu"])
    args = ap.parse_args()

    import jax

    from egophi.sim import backend_mjx
    from egophi.sim.bench.core import _build
    from egophi.sim.bench.frames import make_frames
    from egophi.sim.bench.settings import BenchSetting
    from egophi.sim.contact import ContactParams
    from egophi.sim.objects import load_object

    B = args.frames
    frames = make_frames(load_object(args.object), B, seed=0, hand_verts=args.hand_verts)
    scene, _ = _build(frames.object, frames.sequence, BenchSetting(f"mjx-{args.device}"),
                      Path(tempfile.mkdtemp()))
    ex = backend_mjx.MjxExecutor(frames.sequence, scene, ContactParams(), batch=B, device=args.device)
    zone, call = ex.zone, jax.device_put(ex.args(0, B, B), ex.dev)
    while True:
        labeller = backend_mjx.compiled_labeller(ex.sa, call, zone, ex.dev)
        out = jax.device_get(labeller(ex.sa, *call))
        if not np.any(out["overflow"]):
            break
        zone = ex.grow(zone, out, B)
    fb = np.asarray(out["fallback"])
    print(f"{args.object}: zone {zone}, {int(fb.sum())} of {B} frames fall back "
          f"({100 * fb.mean():.1f} %)")
    print("  unresolved zone rows per fallback frame:", np.asarray(out["unresolved_rows"])[fb].tolist())
    print("  unresolved object vertices per fallback frame:",
          np.asarray(out["unresolved_object"])[fb].tolist())


if __name__ == "__main__":
    main()
