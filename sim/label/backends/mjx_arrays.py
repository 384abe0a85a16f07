"""Scene arrays of the `mjx` backend: the scene and hand topology as device arrays.

`make_scene_arrays` turns a built scene (`scene_tables`: the object, its ring table and hinge
positions) and the hands' faces into a `SceneArrays` pytree: the exact path's per-part triangle
grids (`candidates="grid"`, `exact_frame`) or the knn mode's MJX model and candidate tables
(`mjx_knn`). `cached_scene_arrays` keeps the device copy per scene and hand topology. The
labelling function and the sequence driver are in `backend_mjx`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from egophi.sim.formats.sequence import SIDES
from egophi.sim.label.scene_tables import CANDIDATES, hinge_qpos, ring_table, scene_object
from egophi.sim.physics import surface_query

log = logging.getLogger(__name__)


def _static(**kw):
    return dataclasses.field(metadata={"static": True}, **kw)


class StaticMeshes:
    """Hashable holder of the numpy connectivity the traced code needs as constants.

    `physics.surface_query.mesh_pseudonormals(..., xp=jnp)` builds its topology from numpy faces at trace
    time, so the faces must be static; hashing by content lets sequences that share a scene
    and a hand topology reuse one compiled function.

    Attributes:
      object_faces: (T,3) int64 object triangles.
      hand_faces:   (TL+TR,3) int64 left faces, then right faces offset by V_L.
      num_hand_verts: V_L + V_R.
      rigid_parts:  no object face spans both parts, so rotating template pseudonormals per
        part is exact (else they are recomputed per frame).
      num_left_faces, num_left_verts: TL and V_L (to split `hand_faces` per hand).
    """

    def __init__(self, object_faces, hand_faces, num_hand_verts: int, rigid_parts: bool,
                 num_left_faces: int = 0, num_left_verts: int = 0):
        self.object_faces = np.ascontiguousarray(object_faces, np.int64)
        self.hand_faces = np.ascontiguousarray(hand_faces, np.int64)
        self.num_hand_verts = int(num_hand_verts)
        self.rigid_parts = bool(rigid_parts)
        self.num_left_faces = int(num_left_faces)
        self.num_left_verts = int(num_left_verts)
        import hashlib

        h = hashlib.blake2b(digest_size=16)
        for a in (self.object_faces, self.hand_faces):
            h.update(str(a.shape).encode())
            h.update(a.tobytes())
        h.update(f"{self.num_hand_verts},{self.rigid_parts},{self.num_left_faces},"
                 f"{self.num_left_verts}".encode())
        self._key = h.digest()

    def side_faces(self):
        """(left faces, right faces) in each hand's own vertex numbering (None if absent)."""
        lf = self.hand_faces[:self.num_left_faces]
        rf = self.hand_faces[self.num_left_faces:] - self.num_left_verts
        return (lf if len(lf) else None), (rf if len(rf) else None)

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, StaticMeshes) and other._key == self._key


@functools.partial(jax.tree_util.register_dataclass)
@dataclass(frozen=True)
class SceneArrays:
    """Device arrays of a scene, the argument of the jitted labelling function.

    Attributes:
      mjx_model:          mjx.Model       the scene on the device (knn mode; else None).
      mjx_data:           mjx.Data        template data (knn mode; else None).
      qpos0:              (nq,)           qpos of the object at the template pose, arti = 0.
      qpos_arti:          (nq,)           d qpos / d arti (the hinge coordinate).
      mocap_of_slot:      (N,) int32      mocap index of each kept hand vertex (left then right).
      sphere_of_geom:     (ngeom,) int32  slot of each sphere geom, -1 for other geoms.
      piece_of_geom:      (ngeom,) int32  piece of each piece geom, -1 for other geoms.
      vert_faces:         (V_O, R) int32  object triangles around each object vertex (-1 pad).
      object_verts:       (V_O, 3)        template vertices, object frame.
      object_faces:       (T, 3) int32    object triangles.
      vert_moving:        (V_O,) bool     vertex belongs to the moving part.
      face_moving:        (T,) bool       face belongs to the moving part.
      axis, pivot:        (3,), (3,)      hinge axis (unit) and a point on it, object frame.
      pseudo_face:        (T, 3)          template face normals.
      pseudo_edge:        (T, 3, 3)       template edge pseudonormals.
      pseudo_vert:        (V_O, 3)        template vertex pseudonormals.
      kept_left:          (NL,) int32     left-hand vertex of each left slot.
      kept_right:         (NR,) int32     right-hand vertex of each right slot.
      hand_ring:          (N, R) int32    hand triangles around each slot's vertex (-1 pad).
      grids:              tuple[PartGrid] knn mode: candidate-vertex grid per part (`knn_grid`).
      meshes:             StaticMeshes    numpy connectivity (static).
      num_left_verts:     int             V_L of the sequence (static).
      num_right_verts:    int             V_R (static).
      num_near_verts:     int             K, nearest object vertices per hand vertex (static).
      has_hand_faces:     bool            hand faces given (object proximity test on) (static).
      grid_moving:        tuple[bool]     per grid: part hangs on the hinge (static).
      knn:                str             K-nearest search of the knn mode (static).
      exact:              ExactArrays     the exact path's arrays (`exact_frame`), or None.
      candidates:         str             "grid" (exact, default) or "knn" (approximate) (static).
      sign_rule:          str             the object's sign rule (static).
    """

    mjx_model: object
    mjx_data: object
    qpos0: jax.Array
    qpos_arti: jax.Array
    mocap_of_slot: jax.Array
    sphere_of_geom: jax.Array
    piece_of_geom: jax.Array
    vert_faces: jax.Array
    object_verts: jax.Array
    object_faces: jax.Array
    vert_moving: jax.Array
    face_moving: jax.Array
    axis: jax.Array
    pivot: jax.Array
    pseudo_face: jax.Array
    pseudo_edge: jax.Array
    pseudo_vert: jax.Array
    kept_left: jax.Array
    kept_right: jax.Array
    hand_ring: jax.Array
    grids: tuple = ()
    meshes: StaticMeshes = _static(default=None)
    num_left_verts: int = _static(default=0)
    num_right_verts: int = _static(default=0)
    num_near_verts: int = _static(default=8)
    has_hand_faces: bool = _static(default=True)
    grid_moving: tuple = _static(default=())
    knn: str = _static(default="grid")
    exact: object = None
    candidates: str = _static(default="grid")
    sign_rule: str = _static(default="pseudonormal")

    @property
    def num_slots(self) -> int:
        return int(self.mocap_of_slot.shape[0])

    def replace(self, **changes) -> SceneArrays:
        return dataclasses.replace(self, **changes)


# ---------------------------------------------------------------------------------------------
# Host-side preparation
# ---------------------------------------------------------------------------------------------

def _candidate_tables(scene, obj, candidates, knn, K, nv, left_faces, right_faces, device, f32,
                      i32):
    """(knn grids, their moving flags, `ExactArrays` or None, sign rule) of a scene."""
    grids, moving_flags, exact, rule = (), (), None, "pseudonormal"
    if candidates == "knn" and knn == "grid":
        from egophi.sim.geometry.knn_grid import PartGrid, build_object_grids

        radius = 2.0 * float(getattr(scene, "sphere_radius", 0.0) or 0.02)
        g_np, flags, stats = build_object_grids(obj, K, radius)
        for st in stats:
            log.debug("knn grid: cell %.4f m, %d cells, list %d (mean %.1f), overflow %d",
                     st.cell, st.num_cells, st.list_len, st.mean_len, st.overflow_cells)
        grids = tuple(PartGrid(lo=f32(g["lo"]), inv_cell=f32(g["inv_cell"]),
                               shape=i32(g["shape"]), cells=i32(g["cells"])) for g in g_np)
        moving_flags = tuple(bool(f) for f in flags)
    elif candidates == "knn" and knn != "dense":
        raise ValueError(f"knn must be 'grid' or 'dense', got {knn!r}")
    if candidates == "grid":
        from egophi.sim.label.exact import make_exact_arrays

        r_cap = float(scene.params.delta) if getattr(scene, "params", None) is not None else 0.02
        exact, info = make_exact_arrays(obj, r_cap, {"left": left_faces, "right": right_faces},
                                        nv, device=device)
        rule = info["sign_rule"]
        _BUILD_INFO[id(exact)] = info
    return grids, moving_flags, exact, rule


def make_scene_arrays(scene, left_faces=None, right_faces=None, num_left_verts=None,
                      num_right_verts=None, num_near_verts: int = 8, device=None,
                      knn: str = "grid", candidates: str = "grid") -> SceneArrays:
    """Put a scene (and the sequence's hand topology) on the device.

    Args:
      scene: `egophi.sim.scene.build.Scene`.
      left_faces, right_faces: (T,3) hand faces of the sequence, or None.
      num_left_verts, num_right_verts: V of each hand in the sequence (default: the scene's).
      num_near_verts: K of the knn mode.
      device: a `jax.Device` (default: JAX's default device).
      knn: knn mode's nearest-vertex search, "grid" or "dense".
      candidates: "grid" (exact, default) or "knn" (approximate fast mode).

    Returns:
      `SceneArrays` on `device`.
    """
    from egophi.sim.core.errors import InputError

    if candidates not in CANDIDATES:
        raise InputError(f"--candidates must be one of {', '.join(CANDIDATES)}, got {candidates!r}")
    model = scene.model
    m = d = None
    if candidates == "knn":
        from mujoco import mjx

        with jax.default_device(device) if device is not None else contextlib.nullcontext():
            m = mjx.put_model(model)
            d = mjx.make_data(m)
    obj = scene_object(scene)
    q0, dq = hinge_qpos(scene)
    kept = {s: np.asarray(scene.kept_verts.get(s, np.zeros(0, int)) if scene.kept_verts.get(s) is
                          not None else np.zeros(0, int), np.int64) for s in SIDES}
    mocap = {s: np.asarray(scene.mocap_ids.get(s) if scene.mocap_ids.get(s) is not None
                           else np.zeros(0, int), np.int64) for s in SIDES}
    sph = {s: np.asarray(scene.sphere_geom_ids.get(s) if scene.sphere_geom_ids.get(s) is not None
                         else np.zeros(0, int), np.int64) for s in SIDES}
    nv = {"left": num_left_verts, "right": num_right_verts}
    for s in SIDES:
        if nv[s] is None:
            nv[s] = int(scene.num_hand_verts.get(s, 0) or 0)
    sphere_of_geom = np.full(model.ngeom, -1, np.int32)
    slots = np.concatenate([sph["left"], sph["right"]]).astype(np.int64)
    sphere_of_geom[slots] = np.arange(len(slots), dtype=np.int32)
    piece_of_geom = np.full(model.ngeom, -1, np.int32)
    pg = np.asarray(scene.piece_geom_ids, np.int64)
    piece_of_geom[pg] = np.arange(len(pg), dtype=np.int32)

    faces = np.asarray(obj.faces, np.int64)
    pseudo = surface_query.mesh_pseudonormals(np.asarray(obj.verts, np.float64), faces)
    vert_moving = np.asarray(obj.parts) == 1
    face_moving = np.asarray(obj.face_parts) == 1

    has_faces = left_faces is not None or right_faces is not None or (not kept["left"].size and
                                                                      not kept["right"].size)
    lf = np.zeros((0, 3), np.int64) if left_faces is None else np.asarray(left_faces, np.int64)
    rf = np.zeros((0, 3), np.int64) if right_faces is None else np.asarray(right_faces, np.int64)
    hand_faces = np.concatenate([lf, rf + nv["left"]]).astype(np.int32)
    slot_vertex = np.concatenate([kept["left"], kept["right"] + nv["left"]])
    ring = ring_table(hand_faces, slot_vertex, nv["left"] + nv["right"])

    to = functools.partial(jax.device_put, device=device)
    f32 = lambda a: to(jnp.asarray(np.asarray(a, np.float32)))  # noqa: E731
    i32 = lambda a: to(jnp.asarray(np.asarray(a, np.int32)))  # noqa: E731
    K = int(max(1, min(num_near_verts, len(obj.verts))))
    grids, moving_flags, exact, rule = _candidate_tables(scene, obj, candidates, knn, K, nv,
                                                         left_faces, right_faces, device, f32,
                                                         i32)
    return SceneArrays(
        mjx_model=None if m is None else to(m), mjx_data=None if d is None else to(d),
        qpos0=f32(q0), qpos_arti=f32(dq),
        mocap_of_slot=i32(np.concatenate([mocap["left"], mocap["right"]])),
        sphere_of_geom=i32(sphere_of_geom), piece_of_geom=i32(piece_of_geom),
        vert_faces=i32(ring_table(faces, np.arange(len(obj.verts)), len(obj.verts))),
        object_verts=f32(obj.verts), object_faces=i32(faces),
        vert_moving=to(jnp.asarray(vert_moving)), face_moving=to(jnp.asarray(face_moving)),
        axis=f32(obj.axis), pivot=f32(obj.pivot),
        pseudo_face=f32(pseudo.face), pseudo_edge=f32(pseudo.edge), pseudo_vert=f32(pseudo.vert),
        kept_left=i32(kept["left"]), kept_right=i32(kept["right"]),
        hand_ring=i32(ring), grids=grids, grid_moving=moving_flags, knn=knn,
        meshes=StaticMeshes(faces, hand_faces, nv["left"] + nv["right"],
                            rigid_parts=not np.any(obj.spanning_faces), num_left_faces=len(lf),
                            num_left_verts=nv["left"]),
        num_left_verts=int(nv["left"]), num_right_verts=int(nv["right"]),
        num_near_verts=K, has_hand_faces=bool(has_faces), exact=exact, candidates=candidates,
        sign_rule=rule,
    )


_BUILD_INFO: dict = {}  # id(ExactArrays) -> sign rule, mesh problems, grid stats


def build_info(sa: SceneArrays) -> dict:
    """Sign rule, mesh problems and grid statistics of the exact path (empty in knn mode)."""
    return dict(_BUILD_INFO.get(id(sa.exact), {})) if sa.exact is not None else {}


_SCENE_CACHE: dict = {}


def cached_scene_arrays(scene, left_faces, right_faces, num_left_verts, num_right_verts,
                        num_near_verts=8, device=None, candidates: str = "grid") -> SceneArrays:
    """`make_scene_arrays`, reusing the device copy for the same scene and hand topology."""
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    for f in (left_faces, right_faces):
        a = np.zeros((0, 3), np.int64) if f is None else np.ascontiguousarray(f, np.int64)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    key = (id(scene), h.digest(), num_left_verts, num_right_verts, num_near_verts, str(device),
           candidates)
    hit = _SCENE_CACHE.get(key)
    if hit is not None and hit[0] is scene:
        return hit[1]
    sa = make_scene_arrays(scene, left_faces, right_faces, num_left_verts, num_right_verts,
                           num_near_verts=num_near_verts, device=device, candidates=candidates)
    if len(_SCENE_CACHE) >= 4:
        _SCENE_CACHE.pop(next(iter(_SCENE_CACHE)))
    _SCENE_CACHE[key] = (scene, sa)
    return sa
