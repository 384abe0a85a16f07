"""Top device kernels of the compiled exact `mjx` labeller, and its device frames/s.

  python3 scripts/gpu_engine_profile.py --out DIR [--object box_lid] [--frames 4096]
      [--batch 1024] [--hand-verts 778] [--object-verts N] [--device gpu] [--top 15]

Labels `bench`'s seeded frames (`bench.frames.make_frames`) with the labeller the `label`
command compiles (`MjxExecutor`, the zone sizes its host bounds pick, grown as `label` grows
them if a frame of the batch still overflowed: the safety net, `grow_compile_s` says if it
ran), counts the program's StableHLO ops, times `--repeats` calls of one batch
on the device (arguments already there, so no transfer), then records one call with
`jax.profiler` (a Perfetto trace) and sums the device-side events by kernel name. Writes
`DIR/profile.json` (frames/s, compile seconds, zone sizes, the kernel table) and
`DIR/profile.txt` (the table), and prints the table. The kernel names are XLA's fusion names;
`hlo_op` of the trace args names the HLO op where the trace has it.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import tempfile
import time


def kernel_table(trace_dir: str, top: int) -> tuple[list[dict], float]:
    """(top kernels by summed device time, total device microseconds) of a Perfetto trace."""
    paths = glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True)
    if not paths:
        return [], 0.0
    with gzip.open(max(paths, key=os.path.getmtime), "rt") as fh:
        trace = json.load(fh)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {}  # pid -> process name: device streams are named "/device:GPU:0 ..." or similar
    for ev in events:
        if ev.get("ph") == "M" and ev.get("name") == "process_name":
            names[ev.get("pid")] = str(ev.get("args", {}).get("name", ""))
    dev_pids = {p for p, n in names.items() if "/device:" in n and "CPU" not in n.upper()}
    tot = collections.defaultdict(float)
    cnt = collections.Counter()
    for ev in events:
        if ev.get("ph") != "X" or ev.get("pid") not in dev_pids:
            continue
        name = str(ev.get("name", "?"))
        tot[name] += float(ev.get("dur", 0.0))
        cnt[name] += 1
    total = sum(tot.values())
    rows = [{"kernel": k, "us": round(v, 1), "calls": cnt[k],
             "share": round(v / total, 4) if total else 0.0}
            for k, v in sorted(tot.items(), key=lambda kv: -kv[1])[:top]]
    return rows, total


def program_ops(lowered) -> int:
    """Operations of a lowered program (its StableHLO text, one `= dialect.op` per line)."""
    return sum(1 for line in lowered.as_text().splitlines()
               if re.search(r"= \"?[a-z_]+\.[a-z_]+", line))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--object", default="box_lid")
    ap.add_argument("--frames", type=int, default=4096)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--hand-verts", type=int, default=778)
    ap.add_argument("--object-verts", type=int, default=None,
                    help="upsample the object to about this many vertices (`bench --object-verts`)")
    ap.add_argument("--device", default="gpu")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--sweep-tri-chunk", type=int, nargs="*", default=[],
                    help="also time the labeller with these `label.hand_mask.TRI_CHUNK` values "
                         "(hand triangles per step of the object mask's dense scan), each "
                         "compiled at the final zone, labels compared with the default's")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    import jax

    from egophi.sim.bench.frames import make_frames, upsample_object
    from egophi.sim.bench.metrics import device_call_seconds
    from egophi.sim.label.backends import mjx as backend_mjx
    from egophi.sim.objects.load import load_object
    from egophi.sim.physics.contact import ContactParams
    from egophi.sim.scene.build import build_scene

    obj = load_object(args.object)
    if args.object_verts:
        obj = upsample_object(obj, args.object_verts)
    frames = make_frames(obj, args.frames, seed=0, hand_verts=args.hand_verts)
    seq = frames.sequence
    params = ContactParams()
    t0 = time.perf_counter()
    scene = build_scene(obj, tempfile.mkdtemp(), sequence=seq, progress=False)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ex = backend_mjx.MjxExecutor(seq, scene, params, batch=args.batch, device=args.device)
    put_s = time.perf_counter() - t0
    B = ex.batch
    call = jax.device_put(ex.args(0, B, B), ex.dev)
    t0 = time.perf_counter()
    zone = ex.zone
    lab = backend_mjx.compiled_labeller(ex.sa, call, zone, ex.dev)
    compile_s = time.perf_counter() - t0
    hlo_ops = program_ops(backend_mjx.jitted_labeller(zone, ex.dev).lower(ex.sa, *call))
    out = jax.device_get(lab(ex.sa, *call))
    grown = []
    while out["overflow"].any():  # what `label` does: grow the static sizes, compile again
        zone = ex.grow(zone, out, B)
        t0 = time.perf_counter()
        lab = backend_mjx.compiled_labeller(ex.sa, call, zone, ex.dev)
        grown.append(round(time.perf_counter() - t0, 2))
        out = jax.device_get(lab(ex.sa, *call))
    secs = device_call_seconds(lambda: lab(ex.sa, *call), args.repeats)[0]
    trace_dir = os.path.join(args.out, "trace")
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        jax.block_until_ready(lab(ex.sa, *call))
    rows, total_us = kernel_table(trace_dir, args.top)
    sweep = []
    if args.sweep_tri_chunk:
        import numpy as np

        from egophi.sim.label import hand_mask

        default = hand_mask.TRI_CHUNK
        for chunk in args.sweep_tri_chunk:
            hand_mask.TRI_CHUNK = int(chunk)
            backend_mjx._COMPILED.clear()  # a new trace: the constant is read while tracing
            backend_mjx._jitted.cache_clear()
            jax.clear_caches()
            t0 = time.perf_counter()
            exe = backend_mjx.compiled_labeller(ex.sa, call, zone, ex.dev)
            comp = time.perf_counter() - t0
            got = jax.device_get(exe(ex.sa, *call))
            ts = device_call_seconds(lambda exe=exe: exe(ex.sa, *call), args.repeats)[0]
            same = all(np.array_equal(np.asarray(got[k]), np.asarray(out[k])) for k in out
                       if k.endswith("contact"))
            sweep.append({"tri_chunk": int(chunk), "compile_s": round(comp, 2),
                          "frames_per_s": round(B / min(ts), 1), "masks_equal_default": same})
            print(f"TRI_CHUNK {chunk:4d}: {B / min(ts):9.1f} frames/s, compile {comp:5.1f} s, "
                  f"contact masks equal to TRI_CHUNK {default}'s: {same}")
        hand_mask.TRI_CHUNK = default
    res = {
        "object": args.object, "frames_per_call": B, "hand_verts": args.hand_verts,
        "device": str(ex.dev), "device_kind": getattr(ex.dev, "device_kind", ""),
        "start_zone": list(ex.zone), "zone": list(zone), "grow_compile_s": grown,
        "scene_build_s": round(build_s, 2),
        "executor_s": round(put_s, 2), "compile_s": round(compile_s, 2),
        "stablehlo_ops": hlo_ops, "call_s": sorted(secs), "frames_per_s": round(B / min(secs), 1),
        "overflow_frames": int(out["overflow"].sum()), "fallback_frames": int(out["fallback"].sum()),
        "profiled_device_us": round(total_us, 1), "kernels": rows, "tri_chunk_sweep": sweep,
    }
    lines = [f"{args.object} ({obj.num_verts} vertices), {args.hand_verts}-vertex hands, {B} frames per call on "
             f"{res['device_kind'] or res['device']}: {res['frames_per_s']} frames/s on the device "
             f"(best of {args.repeats}), compile {compile_s:.1f} s (+ {sum(grown):.1f} s to grow {ex.zone} -> {zone}), fallback "
             f"{res['fallback_frames']}, overflow {res['overflow_frames']}",
             f"profiled call: {total_us / 1e3:.2f} ms of device kernels",
             f"program: {hlo_ops} StableHLO ops",
             f"{'share':>6} {'ms':>8} {'calls':>6}  kernel"]
    for r in rows:
        lines.append(f"{100 * r['share']:5.1f}% {r['us'] / 1e3:8.3f} {r['calls']:6d}  "
                     f"{r['kernel'][:110]}")
    text = "\n".join(lines)
    print(text)
    with open(os.path.join(args.out, "profile.txt"), "w") as fh:
        fh.write(text + "\n")
    with open(os.path.join(args.out, "profile.json"), "w") as fh:
        json.dump(res, fh, indent=1)


if __name__ == "__main__":
    main()
