"""`cpu` labelling backend: exact float64 labels batched over frames, on every CPU core.

No scene and no collision engine: the exact part grids (`tri_grid`, built once per object and
cached, the same grids as the `mjx` backend and the C MuJoCo bench peer) are the broad phase and the candidate
search. A chunk of frames is labelled at once: the hand vertices of every frame are moved into
each rigid part's template frame and queried together (`geometry.tri_grid_prune.query_pruned`),
the closest points, signs and normals are computed in that frame against pseudo-normals
computed once per part (each part welded on its own), and rotated back. The per-point loops
(the pruned grid query, the object mask) are compiled (numba, cached on disk; compiled or
loaded when this module is imported, so forked workers inherit them). Chunks run on worker
processes forked from this one at the first batch (numpy's many small calls hold the GIL, so
threads barely overlap); where the platform cannot fork, on threads.

Exactness: the same quantities and rules as `bench.c_mujoco.exact_rows` (the nearest triangle of
every part, inside iff some part says so by its own closest feature), so the labels equal the
float64 `reference` up to float64 rounding. Where the part-wise pseudo-normals would differ from
the posed mesh's (a frame whose posed vertices weld across parts), the rows get
`reference_query` on the posed mesh; rows the grid cannot certify (overflow leaves, points
inside deeper than the zone radius) get the exact nearest triangle of every part from per-part
KD-tree searches (`triangles.MeshSearch`, built once in the template frames); objects with faces spanning
both parts are labelled by the reference (`fallback`). The object mask: a vertex receives force,
or `cpu_mask.object_contact` (every hand of the chunk at once) says `s < tau`.
"""

from __future__ import annotations

import gc
import multiprocessing
import os
import time
import warnings
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from egophi.sim.formats.label_schema import key_of
from egophi.sim.formats.labels import empty_outputs
from egophi.sim.formats.sequence import SIDES
from egophi.sim.geometry.mesh_check import weld_map
from egophi.sim.geometry.tri_grid_prune import prune_grid, query_pruned
from egophi.sim.geometry.triangles_nb import apply_rigid, says_inside
from egophi.sim.label.backends.cpu_mask import hand_closed, object_contact
from egophi.sim.label.driver import Executor, drive
from egophi.sim.label.inputs import hand_sets, object_pose_inputs
from egophi.sim.physics import contact as _contact
from egophi.sim.physics import surface_query


def part_pseudonormals(verts, faces, parts) -> surface_query.PseudoNormals:
    """Pseudo-normals of every rigid part welded on its own (vertices of different parts never
    merge), as one `PseudoNormals` of the whole mesh (faces spanning parts get zeros)."""
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    fp = np.asarray(parts)[faces]
    T, V = len(faces), len(verts)
    face_n, edge_n, vert_n = np.zeros((T, 3)), np.zeros((T, 3, 3)), np.zeros((V, 3))
    for p in np.unique(fp):
        ids = np.flatnonzero((fp == p).all(1))
        if not len(ids):
            continue
        used = np.unique(faces[ids])
        local = np.full(V, -1, np.int64)
        local[used] = np.arange(len(used))
        pn = surface_query.mesh_pseudonormals(verts[used], local[faces[ids]])
        face_n[ids], edge_n[ids], vert_n[used] = pn.face, pn.edge, pn.vert
    return surface_query.PseudoNormals(face=face_n, edge=edge_n, vert=vert_n)


class CpuExecutor(Executor):
    """Exact labels of chunks of frames on worker processes (see the module docstring).

    Args:
      seq: the sequence; obj: its `ArticulatedObject`; params: `ContactParams`.
      r_cap: zone radius of the part grids (the scene's delta; >= params.delta).
      workers: worker processes (default: the CPUs this process may use); forked from this
        process at the first batch (where the platform forks; else threads).
      chunk: frames labelled together by one worker.
    """

    desc = "label cpu"

    def __init__(self, seq, obj, params, r_cap: float | None = None, workers: int | None = None,
                 chunk: int = 16):
        from egophi.sim.core.errors import InputError
        from egophi.sim.geometry import tri_grid_build
        from egophi.sim.geometry.mesh_check import analyze_object

        self.seq, self.obj, self.params = seq, obj, params
        self.r_cap = float(params.delta if r_cap is None else r_cap)
        if self.r_cap < params.delta:
            raise InputError(f"cpu backend: grid radius {self.r_cap} below delta {params.delta}")
        arti, rot, trans = object_pose_inputs(seq)
        self.num_frames = int(arti.shape[0])
        self.hands, self.nv = hand_sets(seq)
        self.valid = {s: self.hands[s][2] for s in SIDES}
        self.num_object_verts = int(obj.verts.shape[0])
        self.faces = np.array(obj.faces, np.int64, order="C")  # own C arrays (the kernels' types)
        self.tverts = np.array(obj.verts, np.float64, order="C")
        self.report = analyze_object(obj)
        self.rule = self.report.rule
        self.spanning = bool(np.any(obj.spanning_faces))
        self.tf = np.asarray(obj.part_transforms(arti, rot, trans), np.float64)  # world <- part
        self.inv = np.linalg.inv(self.tf)
        P = self.tf.shape[1]  # per part, (F, 4, 4) C arrays (the compiled transform's type)
        self.tf_of = [np.ascontiguousarray(self.tf[:, p]) for p in range(P)]
        self.inv_of = [np.ascontiguousarray(self.inv[:, p]) for p in range(P)]
        self.posed = obj.pose(arti, rot, trans)
        self.workers = max(1, int(workers or len(os.sched_getaffinity(0))))
        self.chunk = max(1, int(chunk))
        self.batch = self.chunk * self.workers
        self._pool = None
        self.closed = {s: self.nv[s] > 0 and self.hands[s][1] is not None
                       and hand_closed(self.hands[s][1], self.nv[s]) for s in SIDES}
        if not self.spanning:
            self.grids = tri_grid_build.build_object_grids(obj, self.r_cap, self.rule)[0]
            self.pruned = [prune_grid(g, self.tverts, self.faces) for g in self.grids]
            self.pseudo = part_pseudonormals(self.tverts, self.faces, obj.parts)
            self.weld_parts = self._part_weld()
            self.searches = self._part_searches()
        self.extra = {"sign_rule": self.rule, "workers": self.workers, "own_weld_frames": 0,
                      "reference_rows": 0}
        self.loop_s = 0.0

    def _part_weld(self) -> np.ndarray:
        """Weld representative of each vertex when every part is welded on its own."""
        parts = np.asarray(self.obj.parts)
        rep = np.arange(len(self.tverts))
        for p in np.unique(parts):
            ids = np.flatnonzero(parts == p)
            rep[ids] = ids[weld_map(self.tverts[ids])]
        return rep

    def _part_searches(self) -> list:
        """Per grid, an exact nearest-triangle search over its part's faces (template frame)."""
        from egophi.sim.geometry import triangles as tg

        topo = tg.mesh_topology(self.faces, len(self.tverts))
        degenerate = tg.pseudonormals_xp(np, self.tverts, topo)[3]
        fparts = np.asarray(self.obj.face_parts)
        span = np.asarray(self.obj.spanning_faces)
        return [tg.MeshSearch(self.tverts, self.faces, (fparts == g.part) & ~span & ~degenerate,
                              topo) for g in self.grids]

    def _pick(self, part_dist: list, part_face: list):
        """The coincident-surface tie rule over the parts' nearest (distance, face) lists in
        grid order: (face (M,), nearest distance (M,), switched (M,): a tied lower part's face
        was taken)."""
        order = np.argsort([g.part for g in self.grids], kind="stable")
        dist, faces = np.stack(part_dist)[order], np.stack(part_face)[order]
        bp, best = surface_query.tie_part(np, dist)
        cols = np.arange(dist.shape[1])
        face = np.where(np.isfinite(best), faces[bp, cols], -1)
        return face, best, bp != np.argmin(dist, axis=0)

    def _deep(self, pp: np.ndarray):
        """`_pick` of every part's exact nearest face to points (P, M, 3) in the part frames."""
        dists, faces = [], []
        for gi, search in enumerate(self.searches):
            d, tri = np.full(pp.shape[1], np.inf), np.full(pp.shape[1], -1, np.int64)
            if len(search.good_ids):
                d, tri = search.nearest(pp[gi], search.upper_bound(pp[gi]))[:2]
            dists.append(d)
            faces.append(tri)
        return self._pick(dists, faces)

    def _says_inside(self, points: np.ndarray, face: np.ndarray) -> np.ndarray:
        """(N,) the pseudo-normal of each point's closest feature on its triangle says inside
        (`surface_query.surface_at(...).dist < 0`, without normals and reaction weights)."""
        pn = self.pseudo
        return says_inside(np.ascontiguousarray(points, np.float64), np.asarray(face, np.int64),
                           self.tverts, self.faces, pn.face, pn.edge, pn.vert,
                           surface_query.ON_SURFACE_EPS)

    def _searched(self, pp: np.ndarray):
        """(`_pick` of the exact part searches (any distance), inside: some part's own closest
        feature says so) of points (P, M, 3) in the part frames."""
        inside = np.zeros(pp.shape[1], bool)
        dists, faces = [], []
        for gi, search in enumerate(self.searches):
            d, tri = np.full(pp.shape[1], np.inf), np.full(pp.shape[1], -1, np.int64)
            if len(search.good_ids):
                d, tri = search.nearest(pp[gi], search.upper_bound(pp[gi]))[:2]
                ok = np.flatnonzero(tri >= 0)
                inside[ok] |= self._says_inside(pp[gi, ok], tri[ok])
            dists.append(d)
            faces.append(tri)
        return (*self._pick(dists, faces), inside)

    # -- one chunk -----------------------------------------------------------------------------

    def _points(self, lo, hi):
        """(B, N, 3) world points of both hands, (B, N) valid, hand of each slot offsets."""
        pts, ok = [], []
        for s in SIDES:
            verts, _, valid = self.hands[s]
            if self.nv[s]:
                pts.append(verts[lo:hi])
                ok.append(np.repeat(valid[lo:hi, None], self.nv[s], 1))
        if not pts:
            return np.zeros((hi - lo, 0, 3)), np.zeros((hi - lo, 0), bool)
        return np.concatenate(pts, 1), np.concatenate(ok, 1)

    def _surface(self, fr, pp, face, sign):
        """World `SurfaceQuery` of rows (frame `fr`, part-frame points `pp` (P, M, 3)) at the
        given faces, computed in the template frame of each face's part."""
        n = len(fr)
        dist, closest = np.full(n, np.inf), np.zeros((n, 3))
        normal, bary = np.zeros((n, 3)), np.zeros((n, 3))
        fparts = np.asarray(self.obj.face_parts)
        for gi, g in enumerate(self.grids):
            sel = np.flatnonzero((face >= 0) & (fparts[np.maximum(face, 0)] == g.part))
            if not len(sel):
                continue
            q = surface_query.surface_at(pp[gi, sel], self.tverts, self.faces, face[sel], self.pseudo,
                                    None if sign is None else sign[sel])
            T, f = self.tf_of[g.part], fr[sel]  # world <- part
            dist[sel] = q.dist
            closest[sel] = apply_rigid(T, f, np.ascontiguousarray(q.closest), True)
            normal[sel] = apply_rigid(T, f, np.ascontiguousarray(q.normal), False)
            bary[sel] = q.bary
        return surface_query.SurfaceQuery(dist=dist, closest=closest, normal=normal,
                                     face=np.where(np.isfinite(dist), face, -1), bary=bary)

    def _rows(self, fr, pts):
        """Exact signed distance of rows (frame index `fr`, world points `pts`): `exact_rows` of
        the C MuJoCo peer (`bench.c_mujoco`) over many frames at once. Returns (SurfaceQuery, uncertain)."""
        n = len(pts)
        P = len(self.grids)
        pp = np.empty((P, n, 3))
        dists, faces = [], []
        unc = np.zeros(n, bool)
        deep = np.zeros(n, bool)
        inside = np.zeros(n, bool)
        for gi, g in enumerate(self.grids):
            pp[gi] = apply_rigid(self.inv_of[g.part], fr, np.ascontiguousarray(pts, np.float64),
                                 True)
            res = query_pruned(self.pruned[gi], pp[gi])
            unc |= res.uncertain & ~res.inside  # overflow leaves
            deep |= res.inside & (res.dist > g.r_cap)  # inside this part, deeper than r_cap
            if self.rule == "pseudonormal":
                ok = np.flatnonzero((res.face >= 0) & ((res.dist <= self.r_cap) | res.inside))
                inside[ok] |= self._says_inside(pp[gi, ok], res.face[ok])
            dists.append(res.dist)
            faces.append(res.face)
        face, best, switched = self._pick(dists, faces)  # the coincident-surface tie rule
        if self.rule == "pseudonormal" and unc.any():  # overflow leaves: exact part searches
            u = np.flatnonzero(unc)
            face[u], best[u], switched[u], inside[u] = self._searched(pp[:, u])
            deep[u] = unc[u] = False
        sign = np.where(inside | deep, -1.0, 1.0) if self.rule == "pseudonormal" else None
        deep &= ~unc
        if deep.any():  # inside some part and deeper than its r_cap: nearest over all faces
            face[deep], best[deep], switched[deep] = self._deep(pp[:, deep])
        out = self._surface(fr, pp, face, sign)
        fix = switched & np.isfinite(out.dist)  # a tied part's face: the distance stays the nearest's
        if fix.any():
            sgn = np.sign(out.dist[fix]) if sign is None else sign[fix]
            sgn = np.where(sgn == 0, 1.0, sgn)
            out.dist[fix] = np.where(best[fix] <= surface_query.ON_SURFACE_EPS, 0.0, sgn * best[fix])
        return out, unc, pp

    def _frame_reference(self, f, pts, amb_out):
        """`reference_query` of world points `pts` of frame f (all of them resolved)."""
        q, w = _contact.reference_query(pts, self.posed[f], self.faces, sign_rule=self.rule,
                                        return_winding=True, face_rank=self.obj.face_parts)
        if w is not None:
            from egophi.sim.geometry.mesh_check import AMBIGUOUS_BAND

            zone = q.dist < self.params.delta
            amb_out[f] += int(np.sum(zone & (np.abs(np.nan_to_num(w, nan=0.0) - 0.5)
                                             < AMBIGUOUS_BAND)))
        return q

    def _chunk(self, lo: int, hi: int) -> tuple[dict, dict]:
        """Labels of frames [lo, hi) and the counts for `meta` (own_weld_frames, reference_rows)."""
        from egophi.sim.geometry import tri_grid

        counts = {"own_weld_frames": 0, "reference_rows": 0}
        B = hi - lo
        params = self.params
        pts, ok = self._points(lo, hi)
        N = pts.shape[1]
        zone = np.zeros((B, N), bool)
        frames = np.arange(lo, hi)
        flat_frames = np.repeat(frames, N)
        flat_pts = np.ascontiguousarray(pts.reshape(-1, 3), np.float64)
        for g in self.grids:
            pp = apply_rigid(self.inv_of[g.part], flat_frames, flat_pts, True)
            row = tri_grid.leaf_rows(np, g.lo, g.cell, g.shape, g.top, g.children, g.depth, pp)
            zone |= ((g.flags[row] & tri_grid.ACTIVE) > 0).reshape(B, N)
        zone &= ok
        bi, vi = np.nonzero(zone)
        fr = frames[bi]
        rp = pts[bi, vi]
        amb = np.zeros(self.num_frames, np.int64)
        if self.rule == "winding":  # inside iff w > 1/2: the reference, frame by frame
            q = surface_query.SurfaceQuery(dist=np.full(len(fr), np.inf), closest=np.zeros((len(fr), 3)),
                                      normal=np.zeros((len(fr), 3)),
                                      face=np.full(len(fr), -1, np.int64),
                                      bary=np.zeros((len(fr), 3)))
            unc = np.ones(len(fr), bool)
        else:
            q, unc, _ = self._rows(fr, rp)
            # frames whose posed mesh welds across parts: their own pseudo-normals
            own = np.unique(fr)
            V = self.num_object_verts
            tag = np.repeat(np.arange(len(own), dtype=np.float64), V)[:, None]  # frames apart
            rep = weld_map(np.hstack([self.posed[own].reshape(-1, 3), tag])).reshape(-1, V)
            rep -= (np.arange(len(own)) * V)[:, None]
            for f in own[np.any(rep != self.weld_parts, axis=1)]:
                unc |= fr == f
                counts["own_weld_frames"] += 1
        for f in np.unique(fr[unc]):
            sel = np.flatnonzero((fr == f) & unc)
            r = self._frame_reference(f, rp[sel], amb)
            for name in ("dist", "closest", "normal", "face", "bary"):
                getattr(q, name)[sel] = getattr(r, name)
            counts["reference_rows"] += len(sel)
        okr = q.face >= 0
        force, contact, dist = _contact.penalty_forces(q.dist, q.normal, okr, params)
        out = empty_outputs(B, self.nv, self.num_object_verts)
        dense_f = np.zeros((B, N, 3))
        dense_f[bi, vi] = force
        dense_face = np.full((B, N), -1, np.int64)
        dense_face[bi, vi] = np.where(okr, q.face, -1)
        dense_b = np.zeros((B, N, 3))
        dense_b[bi, vi] = q.bary
        out[key_of("object", "force")][:] = _contact.spread_reaction(dense_f, dense_face, dense_b,
                                                          self.faces, self.num_object_verts)
        receives = np.zeros((B, self.num_object_verts), bool)
        c = contact & okr
        cf = self.faces[q.face[c]]
        cb = q.bary[c] > 0
        receives[np.repeat(bi[c], 3).reshape(-1, 3)[cb], cf[cb]] = True
        off = 0
        for s in SIDES:
            n = self.nv[s]
            if not n:
                continue
            m = (vi >= off) & (vi < off + n)
            out[key_of(s, "force")][bi[m], vi[m] - off] = force[m]
            out[key_of(s, "contact")][bi[m], vi[m] - off] = contact[m]
            out[key_of(s, "dist")][bi[m], vi[m] - off] = dist[m]
            off += n
        hands = []
        for s in SIDES:
            verts, faces, valid = self.hands[s]
            if self.nv[s] and faces is not None:
                fr_s = np.flatnonzero(valid[lo:hi])
                hands.append((fr_s, verts[lo + fr_s], faces, self.closed[s]))
        object_contact(self.posed[lo:hi], receives, hands, params.tau)
        out[key_of("object", "contact")][:] = receives
        out["ambiguous"] = amb[lo:hi]
        return out, counts

    # -- the driver's interface ----------------------------------------------------------------

    def _workers(self):
        """The worker pool, started at the first call (forked: the children share this
        executor's arrays); None for one worker."""
        if self._pool is None and self.workers > 1:
            if "fork" in multiprocessing.get_all_start_methods():
                gc.freeze()  # the children's collector leaves the inherited pages alone
                try:
                    with warnings.catch_warnings():  # JAX warns of fork; children run no JAX
                        warnings.simplefilter("ignore", RuntimeWarning)
                        # fork: the children inherit `self` (nothing is pickled)
                        self._pool = multiprocessing.get_context("fork").Pool(
                            self.workers, initializer=_init_worker, initargs=(self,))
                finally:
                    gc.unfreeze()
            else:
                self._pool = ThreadPoolExecutor(self.workers)
        return self._pool

    def dispatch(self, lo: int, hi: int, zone):
        t0 = time.perf_counter()
        if self.spanning:  # no part grid holds the spanning faces: the reference
            handle = self.fallback(np.arange(lo, hi))
        else:
            cuts = list(range(lo, hi, self.chunk)) + [hi]
            spans = list(zip(cuts[:-1], cuts[1:]))
            pool = self._workers() if len(spans) > 1 else None
            if pool is None:
                handle = [self._chunk(a, b) for a, b in spans]
            elif isinstance(pool, ThreadPoolExecutor):
                handle = list(pool.map(lambda ab: self._chunk(*ab), spans))
            else:
                handle = pool.map_async(_forked_chunk, spans)  # collected in `fetch`
        self.loop_s += time.perf_counter() - t0
        return handle

    def fetch(self, handle) -> dict:
        if isinstance(handle, dict):
            return handle
        t0 = time.perf_counter()
        parts = handle
        if not isinstance(handle, list):
            try:
                parts = handle.get()
            except BaseException:  # a worker failed (or Ctrl-C): no process is left behind
                self._pool.terminate()
                self._pool = None
                raise
        for _, counts in parts:
            for k, n in counts.items():
                self.extra[k] += int(n)
        out = {k: np.concatenate([p[k] for p, _ in parts]) for k in parts[0][0]}
        self.loop_s += time.perf_counter() - t0
        return out

    def fallback(self, frames: np.ndarray) -> dict:
        from egophi.sim.label.backends.reference import reference_frames

        return reference_frames(self.seq, self.obj, self.params, frames, self.rule)

    def finish(self, zone) -> None:
        if isinstance(self._pool, ThreadPoolExecutor):
            self._pool.shutdown()
        elif self._pool is not None:
            self._pool.close()
            self._pool.join()
        self._pool = None

    def meta(self) -> dict:
        return {"device": "cpu", **self.extra, "spanning_faces": self.spanning,
                "mesh_problems": list(self.report.problems),
                "timing": {"loop_s": round(self.loop_s, 3)}}


_WORKER: CpuExecutor | None = None  # a forked worker's copy of its executor


def _init_worker(ex: CpuExecutor) -> None:
    global _WORKER
    _WORKER = ex


def _forked_chunk(span: tuple[int, int]) -> tuple[dict, dict]:
    """`CpuExecutor._chunk` in a forked worker."""
    return _WORKER._chunk(*span)


def label_sequence(seq, params, obj=None, r_cap=None, workers=None, progress=True):
    """Exact labels of a sequence on every CPU core (`drive` of a `CpuExecutor`).

    Args:
      seq: the sequence; params: `ContactParams`.
      obj: its `ArticulatedObject` (default `load_object(seq.object)`).
      r_cap: grid zone radius (default params.delta); workers: worker processes.

    Returns:
      (dense label arrays dict, backend meta dict).
    """
    if obj is None:
        from egophi.sim.objects.load import load_object

        obj = load_object(str(seq.object))
    return drive(CpuExecutor(seq, obj, params, r_cap, workers), progress)
