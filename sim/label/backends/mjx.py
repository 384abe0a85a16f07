"""`mjx` labelling backend: exact labels of whole batches of frames in one jitted JAX call.

Default path (`candidates="grid"`, the stages of `frame_stages`): per frame, inside one
`jax.jit(jax.vmap(...))` with no host round trip, the per-part triangle grids of `tri_grid`
decide which hand vertices are in the zone (every vertex within the zone radius of the object
or inside it, whatever a broad phase would say), give each of them the exact nearest triangle
of every part, the sign by the object's rule (`mesh_check`: pseudo-normal or winding number),
the outward normal, the penalty force, Newton's third law on the object and the exact object
contact mask (`hand_mask`). Rows the grid cannot certify, of the whole batch, are brute-forced on the device
in the same call (`label.stages.settle`: no budget); only a frame with a row nearest to a face
spanning the hinge is recomputed by the float64 reference on the host
(`label.backends.reference.reference_frames`), counted in the labels' meta. MJX's collision is not
needed on this path. The loop over a sequence's batches is `label.driver.drive`; `MjxExecutor`
(one device) and `label.backends.sharded.ShardedExecutor` (local devices) are its JAX executors.

`candidates="knn"` is the APPROXIMATE fast mode (`mjx_knn`): MJX's
sphere-piece collision as the broad phase and the one-rings of the K nearest object vertices
as candidates; BENCHMARKS.md measures what it misses.

The differentiable entry point `label_frames_jax` exposes the same computation: gradients flow
through the exact closest points into hand vertices, object pose and the `ContactParams`
pytree's k and delta (forces and distances); the zone, the candidate selection and the masks
are discrete (no gradient).
"""

from __future__ import annotations

import functools
import logging
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from egophi.sim.formats.sequence import SIDES
from egophi.sim.label.backends.mjx_arrays import (  # noqa: F401
    SceneArrays,
    build_info,
    cached_scene_arrays,
    make_scene_arrays,
)
from egophi.sim.label.driver import Executor, drive
from egophi.sim.label.inputs import (
    hand_sets,
    mask_candidate_counts,
    object_pose_inputs,
    zone_row_counts,
)
from egophi.sim.label.scene_tables import scene_object
from egophi.sim.label.zones import (
    SMALL_OBJECT,
    Zone,
    grown_zone,
    remember_zone,
    remembered_zone,
    start_zone,
)
from egophi.sim.physics import contact as _contact

log = logging.getLogger(__name__)
_contact._register_pytrees()  # ContactParams enters jit as a pytree (its leaves k, delta, tau)


# ---------------------------------------------------------------------------------------------
# Labelling function
# ---------------------------------------------------------------------------------------------

def label_frames_jax(scene_arrays: SceneArrays, left_verts, right_verts, arti, rot, trans,
                     params, left_valid=None, right_valid=None,
                     max_zone: int | None = None, max_obj: int | None = None) -> dict:
    """Differentiable labels of a batch of frames.

    Gradients (e.g. `jax.grad` of the total force) flow through the exact closest points into
    `left_verts`, `right_verts`, `rot`, `trans`, `arti`, `params.k` and `params.delta`: the outputs
    `*_force`, `*_dist` (finite entries) and `object_force` are differentiable. The zone, the
    candidate triangles, `*_contact`, `object_contact` and the flags are discrete: no
    gradient. Not jitted here: wrap in `jax.jit` (sizes static) as `jitted_labeller` does.

    Args:
      scene_arrays: `make_scene_arrays(...)`.
      left_verts: (F,V_L,3) world-frame left-hand vertices (V_L as in `scene_arrays`).
      right_verts: (F,V_R,3).
      arti: (F,) hinge angle, rad.
      rot: (F,3) object axis-angle.
      trans: (F,3) object translation, m.
      params: `physics.contact.ContactParams` with scalar leaves (`ContactParams.resolved()`;
        a pytree, passed as is to the stages and `penalty_forces`): `k` N/m, `delta` m (at
        most the scene's delta), `tau` m.
      left_valid, right_valid: (F,) bool (default all True).
      max_zone: hand vertices refined per frame (default: all kept vertices, never overflows).
      max_obj: object-mask tests per frame and hand, on average over the batch (candidates
        are packed across frames; default: all object vertices, never overflows).

    Returns:
      dict of (F,...) arrays: `left_force (F,V_L,3)`, `left_contact (F,V_L)`, `left_dist
      (F,V_L)`, the same for `right_`, `object_force (F,V_O,3)`, `object_contact (F,V_O)`,
      `overflow (F,)`, `num_zone (F,)`; exact path also `num_obj (F,)`, `fallback (F,)`
      (frame not certified: recompute with the reference) and `ambiguous (F,)`.
    """
    F = arti.shape[0]
    lvalid = jnp.ones((F,), bool) if left_valid is None else jnp.asarray(left_valid, bool)
    rvalid = jnp.ones((F,), bool) if right_valid is None else jnp.asarray(right_valid, bool)
    M = scene_arrays.num_slots if max_zone is None else int(max_zone)
    MO = int(scene_arrays.object_verts.shape[0]) if max_obj is None else int(max_obj)
    if scene_arrays.candidates == "grid":
        from egophi.sim.label.stages import label_batch

        # Full float32 matmuls: TF32 (the GPU default) would move vertices by ~0.1 mm at 10 cm.
        with jax.default_matmul_precision("highest"):
            return label_batch(scene_arrays, left_verts, right_verts, lvalid, rvalid, arti, rot,
                               trans, params, max_zone=M, max_obj=MO)
    from egophi.sim.label.backends.mjx_knn import frame_labels

    fn = functools.partial(frame_labels, scene_arrays, max_zone=M)
    with jax.default_matmul_precision("highest"):
        return jax.vmap(fn, in_axes=(0, 0, 0, 0, 0, 0, 0, None))(
            left_verts, right_verts, lvalid, rvalid, arti, rot, trans, params)


@functools.lru_cache(maxsize=8)
def _jitted(zone: Zone, device_kind: str):
    del device_kind  # part of the cache key only

    def run(sa, lv, rv, lval, rval, arti, rot, trans, params):
        return label_frames_jax(sa, lv, rv, arti, rot, trans, params, lval, rval,
                                max_zone=zone[0], max_obj=zone[1])

    return jax.jit(run)


def jitted_labeller(zone, device=None):
    """`jax.jit` of `label_frames_jax` for one (max_zone, max_obj) (cached; an int is M)."""
    zone = (int(zone), None) if isinstance(zone, int | np.integer) else tuple(zone)
    return _jitted(zone, str(device))


# ---------------------------------------------------------------------------------------------
# Sequence driver pieces: device, memory, zone sizes, executors (the loop is `label_driver`)
# ---------------------------------------------------------------------------------------------

def pick_device(device: str | None):
    """'cpu' | 'gpu' | 'auto'/None -> a `jax.Device`.

    Raises:
      InputError: 'gpu' requested but JAX sees none.
    """
    from egophi.sim.core.errors import InputError

    device = (device or "auto").lower()
    if device not in ("cpu", "gpu", "auto"):
        raise InputError(f"--device: expected cpu, gpu or auto, got {device!r}")
    if device in ("gpu", "auto"):
        try:
            gpus = jax.devices("gpu")
        except RuntimeError:
            gpus = []
        if gpus:
            return gpus[0]
        if device == "gpu":
            raise InputError("--device gpu: JAX sees no GPU (install jax[cuda])")
    return jax.devices("cpu")[0]


def _free_bytes(device) -> int:
    try:
        stats = device.memory_stats() or {}
        if "bytes_limit" in stats:
            return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    except Exception:  # CPU devices have no memory_stats
        pass
    try:
        import os

        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError):
        return 2 << 30


_COMPILED: dict = {}


def compiled_labeller(sa: SceneArrays, args: tuple, zone: Zone, device):
    """Ahead-of-time compiled labeller for these argument shapes (cached per scene arrays)."""
    B = int(args[0].shape[0])
    key = (id(sa), tuple(zone), B, str(device))
    hit = _COMPILED.get(key)
    if hit is not None and hit[0] is sa:
        return hit[1]
    exe = jitted_labeller(zone, device).lower(sa, *args).compile()
    if len(_COMPILED) >= 16:
        _COMPILED.pop(next(iter(_COMPILED)))
    _COMPILED[key] = (sa, exe)
    return exe


def footprint(exe) -> float | None:
    """Device bytes of a compiled call (XLA memory analysis), if the backend reports it."""
    try:
        mem = exe.memory_analysis()
        return float(mem.temp_size_in_bytes + mem.output_size_in_bytes
                     + mem.argument_size_in_bytes)
    except Exception:  # memory_analysis is not available on every backend
        return None


def batch_from_memory(sa, device, args_fn, zone_fn, num_frames: int) -> int:
    """Frames per call that fit in 40% of the free device memory.

    Compiles at a first guess (1024 frames on GPU, 32 on CPU), reads the executable's memory
    footprint and halves until it fits; the compiled executable is kept for the run.
    `zone_fn(B)`: the static sizes at B frames per call.
    """
    budget = 0.4 * _free_bytes(device)
    B = 1024 if device.platform == "gpu" else 32
    B = max(1, min(B, 2 ** math.ceil(math.log2(max(1, num_frames)))))
    while True:
        exe = compiled_labeller(sa, args_fn(B), zone_fn(B), device)
        need = footprint(exe)
        if need is None or need <= budget or B == 1:
            return B
        B = max(1, 2 ** int(math.floor(math.log2(max(1.0, B * budget / need)))))


def _batch_args(per_frame: tuple, params):
    """`args(lo, hi, B)`: frames lo:hi of `per_frame` as float32 (floats) padded to B with
    invalid copies of the last frame (fixed shapes), then `params` (the labeller's last
    argument). The float32 copy is made per batch, while the device works on the previous one."""

    def args(lo, hi, B):
        out = []
        for a in per_frame:
            a = a[lo:hi]
            if a.dtype.kind == "f":
                a = a.astype(np.float32, copy=False)
            if B > len(a):
                pad = np.repeat(a[-1:], B - len(a), axis=0)
                if pad.dtype == bool:
                    pad[:] = False
                a = np.concatenate([a, pad])
            out.append(a)
        return (*out, params)

    return args


class JaxExecutor(Executor):
    """The jitted labeller as a `label_driver` executor: the inputs, zone sizes and fallback
    shared by one device (`MjxExecutor`) and local devices (`label.backends.sharded.ShardedExecutor`).

    Subclasses place the scene arrays (`place`), choose the batch and dispatch a batch.
    """

    def __init__(self, seq, scene, params, candidates: str = "grid", num_near_verts: int = 8):
        arti, rot, trans = poses = object_pose_inputs(seq)
        F = self.num_frames = int(arti.shape[0])
        hands, self.nv = hand_sets(seq)
        self._inputs = (poses, hands)  # read once: the host bounds of `zone_for` reuse them
        self.valid = {s: hands[s][2] for s in SIDES}
        self.seq, self.scene, self.params = seq, scene, params
        t0 = time.perf_counter()
        self.sa = self.place(scene, hands, num_near_verts, candidates)
        self.put_s = time.perf_counter() - t0
        f32 = np.float32
        verts = {s: (np.zeros((F, self.nv[s], 3)) if hands[s][0] is None else hands[s][0])
                 for s in SIDES}
        self.device_params = params.resolved(f32)  # the float32 pytree the stages take
        self.per_frame = (verts["left"], verts["right"], self.valid["left"], self.valid["right"],
                          arti, rot, trans)  # float32 per batch (`_batch_args`)
        self.args = _batch_args(self.per_frame, self.device_params)
        self.num_object_verts = int(self.sa.object_verts.shape[0])
        self.idle = self.sa.num_slots == 0 or F == 0  # every vertex culled: nothing can touch
        self._counts = self.zone_counts = None
        self.zone = remembered_zone(self.sa)  # subclasses size it to their batch: zone_for

    def zone_for(self, batch: int) -> Zone:
        """(max_zone, max_obj) to start with at `batch` frames per call per device: the host
        bounds of `label.zones.start_zone` (computed once per sequence)."""
        if self.idle:
            return remembered_zone(self.sa)
        obj = scene_object(self.scene)
        if self._counts is None and int(self.sa.object_verts.shape[0]) > SMALL_OBJECT:
            self._counts = mask_candidate_counts(obj, self.seq, self.params.tau,
                                                 inputs=self._inputs)
        cover = build_info(self.sa).get("zone_cover")
        if self.zone_counts is None and cover is not None:
            kept = {"left": np.asarray(self.sa.kept_left), "right": np.asarray(self.sa.kept_right)}
            self.zone_counts = zone_row_counts(obj, self.seq, cover.covers, cover.moving, kept,
                                               cover.r_span, inputs=self._inputs)
        return start_zone(self.sa, obj, self.seq, self.params.tau, batch, self._counts,
                          self.zone_counts)

    def place(self, scene, hands: dict, num_near_verts: int, candidates: str) -> SceneArrays:
        raise NotImplementedError

    def fetch(self, handle) -> dict:
        return jax.device_get(handle)

    def grow(self, zone: Zone, res: dict, n: int) -> Zone:
        zone = grown_zone(self.sa, zone, res, n)
        remember_zone(self.sa, zone)
        return zone

    def finish(self, zone: Zone) -> None:
        self.final_zone = tuple(zone)
        remember_zone(self.sa, zone)

    def fallback(self, frames) -> dict:
        from egophi.sim.label.backends.reference import reference_frames

        return reference_frames(self.seq, scene_object(self.scene), self.params, frames,
                                self.sa.sign_rule)

    def meta(self) -> dict:
        sa = self.sa
        meta = {"batch": self.batch, "num_near_verts": sa.num_near_verts,
                "kept_vertices": sa.num_slots, "candidates": sa.candidates,
                "sign_rule": sa.sign_rule, "timing": {"put_model_s": round(self.put_s, 3)}}
        if sa.candidates == "grid":
            info = build_info(sa)
            meta.update(mesh_problems=info.get("mesh_problems", []),
                        grid={k: [g[k] for g in info.get("grids", [])]
                              for k in ("group_size", "leaves", "list_len", "overflow_leaves")})
        return meta


class MjxExecutor(JaxExecutor):
    """One device: batches from free device memory (or `batch`, lowered to the power of two
    above a shorter sequence's length), the compiled labeller.

    Every row the grids cannot certify is brute-forced inside the batch call (`stages.settle`);
    only frames with a row nearest to a face spanning the hinge go to the float64 host
    reference (`fallback`).
    """

    desc = "label mjx"

    def __init__(self, seq, scene, params, batch: int | None = None, device=None,
                 num_near_verts: int = 8, candidates: str = "grid"):
        self.dev = pick_device(device)
        super().__init__(seq, scene, params, candidates, num_near_verts)
        F, self.choose_s = self.num_frames, 0.0
        if self.idle:
            self.batch = max(1, batch or 1)
        elif batch is None:
            tb = time.perf_counter()
            self.batch = batch_from_memory(self.sa, self.dev,
                                           lambda B: self.args(0, min(F, B), B), self.zone_for,
                                           F)
            self.choose_s = time.perf_counter() - tb
        else:  # a short sequence: padded up to a power of two, so lengths share compiles
            self.batch = int(max(1, min(batch, 2 ** math.ceil(math.log2(max(1, F))))))
        self.zone = self.zone_for(self.batch)

    def place(self, scene, hands, num_near_verts, candidates):
        return cached_scene_arrays(scene, hands["left"][1], hands["right"][1], self.nv["left"],
                                   self.nv["right"], num_near_verts=num_near_verts,
                                   device=self.dev, candidates=candidates)

    def dispatch(self, lo: int, hi: int, zone: Zone):
        a = jax.device_put(self.args(lo, hi, self.batch), self.dev)
        return compiled_labeller(self.sa, a, zone, self.dev)(self.sa, *a)

    def meta(self) -> dict:
        meta = super().meta()
        meta["device"] = self.dev.platform
        meta["timing"]["batch_choice_s"] = round(self.choose_s, 3)
        return meta


def label_sequence(seq, scene, params, batch=None, device=None, progress=True, num_near_verts=8,
                   candidates: str = "grid"):
    """Label a sequence on one device (`candidates`: "grid" exact, "knn" approximate).

    `label.driver.drive` of an `MjxExecutor`; no scene checks (`label.compute.compute_labels` runs
    them).

    Returns:
      (dense label arrays dict, backend meta dict).
    """
    ex = MjxExecutor(seq, scene, params, batch=batch, device=device,
                     num_near_verts=num_near_verts, candidates=candidates)
    return drive(ex, progress)
