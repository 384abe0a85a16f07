"""`bench`: speed against error of every labelling backend and setting, on the same frames.

Everything runs in one process on one set of deterministic, contact-rich synthetic frames
(`make_frames`): the built-in hands are placed with a fingertip or pad at a signed distance
drawn from a mix (penetrating, touching, near, far) from a random point of the posed object.
Every backend (`mjx` on GPU when present and on CPU, `cpu`, the exact float64 `reference`) and
the peers asked for (`bench.peers`: C MuJoCo, Open3D, libigl, brute-force JAX; at the default
only) label those frames over a one-at-a-time grid around the default setting (CoACD
threshold, hull vertex cap, exact refinement on/off, culling on/off, candidate-pair cap,
refinement candidates K, batch size, float32/float64), and each point is scored against the
reference (`label_errors`).

Scores are defined in `egophi.sim.bench.metrics`, the grid in `egophi.sim.bench.settings`.

The frames come from `egophi.sim.bench.frames` (and the realistic ones of `--frames-from` /
`--arctic-fixture` from `egophi.sim.bench.sources`); `run_bench` here drives the backends;
`egophi.sim.bench.report` writes the table, `bench.json` and the plot.
"""

from __future__ import annotations

import dataclasses
import logging
import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egophi.sim.bench.frames import BenchFrames
from egophi.sim.bench.metrics import (
    ErrorStats,
    PeakRSS,
    device_peak_mb,
    first_and_timed,
    label_errors,
)
from egophi.sim.bench.peers import FULL_FRAMES, PEERS, SCENE_PEERS
from egophi.sim.bench.settings import BACKENDS, SCENELESS, BenchSetting, make_grid
from egophi.sim.core.devices import jax_device_name
from egophi.sim.core.errors import InputError
from egophi.sim.formats.label_schema import key_of
from egophi.sim.formats.sequence import SIDES

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------
# Running one point
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BenchPoint:
    """Measurements of one setting on one object's frames.

    Attributes:
      object:          object name.
      num_object_verts: V_O.
      num_hand_verts:  V_H of each hand.
      setting:         `BenchSetting`.
      frames:          F.
      frames_per_s:    F / median seconds of the timed runs (after compile), labels in host
                       memory; `None` if the point failed.
      frames_per_s_with_write: F / (median seconds + label-file writing seconds).
      seconds:         (R,) seconds of each timed run.
      compile_s:       first run minus the median timed run (jit compile), `mjx-*` only.
      put_model_s:     `mjx.put_model` + scene arrays to the device, `mjx-*` only.
      scene_build_s:   `build_scene` seconds (CoACD cached after the first build).
      write_s:         `write_labels` seconds of the labels.
      num_pieces:      convex pieces of the scene.
      kept_vertices:   hand vertices kept by culling (both hands).
      host_rss_mb:     peak host RSS during the point minus RSS at its start, MiB.
      device_peak_mb:  process-wide peak device memory after the point, MiB (GPU only).
      errors:          `ErrorStats` against `reference`, or None.
      note:            failure or caveat.
      frames_source:   where the frames come from (`bench.sources.FrameSet.source`: "bench"
                       for the adversarial frames, "synth:NAME", "arctic-fixture", ...).
      distinct_frames: distinct frames among `frames` (realistic sets are repeated cyclically).
    """

    object: str
    num_object_verts: int
    num_hand_verts: int
    setting: BenchSetting
    frames: int
    frames_per_s: float | None
    frames_per_s_with_write: float | None = None
    seconds: list = field(default_factory=list)
    compile_s: float | None = None
    put_model_s: float | None = None
    scene_build_s: float | None = None
    write_s: float | None = None
    num_pieces: int | None = None
    kept_vertices: int | None = None
    host_rss_mb: float | None = None
    device_peak_mb: float | None = None
    errors: ErrorStats | None = None
    note: str = ""
    frames_source: str = "bench"
    distinct_frames: int | None = None

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["label"] = self.setting.label
        return d


def _hands(seq) -> dict:
    return {s: (np.asarray(getattr(seq, f"{s}_verts"), np.float64),
                np.asarray(getattr(seq, f"{s}_faces"), np.int64), None) for s in SIDES}


def run_reference(frames: BenchFrames, params) -> dict:
    """Exact float64 labels of the frames (`physics.contact.reference_labels` on the true mesh), with
    the object's sign rule (`geometry.mesh_check.analyze_object`: the winding number for open or
    self-intersecting meshes), as the `reference` backend and every label path use it."""
    from egophi.sim.geometry.mesh_check import analyze_object
    from egophi.sim.physics.contact import reference_labels

    seq, obj = frames.sequence, frames.object
    posed = obj.pose(seq.object_arti, seq.object_rot, seq.object_trans)
    return reference_labels(_hands(seq), posed, np.asarray(obj.faces, np.int64), params,
                            sign_rule=analyze_object(obj).rule, face_rank=obj.face_parts)


def _device(backend: str):
    import jax

    if backend == "mjx-gpu":
        try:
            gpus = jax.devices("gpu")
        except RuntimeError:
            gpus = []
        return gpus[0] if gpus else None
    return jax.devices("cpu")[0]


def _frame_args(seq, lo, hi, B, dtype):
    """Padded (B, ...) inputs of `label_frames_jax` for frames [lo, hi)."""
    pad = B - (hi - lo)

    def p(a):
        a = np.asarray(a)[lo:hi]
        return np.concatenate([a, np.repeat(a[-1:], pad, 0)]) if pad else a

    return tuple(p(np.asarray(getattr(seq, k), dtype)) for k in
                 ("left_verts", "right_verts", "object_arti", "object_rot", "object_trans"))


def raw_frame_labels(sa, left_verts, right_verts, arti, rot, trans, params, radius) -> dict:
    """Labels of one frame from MJX's raw sphere-piece contacts (no exact refinement).

    A contact of a sphere of `radius` (>= delta: the scene's broad-phase pad) has
    `dist = s - radius`; `s` of a kept vertex = `radius + min dist` over its contacts, the
    normal = the deepest contact's frame normal turned to point out of the piece. No object
    labels.

    Returns:
      dict with `{side}_force (V,3)`, `{side}_contact (V,)`, `{side}_dist (V,)`.
    """
    import jax.numpy as jnp
    from mujoco import mjx

    from egophi.sim.core.rotation import axis_angle_to_matrix_jax
    from egophi.sim.physics.contact import penalty_forces

    R = axis_angle_to_matrix_jax(rot)
    lv, rv = (left_verts - trans) @ R, (right_verts - trans) @ R
    pts = jnp.concatenate([lv[sa.kept_left], rv[sa.kept_right]], 0)
    N = sa.num_slots
    d = sa.mjx_data
    qpos = (sa.qpos0 + arti * sa.qpos_arti).astype(d.qpos.dtype)
    d = d.replace(qpos=qpos, mocap_pos=d.mocap_pos.at[sa.mocap_of_slot].set(
        pts.astype(d.mocap_pos.dtype)))
    d = mjx.collision(sa.mjx_model, mjx.kinematics(sa.mjx_model, d))
    c = d._impl.contact
    g0, g1 = c.geom[:, 0], c.geom[:, 1]
    slot = jnp.maximum(sa.sphere_of_geom[g0], sa.sphere_of_geom[g1])
    hit = (c.dist < 0) & (slot >= 0) & (jnp.maximum(sa.piece_of_geom[g0], sa.piece_of_geom[g1]) >= 0)
    target = jnp.where(hit, slot, N)
    depth = jnp.where(hit, -c.dist, -jnp.inf)
    best = jnp.full((N + 1,), -jnp.inf, depth.dtype).at[target].max(depth)
    # MuJoCo's frame normal points from geom 0 to geom 1: outward when geom 0 is the piece
    sign = jnp.where(sa.piece_of_geom[g0] >= 0, 1.0, -1.0).astype(c.frame.dtype)
    is_best = hit & (depth >= best[target])
    normal = jnp.zeros((N + 1, 3), c.frame.dtype).at[jnp.where(is_best, slot, N)].set(
        c.frame[:, 0, :] * sign[:, None])[:N]
    best = best[:N]
    s = jnp.where(jnp.isfinite(best), radius - best, jnp.inf)
    force, contact, dist = penalty_forces(s, normal @ R.T, jnp.isfinite(best),
                                          params, jnp)
    from egophi.sim.label.exact import scatter_rows

    return scatter_rows(sa, jnp.arange(N), force, contact, dist, {})


def _direct_mjx(frames, scene, params, setting, device, repeats):
    """Raw (refine off) or float64 MJX labels with our own driver (no zone compaction).

    Returns:
      (dense outputs, first-call seconds, [timed seconds], put_model seconds).
    """
    import jax
    import jax.numpy as jnp

    from egophi.sim.label.backends import mjx as backend_mjx
    from egophi.sim.label.backends import mjx_arrays

    seq = frames.sequence
    F, B = seq.num_frames, int(min(setting.batch, seq.num_frames))
    f64 = setting.dtype == "float64"
    dt = np.float64 if f64 else np.float32
    with jax.enable_x64(f64):
        t0 = time.perf_counter()
        sa = mjx_arrays.make_scene_arrays(scene, seq.left_faces, seq.right_faces,
                                           seq.left_verts.shape[1], seq.right_verts.shape[1],
                                           num_near_verts=setting.num_near_verts, device=device,
                                           # the raw contacts need MJX's model and data
                                           candidates="grid" if setting.refine else "knn")
        if f64:
            # x64 mode makes new integers int64: widen the stored int32 indices to match
            wide = {np.dtype(np.float32): np.float64, np.dtype(np.int32): np.int64}
            sa = jax.tree_util.tree_map(
                lambda x: x.astype(wide[x.dtype]) if getattr(x, "dtype", None) in wide else x, sa)
        sa = jax.block_until_ready(sa)
        put_s = time.perf_counter() - t0
        dparams = params.resolved(dt)
        radius = jnp.asarray(float(getattr(scene, "sphere_radius", 0.0) or params.delta), dt)
        if setting.refine:
            N = sa.num_slots

            def one(sa, lv, rv, a, r, t, p):
                return backend_mjx.label_frames_jax(sa, lv, rv, a, r, t, p, max_zone=N)
        else:
            def one(sa, lv, rv, a, r, t, p):
                return jax.vmap(raw_frame_labels, (None, 0, 0, 0, 0, 0, None, None))(
                    sa, lv, rv, a, r, t, p, radius)
        fn = jax.jit(one)

        def run_all():
            res = []
            for lo in range(0, F, B):
                hi = min(F, lo + B)
                args = jax.device_put(_frame_args(seq, lo, hi, B, dt), device)
                out = jax.device_get(fn(sa, *args, dparams))
                res.append({k: np.asarray(v)[:hi - lo] for k, v in out.items()})
            return {k: np.concatenate([r[k] for r in res]) for k in res[0]}

        out, first, secs = first_and_timed(run_all, repeats)
    V_O = frames.object.num_verts
    out.setdefault(key_of("object", "force"), np.zeros((F, V_O, 3), np.float32))
    out.setdefault(key_of("object", "contact"), np.zeros((F, V_O), bool))
    return out, first, secs, put_s


def _write_seconds(out: dict, tmp: Path) -> float:
    from egophi.sim.formats.label_schema import ARRAY_KEYS
    from egophi.sim.formats.labels import Labels, write_labels

    labels = Labels(**{k: np.asarray(out[k]) for k in ARRAY_KEYS}, meta={"bench": True})
    t0 = time.perf_counter()
    write_labels(tmp / "labels.npz", labels)
    return time.perf_counter() - t0


def run_point(frames: BenchFrames, scene, scene_build_s: float | None, setting: BenchSetting,
              params, ref: dict | None, repeats: int, tmp: Path) -> tuple[BenchPoint, dict]:
    """Run one setting on the frames and score it against `ref`.

    The host backends (`reference`, `cpu`) and the CPU peers (`mujoco`, ...) label only the first
    `len(ref)` frames (the error frames); `mjx-*` and `jax-brute` label all of them
    (throughput needs frames >= batch) and are scored on the first `len(ref)`.

    Returns:
      (the point, the backend's dense outputs).
    """
    from egophi.sim.label.backends import mjx as backend_mjx

    seq, obj = frames.sequence, frames.object
    n_err = seq.num_frames if ref is None else int(ref[key_of("object", "contact")].shape[0])
    if not setting.backend.startswith("mjx") and setting.backend not in FULL_FRAMES:
        seq = seq.slice(0, n_err)
    F = seq.num_frames
    common = dict(object=obj.name, num_object_verts=obj.num_verts,
                  num_hand_verts=int(seq.left_verts.shape[1]), setting=setting, frames=F)
    compile_s = put_s = dev_peak = None
    info = {}
    dev = None
    with PeakRSS() as rss:
        if setting.backend == "reference":
            t0 = time.perf_counter()
            out = run_reference(frames, params) if ref is None else ref
            secs = [time.perf_counter() - t0] if ref is None else [np.nan]
        elif setting.backend == "cpu":
            from egophi.sim.label.backends import cpu as backend_cpu

            t0 = time.perf_counter()
            out, info = backend_cpu.label_sequence(seq, params, obj=obj, progress=False)
            secs = [time.perf_counter() - t0]
        elif setting.backend == "jax-brute":
            from egophi.sim.bench.brute import brute_labels

            run = brute_labels(frames, params, batch=setting.batch, repeats=repeats)
            out, secs, dev = run.labels, run.seconds, run.device
            compile_s = max(0.0, run.first_s - statistics.median(secs))
            dev_peak = device_peak_mb(dev)
            info = {"note": f"device={jax_device_name(dev)}, chunk={run.chunk}"}
        elif setting.backend in SCENE_PEERS:  # C MuJoCo (its meta: kept vertices, misses)
            from egophi.sim.bench.c_mujoco import label_sequence

            t0 = time.perf_counter()
            out, info = label_sequence(seq, scene, params, progress=False)
            secs = [time.perf_counter() - t0]
        elif setting.backend in PEERS:
            from egophi.sim.bench.peers import peer_labels

            t0 = time.perf_counter()
            out = peer_labels(setting.backend, dataclasses.replace(frames, sequence=seq), params)
            secs = [time.perf_counter() - t0]
        else:
            dev = _device(setting.backend)
            if dev is None:
                return BenchPoint(**common, frames_per_s=None, note="no GPU visible to JAX"), {}
            if setting.refine and setting.dtype == "float32":
                def call():
                    return backend_mjx.label_sequence(seq, scene, params, batch=setting.batch,
                                                      device=dev.platform, progress=False,
                                                      num_near_verts=setting.num_near_verts)
                t0 = time.perf_counter()
                out, info = call()
                first = time.perf_counter() - t0
                put_s = info.get("timing", {}).get("put_model_s")
                secs = []
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    out, info = call()
                    secs.append(time.perf_counter() - t0)
                first -= put_s or 0.0
            else:
                out, first, secs, put_s = _direct_mjx(frames, scene, params, setting, dev, repeats)
            # the first call labels every frame too: compile = first - a steady run
            compile_s = max(0.0, first - statistics.median(secs))
            dev_peak = device_peak_mb(dev)
    write_s = _write_seconds(out, tmp)
    med = statistics.median(secs)
    fps = F / med if np.isfinite(med) and med > 0 else None
    errors = None
    if ref is not None:
        errors = label_errors({k: v[:n_err] for k, v in out.items()}, ref, params.delta, params.tau, params.spring_constant,
                              object_labels=setting.refine or not setting.backend.startswith("mjx"))
    note = info.get("note", "")
    if setting.backend.startswith("mjx") and setting.refine and setting.dtype == "float32":
        note = f"zone_reruns={info.get('zone_reruns')}, max_zone={info.get('max_zone')}"
    kept = info.get("kept_vertices")
    pieces = None if scene is None else len(scene.piece_geom_ids)
    point = BenchPoint(**common, frames_per_s=fps,
                       frames_per_s_with_write=None if fps is None else F / (med + write_s),
                       seconds=[round(float(s), 4) for s in secs], compile_s=compile_s,
                       put_model_s=put_s, scene_build_s=scene_build_s, write_s=write_s,
                       num_pieces=pieces, kept_vertices=kept, host_rss_mb=rss.delta_mb,
                       device_peak_mb=dev_peak, errors=errors, note=note)
    return point, out


@dataclass(frozen=True)
class BenchConfig:
    """What `run_bench` runs.

    Attributes:
      objects:      object specs `load_object` reads (built-in names, zoo:NAME, files, dirs).
      frames:       F frames per object.
      backends:     subset of `BACKENDS`.
      batches:      mjx batch sizes (first = default).
      repeats:      timed runs per mjx point (median reported).
      hand_verts:   V_H of each hand (634 built-in, 778 MANO-sized).
      object_verts: upsample objects to about this many vertices (None: as built in).
      quick:        the small grid.
      error_frames: the host backends and peers label only the first this many frames (errors are
                    measured there); None: all frames.
      seed:         frame generator seed.
      axes:         axis -> values override of the grid (None: `QUICK_AXES` / `FULL_AXES`).
      peers:        peer labellers to run beside the backends (`bench.peers.PEERS`).
      frames_from:  datasets / sequence files whose frames are labelled too (`bench.sources`).
      arctic_fixture: also the converted ARCTIC fixture's frames.
    """

    objects: tuple = ("box_lid",)
    frames: int = 256
    backends: tuple = BACKENDS
    batches: tuple = (256,)
    repeats: int = 3
    hand_verts: int | None = None
    object_verts: int | None = None
    quick: bool = False
    error_frames: int | None = None
    seed: int = 0
    axes: dict | None = None
    peers: tuple = ()
    frames_from: tuple = ()
    arctic_fixture: bool = False


def _build(obj, seq, setting: BenchSetting, root: Path):
    from egophi.sim.scene.build import build_scene

    name = "scene_" + "_".join(str(v) for v in setting.scene_key).replace(".", "p")
    t0 = time.perf_counter()
    scene = build_scene(obj, root / obj.name / name, sequence=seq, cull=setting.cull,
                        coacd_threshold=setting.coacd_threshold,
                        max_hull_verts=setting.max_hull_verts, max_pairs=setting.max_pairs,
                        progress=False)
    return scene, time.perf_counter() - t0


def run_bench(config: BenchConfig, progress: bool = True, on_point=None) -> list[BenchPoint]:
    """Run the grid on every frame set (the adversarial frames of each object, then the
    realistic ones: `bench.sources`); every backend labels the same frames in this process.

    Args:
      config: what to run.
      progress: tqdm bar over the grid points.
      on_point: called with the list of points so far after each point (partial reports).

    Raises:
      InputError: unknown object or backend, or bad sizes.
    """
    from tqdm import tqdm

    from egophi.sim.objects.load import load_object
    from egophi.sim.physics.contact import ContactParams

    bad = [b for b in config.backends if b not in BACKENDS]
    if bad:
        raise InputError(f"--backends: unknown {bad} (choose from {', '.join(BACKENDS)})")
    for name in config.objects:  # anything `load_object` reads: built-in, zoo:NAME, file, dir
        try:
            load_object(name)
        except InputError as e:
            raise InputError(f"--objects: {e}") from None
    if config.repeats < 1 or any(int(b) < 1 for b in config.batches):
        raise InputError("--repeats and --batch sizes must be >= 1")
    params = ContactParams()
    bad = [p for p in config.peers if p not in PEERS]
    if bad:
        raise InputError(f"--peers: unknown {bad} (choose from {', '.join(PEERS)})")
    if config.peers:
        from egophi.sim.bench.peers import require

        for p in config.peers:  # a missing extra is one line before anything runs
            require(p)
    grid = make_grid(config.backends, config.batches, config.quick, axes=config.axes)
    grid += [BenchSetting(p, batch=int(config.batches[0])) for p in config.peers]
    if "mjx-gpu" in config.backends and _device("mjx-gpu") is None:  # one "no GPU" line
        grid = [g for g in grid if g.backend != "mjx-gpu" or g.varied == "default"]
    points: list[BenchPoint] = []
    with tempfile.TemporaryDirectory(prefix="egophi-bench-") as tmp:
        tmp = Path(tmp)
        from egophi.sim.bench.sources import frame_sets

        sets = frame_sets(config, tmp)
        if not sets:
            raise InputError("nothing to label: give --object, --frames-from or --arctic-fixture")
        bar = tqdm(total=len(grid) * len(sets), unit="point", disable=not progress, desc="bench")
        for fset in sets:
            frames, obj = fset.frames, fset.frames.object
            n_err = min(config.error_frames or config.frames, fset.distinct)
            err_frames = dataclasses.replace(frames, sequence=frames.sequence.slice(0, n_err))
            where = dict(frames_source=fset.source, distinct_frames=fset.distinct)
            t0 = time.perf_counter()
            ref = run_reference(err_frames, params)
            ref_s = time.perf_counter() - t0
            scenes = {}
            for setting in grid:
                bar.set_postfix_str(f"{obj.name}@{fset.source} {setting.backend} {setting.label}")
                scene, build_s = None, None
                if setting.backend in SCENE_PEERS or setting.backend not in SCENELESS + PEERS:
                    if setting.scene_key not in scenes:
                        scenes[setting.scene_key] = _build(obj, frames.sequence, setting, tmp)
                    scene, build_s = scenes[setting.scene_key]
                try:
                    point, _ = run_point(frames, scene, build_s, setting, params, ref,
                                         config.repeats, tmp)
                    point = dataclasses.replace(point, **where)
                except Exception as e:  # one failing setting must not lose the others
                    log.warning("%s %s %s failed: %s", obj.name, setting.backend, setting.label, e)
                    point = BenchPoint(object=obj.name, num_object_verts=obj.num_verts,
                                       num_hand_verts=int(frames.sequence.left_verts.shape[1]),
                                       setting=setting, frames=config.frames, frames_per_s=None,
                                       note=f"failed: {type(e).__name__}: {e}"[:300], **where)
                if setting.backend == "reference":
                    point = dataclasses.replace(point, frames_per_s=n_err / ref_s,
                                                seconds=[round(ref_s, 4)])
                points.append(point)
                bar.update()
                if on_point is not None:
                    on_point(points)
    bar.close()
    return points
