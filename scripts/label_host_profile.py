"""Where the end-to-end time of `mjx` labelling goes: host set-up, host work per batch, device.

  python3 scripts/label_host_profile.py [--source bench|arctic-fixture] [--object box_lid]
      [--frames 8192] [--batch 1024] [--hand-verts 778] [--device gpu] [--repeats 2]
      [--out DIR] [--setup-only]

Labels the frames `bench` labels (its seeded frames of `--object`, or the converted ARCTIC
fixture of `bench --arctic-fixture`) with `label.backends.mjx.label_sequence`'s executor and
driver, once to compile, then `--repeats` timed runs in which every stage is timed with
`time.perf_counter` and the device is waited for explicitly (`jax.block_until_ready`), so
host and device seconds separate:

* set-up (once per sequence): the per-frame inputs, the scene arrays (cached), the host
  bounds of the static sizes (`label.inputs.mask_candidate_counts`, `zone_row_counts`);
* per batch: padding the inputs (`args`), the host->device copy (`device_put`), the
  dispatch of the compiled call, the wait for the device (`device`: the part of the device
  time the host did not hide behind its own work), the device->host copy (`device_get`),
  the driver's scatter into the outputs and the float64 host reference of flagged frames;
* the end-to-end frames/s of the same run, and of `label_sequence` itself (no timers).

`--setup-only` times only the executor's construction (`--repeats` fresh executors on
cached scene arrays, no labelling, no compile): the per-sequence host cost alone.

Prints a table, writes `DIR/host_profile.json` with `--out`. The counts of host<->device
transfers and waits per batch are printed too (one copy each way and one wait per batch
is the driver's design: `label.driver`).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import statistics
import tempfile
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", choices=("bench", "arctic-fixture"), default="bench")
    ap.add_argument("--object", default="box_lid")
    ap.add_argument("--frames", type=int, default=8192)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--hand-verts", type=int, default=778)
    ap.add_argument("--device", default="gpu")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default=None)
    ap.add_argument("--setup-only", action="store_true",
                    help="time only the executor's construction (host bounds, inputs)")
    args = ap.parse_args()

    import jax

    from egophi.sim.bench.frames import make_frames
    from egophi.sim.label import driver
    from egophi.sim.label.backends import mjx as backend_mjx
    from egophi.sim.objects.load import load_object
    from egophi.sim.physics.contact import ContactParams
    from egophi.sim.scene.build import build_scene

    tmp = tempfile.mkdtemp(prefix="egophi-host-profile-")
    if args.source == "bench":
        obj = load_object(args.object)
        seq = make_frames(obj, args.frames, seed=0, hand_verts=args.hand_verts).sequence
    else:
        from egophi.sim.bench.sources import arctic_fixture_sets

        fs = arctic_fixture_sets(args.frames, os.path.join(tmp, "fixture"))[0]
        obj, seq = fs.frames.object, fs.frames.sequence
    scene = build_scene(obj, os.path.join(tmp, "scene"), sequence=seq, progress=False)
    params = ContactParams()
    if args.setup_only:
        backend_mjx.MjxExecutor(seq, scene, params, batch=args.batch, device=args.device)
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            ex = backend_mjx.MjxExecutor(seq, scene, params, batch=args.batch, device=args.device)
            ts.append(time.perf_counter() - t0)
        print(f"{args.source} {obj.name}: {seq.num_frames} frames, executor set-up median "
              f"{statistics.median(ts):.3f} s (runs {', '.join(f'{t:.3f}' for t in ts)}), "
              f"zone {ex.zone}")
        return
    t0 = time.perf_counter()
    backend_mjx.label_sequence(seq, scene, params, batch=args.batch, device=args.device,
                               progress=False)
    first_s = time.perf_counter() - t0

    secs = collections.defaultdict(list)  # stage -> seconds of each occurrence
    counts = collections.Counter()

    def timed(name, fn, *a):
        t = time.perf_counter()
        out = fn(*a)
        secs[name].append(time.perf_counter() - t)
        return out

    class Timed(backend_mjx.MjxExecutor):
        def zone_for(self, batch):
            return timed("setup: host bounds (zone_for)", super().zone_for, batch)

        def dispatch(self, lo, hi, zone):
            a = timed("batch: args (pad)", self.args, lo, hi, self.batch)
            a = timed("batch: device_put", jax.device_put, a, self.dev)
            counts["host->device copies"] += 1
            exe = backend_mjx.compiled_labeller(self.sa, a, zone, self.dev)
            return timed("batch: dispatch", exe, self.sa, *a)

        def fetch(self, handle):
            timed("batch: device (wait)", jax.block_until_ready, handle)
            counts["device waits"] += 1
            counts["device->host copies"] += 1
            return timed("batch: device_get", jax.device_get, handle)

        def fallback(self, frames):
            return timed("host reference (flagged frames)", super().fallback, frames)

    runs = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        ex = timed("setup: executor (inputs, arrays, bounds)", Timed, seq, scene, params,
                   args.batch, args.device)
        t1 = time.perf_counter()
        _, meta = driver.drive(ex, progress=False)
        t2 = time.perf_counter()
        runs.append({"setup_s": t1 - t0, "drive_s": t2 - t1, "total_s": t2 - t0,
                     "fallback_frames": meta.get("fallback_frames", 0), "zone": ex.final_zone})
    plain = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        backend_mjx.label_sequence(seq, scene, params, batch=args.batch, device=args.device,
                                   progress=False)
        plain.append(time.perf_counter() - t0)
    F, R = seq.num_frames, args.repeats
    nb = -(-F // ex.batch)
    total = statistics.median(r["total_s"] for r in runs)
    drive_s = statistics.median(r["drive_s"] for r in runs)
    rows = {k: sum(v) / R for k, v in secs.items()}
    per_stage = {k: v for k, v in rows.items() if k.startswith("batch:")}
    host_batch = sum(v for k, v in per_stage.items() if k != "batch: device (wait)")
    dev = jax.devices(args.device)[0] if args.device != "auto" else jax.devices()[0]
    res = {
        "source": args.source, "object": obj.name, "frames": F, "batch": ex.batch,
        "batches": nb, "device": str(dev), "device_kind": getattr(dev, "device_kind", ""),
        "first_call_s": round(first_s, 3), "runs": runs, "stage_s_per_run": rows,
        "drive_unaccounted_s": drive_s - sum(per_stage.values())
        - rows.get("host reference (flagged frames)", 0.0),
        "end_to_end_frames_per_s": F / total,
        "label_sequence_frames_per_s": F / statistics.median(plain),
        "host_s_per_batch": host_batch / nb,
        "device_wait_s_per_batch": per_stage.get("batch: device (wait)", 0.0) / nb,
        "per_batch_counts": {k: v / (R * nb) for k, v in counts.items()},
    }
    lines = [f"{args.source} {obj.name}: {F} frames, {ex.batch} per call ({nb} calls) on "
             f"{res['device_kind'] or res['device']}; zone {runs[-1]['zone']}, "
             f"{runs[-1]['fallback_frames']} frames to the host reference",
             f"{'seconds/run':>12} {'per batch':>10}  stage"]
    for k, v in sorted(rows.items()):
        lines.append(f"{v:12.4f} {v / nb if k.startswith('batch:') else float('nan'):10.5f}  {k}")
    lines += [f"{res['drive_unaccounted_s']:12.4f} {'':>10}  drive: rest (scatter into outputs, "
              "tally, invalid frames)",
              f"end to end {res['end_to_end_frames_per_s']:.1f} frames/s (timed run), "
              f"label_sequence {res['label_sequence_frames_per_s']:.1f} frames/s (no timers)",
              f"host seconds per batch (args+put+dispatch+get) {res['host_s_per_batch']:.5f}, "
              f"device wait per batch {res['device_wait_s_per_batch']:.5f}",
              "per batch: " + ", ".join(f"{k} {v:g}" for k, v in res["per_batch_counts"].items())]
    print("\n".join(lines))
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "host_profile.json"), "w") as fh:
            json.dump(res, fh, indent=1, default=str)


if __name__ == "__main__":
    main()
