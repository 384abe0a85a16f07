"""Per-vertex contact and force labels: `compute_labels` (checks, executor, meta) and dispatch.

The label definition is the penalty rule of the paper (Sec. 3.2, "Physically Simulating Contact
and Force") as fixed in DESIGN.md: a hand vertex at signed distance `s` from the posed object
surface gets `f = k * max(0, delta - s) * n`, is in contact iff `s < tau`, and every in-contact
hand force acts back on the object (Newton's third law, spread by barycentric weights).

Backends (one executor each, chosen from `BACKENDS`, all run by the one sequence driver
`label_driver.drive`):
  * `mjx`: the exact per-frame stages (`frame_stages`) in one `jax.jit(jax.vmap(...))` per
    batch on one device (`backend_mjx.MjxExecutor`), or with the frames of each batch split
    over local devices (`devices=`, `shard_devices.ShardedExecutor`);
  * `mujoco`: C MuJoCo's broad phase and the same exact grids in float64, one frame at a time
    (`backend_mujoco.MujocoExecutor`);
  * `reference`: exact float64 distance to the full, undecomposed mesh (`contact.reference_labels`);
  * `cpu`: the exact grids without a scene, chunks of frames on every core (`backends.cpu`).

The container and the label file live in `label_file`, the per-frame inputs and scene checks
in `frame_inputs`; both are re-exported here.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.formats.labels import (  # noqa: F401  (re-exported)
    ARRAY_KEYS,
    EQ_FRAME_KEYS,
    EQ_VERTEX_GROUPS,
    READ_LAYOUTS,
    READ_SCHEMAS,
    SCHEMA,
    SPARSE_LAYOUT,
    Labels,
    empty_hand,
    read_labels,
    validate_label_arrays,
    write_labels,
)
from egophi.sim.formats.sequence import SIDES
from egophi.sim.label.inputs import (  # noqa: F401  (re-exported)
    _same_object,
    check_scene_matches,
    hand_inputs,
    object_pose_inputs,
)

if TYPE_CHECKING:  # heavy or optional imports only for annotations
    from egophi.sim.formats.sequence import Sequence
    from egophi.sim.physics.contact import ContactParams
    from egophi.sim.scene.build import Scene


# ---------------------------------------------------------------------------------------------
# compute_labels
# ---------------------------------------------------------------------------------------------

def _mjx_executor(seq, scene, params, batch, device, candidates, devices, progress):
    if devices is not None:
        from egophi.sim.label.backends.sharded import ShardedExecutor

        return ShardedExecutor(seq, scene, params, devices=devices, batch=batch,
                               candidates=candidates)
    from egophi.sim.label.backends.mjx import MjxExecutor

    return MjxExecutor(seq, scene, params, batch=batch, device=device, candidates=candidates)


def _mujoco_executor(seq, scene, params, batch, device, candidates, devices, progress):
    from egophi.sim.label.backends.mujoco import MujocoExecutor

    return MujocoExecutor(seq, scene, params, candidates=candidates)


def _reference_executor(seq, scene, params, batch, device, candidates, devices, progress):
    from egophi.sim.label.backends.mujoco import ReferenceExecutor

    obj = getattr(scene, "object", None) if scene is not None else None
    return ReferenceExecutor(seq, params, obj=obj, progress=progress)


def _cpu_executor(seq, scene, params, batch, device, candidates, devices, progress):
    from egophi.sim.label.backends.cpu import CpuExecutor
    from egophi.sim.objects.load import load_object

    obj = getattr(scene, "object", None) if scene is not None else None
    return CpuExecutor(seq, load_object(str(seq.object)) if obj is None else obj, params)


# name -> (executor factory, needs a scene); factories take (seq, scene, params, batch, device,
# candidates, devices, progress) and return a `label_driver.Executor`, which `drive` runs
BACKENDS: dict[str, tuple[Callable, bool]] = {
    "mjx": (_mjx_executor, True),
    "mujoco": (_mujoco_executor, True),
    "reference": (_reference_executor, False),
    "cpu": (_cpu_executor, False),
}


def _default_params(scene):
    from egophi.sim.physics.contact import ContactParams

    p = getattr(scene, "params", None) if scene is not None else None
    if p is None:
        return ContactParams()
    if isinstance(p, dict):
        names = {f.name for f in dataclasses.fields(ContactParams)}
        return ContactParams(**{k: v for k, v in p.items() if k in names})
    return p


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {}
    for pkg in ("egophi", "numpy", "jax", "mujoco", "mujoco-mjx"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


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
        hand_inputs(seq, side)
    if needs_scene:
        from egophi.sim.label.scene_guard import scene_for_sequence

        scene = scene_for_sequence(seq, scene, recull=recull, progress=progress)
    return scene, params


def compute_labels(seq: Sequence, scene: Scene | None, backend: str = "mjx",
                   batch: int | None = None, device: str | None = None, progress: bool = True,
                   params: ContactParams | None = None, candidates: str = "grid",
                   recull: bool = True, devices=None) -> Labels:
    """Label one sequence with the chosen backend: the backend's executor run by the one
    sequence driver (`label_driver.drive`).

    Hands that are absent from the scene, culled vertices and invalid frames get zero force, no
    contact and `+inf` distance.

    Args:
      seq: the sequence (DESIGN.md sequence file).
      scene: the scene built for `seq.object` (`load_scene`); may be None for `reference`.
      backend: "mjx", "mujoco" or "reference".
      batch: frames per jitted call (`mjx`; per device with `devices`); None chooses from free
        device memory (one device) or 1024 / 16 frames per GPU / CPU device (`devices`).
      device: "cpu", "gpu" or "auto"/None (`mjx` on one device).
      progress: show a tqdm bar with frames/s.
      params: contact parameters; default: the scene's (k, delta, tau), else `ContactParams()`.
        `delta` may not exceed the scene's delta (its grids are exact up to it).
      candidates: "grid" (exact candidate search, default) or "knn" (APPROXIMATE fast mode:
        MJX / C MuJoCo broad phase and the one-rings of the 8 nearest object vertices).
      recull: when `scene` was culled for other sequences and `seq` reaches hand vertices or
        pieces it dropped, re-cull it for `seq` (cached under `<scene>/recull/`, one log line);
        False: raise `InputError` instead. Never labels with a scene that does not cover `seq`.
      devices: None (one device), or the local devices to split the frames of each call over
        (`mjx` only; `shard_devices.resolve_devices`: "auto", "cpu", "gpu", a count or a list
        of `jax.Device`); the labels equal the one-device labels bitwise.

    Returns:
      Dense `Labels` with `meta` filled in (`meta["num_devices"]` etc. with `devices`).

    Raises:
      InputError: unknown backend, missing scene, bad devices, or a sequence that does not fit
        the scene.
    """
    if backend not in BACKENDS:
        raise InputError(f"unknown backend {backend!r} (choose from {', '.join(BACKENDS)})")
    factory, needs_scene = BACKENDS[backend]
    if needs_scene and scene is None:
        raise InputError(f"backend {backend!r} needs a scene (egophi-sim build-scene)")
    if devices is not None and backend != "mjx":
        raise InputError(f"sharding frames over devices needs backend mjx (got {backend})")
    if batch is not None and batch < 1:
        raise InputError(f"--batch: expected a positive integer, got {batch}")
    scene, params = prepare_scene(seq, scene, params, needs_scene=needs_scene, recull=recull,
                                  progress=progress)
    from egophi.sim.label.driver import drive

    t0 = time.perf_counter()
    executor = factory(seq, scene, params, batch, device, candidates, devices, progress)
    arrays, backend_meta = drive(executor, progress)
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
    return Labels(**{k: arrays[k] for k in ARRAY_KEYS}, meta=meta)


# ---------------------------------------------------------------------------------------------
# Differentiable API (JAX; imported lazily so that this module stays light)
# ---------------------------------------------------------------------------------------------

def scene_arrays(scene: Scene, left_faces=None, right_faces=None, num_left_verts=None,
                 num_right_verts=None, num_near_verts: int = 8, device=None):
    """The scene on a JAX device, the first argument of `label_frames_jax`.

    See `egophi.sim.label.backends.mjx.make_scene_arrays`.
    """
    from egophi.sim.label.backends.mjx import make_scene_arrays

    return make_scene_arrays(scene, left_faces, right_faces, num_left_verts, num_right_verts,
                             num_near_verts=num_near_verts, device=device)


def label_frames_jax(scene_arrays, left_verts, right_verts, arti, rot, trans, k, delta,
                     tau: float = 0.0025, left_valid=None, right_valid=None,
                     max_zone: int | None = None) -> dict:
    """Differentiable labels of a batch of frames (JAX), usable under `jax.grad` / `jax.jit`.

    Gradients flow through the exact refinement: `*_force`, finite `*_dist` and
    `object_force` are differentiable in the hand vertices, `rot`, `trans`, `arti`, `k` and
    `delta`. The MJX broad phase and candidate selection are discrete, and so are the masks
    (`*_contact`, `object_contact`): no gradient. See `egophi.sim.label.backends.mjx.label_frames_jax`
    for shapes.
    """
    from egophi.sim.label.backends import mjx as backend_mjx

    return backend_mjx.label_frames_jax(scene_arrays, left_verts, right_verts, arti, rot, trans,
                                        k, delta, tau, left_valid, right_valid, max_zone)
