"""Exact contact and force kernels of the EgoPHI label definition (DESIGN.md, "Label definition").

The paper (Sec. 3.2, "Physically Simulating Contact and Force") labels each hand vertex with a
penalty-contact force of SOFA: a vertex at signed distance `s` from the object surface, inside
the contact proximity zone `s < delta`, is pushed out along the outward object normal `n` at its
closest surface point `p` with `f = k * (delta - s) * n`; contact masks keep `s < tau`; the
reaction `-f` acts on the object at `p` (Newton's third law).

This module holds the geometry and force maths only, as pure array functions; it is the one
import for them (the names of the two modules below are re-exported here):
  * `surface_query`: point-triangle closest points (numpy float64 and JAX twins, same
    arithmetic), angle-weighted pseudo-normals (sign of the distance at faces, edges and
    corners), and `query_candidates[_jax]`: the signed distance restricted to candidate
    triangles (the exact refinement behind the `mujoco` / `mjx` broad phases; differentiable),
  * `contact_reference`: `reference_query`, exact float64 signed distance to a full triangle
    mesh (the `reference` backend and the yardstick every other backend is measured against),
  * here: `ContactParams`, `penalty_forces`, `spread_reaction`, `object_contact_reference`,
    `reference_labels`.

Normal convention (every function here): `n_i` is the outward object normal at `p_i`. With
`u = v_i - p_i`: when `p_i` lies inside a face, `n_i` is that face's normal (turned to point
from the surface towards the outside, `n . sign(s) u >= 0`; for an oriented mesh the face
normal itself), exact however close `v_i` is; on an edge or a corner, `n_i = sign(s_i) u / |u|`
when `|s_i| > FEATURE_EPS` (so `n_i` points from the surface towards the outside on both sides
of it), else the unit pseudo-normal of that edge or corner. `s_i = 0` when `|u| <= 1e-9` m.

Sign rules (`mesh_check`): "pseudonormal" (closed, consistently oriented meshes) or "winding"
(inside iff the generalized winding number exceeds 1/2; open meshes, overlapping shells,
self-intersections). Topology (pseudo-normals, open-edge tests) is taken after welding vertices
at identical positions.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from egophi.sim.formats.label_schema import key_of
from egophi.sim.physics import surface_query as _sq
from egophi.sim.physics.reference import reference_query
from egophi.sim.physics.surface_query import _check_mesh

__all__ = ["ContactParams", "reference_query", "penalty_forces", "spread_reaction",
           "object_contact_reference", "receives_force", "reference_labels"]


# --------------------------------------------------------------------------------------------
# Containers


@dataclass(frozen=True)
class ContactParams:
    """Penalty-contact parameters of the label definition.

    SOFA's penalty contact (`BarycentricPenalityContact` -> `PenalityContactForceField`) gives
    each contact a spring of constant `ks = contactStiffness_1 * contactStiffness_2 / d0`, where
    `d0` is the contact distance, and force `ks * (d0 - dist) * n` while `dist < d0`. The
    reference scene sets `contactStiffness = 10` on every body and `d0 = 0.02 m`, hence
    `k = 10 * 10 / 0.02 = 5000 N/m`. Only the product matters for the labels, so `k` may be
    given directly instead.

    A JAX pytree (all four fields are leaves, registered once JAX is imported): this one object
    travels from `build-scene` / the scene manifest through the backends into the stages and
    `penalty_forces`; `resolved()` gives the float32 copy the device kernels take (traced,
    differentiable in `k` and `delta`).

    Attributes:
      stiffness: SOFA `contactStiffness` of each body (dimensionless in SOFA; both bodies equal).
      delta:     contact distance: width of the proximity zone, m.
      tau:       contact-mask threshold on the signed distance, m.
      k:         explicit spring constant, N/m; None derives it from `stiffness` and `delta`.
    """

    stiffness: float = 10.0
    delta: float = 0.02
    tau: float = 0.0025
    k: float | None = None

    @property
    def spring_constant(self):
        """k in N/m: `k` if given, else `stiffness * stiffness / delta` (5000 by default)."""
        if self.k is not None:
            return self.k
        return self.stiffness * self.stiffness / self.delta

    def validate(self) -> ContactParams:
        """Raise ValueError unless every parameter is a positive finite number; returns self."""
        for name in ("stiffness", "delta", "tau", "k"):
            value = getattr(self, name)
            if value is None and name == "k":
                continue
            try:
                ok = math.isfinite(float(value)) and float(value) > 0
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ValueError(f"ContactParams.{name} must be a positive number, got {value!r}")
        return self

    def resolved(self, dtype=np.float32) -> ContactParams:
        """These parameters as the kernels take them: `k` = `spring_constant`, every field a
        `dtype` scalar (the leaves of the pytree that travels through jit / vmap / grad)."""
        if "jax" in sys.modules:  # the copy is for jit: make sure the pytree is registered
            _register_pytrees()
        cast = np.dtype(dtype).type
        return ContactParams(stiffness=cast(self.stiffness), delta=cast(self.delta),
                             tau=cast(self.tau), k=cast(self.spring_constant))



_sq.lazy_pytree(ContactParams, ["stiffness", "delta", "tau", "k"])
_register_pytrees = _sq._register_pytrees
_jnp = _sq._jnp


# --------------------------------------------------------------------------------------------
# Force law and reactions


def _concrete(*values) -> bool:
    return all(v is None or isinstance(v, (int, float, np.number)) for v in values)


def penalty_forces(dist, normal, valid, params: ContactParams, xp=np):
    """Penalty force law and contact mask of the label definition.

        d = max(0, delta - s);  f = k d n;  contact = s < tau;  force = contact * f

    Args:
      dist: (..., N) signed distance s, m (+inf allowed).
      normal: (..., N, 3) outward unit object normal n.
      valid: (..., N) bool; invalid vertices get zero force, no contact, +inf distance.
      params: ContactParams (fields may be traced JAX values under xp=jax.numpy).
      xp: numpy or jax.numpy (differentiable in dist, normal, k and delta under JAX).

    Returns:
      (force (..., N, 3) N, contact (..., N) bool, dist_out (..., N) = s where s < delta,
      else +inf).
    """
    if xp is not np:
        _register_pytrees()
    if _concrete(params.stiffness, params.delta, params.tau, params.k):
        params.validate()
    k = params.spring_constant
    delta = params.delta
    dist = xp.asarray(dist)
    normal = xp.asarray(normal)
    valid = xp.asarray(valid, dtype=bool)
    in_zone = valid & (dist < delta)
    s_safe = xp.where(in_zone, dist, delta)  # keeps +inf out of the arithmetic (and gradients)
    depth = xp.maximum(delta - s_safe, 0.0)
    contact = valid & (dist < params.tau)
    force = xp.where(contact[..., None], (k * depth)[..., None] * normal, 0.0)
    dist_out = xp.where(in_zone, dist, xp.inf)
    return force, contact, dist_out


def spread_reaction(hand_force, face, bary, faces, num_object_verts: int, xp=np):
    """Newton's third law: spread each hand force's reaction over its object triangle.

    The reaction -f_i acts at p_i = sum_j bary_ij * v(faces[face_i, j]) and is split among the
    three vertices by the barycentric weights, so sum(object force) = -sum(hand force) per frame.

    Args:
      hand_force: (F, N, 3) masked hand forces, N.
      face: (F, N) int object triangle holding p_i (-1: none).
      bary: (F, N, 3) barycentric weights of p_i.
      faces: (T, 3) int object triangles.
      num_object_verts: V_O.
      xp: numpy or jax.numpy.

    Returns:
      (F, V_O, 3) object vertex forces, N.
    """
    hand_force = xp.asarray(hand_force)
    face = xp.asarray(face)
    bary = xp.asarray(bary, dtype=hand_force.dtype)
    nf = hand_force.shape[0]
    ok = face >= 0
    vid = xp.asarray(faces)[xp.where(ok, face, 0)]  # (F, N, 3)
    w = xp.where(ok[..., None], bary, 0.0)
    contrib = -w[..., :, None] * hand_force[..., None, :]  # (F, N, 3 corners, 3 xyz)
    flat = (xp.arange(nf)[:, None, None] * num_object_verts + vid).reshape(-1)
    contrib = contrib.reshape(-1, 3)
    size = nf * num_object_verts
    if xp is np:
        out = np.stack([np.bincount(flat, weights=contrib[:, i], minlength=size)
                        for i in range(3)], axis=-1).astype(hand_force.dtype, copy=False)
    else:
        out = xp.zeros((size, 3), hand_force.dtype).at[flat].add(contrib)
    return out.reshape(nf, num_object_verts, 3)


def object_contact_reference(object_verts, object_force, hands, tau: float) -> np.ndarray:
    """Object contact mask: receives force, or signed distance to a hand surface below tau.

    The signed distance is `reference_query(..., union=False)` against the hand mesh: below
    `tau` means within `tau` of the hand surface, or inside the hand: the inside test says so
    (winding number > 1/2; exact signed ray crossings on a closed hand) and the closest sheet
    does not say outside (its pseudo-normal, where that is certain: a manifold, non-tangent
    feature and no equally close triangle voting otherwise). Where fingers interpenetrate, a
    point inside one finger whose closest sheet is the other finger's outside is outside; behind
    a fold that went through the surface (an inside-out pocket: the closest sheet says inside,
    the winding number is 0) it is outside too, as everywhere outside the hand's box, which is
    what lets every backend skip the vertices beyond the box grown by `tau`.

    Args:
      object_verts: (V_O, 3) posed object vertices.
      object_force: (V_O, 3) object vertex forces (any non-zero component counts), or (V_O,)
        bool: the vertices that receive force.
      hands: list of (verts (N, 3), faces (T, 3)) hand meshes present in the frame.
      tau: proximity threshold, m.

    Returns:
      (V_O,) bool.
    """
    object_verts = np.asarray(object_verts, dtype=np.float64)
    object_force = np.asarray(object_force)
    contact = (object_force.astype(bool).copy() if object_force.ndim == 1
               else np.any(object_force != 0, axis=-1))
    for hv, hf in hands:
        hv = np.asarray(hv, dtype=np.float64)
        hf = np.asarray(hf, dtype=np.int64)
        _check_mesh(hv, hf)
        lo = hv.min(axis=0) - tau
        hi = hv.max(axis=0) + tau
        cand = np.nonzero(~contact & np.all((object_verts >= lo) & (object_verts <= hi), axis=1))[0]
        if len(cand):
            # every candidate resolved (no max_dist)
            q = reference_query(object_verts[cand], hv, hf, union=False)
            contact[cand] = q.dist < tau
    return contact


def receives_force(contact, face, bary, faces, num_object_verts: int) -> np.ndarray:
    """(V_O,) bool: corners, with non-zero barycentric weight, of the triangles holding the
    closest points of in-contact hand vertices (contact (N,), face (N,), bary (N, 3))."""
    out = np.zeros(num_object_verts, bool)
    ok = np.asarray(contact, bool) & (np.asarray(face) >= 0)
    corners = np.asarray(faces)[np.asarray(face)[ok]]
    out[corners[np.asarray(bary)[ok] > 0]] = True
    return out


def reference_labels(hands: dict, object_verts, object_faces, params: ContactParams,
                     progress: bool = False, sign_rule: str = "pseudonormal",
                     face_rank=None) -> dict[str, np.ndarray]:
    """Exact labels of a sequence against the full object mesh (the `reference` backend maths).

    Args:
      hands: side -> (verts (F, N, 3), faces (T, 3), valid (F,) bool or None).
      object_verts: (F, V_O, 3) posed object vertices.
      object_faces: (T_O, 3) object triangles.
      params: ContactParams.
      progress: show a tqdm bar over frames.
      sign_rule: the object's sign rule (`mesh_check`): "pseudonormal" or "winding".
      face_rank: (T_O,) int part of each object face (`ArticulatedObject.face_parts`) for the
        coincident-surface tie rule (`reference_query`); None: no parts (a rigid mesh).

    Returns:
      {side}_force (F, N, 3) float32, {side}_contact (F, N) bool, {side}_dist (F, N) float32
      (+inf beyond delta), object_force (F, V_O, 3) float32, object_contact (F, V_O) bool,
      ambiguous (F,) int: in-zone hand vertices with |w - 1/2| < `geometry.mesh_check.AMBIGUOUS_BAND`
      (rule "winding"; the sign is still w > 1/2, but the mesh does not say it clearly).

    Raises:
      ValueError: inconsistent shapes or invalid parameters.
    """
    params.validate()
    object_verts = np.asarray(object_verts, dtype=np.float64)
    object_faces = np.asarray(object_faces, dtype=np.int64)
    if object_verts.ndim != 3 or object_verts.shape[2] != 3:
        raise ValueError(f"object_verts must have shape (F, V_O, 3), got {object_verts.shape}")
    nf, nv = object_verts.shape[:2]
    prepared = {}
    for side, entry in hands.items():
        hv, hf, valid = entry
        hv = np.asarray(hv)
        if hv.ndim != 3 or hv.shape[0] != nf or hv.shape[2] != 3:
            raise ValueError(f"{side} verts must have shape ({nf}, N, 3), got {hv.shape}")
        valid = np.ones(nf, bool) if valid is None else np.asarray(valid, dtype=bool).reshape(-1)
        if valid.shape != (nf,):
            raise ValueError(f"{side} valid must have shape ({nf},), got {valid.shape}")
        prepared[side] = (hv, np.asarray(hf, dtype=np.int64), valid)
    out: dict[str, np.ndarray] = {}
    for side, (hv, _, _) in prepared.items():
        out[key_of(side, "force")] = np.zeros(hv.shape, np.float32)
        out[key_of(side, "contact")] = np.zeros(hv.shape[:2], bool)
        out[key_of(side, "dist")] = np.full(hv.shape[:2], np.inf, np.float32)
    out[key_of("object", "force")] = np.zeros((nf, nv, 3), np.float32)
    out[key_of("object", "contact")] = np.zeros((nf, nv), bool)
    out["ambiguous"] = np.zeros(nf, np.int64)
    from egophi.sim.geometry.mesh_check import AMBIGUOUS_BAND

    for f in tqdm(range(nf), desc="reference labels", unit="frame", disable=not progress):
        ov = object_verts[f]
        obj_force = np.zeros((nv, 3))
        receives = np.zeros(nv, bool)
        present = []
        for side, (hv, hf, valid) in prepared.items():
            if not valid[f]:
                continue
            if not np.isfinite(hv[f]).all():
                raise ValueError(f"{side} hand vertices of frame {f} are not finite "
                                 "(mark the frame invalid instead)")
            q, w = reference_query(hv[f], ov, object_faces, max_dist=params.delta,
                                   sign_rule=sign_rule, return_winding=True,
                                   face_rank=face_rank)
            force, contact, dist = penalty_forces(q.dist, q.normal, np.ones(len(q.dist), bool),
                                                  params)
            obj_force += spread_reaction(force[None], q.face[None], q.bary[None], object_faces,
                                         nv)[0]
            receives |= receives_force(contact, q.face, q.bary, object_faces, nv)
            if w is not None:
                amb = np.isfinite(dist) & (np.abs(np.nan_to_num(w, nan=0.0) - 0.5) < AMBIGUOUS_BAND)
                out["ambiguous"][f] += int(amb.sum())
            out[key_of(side, "force")][f] = force
            out[key_of(side, "contact")][f] = contact
            out[key_of(side, "dist")][f] = dist
            present.append((hv[f], hf))
        out[key_of("object", "force")][f] = obj_force
        out[key_of("object", "contact")][f] = object_contact_reference(ov, receives, present, params.tau)
    return out
