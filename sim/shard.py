"""Labelling at scale: frames sharded over the local devices, sequences sharded over Ray workers.

Two independent ways to spread the `mjx` labeller (`egophi.sim.backend_mjx`) over hardware:

* **Frames over local devices, one process** (`label_sequence_sharded`). The frames of a
  sequence are cut into calls of `per_device_batch x num_devices` frames; each call's frame
  arrays are placed with a `NamedSharding` over a 1-D mesh (axis `"frames"`), the scene is
  replicated, and `jax.shard_map` runs the *single-device* labeller `label_frames_jax` on every
  device's block. Frames are independent (`jax.vmap` in `backend_mjx`), so no communication is
  needed and each device runs the same program as one-device labelling: the labels are
  bitwise identical to `compute_labels(..., backend="mjx")` (tested with two XLA host devices).
  The last call is padded with invalid frames (both hands absent), which are discarded.
* **Sequences over Ray workers** (`label_with_ray`). Sequences are grouped into shards
  (balanced by file size); one Ray task labels one shard with any backend and writes each
  label file atomically (`labels.write_labels` -> `fileio.atomic_path`). A label file that
  already exists is skipped, both before submitting and inside the task, so an interrupted run
  resumes where it stopped and never leaves a half-written file. Each worker process keeps its
  loaded scene, so `put_model` and the compile are paid once per worker, not per sequence.

Nothing here is needed for one-device, one-process labelling; `egophi-sim label` wires these in
with `--shard auto|none`, `--ray [ADDRESS]` and `--ray-workers N`.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import socket
import time
from collections.abc import Sequence as SequenceOf
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from egophi.sim.errors import InputError

if TYPE_CHECKING:  # jax and mujoco are imported inside the functions (cheap CLI imports)
    from egophi.sim.contact import ContactParams
    from egophi.sim.labels import Labels
    from egophi.sim.scene import Scene
    from egophi.sim.sequence import Sequence

log = logging.getLogger(__name__)

FRAME_AXIS = "frames"  # name of the 1-D device mesh axis that frames are split over
CPU_PER_DEVICE_BATCH = 16  # frames per device per call on CPU when no batch is given
GPU_PER_DEVICE_CAP = 4096  # most frames per device per call on GPU (as backend_mjx's cap)


# ---------------------------------------------------------------------------------------------
# Frame plan (pure)
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FramePlan:
    """How the frames of one sequence are cut into sharded calls.

    Attributes:
      num_frames:       int  F, frames of the sequence.
      num_devices:      int  D, devices of the mesh.
      per_device_batch: int  b, frames each device labels per call.
      call_frames:      int  b * D, frames per call (the global batch).
      num_calls:        int  ceil(F / (b * D)).
      padded_frames:    int  num_calls * b * D - F, invalid frames appended to the last call.
    """

    num_frames: int
    num_devices: int
    per_device_batch: int
    call_frames: int
    num_calls: int
    padded_frames: int

    def call_range(self, i: int) -> tuple[int, int]:
        """[lo, hi) real frames of call `i` (hi - lo < call_frames only for the last call)."""
        lo = i * self.call_frames
        return lo, min(self.num_frames, lo + self.call_frames)


def plan_frames(num_frames: int, num_devices: int, per_device_batch: int) -> FramePlan:
    """Cut F frames into calls of `per_device_batch` frames on each of `num_devices` devices.

    The per-device batch is lowered to ceil(F / D) when the sequence is short, so a short
    sequence does not pay for a large padded call.

    Raises:
      ValueError: a non-positive device count or batch, or a negative frame count.
    """
    if num_devices < 1 or per_device_batch < 1 or num_frames < 0:
        raise ValueError(f"plan_frames: need num_frames >= 0 and positive devices/batch, got "
                         f"{num_frames}, {num_devices}, {per_device_batch}")
    b = max(1, min(per_device_batch, math.ceil(num_frames / num_devices)))
    call = b * num_devices
    calls = math.ceil(num_frames / call)
    return FramePlan(num_frames=num_frames, num_devices=num_devices, per_device_batch=b,
                     call_frames=call, num_calls=calls, padded_frames=calls * call - num_frames)


def pad_frames(a: np.ndarray, lo: int, hi: int, size: int, fill=0) -> np.ndarray:
    """Frames a[lo:hi] padded with `fill` to `size` frames along axis 0."""
    a = a[lo:hi]
    pad = size - a.shape[0]
    if pad <= 0:
        return a
    return np.concatenate([a, np.full((pad, *a.shape[1:]), fill, a.dtype)])


# ---------------------------------------------------------------------------------------------
# Devices and the sharded labeller
# ---------------------------------------------------------------------------------------------

def resolve_devices(devices="auto") -> list:
    """The local JAX devices to shard frames over.

    Args:
      devices: "auto" (every local device of JAX's default backend: all GPUs when present, else
        the CPU devices, one unless `XLA_FLAGS=--xla_force_host_platform_device_count=N`),
        "cpu" / "gpu" (every local device of that platform), a positive int N (the first N
        "auto" devices), or a sequence of `jax.Device`.

    Returns:
      A non-empty list of `jax.Device`.

    Raises:
      InputError: an unknown name, no such devices, or more devices asked for than present.
    """
    import jax

    if isinstance(devices, str):
        name = devices.lower()
        if name == "auto":
            return list(jax.local_devices())
        if name in ("cpu", "gpu"):
            try:
                found = list(jax.local_devices(backend=name))
            except RuntimeError:
                found = []
            if not found:
                raise InputError(f"--shard: JAX sees no {name.upper()} device")
            return found
        if name.isdigit():
            devices = int(name)
        else:
            raise InputError(f"--shard: expected auto, none, cpu, gpu or a device count, got "
                             f"{devices!r}")
    if isinstance(devices, (int, np.integer)):
        have = list(jax.local_devices())
        if not 1 <= devices <= len(have):
            raise InputError(f"--shard: asked for {devices} devices, JAX sees {len(have)} "
                             f"({have[0].platform})")
        return have[:int(devices)]
    found = list(devices)
    if not found:
        raise InputError("--shard: empty device list")
    return found


def frame_mesh(devices: SequenceOf):
    """1-D `jax.sharding.Mesh` with axis `FRAME_AXIS` over `devices`."""
    from jax.sharding import Mesh

    return Mesh(np.asarray(list(devices), dtype=object), (FRAME_AXIS,))


@functools.lru_cache(maxsize=8)
def sharded_labeller(max_zone: int, mesh):
    """`jax.jit(jax.shard_map(label_frames_jax))`: frames split over `mesh`, scene replicated.

    Arguments of the returned function, in order: scene arrays (replicated), left_verts
    (B,V_L,3), right_verts (B,V_R,3), left_valid (B,), right_valid (B,), arti (B,), rot (B,3),
    trans (B,3) (all split along frames, B = per-device batch x devices), and the replicated
    scalars k, delta, tau. Returns `label_frames_jax`'s dict, split along frames.
    """
    import jax
    from jax.sharding import PartitionSpec as P

    from egophi.sim.backend_mjx import label_frames_jax

    def per_device(sa, lv, rv, lval, rval, arti, rot, trans, k, delta, tau):
        # The same call as backend_mjx's single-device `jitted_labeller`, on this device's block.
        return label_frames_jax(sa, lv, rv, arti, rot, trans, k, delta, tau, lval, rval,
                                max_zone=max_zone)

    split, rep = P(FRAME_AXIS), P()
    fn = jax.shard_map(per_device, mesh=mesh, in_specs=(rep,) + (split,) * 7 + (rep,) * 3,
                       out_specs=split)
    return jax.jit(fn)


_REPLICATED: dict = {}


def replicated_scene_arrays(scene, left_faces, right_faces, num_left_verts, num_right_verts,
                            mesh, num_near_verts: int = 8):
    """`backend_mjx.SceneArrays` of `scene`, replicated on every device of `mesh` (cached)."""
    import jax
    from jax.sharding import NamedSharding, PartitionSpec

    from egophi.sim.backend_mjx import cached_scene_arrays

    first = mesh.devices.reshape(-1)[0]
    sa = cached_scene_arrays(scene, left_faces, right_faces, num_left_verts, num_right_verts,
                             num_near_verts=num_near_verts, device=first)
    key = (id(sa), tuple(d.id for d in mesh.devices.reshape(-1)))
    hit = _REPLICATED.get(key)
    if hit is not None and hit[0] is sa:
        return hit[1]
    rep = jax.device_put(sa, NamedSharding(mesh, PartitionSpec()))
    if len(_REPLICATED) >= 4:
        _REPLICATED.pop(next(iter(_REPLICATED)))
    _REPLICATED[key] = (sa, rep)
    return rep


def _default_per_device_batch(devices) -> int:
    return GPU_PER_DEVICE_CAP // 4 if devices[0].platform == "gpu" else CPU_PER_DEVICE_BATCH


# ---------------------------------------------------------------------------------------------
# Sequence driver
# ---------------------------------------------------------------------------------------------

def label_arrays_sharded(seq: Sequence, scene: Scene, params: ContactParams, devices="auto",
                         batch: int | None = None, progress: bool = True,
                         num_near_verts: int = 8) -> tuple[dict, dict]:
    """Label a sequence with the `mjx` labeller, frames split over local devices.

    The driver mirrors `backend_mjx.label_sequence` (same inputs, zone size rule, overflow
    reruns and masking of invalid frames) so its outputs are identical; one call is kept in
    flight while the previous one is copied back.

    Args:
      seq: the sequence.
      scene: its scene (`load_scene`).
      params: contact parameters (k, delta, tau).
      devices: see `resolve_devices`.
      batch: frames per device per call; None: 1024 on GPU, 16 on CPU (capped at ceil(F/D)).
      progress: tqdm bar over frames.
      num_near_verts: K, nearest object vertices whose one-rings are the exact candidates.

    Returns:
      (dense label arrays dict, backend meta dict), as the backends of `labels.BACKENDS`.
    """
    import jax
    from jax.sharding import NamedSharding, PartitionSpec
    from tqdm import tqdm

    from egophi.sim.backend_mjx import SMALL_ZONE
    from egophi.sim.labels import SIDES, empty_hand, hand_inputs, object_pose_inputs

    devs = resolve_devices(devices)
    mesh = frame_mesh(devs)
    arti, rot, trans = object_pose_inputs(seq)
    F = arti.shape[0]
    hands = {s: hand_inputs(seq, s) for s in SIDES}
    nv = {s: (0 if hands[s][0] is None else hands[s][0].shape[1]) for s in SIDES}
    t0 = time.perf_counter()
    sa = replicated_scene_arrays(scene, hands["left"][1], hands["right"][1], nv["left"],
                                 nv["right"], mesh, num_near_verts=num_near_verts)
    t_put = time.perf_counter() - t0
    f32 = np.float32
    verts = {s: (np.zeros((F, nv[s], 3), f32) if hands[s][0] is None else hands[s][0].astype(f32))
             for s in SIDES}
    valid = {s: hands[s][2] for s in SIDES}
    pose = (arti.astype(f32), rot.astype(f32), trans.astype(f32))
    scalars = (f32(params.spring_constant), f32(params.delta), f32(params.tau))

    out = {}
    for s in SIDES:
        out.update(zip((f"{s}_force", f"{s}_contact", f"{s}_dist"), empty_hand(F, nv[s])))
    V_O = int(sa.object_verts.shape[0])
    out["object_force"] = np.zeros((F, V_O, 3), np.float32)
    out["object_contact"] = np.zeros((F, V_O), bool)
    N = sa.num_slots
    base_meta = {"device": devs[0].platform, "num_devices": len(devs),
                 "sharding": f"frames over a 1-D mesh of {len(devs)} device(s) (shard_map)"}
    if N == 0 or F == 0:  # every vertex culled, or no frames: nothing can touch
        return out, {**base_meta, "kept_vertices": N, "timing": {}}
    plan = plan_frames(F, len(devs), batch or _default_per_device_batch(devs))
    split = NamedSharding(mesh, PartitionSpec(FRAME_AXIS))
    rep = NamedSharding(mesh, PartitionSpec())
    scalars = jax.device_put(scalars, rep)

    def call_args(i):
        lo, hi = plan.call_range(i)
        B = plan.call_frames
        frames = (pad_frames(verts["left"], lo, hi, B), pad_frames(verts["right"], lo, hi, B),
                  pad_frames(valid["left"], lo, hi, B, False),
                  pad_frames(valid["right"], lo, hi, B, False),
                  *(pad_frames(a, lo, hi, B) for a in pose))
        return jax.device_put(frames, split)

    # Same rule as backend_mjx.label_sequence: refine every kept vertex when there are few.
    max_zone = N if N <= SMALL_ZONE else int(2 ** math.ceil(math.log2(max(1, N // 4))))
    stats = {"reruns": 0, "max_seen": 0, "first_call_s": 0.0}

    def finish(i, frames, res, zone_used):
        nonlocal max_zone
        lo, hi = plan.call_range(i)
        n = hi - lo
        while True:
            res = jax.device_get(res)
            if i == 0 and not stats["first_call_s"]:
                stats["first_call_s"] = time.perf_counter() - t_start
            seen = int(np.max(res["num_zone"][:n], initial=0))
            stats["max_seen"] = max(stats["max_seen"], seen)
            if not np.any(res["overflow"][:n]):
                break
            zone_used = max_zone = max(max_zone, int(min(N, 2 ** math.ceil(math.log2(seen)))))
            stats["reruns"] += 1
            res = sharded_labeller(zone_used, mesh)(sa, *frames, *scalars)
        for key in out:
            out[key][lo:hi] = res[key][:n]
        bar.update(n)

    bar = tqdm(total=F, unit="frame", disable=not progress,
               desc=f"label mjx x{len(devs)} {devs[0].platform}")
    t_start = time.perf_counter()
    pending = None
    for i in range(plan.num_calls):
        frames = call_args(i)
        res = sharded_labeller(max_zone, mesh)(sa, *frames, *scalars)  # async dispatch
        if pending is not None:
            finish(*pending)
        pending = (i, frames, res, max_zone)
    if pending is not None:
        finish(*pending)
    bar.close()
    total = time.perf_counter() - t_start
    for s in SIDES:
        if nv[s]:
            out[f"{s}_force"][~valid[s]] = 0.0
            out[f"{s}_contact"][~valid[s]] = False
            out[f"{s}_dist"][~valid[s]] = np.inf
    rest = F - min(F, plan.call_frames)
    meta = {**base_meta, "devices": [str(d) for d in devs],
            "per_device_batch": plan.per_device_batch, "batch": plan.call_frames,
            "padded_frames": plan.padded_frames, "max_zone": max_zone,
            "num_near_verts": sa.num_near_verts, "zone_reruns": stats["reruns"],
            "max_zone_vertices": stats["max_seen"], "kept_vertices": N,
            "timing": {"put_model_s": round(t_put, 3),
                       "first_call_s": round(stats["first_call_s"], 3),
                       "frames_per_s_after_compile": round(
                           rest / max(total - stats["first_call_s"], 1e-9), 2) if rest else None}}
    return out, meta


def run_sharded(seq, scene, params, batch, device, progress, devices=None):
    """Runner with the signature of `labels.BACKENDS` entries (for wiring into `compute_labels`).

    `device` ("cpu" | "gpu" | "auto"/None) picks the platform when `devices` is None.
    """
    if devices is None:
        devices = (device or "auto").lower()
    return label_arrays_sharded(seq, scene, params, devices=devices, batch=batch,
                                progress=progress)


def label_sequence_sharded(seq: Sequence, scene: Scene, params: ContactParams | None = None,
                           devices="auto", batch: int | None = None,
                           progress: bool = True, recull: bool = True) -> Labels:
    """`compute_labels(seq, scene, backend="mjx")` with the frames split over local devices.

    Args:
      seq: the sequence.
      scene: the scene built for `seq.object`.
      params: contact parameters; default: the scene's (as `compute_labels`).
      devices: see `resolve_devices` ("auto": every local device).
      batch: frames per device per call (see `label_arrays_sharded`).
      progress: tqdm bar over frames.
      recull: re-cull a culled scene that does not cover `seq` (see `compute_labels`).

    Returns:
      Dense `Labels`, equal to the single-device `mjx` labels; `meta["backend"]` is "mjx" and
      `meta["num_devices"]`, `meta["sharding"]` record the split.

    Raises:
      InputError: missing scene, a sequence that does not fit the scene, bad devices.
    """
    from egophi.sim import labels as _labels

    if scene is None:
        raise InputError("sharded labelling (mjx) needs a scene (egophi-sim build-scene)")
    if batch is not None and batch < 1:
        raise InputError(f"--batch: expected a positive integer, got {batch}")
    scene, params = _labels.prepare_scene(seq, scene, params, recull=recull, progress=progress)
    t0 = time.perf_counter()
    arrays, backend_meta = label_arrays_sharded(seq, scene, params, devices=devices, batch=batch,
                                                progress=progress)
    seconds = time.perf_counter() - t0
    F = int(np.asarray(seq.object_arti).shape[0])
    manifest = getattr(scene, "manifest", {}) or {}
    meta = {
        "schema": _labels.SCHEMA,
        "units": {"force": "N", "dist": "m", "k": "N/m", "delta": "m", "tau": "m"},
        "k": float(params.spring_constant), "delta": float(params.delta),
        "tau": float(params.tau), "stiffness": float(getattr(params, "stiffness", np.nan)),
        "backend": "mjx", "object": str(seq.object), "num_frames": F,
        "decomposition": manifest.get("decomposition", manifest.get("coacd")),
        "versions": _labels._versions(),
        "timing": {"seconds": round(seconds, 4), "frames_per_s": round(F / max(seconds, 1e-9), 2),
                   **backend_meta.pop("timing", {})},
        **backend_meta,
    }
    return _labels.Labels(**{k: arrays[k] for k in _labels.ARRAY_KEYS}, meta=meta)


# ---------------------------------------------------------------------------------------------
# Ray: one task per shard of sequences
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SequenceResult:
    """Outcome of one sequence in a (Ray) labelling job.

    Attributes:
      sequence: str    file stem of the sequence (= label file stem).
      status:   str    "labelled", "skipped" (label file present) or "failed".
      frames:   int    frames labelled (0 unless labelled).
      seconds:  float  wall time of reading, labelling and writing it.
      message:  str    the error of a failed sequence, else "".
      worker:   str    host:pid of the process that handled it.
    """

    sequence: str
    status: str
    frames: int = 0
    seconds: float = 0.0
    message: str = ""
    worker: str = ""


def shard_sequences(paths: SequenceOf[str | os.PathLike], num_shards: int) -> list[list[Path]]:
    """Split sequence files into at most `num_shards` non-empty shards of similar total size.

    File size stands in for frame count (sequence files are uncompressed arrays); greedy
    largest-first onto the lightest shard, deterministic for the same files. Within a shard the
    input order is kept.

    Raises:
      ValueError: num_shards < 1.
    """
    if num_shards < 1:
        raise ValueError(f"num_shards must be >= 1, got {num_shards}")
    paths = [Path(p) for p in paths]
    if not paths:
        return []
    sizes = [p.stat().st_size if p.is_file() else 0 for p in paths]
    n = min(num_shards, len(paths))
    load = [0] * n
    members: list[list[int]] = [[] for _ in range(n)]
    for i in sorted(range(len(paths)), key=lambda i: (-sizes[i], i)):
        j = min(range(n), key=lambda j: (load[j], j))
        load[j] += sizes[i]
        members[j].append(i)
    return [[paths[i] for i in sorted(m)] for m in members if m]


_WORKER_SCENES: dict = {}


def _worker_scene(scene_dir):
    """The scene of `scene_dir`, loaded once per process (keeps the device copy and compile)."""
    if scene_dir is None:
        return None
    key = os.path.abspath(os.fspath(scene_dir))
    if key not in _WORKER_SCENES:
        from egophi.sim.scene import load_scene

        _WORKER_SCENES[key] = load_scene(scene_dir)
    return _WORKER_SCENES[key]


def label_shard(sequence_paths: SequenceOf[str | os.PathLike], scene_dir, out_dir,
                backend: str = "mjx", batch: int | None = None, device: str = "auto",
                overwrite: bool = False, shard: str = "none",
                progress: bool = False) -> list[SequenceResult]:
    """Label a shard of sequences one after the other; the body of one Ray task.

    Each label file `out_dir/<stem>.npz` is written atomically; one that exists is skipped
    unless `overwrite`. A bad sequence (`InputError`) is reported as "failed" and the shard goes
    on; any other exception is a bug and propagates.

    Args:
      sequence_paths: sequence files of this shard.
      scene_dir: scene directory (None for the `reference` backend).
      out_dir: label directory (created).
      backend: "mjx", "mujoco" or "reference".
      batch: frames per jitted call (`mjx`).
      device: "cpu", "gpu" or "auto" (`mjx`).
      overwrite: relabel sequences whose label file exists.
      shard: "none", or `resolve_devices` devices to split frames over (`mjx` only).
      progress: per-sequence tqdm bars.

    Returns:
      One `SequenceResult` per sequence, in order.
    """
    from egophi.sim.labels import compute_labels, write_labels
    from egophi.sim.sequence import read_sequence

    out_dir = Path(out_dir)
    worker = f"{socket.gethostname()}:{os.getpid()}"
    results = []
    scene = None
    for p in map(Path, sequence_paths):
        t0 = time.perf_counter()
        target = out_dir / f"{p.stem}.npz"
        if target.is_file() and not overwrite:
            results.append(SequenceResult(p.stem, "skipped", worker=worker))
            continue
        try:
            if scene is None and scene_dir is not None:
                scene = _worker_scene(scene_dir)
            seq = read_sequence(p)
            if shard != "none" and backend == "mjx":
                labels = label_sequence_sharded(seq, scene, devices=shard, batch=batch,
                                                progress=progress)
            else:
                labels = compute_labels(seq, scene, backend=backend, batch=batch, device=device,
                                        progress=progress)
            labels.meta["sequence"] = p.stem
            labels.meta["worker"] = worker
            write_labels(target, labels)
        except InputError as e:
            msg = str(e) if e.path is not None else f"{p}: {e}"
            results.append(SequenceResult(p.stem, "failed", seconds=time.perf_counter() - t0,
                                          message=msg, worker=worker))
            continue
        results.append(SequenceResult(p.stem, "labelled", frames=labels.num_frames,
                                      seconds=time.perf_counter() - t0, worker=worker))
    return results


def _start_ray(ray, address, num_workers):
    """ray.init for a local cluster of `num_workers` CPUs, or a connection to `address`."""
    kw = {"include_dashboard": False, "log_to_driver": False,
          "configure_logging": True, "logging_level": logging.WARNING}
    if address is None:
        kw["num_cpus"] = num_workers
    else:
        kw["address"] = address
    try:
        ray.init(**kw)
    except ConnectionError as e:
        raise InputError(f"--ray: cannot connect to the Ray cluster at {address!r} ({e})") from None


def label_with_ray(sequence_paths: SequenceOf[str | os.PathLike], scene_dir, out_dir,
                   backend: str = "mjx", num_workers: int | None = None,
                   address: str | None = None, *, batch: int | None = None, device: str = "auto",
                   overwrite: bool = False, shard: str = "none", num_shards: int | None = None,
                   gpus_per_worker: float = 0.0, progress: bool = True) -> list[SequenceResult]:
    """Label sequences with one Ray task per shard of sequences (resumable, atomic writes).

    Args:
      sequence_paths: sequence files.
      scene_dir: scene directory for the mjx / mujoco backends (None for `reference`); every
        worker must see it (a shared filesystem on a multi-node cluster), as `out_dir`.
      out_dir: label directory; labels go to `out_dir/<stem>.npz`.
      backend: "mjx", "mujoco" or "reference".
      num_workers: concurrent tasks (CPUs of a local cluster); None: os.cpu_count().
      address: a Ray cluster address ("auto", "ray://host:10001", ...); None starts a local one
        (or uses the one this process already started).
      batch, device, shard: passed to `label_shard`.
      overwrite: relabel sequences whose label file exists.
      num_shards: number of tasks; None: min(sequences, 4 x workers) (small shards balance
        load; a worker process keeps its scene and compiled labeller across tasks).
      gpus_per_worker: GPUs Ray reserves per task (1 on a GPU cluster: one JAX process per GPU).
      progress: tqdm bar over sequences.

    Returns:
      One `SequenceResult` per input sequence, in input order.

    Raises:
      InputError: Ray missing or unreachable, bad worker/shard counts.
    """
    from tqdm import tqdm

    paths = [Path(p) for p in sequence_paths]
    workers = int(num_workers or os.cpu_count() or 1)
    if workers < 1:
        raise InputError(f"--ray-workers: expected a positive integer, got {num_workers}")
    if num_shards is not None and num_shards < 1:
        raise InputError(f"num_shards: expected a positive integer, got {num_shards}")
    out_dir = Path(out_dir)
    done = {p.stem: SequenceResult(p.stem, "skipped") for p in paths
            if not overwrite and (out_dir / f"{p.stem}.npz").is_file()}
    todo = [p for p in paths if p.stem not in done]
    if not todo:
        return [done[p.stem] for p in paths]
    try:
        import ray
    except ImportError:
        raise InputError("--ray: Ray is not installed (pip install 'ray[default]')") from None
    started = not ray.is_initialized()
    if started:
        _start_ray(ray, address, workers)
    try:
        task = ray.remote(num_cpus=1, num_gpus=gpus_per_worker, max_retries=0)(label_shard)
        shards = shard_sequences(todo, num_shards or min(len(todo), 4 * workers))
        refs = {task.remote([str(p) for p in s], None if scene_dir is None else str(scene_dir),
                            str(out_dir), backend, batch, device, overwrite, shard): s
                for s in shards}
        results: dict[str, SequenceResult] = dict(done)
        bar = tqdm(total=len(todo), unit="seq", desc=f"label {backend} (ray)", disable=not progress)
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                try:
                    got = ray.get(ref)
                except Exception as e:  # a bug or a lost worker: fail the shard, keep the rest
                    got = [SequenceResult(p.stem, "failed", message=f"{type(e).__name__}: {e}")
                           for p in refs[ref]]
                for r in got:
                    results[r.sequence] = r
                bar.update(len(got))
        bar.close()
    finally:
        if started:
            ray.shutdown()
    return [results[p.stem] for p in paths]


def summarize(results: SequenceOf[SequenceResult]) -> dict:
    """Counts of labelled / skipped / failed sequences, frames and frames/s of a job."""
    lab = [r for r in results if r.status == "labelled"]
    seconds = sum(r.seconds for r in lab)
    return {"labelled": len(lab), "skipped": sum(r.status == "skipped" for r in results),
            "failed": sum(r.status == "failed" for r in results),
            "frames": sum(r.frames for r in lab),
            "worker_seconds": round(seconds, 3),
            "workers": len({r.worker for r in lab})}
