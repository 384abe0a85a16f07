"""Frames of one sequence sharded over the local devices (`label_sequence_sharded`).

The frames of a sequence are cut into calls of `per_device_batch x num_devices` frames; each
call's frame arrays are placed with a `NamedSharding` over a 1-D mesh (axis `"frames"`), the
scene is replicated, and `jax.shard_map` runs the *single-device* labeller `label_frames_jax` on
every device's block. Frames are independent (`jax.vmap` in `backend_mjx`), so no communication
is needed and each device runs the same program as one-device labelling: the labels are bitwise
identical to `compute_labels(..., backend="mjx")` (tested with two XLA host devices). The last
call is padded with invalid frames (both hands absent), which are discarded. Re-exported by
`shard`; `egophi-sim label` wires it in with `--shard auto|none`.
"""
from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Sequence as SequenceOf
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from egophi.sim.errors import InputError
from egophi.sim.label_file import empty_outputs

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

    from egophi.sim.backend_mjx import SMALL_ZONE, mask_invalid
    from egophi.sim.frame_inputs import hand_sets, object_pose_inputs
    from egophi.sim.sequence import SIDES

    devs = resolve_devices(devices)
    mesh = frame_mesh(devs)
    arti, rot, trans = object_pose_inputs(seq)
    F = arti.shape[0]
    hands, nv = hand_sets(seq)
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

    out = empty_outputs(F, nv, int(sa.object_verts.shape[0]))
    N = sa.num_slots
    base_meta = {"device": devs[0].platform, "num_devices": len(devs),
                 "sharding": f"frames over a 1-D mesh of {len(devs)} device(s) (shard_map)"}
    if N == 0 or F == 0:  # every vertex culled, or no frames: nothing can touch
        return out, {**base_meta, "kept_vertices": N, "timing": {}}
    plan = plan_frames(F, len(devs), batch or _default_per_device_batch(devs))
    split = NamedSharding(mesh, PartitionSpec(FRAME_AXIS))
    rep = NamedSharding(mesh, PartitionSpec())
    scalars = jax.device_put(scalars, rep)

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
        frames = jax.device_put(_call_frames(plan, i, verts, valid, pose), split)
        res = sharded_labeller(max_zone, mesh)(sa, *frames, *scalars)  # async dispatch
        if pending is not None:
            finish(*pending)
        pending = (i, frames, res, max_zone)
    if pending is not None:
        finish(*pending)
    bar.close()
    total = time.perf_counter() - t_start
    mask_invalid(out, valid, nv)
    rest = F - min(F, plan.call_frames)
    timing = {"put_model_s": round(t_put, 3), "first_call_s": round(stats["first_call_s"], 3),
              "frames_per_s_after_compile": round(
                  rest / max(total - stats["first_call_s"], 1e-9), 2) if rest else None}
    return out, _meta(base_meta, devs, plan, max_zone, sa, stats, timing)


def _call_frames(plan: FramePlan, i: int, verts: dict, valid: dict, pose: tuple) -> tuple:
    """Host frame arrays of call `i`, padded to `plan.call_frames` with invalid frames."""
    lo, hi = plan.call_range(i)
    B = plan.call_frames
    return (pad_frames(verts["left"], lo, hi, B), pad_frames(verts["right"], lo, hi, B),
            pad_frames(valid["left"], lo, hi, B, False),
            pad_frames(valid["right"], lo, hi, B, False),
            *(pad_frames(a, lo, hi, B) for a in pose))


def _meta(base_meta: dict, devs, plan: FramePlan, max_zone: int, sa, stats: dict,
          timing: dict) -> dict:
    """Backend meta of a sharded run."""
    return {**base_meta, "devices": [str(d) for d in devs],
            "per_device_batch": plan.per_device_batch, "batch": plan.call_frames,
            "padded_frames": plan.padded_frames, "max_zone": max_zone,
            "num_near_verts": sa.num_near_verts, "zone_reruns": stats["reruns"],
            "max_zone_vertices": stats["max_seen"], "kept_vertices": sa.num_slots,
            "timing": timing}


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
