"""`bench --peers mujoco`: C MuJoCo's broad phase with the exact part grids, float64, one thread.

The labeller a user would write with C MuJoCo: per frame, `mj_kinematics` + `mj_collision` with
the object at `scene.qpos_for(...)` and one sphere per kept hand vertex at its world position.
The zone is the union of its sphere-piece contacts and the `tri_grid` zone (which alone holds
every vertex within delta of the object or inside it; the meta counts the in-zone vertices C
MuJoCo's broad phase missed); every zone vertex gets the exact nearest triangle of each part
from the same grids as the `mjx` and `cpu` backends, in float64, the object's sign rule
(`mesh_check`) and the exact object mask (`physics.contact.object_contact_reference`). Its labels
are the `reference`'s (BENCHMARKS.md); it is a yardstick of `bench`, not a label backend (the
`cpu` backend gives the same labels faster, without a scene).
"""

from __future__ import annotations

import time

import numpy as np

from egophi.sim.formats.label_schema import key_of
from egophi.sim.formats.labels import empty_outputs
from egophi.sim.formats.sequence import SIDES
from egophi.sim.label.driver import Executor, drive
from egophi.sim.label.inputs import hand_sets, object_pose_inputs
from egophi.sim.physics import contact as _contact
from egophi.sim.physics import surface_query

FAR = 1.0e4  # m: parking position of spheres of absent hands


def broad_phase_zone(data, slot_of_geom: np.ndarray, piece_of_geom: np.ndarray,
                     num_slots: int) -> np.ndarray:
    """(N,) bool after `mj_collision`: the slot's sphere penetrates some piece (dist < 0)."""
    zone = np.zeros(num_slots + 1, bool)
    nc = data.ncon
    if nc:
        con = data.contact
        g = np.asarray(con.geom[:nc], np.int64)
        dist = np.asarray(con.dist[:nc], np.float64)
        slot = np.maximum(slot_of_geom[g[:, 0]], slot_of_geom[g[:, 1]])
        piece = np.maximum(piece_of_geom[g[:, 0]], piece_of_geom[g[:, 1]])
        hit = (dist < 0) & (slot >= 0) & (piece >= 0)
        zone[slot[hit]] = True
    return zone[:num_slots]


def _part_frames(obj, arti, rot, trans):
    """(F, P, 4, 4) template <- world transform of each part."""
    return np.linalg.inv(np.asarray(obj.part_transforms(arti, rot, trans), np.float64))


def exact_rows(points, posed, faces, grids, to_part, pseudo, sign_rule, r_cap, face_rank=None):
    """Exact signed distance of zone rows through the part grids (numpy twin of `exact_frame`).

    Args:
      points: (M, 3) world points; posed: (V_O, 3) posed object vertices; faces: (T, 3).
      grids: per part `geometry.tri_grid.PartGrid`; to_part: per part (4, 4) world -> template.
      pseudo: pseudo-normals of the posed mesh (welded); sign_rule: the object's rule.
      r_cap: the grids' zone radius, m.
      face_rank: (T,) part of each face (the tie rule of the brute-forced rows).

    Returns:
      `physics.surface_query.SurfaceQuery` of the rows (dist +inf where no part is within reach), float64.
    """
    from egophi.sim.geometry import tri_grid

    n = len(points)
    unc = np.zeros(n, bool)
    inside = np.zeros(n, bool)
    part_dist, part_face = [], []
    for g, T in zip(grids, to_part):
        res = tri_grid.query(g, posed @ T[:3, :3].T + T[:3, 3], faces,
                             points @ T[:3, :3].T + T[:3, 3])
        unc |= res.uncertain
        if sign_rule == "pseudonormal":  # exact nearest: within r_cap or in an INSIDE leaf
            own = surface_query.surface_at(points, posed, faces, res.face, pseudo)
            inside |= (own.dist < 0) & ((res.dist <= r_cap) | res.inside)
        part_dist.append(res.dist)
        part_face.append(res.face)
    # the coincident-surface tie rule: the lowest part within TIE_BAND of the nearest
    bp, best = surface_query.tie_part(np, np.stack(part_dist))
    face = np.where(np.isfinite(best), np.stack(part_face)[bp, np.arange(n)], -1)
    switched = bp != np.argmin(np.stack(part_dist), axis=0)
    if sign_rule == "winding":
        inside = _contact.reference_query(points, posed, faces, sign_rule="winding",
                                          return_winding=True)[1] > 0.5
    sign = np.where(inside, -1.0, 1.0)
    out = surface_query.surface_at(points, posed, faces, face, pseudo, sign)
    if switched.any():  # the distance stays the nearest part's
        out.dist[switched] = np.where(best <= surface_query.ON_SURFACE_EPS, 0.0, sign * best)[switched]
    if unc.any():  # not certified by the grid: brute force (exact at any depth)
        r = _contact.reference_query(points[unc], posed, faces, sign_rule=sign_rule,
                                     face_rank=face_rank)
        for name in ("dist", "closest", "normal", "face", "bary"):
            getattr(out, name)[unc] = getattr(r, name)
    return out


def grid_zone(points, grids, to_part) -> np.ndarray:
    """(N,) bool: the points the part grids put in the zone (`tri_grid` guarantee (1))."""
    from egophi.sim.geometry import tri_grid

    zone = np.zeros(len(points), bool)
    for g, T in zip(grids, to_part):
        pp = points @ T[:3, :3].T + T[:3, 3]
        row = tri_grid.leaf_rows(np, g.lo, g.cell, g.shape, g.top, g.children, g.depth, pp)
        zone |= (g.flags[row] & tri_grid.ACTIVE) > 0
    return zone


def refine_frame_grid(points, zone, posed, faces, ctx, params, hands):
    """Exact labels of one frame's zone rows (grid candidates, numpy float64).

    Args:
      points: (N, 3) kept hand vertices, world frame; zone: (N,) rows to refine.
      posed: (V_O, 3) posed object vertices; faces: (T, 3).
      ctx: (grids, to_part (P, 4, 4), sign rule, r_cap, spanning faces exist, face part (T,)).
      params: `ContactParams`; hands: [(verts, faces)] present hands (object mask).

    Returns:
      (force (N,3), contact (N,), dist (N,), object_force (V_O,3), object_contact (V_O,)).
    """
    grids, to_part, rule, r_cap, spanning, face_rank = ctx
    N, V_O = len(points), len(posed)
    force, contact, dist = np.zeros((N, 3)), np.zeros(N, bool), np.full(N, np.inf)
    rows = np.flatnonzero(zone)
    obj_force = np.zeros((V_O, 3))
    receives = np.zeros(V_O, bool)
    if len(rows):
        if spanning:  # faces stretched by the hinge: no template grid holds them
            q = _contact.reference_query(points[rows], posed, faces, max_dist=params.delta,
                                         sign_rule=rule, face_rank=face_rank)
        else:
            pseudo = surface_query.mesh_pseudonormals(posed, faces)
            q = exact_rows(points[rows], posed, faces, grids, to_part, pseudo, rule, r_cap,
                           face_rank)
        ok = q.face >= 0
        f, c, d = _contact.penalty_forces(q.dist, q.normal, ok, params, np)
        force[rows], contact[rows], dist[rows] = f, c, d
        obj_force = _contact.spread_reaction(f[None], q.face[None], q.bary[None], faces, V_O)[0]
        receives = _contact.receives_force(c, q.face, q.bary, faces, V_O)
    obj_contact = _contact.object_contact_reference(posed, receives, hands, params.tau)
    return force, contact, dist, obj_force, obj_contact


class MujocoExecutor(Executor):
    """C MuJoCo (one thread, one frame at a time) as a `label.driver` executor.

    The scene tables, posed object and part grids are set up once here; `dispatch` labels
    frames [lo, hi) synchronously.
    """

    desc = "label mujoco"
    batch = 16  # frames per dispatch (the progress bar's step)

    def __init__(self, seq, scene, params):
        import mujoco

        from egophi.sim.geometry import tri_grid_build
        from egophi.sim.geometry.mesh_check import analyze_object
        from egophi.sim.label.scene_tables import scene_object

        self.params = params
        self.obj = obj = scene_object(scene)
        arti, rot, trans = object_pose_inputs(seq)
        self.num_frames = int(arti.shape[0])
        self.hands, self.nv = hand_sets(seq)
        self.valid = {s: self.hands[s][2] for s in SIDES}
        self.num_object_verts = int(obj.verts.shape[0])
        self.model, self.data = scene.model, mujoco.MjData(scene.model)
        self._tables(scene)
        self.qpos = np.asarray(scene.qpos_for(arti, rot, trans), np.float64)
        self.posed = obj.pose(arti, rot, trans)
        self.faces = np.asarray(obj.faces, np.int64)
        self.rule = analyze_object(obj).rule
        self.r_cap = float(scene.params.delta)
        self.grids = tri_grid_build.build_object_grids(obj, self.r_cap, self.rule)[0]
        self.inv = _part_frames(obj, arti, rot, trans)
        self.spanning = bool(np.any(obj.spanning_faces))
        self.extra = {"candidates": "grid", "kept_vertices": self.N, "sign_rule": self.rule,
                      "engine_missed": 0}
        self.loop_s = 0.0

    def _tables(self, scene) -> None:
        """Slots, mocap bodies and geoms of the kept hand vertices."""
        def ids(table, s):
            return np.asarray(table.get(s) if table.get(s) is not None else np.zeros(0), np.int64)

        model = self.model
        self.kept = {s: ids(scene.kept_verts, s) for s in SIDES}
        sph = np.concatenate([ids(scene.sphere_geom_ids, s) for s in SIDES])
        self.slot_of_geom = np.full(model.ngeom, -1, np.int64)
        self.slot_of_geom[sph] = np.arange(len(sph))
        self.piece_of_geom = np.full(model.ngeom, -1, np.int64)
        pg = np.asarray(scene.piece_geom_ids, np.int64)
        self.piece_of_geom[pg] = np.arange(len(pg))
        self.NL = len(self.kept["left"])
        self.N = self.NL + len(self.kept["right"])
        self.mocap_all = np.concatenate([ids(scene.mocap_ids, s) for s in SIDES])

    def _frame(self, f: int) -> tuple:
        """(force, contact, dist) of the N slots and (object force, object contact) of frame f."""
        import mujoco

        hands, nv, N, NL = self.hands, self.nv, self.N, self.NL
        hv = {s: (hands[s][0][f] if nv[s] else np.zeros((0, 3))) for s in SIDES}
        valid = {s: bool(hands[s][2][f]) for s in SIDES}
        pts = np.concatenate([hv["left"][self.kept["left"]], hv["right"][self.kept["right"]]])
        slot_valid = np.concatenate([np.full(NL, valid["left"]), np.full(N - NL, valid["right"])])
        self.data.qpos[:] = self.qpos[f]
        self.data.mocap_pos[self.mocap_all] = np.where(slot_valid[:, None], pts, FAR)
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_collision(self.model, self.data)
        engine = broad_phase_zone(self.data, self.slot_of_geom, self.piece_of_geom, N) & slot_valid
        T = [self.inv[f, g.part] for g in self.grids]
        zone = (engine | grid_zone(pts, self.grids, T)) & slot_valid
        present = [(hv[s], hands[s][1]) for s in SIDES
                   if nv[s] and valid[s] and hands[s][1] is not None]
        res = refine_frame_grid(pts, zone, self.posed[f], self.faces,
                                (self.grids, T, self.rule, self.r_cap, self.spanning,
                                 self.obj.face_parts),
                                self.params, present)
        self.extra["engine_missed"] += int(np.sum(np.isfinite(res[2]) & ~engine))
        return res

    def dispatch(self, lo: int, hi: int, zone) -> dict:
        t0 = time.perf_counter()
        out = empty_outputs(hi - lo, self.nv, self.num_object_verts)
        NL, N = self.NL, self.N
        for f in range(lo, hi):
            force, cont, dist, of, oc = self._frame(f)
            for s, sl in (("left", slice(0, NL)), ("right", slice(NL, N))):
                if self.nv[s]:
                    out[key_of(s, "force")][f - lo, self.kept[s]] = force[sl]
                    out[key_of(s, "contact")][f - lo, self.kept[s]] = cont[sl]
                    out[key_of(s, "dist")][f - lo, self.kept[s]] = dist[sl]
            out[key_of("object", "force")][f - lo] = of
            out[key_of("object", "contact")][f - lo] = oc
        self.loop_s += time.perf_counter() - t0
        return out

    def meta(self) -> dict:
        return {"device": "cpu", **self.extra, "timing": {"loop_s": round(self.loop_s, 3)}}


def label_sequence(seq, scene, params, progress: bool = True) -> tuple[dict, dict]:
    """Label a sequence with C MuJoCo (`label.driver.drive` of a `MujocoExecutor`); the
    sequence must fit the scene (`label.compute.prepare_scene` checks it; the bench's frames
    are those the scene was built for).

    Returns:
      (dense label arrays dict, the executor's meta dict).
    """
    return drive(MujocoExecutor(seq, scene, params), progress)
