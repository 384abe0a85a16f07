"""Per-vertex contact and force labels: `compute_labels` (checks, executor, meta) and dispatch.

The label definition is the penalty rule of the paper (Sec. 3.2, "Physically Simulating Contact
and Force") as fixed in DESIGN.md: a hand vertex at signed distance `s` from the posed object
surface gets `f = k * max(0, delta - s) * n`, is in contact iff `s < tau`, and every in-contact
hand force acts back on the object (Newton's third law, spread by barycentric weights).

Backends (registered in `egophi.sim.label.backends.registry`, one executor each, all run by the
one sequence driver `label.driver.drive`):
  * `mjx`: the exact per-frame stages (`frame_stages`) in one `jax.jit(jax.vmap(...))` per
    batch on one device (`label.backends.mjx.MjxExecutor`), or with the frames of each batch split
    over local devices (`devices=`, `label.backends.sharded.ShardedExecutor`);
  * `cpu`: the same exact grids in float64 batched over frames on forked host processes, no
    scene (`label.backends.cpu.CpuExecutor`);
  * `reference`: exact float64 distance to the full, undecomposed mesh (`physics.contact.reference_labels`).
The default `auto` is `mjx` where JAX sees a GPU, else `cpu` (`registry.resolve`).

The container and the label file live in `label_file`, the per-frame inputs and scene checks
in `frame_inputs`; both are re-exported here.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.formats.label_schema import ARRAY_KEYS, SCHEMA
from egophi.sim.formats.labels import Labels
from egophi.sim.formats.sequence import SIDES
from egophi.sim.label.backends import registry
from egophi.sim.label.inputs import check_scene_matches, hand_inputs, object_pose_inputs

if TYPE_CHECKING:  # heavy or optional imports only for annotations
    from egophi.sim.formats.sequence import Sequence
    from egophi.sim.physics.contact import ContactParams
    from egophi.sim.scene.model import Scene


# ---------------------------------------------------------------------------------------------
# compute_labels
# ---------------------------------------------------------------------------------------------

def _default_params(scene) -> ContactParams:
    """The scene's own `ContactParams` (the object `load_scene` read), else the defaults."""
    from egophi.sim.physics.contact import ContactParams

    p = getattr(scene, "params", None) if scene is not None else None
    return ContactParams() if p is None else p


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {}
    for pkg in ("egophi", "numpy", "jax", "mujoco", "mujoco-mjx"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def _check_hand(seq: Sequence, side: str, chunk: int = 4096) -> None:
    """`hand_inputs`' checks (shape, finite valid frames), a chunk of frames at a time: no
    copy of the whole hand (the labelling of a long sequence stays bounded in memory)."""
    F = len(np.asarray(seq.object_arti))
    verts = getattr(seq, f"{side}_verts", None)
    if verts is None:
        return
    if np.ndim(verts) != 3 or np.shape(verts)[0] != F or np.shape(verts)[2] != 3:
        hand_inputs(seq, side)  # raises its one-line error
    valid = getattr(seq, f"{side}_valid", None)
    valid = np.ones(F, bool) if valid is None else np.asarray(valid, bool).reshape(F)
    for lo in range(0, F, chunk):
        fin = np.isfinite(np.asarray(verts[lo:lo + chunk])).all(axis=(1, 2))
        bad = valid[lo:lo + chunk] & ~fin
        if bad.any():
            raise InputError(f"{side}_verts: non-finite vertices in frame "
                             f"{lo + int(np.flatnonzero(bad)[0])}", getattr(seq, "path", None))


def prepare_scene(seq: Sequence, scene: Scene | None, params: ContactParams | None = None,
                  needs_scene: bool = True, recull: bool = True,
                  progress: bool = False) -> tuple[Scene | None, ContactParams]:
    """The checks every labelling entry point runs before a backend; the scene and params to use.

    Checks that the sequence fits the scene (object, vertex counts), that `delta` does not
    exceed the scene's, that poses and valid hand vertices are finite, and that a culled scene
    covers the sequence (`egophi.sim.label.scene_guard`: else it is re-culled, or refused when
    `recull` is False).

    Returns:
      (scene, possibly the re-culled one; params, the given ones or the scene's).

    Raises:
      InputError: missing scene, a sequence that does not fit the scene, bad values.
    """
    if needs_scene and scene is None:
        raise InputError("labelling with a scene backend needs a scene (egophi-sim build-scene)")
    if scene is not None:
        check_scene_matches(seq, scene)
    if params is None:
        params = _default_params(scene)
    if needs_scene:
        scene_delta = float(_default_params(scene).delta)
        if float(params.delta) > scene_delta * (1 + 1e-9):
            raise InputError(f"delta {params.delta} m exceeds the scene's sphere radius "
                             f"{scene_delta} m: rebuild the scene")
    object_pose_inputs(seq)
    for side in SIDES:
        _check_hand(seq, side)
    if needs_scene:
        from egophi.sim.label.scene_guard import scene_for_sequence

        scene = scene_for_sequence(seq, scene, recull=recull, progress=progress)
    return scene, params


def compute_labels(seq: Sequence, scene: Scene | None, backend: str = registry.DEFAULT,
                   batch: int | None = None, device: str | None = None, progress: bool = True,
                   params: ContactParams | None = None, candidates: str = "grid",
                   recull: bool = True, devices=None, workers: int | None = None,
                   obj=None) -> Labels:
    """Label one sequence with the chosen backend: the backend's executor run by the one
    sequence driver (`label.driver.drive`).

    Hands that are absent from the scene, culled vertices and invalid frames get zero force, no
    contact and `+inf` distance.

    Args:
      seq: the sequence (DESIGN.md sequence file).
      scene: the scene built for `seq.object` (`load_scene`); may be None for `reference`.
      backend: `registry.choices()`: "auto" (`registry.resolve`: mjx where JAX sees a GPU, else
        cpu) or a backend of `registry.names()`; `meta["backend"]` is the one that ran.
      batch: frames per jitted call (`mjx`; per device with `devices`); None chooses from free
        device memory (one device) or 1024 / 16 frames per GPU / CPU device (`devices`).
      device: "cpu", "gpu" or "auto"/None (`mjx` on one device).
      progress: show a tqdm bar with frames/s.
      params: contact parameters; default: the scene's (k, delta, tau), else `ContactParams()`.
        `delta` may not exceed the scene's delta (its grids are exact up to it).
      candidates: "grid" (exact candidate search, default) or "knn" (APPROXIMATE fast mode:
        the MJX broad phase and the one-rings of the 8 nearest object vertices; `mjx` only).
      recull: when `scene` was culled for other sequences and `seq` reaches hand vertices or
        pieces it dropped, re-cull it for `seq` (cached under `<scene>/recull/`, one log line);
        False: raise `InputError` instead. Never labels with a scene that does not cover `seq`.
      devices: None (one device), or the local devices to split the frames of each call over
        (`mjx` only; `label.backends.sharded.resolve_devices`: "auto", "cpu", "gpu", a count or a list
        of `jax.Device`); the labels equal the one-device labels bitwise.
      workers: host processes of a forking backend (`cpu`; None: every CPU this process may
        use; 1 in a dataset worker process, which labels its own sequence).
      obj: the `ArticulatedObject` for a backend without a scene (default: the scene's, else
        `load_object(seq.object)`; a dataset of mesh-file objects passes it).

    Returns:
      Dense `Labels` with `meta` filled in (`meta["num_devices"]` etc. with `devices`).

    Raises:
      InputError: unknown backend, missing scene, bad devices, or a sequence that does not fit
        the scene.
    """
    arrays, meta = _run(seq, scene, backend, batch, device, progress, params, candidates,
                        recull, devices, workers=workers, obj=obj)
    return Labels(**{k: arrays[k] for k in ARRAY_KEYS}, meta=meta)


STREAM_BATCH = 256  # frames per dispatch of a streamed host loop (the reference's single call)


def label_to_file(path, seq: Sequence, scene: Scene | None, backend: str = registry.DEFAULT,
                  batch: int | None = None, device: str | None = None, progress: bool = True,
                  params: ContactParams | None = None, candidates: str = "grid",
                  recull: bool = True, devices=None, meta_extra: dict | None = None) -> dict:
    """`compute_labels` streamed into a label file: each batch of frames is reduced to its
    sparse entries as it finishes (`formats.labels.SparseLabelWriter`), so memory stays bounded by
    the batch and the entries kept, whatever the number of frames. The file equals
    `write_labels(path, compute_labels(...))` (same arguments); it is written atomically.

    Returns:
      The labels' meta.
    """
    from egophi.sim.formats.labels import SparseLabelWriter

    holder = {}

    def make_sink(ex):
        if ex.zone is None and ex.batch > STREAM_BATCH:  # host loop of one dispatch: cut it
            ex.batch = STREAM_BATCH
            if not ex.progress_bar:  # the driver's bar instead of one per dispatch
                ex.progress, ex.progress_bar = False, True
        holder["w"] = SparseLabelWriter(path, ex.num_frames, ex.nv, ex.num_object_verts)
        return holder["w"]

    _, meta = _run(seq, scene, backend, batch, device, progress, params, candidates, recull,
                   devices, make_sink)
    meta = {**meta, **(meta_extra or {})}
    holder["w"].close(meta)
    return meta


def _run(seq, scene, backend, batch, device, progress, params, candidates, recull, devices,
         make_sink=None, workers=None, obj=None):
    """The labelling run behind `compute_labels` / `label_to_file`: (dense arrays or None,
    meta)."""
    backend = registry.resolve(backend, device)
    chosen = registry.get(backend)
    chosen.check_candidates(candidates)
    needs_scene = chosen.needs_scene
    if needs_scene and scene is None:
        raise InputError(f"backend {backend!r} needs a scene (egophi-sim build-scene)")
    if devices is not None and not chosen.shards:
        raise InputError(f"sharding frames over devices needs backend "
                         f"{' or '.join(b for b in registry.names() if registry.get(b).shards)} "
                         f"(got {backend})")
    if batch is not None and batch < 1:
        raise InputError(f"--batch: expected a positive integer, got {batch}")
    scene, params = prepare_scene(seq, scene, params, needs_scene=needs_scene, recull=recull,
                                  progress=progress)
    from egophi.sim.label.driver import drive

    t0 = time.perf_counter()
    executor = chosen.executor(registry.Job(seq, scene, params, batch=batch, device=device,
                                            candidates=candidates, devices=devices,
                                            progress=progress, workers=workers, obj=obj))
    sink = None if make_sink is None else make_sink(executor)
    arrays, backend_meta = drive(executor, progress, sink)
    seconds = time.perf_counter() - t0
    F = int(np.asarray(seq.object_arti).shape[0])
    manifest = getattr(scene, "manifest", {}) if scene is not None else {}
    meta = {
        "schema": SCHEMA,
        "units": {"force": "N", "dist": "m", "k": "N/m", "delta": "m", "tau": "m"},
        "k": float(params.spring_constant), "delta": float(params.delta),
        "tau": float(params.tau), "stiffness": float(getattr(params, "stiffness", np.nan)),
        "backend": backend,
        "object": str(seq.object),
        "num_frames": F,
        "decomposition": (manifest or {}).get("decomposition", (manifest or {}).get("coacd")),
        "versions": _versions(),
        "timing": {"seconds": round(seconds, 4), "frames_per_s": round(F / max(seconds, 1e-9), 2),
                   **backend_meta.pop("timing", {})},
        **backend_meta,
    }
    return arrays, meta


# ---------------------------------------------------------------------------------------------
# Differentiable API (JAX; imported lazily so that this module stays light)
# ---------------------------------------------------------------------------------------------

def scene_arrays(scene: Scene, left_faces=None, right_faces=None, num_left_verts=None,
                 num_right_verts=None, num_near_verts: int = 8, device=None):
    """The scene on a JAX device, the first argument of `label_frames_jax`.

    See `egophi.sim.label.backends.mjx.make_scene_arrays`.
    """
    from egophi.sim.label.backends.mjx_arrays import make_scene_arrays

    return make_scene_arrays(scene, left_faces, right_faces, num_left_verts, num_right_verts,
                             num_near_verts=num_near_verts, device=device)


def label_frames_jax(scene_arrays, left_verts, right_verts, arti, rot, trans,
                     params: ContactParams, left_valid=None, right_valid=None,
                     max_zone: int | None = None) -> dict:
    """Differentiable labels of a batch of frames (JAX), usable under `jax.grad` / `jax.jit`.

    Gradients flow through the exact refinement: `*_force`, finite `*_dist` and
    `object_force` are differentiable in the hand vertices, `rot`, `trans`, `arti`, and
    `params.k` and `params.delta` (`params`: a `ContactParams` pytree of scalars, e.g.
    `ContactParams().resolved()`). The MJX broad phase and candidate selection are discrete, and so are the masks
    (`*_contact`, `object_contact`): no gradient. See `egophi.sim.label.backends.mjx.label_frames_jax`
    for shapes.
    """
    from egophi.sim.label.backends import mjx as backend_mjx

    return backend_mjx.label_frames_jax(scene_arrays, left_verts, right_verts, arti, rot, trans,
                                        params, left_valid, right_valid, max_zone)
