"""Report of `egophi-sim bench`: table, plot, JSON; stage timings; summary against targets.

`write_report` writes `bench.json`, `table.txt` and `speed_vs_error.png` (frames/s on a log
axis against p99 depth error, one marker per backend, the Pareto front dashed).

`stage_breakdown` times, on one batch of bench frames and the default setting, what
`compute_labels` runs: `put_model` (scene arrays to the device), the compile and one call of the
driver's labeller, every per-frame stage of `label.stages.STAGES` (the functions the labeller
composes: broad phase, candidates, exact query, penalty, reactions, object mask) and the
final scatter, each jitted alone; device-to-host transfer and label writing; and the compiled
call's device memory (XLA `memory_analysis`) per 1000 frames.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from egophi.sim.bench.core import BenchConfig, BenchPoint
from egophi.sim.bench.metrics import device_call_seconds, pareto_front
from egophi.sim.core.fileio import atomic_path, json_default, save_json
from egophi.sim.label.backends.registry import bench_names, parse_bench_name

# targets of the GPU run, reported against by `summary`
TARGET_FPS = 50_000
TARGET_P99_MM = 0.5
TARGET_SPEEDUP = 100.0
TARGET_BUILD_COMPILE_S = 30.0


def _median_time(fn, repeats: int = 3) -> float:
    return statistics.median(device_call_seconds(fn, repeats)[0])


def _timed_stages(sa, state, repeats: int = 3) -> dict:
    """Median seconds of each stage of `label.stages.STAGES` and of `scatter`, each jitted
    alone (`label.stages.batched`) on the state the stage before it left on the device."""
    import jax

    from egophi.sim.label import stages as frame_stages

    seconds = {}
    for fn in (*frame_stages.STAGES, frame_stages.scatter):
        call = jax.jit(frame_stages.batched(fn)).lower(sa, state).compile()
        seconds[fn.__name__] = _median_time(lambda call=call, st=state: call(sa, st), repeats)
        if fn is not frame_stages.scatter:
            state = call(sa, state)
    return seconds


def stage_breakdown(frames, setting, params, device, batch: int, tmp: Path) -> dict:
    """Seconds per stage of the default (exact grid) mjx path on one batch of `frames`.

    What is timed, on `device`, medians of 3 runs after compile:
      * `put_model_s`: the scene arrays to the device (as `MjxExecutor`, the driver's);
      * `compile_s`, `full_s`: compile and one call of the driver's compiled labeller
        (`label.backends.mjx.compiled_labeller`, what `compute_labels` runs), at the driver's zone
        sizes (`remembered_zone`, grown until the batch does not overflow);
      * `stages` (name -> s): every stage of `label.stages.STAGES`, the functions
        `label.stages.label_batch` composes, and its final `scatter`, each `jax.jit` of the
        (vmapped) stage alone on the state the previous stage left in device memory. XLA fuses
        across stages inside `full_s` but not across these calls: their sum `stages_sum_s`
        is near `full_s`, not equal to it;
      * `transfer_s`: the labeller's outputs to the host; `write_s`: writing the label file.

    Args:
      frames: `BenchFrames`.
      setting: `BenchSetting` of the scene (threshold, hull cap, culling).
      params: `ContactParams`.
      device: `jax.Device`.
      batch: frames per call (frames are repeated if fewer).
      tmp: scratch directory (scene, label file).

    Returns:
      dict of seconds / rates / MiB (keys printed by `format_breakdown`).
    """
    import jax

    from egophi.sim.bench.core import _build, _write_seconds
    from egophi.sim.label import stages as frame_stages
    from egophi.sim.label.backends import mjx as backend_mjx

    seq = frames.sequence.select(np.arange(batch) % frames.sequence.num_frames)
    scene, build_s = _build(frames.object, frames.sequence, setting, tmp)
    ex = backend_mjx.MjxExecutor(seq, scene, params, batch=batch, device=device.platform)
    sa, zone = ex.sa, ex.zone
    args = jax.device_put(ex.args(0, batch, batch), ex.dev)
    while True:  # the driver's sizes: grow until the batch fits
        t0 = time.perf_counter()
        full = backend_mjx.compiled_labeller(sa, args, zone, ex.dev)
        compile_s = time.perf_counter() - t0
        host = jax.device_get(full(sa, *args))
        if not np.any(host["overflow"]):
            break
        zone = ex.grow(zone, host, batch)
    t_full = _median_time(lambda: full(sa, *args))
    state = frame_stages.initial_state(*args, max_zone=zone[0], max_obj=zone[1])
    stages = _timed_stages(sa, state)
    res = jax.block_until_ready(full(sa, *args))
    t0 = time.perf_counter()
    host = jax.device_get(res)
    t_get = time.perf_counter() - t0
    write_s = _write_seconds({k: np.asarray(v) for k, v in host.items()}, tmp)
    mem = backend_mjx.footprint(full)
    return {"object": frames.object.name, "num_object_verts": frames.object.num_verts,
            "num_hand_verts": int(seq.left_verts.shape[1]), "device": str(device),
            "batch": batch, "kept_vertices": sa.num_slots, "max_zone": zone[0],
            "max_obj": zone[1], "num_pieces": len(scene.piece_geom_ids),
            "fallback_frames": int(np.sum(host["fallback"])), "scene_build_s": build_s,
            "put_model_s": ex.put_s, "compile_s": compile_s, "full_s": t_full,
            "stages": stages, "stages_sum_s": sum(stages.values()), "transfer_s": t_get,
            "write_s": write_s, "frames_per_s_device": batch / t_full,
            "frames_per_s_end_to_end": batch / (t_full + t_get + write_s),
            "device_mb_per_1000_frames": None if mem is None else mem / batch * 1000 / 2**20}


def breakdown_all(config, progress: bool = True) -> list[dict]:
    """`stage_breakdown` of the default setting for every object of a `BenchConfig`
    (on the GPU when JAX sees one, else the CPU; batch = the default, `config.batches[0]`).
    An object whose breakdown fails (e.g. out of device memory) gets a row with `error`."""
    from tqdm import tqdm

    from egophi.sim.bench.core import _device
    from egophi.sim.bench.frames import make_frames, upsample_object
    from egophi.sim.bench.settings import BenchSetting
    from egophi.sim.objects.load import load_object
    from egophi.sim.physics.contact import ContactParams

    device = _device("mjx-gpu") or _device("mjx-cpu")
    batch = int(config.batches[0])
    out = []
    with tempfile.TemporaryDirectory(prefix="egophi-breakdown-") as tmp:
        for name in tqdm(config.objects, desc="breakdown", disable=not progress):
            obj = load_object(name)
            if config.object_verts:
                obj = upsample_object(obj, int(config.object_verts))
            frames = make_frames(obj, config.frames, config.seed, config.hand_verts)
            try:
                out.append(stage_breakdown(frames, BenchSetting("mjx", batch=batch),
                                           ContactParams(), device, batch, Path(tmp)))
            except Exception as e:  # report the others (an OOM at a big batch is a result too)
                out.append({"object": obj.name, "batch": batch,
                            "error": f"{type(e).__name__}: {e}"[:300]})
    return out


def format_breakdown(rows: list[dict]) -> str:
    """Text table of `stage_breakdown` rows: seconds per call of B frames, per stage."""
    names = next((list(r["stages"]) for r in rows if "stages" in r), [])
    cols = ["put_model_s", "compile_s", *names, "stages_sum_s", "full_s", "transfer_s",
            "write_s"]

    def value(r, c):
        return r["stages"][c] if c in names else r[c]

    head = (f"{'object':<18}{'B':>6}{'kept':>6}"
            + "".join(f"{c.removesuffix('_s')[:11]:>12}" for c in cols)
            + f"{'fps dev':>10}{'fps e2e':>10}{'MB/1k fr':>9}{'build':>7}")
    lines = ["seconds per call of B frames; each stage jitted alone on the previous stage's "
             "state; full = the labeller compute_labels runs; fps = frames/s",
             head, "-" * len(head)]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['object'][:17]:<18}{r['batch']:>6}  failed: {r['error']}")
            continue
        mb = r["device_mb_per_1000_frames"]
        lines.append(f"{r['object'][:17]:<18}{r['batch']:>6}{r['kept_vertices']:>6}"
                     + "".join(f"{value(r, c):>12.4f}" for c in cols)
                     + f"{r['frames_per_s_device']:>10.0f}{r['frames_per_s_end_to_end']:>10.0f}"
                     + (f"{mb:>9.0f}" if mb is not None else f"{'-':>9}")
                     + f"{r['scene_build_s']:>7.1f}")
    return "\n".join(lines)


def summary(points, breakdown: list[dict] | None = None) -> list[dict]:
    """Per object: the default mjx point (best batch) against the targets and C MuJoCo."""
    rows = []
    for name, source in dict.fromkeys((p.object, p.frames_source) for p in points):
        mine = [p for p in points if (p.object, p.frames_source) == (name, source)
                and p.frames_per_s]
        c = [p for p in mine if p.setting.backend == "mujoco" and p.setting.varied == "default"]
        brute = [p for p in mine if p.setting.backend == "jax-brute"]
        for backend in (b for b in bench_names() if parse_bench_name(b)[1]):  # on a device
            cand = [p for p in mine if p.setting.backend == backend
                    and p.setting.varied in ("default", "batch")]
            if not cand:
                continue
            best = max(cand, key=lambda p: p.frames_per_s)
            c_fps = c[0].frames_per_s if c else None
            bd = next((b for b in breakdown or [] if b["object"] == name and "error" not in b
                       and source == "bench"), None)
            build_compile = None if bd is None else bd["scene_build_s"] + bd["put_model_s"] + \
                bd["compile_s"]
            rows.append({"object": name, "frames_source": source, "backend": backend,
                         "batch": best.setting.batch,
                         "frames_per_s": best.frames_per_s,
                         "p99_depth_mm": best.errors.depth_p99_mm if best.errors else None,
                         "mujoco_frames_per_s": c_fps,
                         "speedup_vs_mujoco": None if not c_fps else best.frames_per_s / c_fps,
                         "jax_brute_frames_per_s": brute[0].frames_per_s if brute else None,
                         "speedup_vs_jax_brute": best.frames_per_s / brute[0].frames_per_s
                         if brute else None,
                         "build_put_compile_s": build_compile,
                         "meets_fps": best.frames_per_s >= TARGET_FPS,
                         "meets_p99": bool(best.errors and best.errors.depth_p99_mm <= TARGET_P99_MM),
                         "meets_speedup": bool(c_fps and best.frames_per_s / c_fps >= TARGET_SPEEDUP),
                         "meets_build": None if build_compile is None
                         else build_compile <= TARGET_BUILD_COMPILE_S})
    return rows


def format_summary(rows: list[dict]) -> str:
    """Text table of `summary` rows."""
    def f(v, spec):
        return "-" if v is None else format(v, spec)

    head = (f"{'object':<18}{'backend':<9}{'B':>6}{'frames/s':>11}{'p99mm':>8}{'C fps':>8}"
            f"{'xC':>8}{'xbrute':>8}{'build+put+compile s':>21}  targets (fps, p99, xC, build)")
    lines = [head, "-" * len(head)]
    for r in rows:
        ok = "".join("-" if v is None else ("Y" if v else "n") for v in
                     (r["meets_fps"], r["meets_p99"], r["meets_speedup"], r["meets_build"]))
        src = r.get("frames_source", "bench")
        name = r["object"] if src == "bench" else f"{r['object']}@{src}"
        lines.append(f"{name[:17]:<18}{r['backend']:<9}{r['batch']:>6}"
                     f"{r['frames_per_s']:>11.1f}{f(r['p99_depth_mm'], '.3f'):>8}"
                     f"{f(r['mujoco_frames_per_s'], '.1f'):>8}{f(r['speedup_vs_mujoco'], '.1f'):>8}"
                     f"{f(r.get('speedup_vs_jax_brute'), '.1f'):>8}"
                     f"{f(r['build_put_compile_s'], '.1f'):>21}  {ok}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------

def _fmt(v, spec):
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def _source(p: BenchPoint) -> str:
    """`bench` / `synth:NAME 128/4096`: the frames' source, distinct / labelled if repeated."""
    n = p.distinct_frames
    return p.frames_source + (f" {n}/{p.frames}" if n is not None and n < p.frames else "")


def format_table(points: list[BenchPoint]) -> str:
    """Fixed-width text table of the points (one line each)."""
    head = (f"{'object':<16}{'frames':<20}{'backend':<10}{'setting':<22}{'frames/s':>10}{'+write':>9}"
            f"{'compile':>8}{'put':>6}{'build':>6}{'d50mm':>8}{'d99mm':>8}{'dmax':>8}"
            f"{'f99rel':>7}{'F1hand':>7}{'F1obj':>7}{'rssMB':>7}{'devMB':>7}")
    lines = [head, "-" * len(head)]
    for p in points:
        e = p.errors
        lines.append(
            f"{p.object[:15]:<16}{_source(p)[:19]:<20}{p.setting.backend:<10}{p.setting.label[:21]:<22}"
            f"{_fmt(p.frames_per_s, '.1f'):>10}{_fmt(p.frames_per_s_with_write, '.1f'):>9}"
            f"{_fmt(p.compile_s, '.1f'):>8}{_fmt(p.put_model_s, '.1f'):>6}"
            f"{_fmt(p.scene_build_s, '.1f'):>6}"
            f"{_fmt(e and e.depth_p50_mm, '.3f'):>8}{_fmt(e and e.depth_p99_mm, '.3f'):>8}"
            f"{_fmt(e and e.depth_max_mm, '.2f'):>8}{_fmt(e and e.force_rel_p99, '.3f'):>7}"
            f"{_fmt(e and e.hand_f1, '.3f'):>7}{_fmt(e and e.object_f1, '.3f'):>7}"
            f"{_fmt(p.host_rss_mb, '.0f'):>7}{_fmt(p.device_peak_mb, '.0f'):>7}"
            + (f"  {p.note}" if p.note.startswith(("failed", "no ", "device=")) else ""))
    return "\n".join(lines)


MARKERS = {"mjx-gpu": "o", "mjx-cpu": "s", "mujoco": "^", "reference": "D", "cpu": "P",
           "open3d": "x", "libigl": "v", "jax-brute": "*"}


def plot_speed_vs_error(points: list[BenchPoint], path, error_floor_mm: float = 1e-4,
                        title: str | None = None) -> None:
    """frames/s (log) against p99 depth error (symlog) with the Pareto front; written atomically.

    Args:
      points: bench points (failed ones are skipped).
      path: .png destination.
      error_floor_mm: linear range of the symlog error axis (the reference sits at 0).
      title: the figure title (default: the objects, the backends and the date).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [p for p in points if p.frames_per_s and p.errors is not None]
    fig, ax = plt.subplots(figsize=(9, 5), dpi=110)
    placed: list[tuple[float, float]] = []  # (error, log10 fps) of the labels written so far
    for backend, marker in MARKERS.items():
        sel = [p for p in ok if p.setting.backend == backend]
        if sel:
            ax.scatter([p.errors.depth_p99_mm for p in sel], [p.frames_per_s for p in sel],
                       marker=marker, s=40, label=backend, alpha=0.85)
            for p in sorted(sel, key=lambda q: -q.frames_per_s):
                if p.setting.varied != "default" or backend.startswith("mjx"):
                    at = (p.errors.depth_p99_mm, float(np.log10(p.frames_per_s)))
                    near = sum(abs(e - at[0]) <= 1e-3 * max(1.0, abs(at[0]))
                               and abs(f - at[1]) < 0.08 for e, f in placed)
                    placed.append(at)
                    ax.annotate(f"{p.object[:8]}:{p.setting.label}", (p.errors.depth_p99_mm,
                                p.frames_per_s), fontsize=6, alpha=0.7,
                                xytext=(4, 2 - 8 * near), textcoords="offset points")
    if ok:
        sp = np.array([p.frames_per_s for p in ok])
        er = np.array([p.errors.depth_p99_mm for p in ok])
        front = pareto_front(sp, er)
        ax.step(er[front], sp[front], where="post", color="k", lw=1, ls="--", label="Pareto front")
    ax.axvline(0.5, color="r", lw=0.8, ls=":", label="0.5 mm target")
    ax.set_xscale("symlog", linthresh=error_floor_mm)
    worst = max([p.errors.depth_p99_mm for p in ok] + [0.5])
    ax.set_xlim(-0.5 * error_floor_mm, 3 * worst)
    ax.set_yscale("log")
    ax.set_xlabel("p99 depth error vs reference (mm)")
    ax.set_ylabel("frames/s after compile")
    if title is None:
        objects = ", ".join(sorted({p.object for p in ok})) or "no points"
        backends = ", ".join(sorted({p.setting.backend for p in ok}))
        title = (f"labelling speed against error: {objects} ({backends}), "
                 f"{time.strftime('%Y-%m-%d', time.gmtime())}")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def machine_info() -> dict:
    """CPU model, core count, Python / JAX devices: where the numbers come from."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {"cpu": cpu, "cpu_count": os.cpu_count(), "python": platform.python_version(),
            "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime())}
    try:
        info["loadavg"] = os.getloadavg()
    except OSError:
        pass
    try:
        import jax

        info["jax"] = jax.__version__
        info["jax_devices"] = [str(d) for d in jax.devices()]
    except Exception as e:  # JAX missing or misconfigured: still report the CPU numbers
        info["jax"] = f"unavailable ({e})"
    return info


def write_report(points: list[BenchPoint], out_dir, config: BenchConfig,
                 extra: dict | None = None, plot: bool = True) -> Path:
    """Write `bench.json`, `table.txt` and `speed_vs_error.png` into `out_dir` (atomically).

    Args:
      points: the measured points.
      out_dir: output directory (created).
      config: the run's `BenchConfig` (stored in the JSON).
      extra: more top-level JSON keys (breakdown, summary).
      plot: also draw the png (False for cheap partial reports during the run).

    Returns:
      The output directory.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {"schema": "egophi-bench/1", "machine": machine_info(),
           "config": dataclasses.asdict(config),
           "error_definitions": {
               "depth": "|max(0,delta-s) - max(0,delta-s_ref)| over vertex-frames in the zone "
                        "of either, mm",
               "force_rel": "|f-f_ref|/max(|f_ref|, eps), eps = k*(delta-tau), over vertex-"
                            "frames in contact in either",
               "f1": "pooled F1 of boolean contact masks"},
           "points": [p.to_json() for p in points], **(extra or {})}
    save_json(out_dir / "bench.json", json.loads(json.dumps(doc, default=json_default)))
    with atomic_path(out_dir / "table.txt") as tmp:
        tmp.write_text(format_table(points) + "\n")
    if plot:
        plot_speed_vs_error(points, out_dir / "speed_vs_error.png")
    return out_dir
