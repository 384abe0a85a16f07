"""Frames of one sequence sharded over the local devices: `ShardedExecutor` of `label_driver`.

The frames of a sequence are cut into calls of `per_device_batch x num_devices` frames; each
call's frame arrays are placed with a `NamedSharding` over a 1-D mesh (axis `"frames"`), the
scene is replicated, and `jax.shard_map` runs the *single-device* labeller `label_frames_jax` on
every device's block, with the same static sizes (max_zone, max_obj) as one device. Frames are
independent (`jax.vmap` in `backend_mjx`), so no communication is needed and each device runs
the same program as one-device labelling; the loop (zone growth, fallback frames, invalid
frames, meta) is `label.driver.drive`, as for one device: the labels are bitwise identical to
`compute_labels(..., backend="mjx")` (tested with two XLA host devices). The last call is
padded with invalid frames, which are discarded. `compute_labels(..., devices=...)` and
`egophi-sim label --shard auto|cpu|gpu|N` use it.
"""
from __future__ import annotations

import functools
import math
from collections.abc import Sequence as SequenceOf
from dataclasses import dataclass

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.label.backends.mjx import JaxExecutor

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
def sharded_labeller(zone: tuple, mesh):
    """`jax.jit(jax.shard_map(label_frames_jax))`: frames split over `mesh`, scene replicated.

    Args:
      zone: (max_zone, max_obj), the static sizes of every device's block (as one device's
        `label.backends.mjx.jitted_labeller`).
      mesh: `frame_mesh(devices)`.

    Arguments of the returned function, in order: scene arrays (replicated), left_verts
    (B,V_L,3), right_verts (B,V_R,3), left_valid (B,), right_valid (B,), arti (B,), rot (B,3),
    trans (B,3) (all split along frames, B = per-device batch x devices), and the replicated
    `ContactParams` pytree (scalar leaves). Returns `label_frames_jax`'s dict (flags included), split along
    frames.
    """
    import jax
    from jax.sharding import PartitionSpec as P

    from egophi.sim.label.backends.mjx import label_frames_jax

    max_zone, max_obj = zone

    def per_device(sa, lv, rv, lval, rval, arti, rot, trans, params):
        # The same call as backend_mjx's single-device `jitted_labeller`, on this device's block.
        return label_frames_jax(sa, lv, rv, arti, rot, trans, params, lval, rval,
                                max_zone=max_zone, max_obj=max_obj)

    split, rep = P(FRAME_AXIS), P()
    fn = jax.shard_map(per_device, mesh=mesh, in_specs=(rep,) + (split,) * 7 + (rep,),
                       out_specs=split)
    return jax.jit(fn)


_REPLICATED: dict = {}


def replicated_scene_arrays(scene, left_faces, right_faces, num_left_verts, num_right_verts,
                            mesh, num_near_verts: int = 8, candidates: str = "grid"):
    """`label.backends.mjx_arrays.SceneArrays` of `scene`, replicated on every device of `mesh` (cached)."""
    import jax
    from jax.sharding import NamedSharding, PartitionSpec

    from egophi.sim.label.backends.mjx_arrays import cached_scene_arrays

    first = mesh.devices.reshape(-1)[0]
    sa = cached_scene_arrays(scene, left_faces, right_faces, num_left_verts, num_right_verts,
                             num_near_verts=num_near_verts, device=first,
                             candidates=candidates)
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


class ShardedExecutor(JaxExecutor):
    """The `mjx` labeller with the frames of each batch split over local devices: a
    `label_driver` executor (zone growth, fallback frames and invalid frames as one device).

    Args:
      seq, scene, params: as `label.backends.mjx.MjxExecutor`.
      devices: see `resolve_devices`.
      batch: frames per device per call; None: 1024 on GPU, 16 on CPU (capped at ceil(F/D)).
      candidates, num_near_verts: as `label.backends.mjx.MjxExecutor`.
    """

    def __init__(self, seq, scene, params, devices="auto", batch: int | None = None,
                 candidates: str = "grid", num_near_verts: int = 8):
        import jax
        from jax.sharding import NamedSharding, PartitionSpec

        self.devs = resolve_devices(devices)
        self.mesh = frame_mesh(self.devs)
        super().__init__(seq, scene, params, candidates, num_near_verts)
        self.plan = plan_frames(self.num_frames, len(self.devs),
                                batch or _default_per_device_batch(self.devs))
        self.batch = max(1, self.plan.call_frames)
        self.zone = self.zone_for(self.plan.per_device_batch)  # each device's block
        self.split = NamedSharding(self.mesh, PartitionSpec(FRAME_AXIS))
        self.params_rep = jax.device_put(self.device_params,
                                         NamedSharding(self.mesh, PartitionSpec()))
        self.desc = f"label mjx x{len(self.devs)} {self.devs[0].platform}"

    def place(self, scene, hands, num_near_verts, candidates):
        return replicated_scene_arrays(scene, hands["left"][1], hands["right"][1],
                                       self.nv["left"], self.nv["right"], self.mesh,
                                       num_near_verts=num_near_verts, candidates=candidates)

    def dispatch(self, lo: int, hi: int, zone):
        import jax

        frames = jax.device_put(self.args(lo, hi, self.batch)[:-1], self.split)
        return sharded_labeller(tuple(zone), self.mesh)(self.sa, *frames, self.params_rep)

    def meta(self) -> dict:
        n = len(self.devs)
        return {**super().meta(), "device": self.devs[0].platform, "num_devices": n,
                "sharding": f"frames over a 1-D mesh of {n} device(s) (shard_map)",
                "devices": [str(d) for d in self.devs],
                "per_device_batch": self.plan.per_device_batch,
                "padded_frames": self.plan.padded_frames}
