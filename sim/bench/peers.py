"""`bench --peers`: the labellers a user would write with a geometry engine, on the bench frames.

Not label backends: the yardsticks of `bench` beside ours, on the same frames in the same
process. Each peer answers the engine's question (nearest surface point of each hand vertex,
per rigid part in its template frame, structures built once per object; signed distance of the
object vertices to each posed hand, a structure per frame and hand) and numpy does the rest
with our kernels, as a user would: the sign of the nearest part by the pseudo-normal of the
closest feature (inside iff some part's own closest feature says so), the penalty law, the
reactions and the object mask (`physics.contact.penalty_forces`, `spread_reaction`, `receives_force`).

  * `open3d`: Open3D's `RaycastingScene` (Embree, float32): `compute_closest_points` for the
    hands, `compute_signed_distance` (ray-parity sign) for the object mask.
  * `libigl`: libigl's `signed_distance` (AABB tree, float64, pseudo-normal sign), for both.
  * `jax-brute`: the plain brute-force kernel on the GPU (`bench.brute`: every point against
    every triangle, jitted and vmapped over frames, float32; JAX's CPU where it sees no GPU).
  * `mujoco`: C MuJoCo's broad phase on the bench's scene, one frame at a time on one thread,
    with the exact part grids in float64 (`bench.c_mujoco`; the one peer that needs a scene).

Open3D and libigl are the optional extra `peers` (`pip install 'egophi[peers]'`); a missing one
is a one-line error naming the extra. Peers label objects whose sign rule is "pseudonormal"
(every built-in object); their distances are the engine's (float32 for Open3D and jax-brute).
"""

from __future__ import annotations

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.formats.label_schema import key_of
from egophi.sim.formats.sequence import SIDES

PEERS = ("mujoco", "open3d", "libigl", "jax-brute")
_MODULES = {"mujoco": "mujoco", "open3d": "open3d", "libigl": "igl", "jax-brute": "jax"}
FULL_FRAMES = ("jax-brute",)  # peers that label every bench frame (throughput), like mjx
SCENE_PEERS = ("mujoco",)  # peers that label on the bench's built scene


def require(peer: str):
    """Import a peer's module, or raise a one-line `InputError` naming the extra."""
    import importlib

    if peer not in PEERS:
        raise InputError(f"unknown peer {peer!r} (choose from {', '.join(PEERS)})")
    try:
        return importlib.import_module(_MODULES[peer])
    except ImportError as e:
        raise InputError(f"peer {peer} needs the optional extra 'peers' "
                         f"(pip install 'egophi[peers]'): {e}") from None


def installed() -> tuple[str, ...]:
    """The peers whose module imports (`--peers` with no names runs these)."""
    return tuple(p for p in PEERS if available(p))


def available(peer: str) -> bool:
    """The peer's module imports."""
    try:
        require(peer)
    except InputError:
        return False
    return True


class _Open3d:
    """Open3D RaycastingScene queries (float32)."""

    def __init__(self, o3d):
        self.o3d = o3d

    def _scene(self, verts, faces):
        o3d = self.o3d
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.asarray(verts, np.float32)),
                            o3d.core.Tensor(np.asarray(faces, np.uint32)))
        return scene

    def part(self, verts, faces):
        return self._scene(verts, faces)

    def nearest(self, scene, points):
        """(distance (N,), face (N,)) of the nearest triangle (face index in the scene)."""
        o3d = self.o3d
        res = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, np.float32)))
        q = res["points"].numpy().astype(np.float64)
        return np.linalg.norm(points - q, axis=1), res["primitive_ids"].numpy().astype(np.int64)

    def signed(self, verts, faces, points):
        scene = self._scene(verts, faces)
        o3d = self.o3d
        return scene.compute_signed_distance(
            o3d.core.Tensor(np.asarray(points, np.float32))).numpy().astype(np.float64)


class _Libigl:
    """libigl signed_distance (AABB tree, float64)."""

    def __init__(self, igl):
        self.igl = igl

    def part(self, verts, faces):
        return (np.ascontiguousarray(verts, np.float64), np.ascontiguousarray(faces, np.int64))

    def nearest(self, part, points, upper=np.inf):
        v, f = part
        s, i, _, _ = self.igl.signed_distance(np.ascontiguousarray(points, np.float64), v, f,
                                              sign_type=self.igl.SIGNED_DISTANCE_TYPE_UNSIGNED,
                                              upper_bound=upper)
        return np.abs(s), np.asarray(i, np.int64)

    def signed(self, verts, faces, points):
        s = self.igl.signed_distance(
            np.ascontiguousarray(points, np.float64), np.ascontiguousarray(verts, np.float64),
            np.ascontiguousarray(faces, np.int64),
            sign_type=self.igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)[0]
        return np.asarray(s, np.float64)


def peer_labels(peer: str, frames, params, scene=None) -> dict:
    """Dense labels of the bench frames by a peer (module docstring).

    Args:
      peer: one of `PEERS`; frames: `BenchFrames`; params: `ContactParams`.
      scene: the scene built for the frames (`SCENE_PEERS` only).

    Returns:
      dict of `physics.contact.reference_labels`' arrays (no `ambiguous`).

    Raises:
      InputError: the peer is not installed, a scene peer without a scene, or (Open3D, libigl)
        the object's sign rule is not "pseudonormal".
    """
    mod = require(peer)
    if peer in SCENE_PEERS:
        if scene is None:
            raise InputError(f"peer {peer} labels on a scene (egophi-sim build-scene)")
        from egophi.sim.bench.c_mujoco import label_sequence

        return label_sequence(frames.sequence, scene, params, progress=False)[0]
    if peer == "jax-brute":
        from egophi.sim.bench.brute import brute_labels

        return brute_labels(frames, params, repeats=0).labels
    return _engine_labels(_Open3d(mod) if peer == "open3d" else _Libigl(mod), frames, params)


def _engine_labels(eng, frames, params) -> dict:
    """`peer_labels` of a geometry engine (`_Open3d`, `_Libigl`): its nearest-point and signed
    distance queries, our kernels for the rest."""
    from egophi.sim.geometry.mesh_check import analyze_object
    from egophi.sim.label.backends.cpu import part_pseudonormals
    from egophi.sim.physics import contact as _contact
    from egophi.sim.physics import surface_query

    seq, obj = frames.sequence, frames.object
    if analyze_object(obj).rule != "pseudonormal":
        raise InputError(f"peers label closed, consistent meshes only ({obj.name} takes the "
                         "winding-number rule)")
    tv = np.asarray(obj.verts, np.float64)
    faces = np.asarray(obj.faces, np.int64)
    fparts = np.asarray(obj.face_parts)
    pseudo = part_pseudonormals(tv, faces, obj.parts)
    parts = []
    for p in sorted(set(fparts.tolist())):
        ids = np.flatnonzero(fparts == p)
        parts.append((p, ids, eng.part(tv, faces[ids])))
    tf = np.asarray(obj.part_transforms(seq.object_arti, seq.object_rot, seq.object_trans))
    inv = np.linalg.inv(tf)
    posed = obj.pose(seq.object_arti, seq.object_rot, seq.object_trans)
    F, V_O = seq.num_frames, obj.num_verts
    hands = {s: (np.asarray(getattr(seq, f"{s}_verts"), np.float64),
                 np.asarray(getattr(seq, f"{s}_faces"), np.int64)) for s in SIDES}
    out = {}
    for s, (hv, _) in hands.items():
        out[key_of(s, "force")] = np.zeros(hv.shape, np.float32)
        out[key_of(s, "contact")] = np.zeros(hv.shape[:2], bool)
        out[key_of(s, "dist")] = np.full(hv.shape[:2], np.inf, np.float32)
    out[key_of("object", "force")] = np.zeros((F, V_O, 3), np.float32)
    out[key_of("object", "contact")] = np.zeros((F, V_O), bool)
    for f in range(F):
        pts = np.concatenate([hands[s][0][f] for s in SIDES])
        n = len(pts)
        best, face = np.full(n, np.inf), np.full(n, -1, np.int64)
        inside = np.zeros(n, bool)
        local = {}
        for p, ids, part in parts:
            pp = pts @ inv[f, p, :3, :3].T + inv[f, p, :3, 3]
            d, i = eng.nearest(part, pp)
            fid = ids[np.maximum(i, 0)]
            own = surface_query.surface_at(pp, tv, faces, fid, pseudo)
            inside |= own.dist < 0
            take = d < best
            best, face = np.where(take, d, best), np.where(take, fid, face)
            local[p] = pp
        sign = np.where(inside, -1.0, 1.0)
        q_dist, q_normal = np.full(n, np.inf), np.zeros((n, 3))
        q_bary = np.zeros((n, 3))
        for p, _, _ in parts:
            sel = np.flatnonzero((fparts[face] == p) & (inside | (best < params.delta)))
            if not len(sel):
                continue
            q = surface_query.surface_at(local[p][sel], tv, faces, face[sel], pseudo, sign[sel])
            q_dist[sel] = np.where(q.dist == 0, 0.0, sign[sel] * best[sel])
            q_normal[sel] = q.normal @ tf[f, p, :3, :3].T
            q_bary[sel] = q.bary
        ok = np.isfinite(q_dist)
        force, contact, dist = _contact.penalty_forces(q_dist, q_normal, ok, params)
        fc = np.where(ok, face, -1)
        out[key_of("object", "force")][f] = _contact.spread_reaction(force[None], fc[None], q_bary[None],
                                                          faces, V_O)[0]
        receives = _contact.receives_force(contact, fc, q_bary, faces, V_O)
        off = 0
        for s in SIDES:
            m = hands[s][0].shape[1]
            out[key_of(s, "force")][f] = force[off:off + m]
            out[key_of(s, "contact")][f] = contact[off:off + m]
            out[key_of(s, "dist")][f] = dist[off:off + m]
            off += m
        ov = posed[f]
        mask = receives.copy()
        for s in SIDES:
            hv, hf = hands[s][0][f], hands[s][1]
            lo, hi = hv.min(0) - params.tau, hv.max(0) + params.tau
            cand = np.flatnonzero(~mask & np.all((ov >= lo) & (ov <= hi), axis=1))
            if len(cand):
                mask[cand] = eng.signed(hv, hf, ov[cand]) < params.tau
        out[key_of("object", "contact")][f] = mask
    return out
