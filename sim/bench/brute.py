"""`bench --peers jax-brute`: the plain brute-force labeller a user would write in JAX.

No broad phase, no grid, no scene: every hand vertex against every triangle of the posed
object, every object vertex against every triangle of each posed hand, jitted and vmapped over
the frames of a chunk, float32, on the GPU when JAX sees one (else the CPU). It computes the
label definition (`physics.contact`) with our kernels, as a user would:

  * hands: per rigid part (points in the part's template frame), the squared distance to the
    closest point of every triangle of the part, its argmin, then the exact query at that one
    triangle (`physics.surface_query.query_candidates_jax`: pseudo-normal sign of the closest
    feature, outward normal, reaction barycentrics); inside iff some part's closest feature
    says so; of the parts the nearest one (coincident-surface tie rule `tie_part`) gives the
    normal and the face; the penalty law and the reactions (`penalty_forces`,
    `spread_reaction`).
  * object mask: receives a reaction, or its signed distance to either hand is below tau (the
    nearest hand triangle, the pseudo-normal of its closest feature; the hand's pseudo-normals
    computed per frame), within the hand's bounding box grown by tau as in the reference. On a
    hand open at the wrist (MANO) the reference takes the winding number where the closest
    feature is on the opening; this kernel keeps the pseudo-normal (measured in BENCHMARKS.md).

Frames are labelled in chunks of at most `batch` frames, fewer where the compiled chunk's
device memory (XLA's memory analysis of the call) would pass `memory_budget`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from egophi.sim.bench.metrics import first_and_timed
from egophi.sim.core.errors import InputError
from egophi.sim.formats.label_schema import key_of


@dataclass(frozen=True)
class BruteRun:
    """Labels and timings of `brute_labels`.

    Attributes:
      labels:    dict of `physics.contact.reference_labels`' arrays (no `ambiguous`), numpy.
      device:    the `jax.Device` it ran on.
      chunk:     frames per jitted call.
      first_s:   seconds of the compile (two where the first chunk size passes the memory
                 budget) and of the first pass over every frame.
      seconds:   seconds of each timed pass after it.
    """

    labels: dict
    device: object
    chunk: int
    first_s: float
    seconds: list


def default_device():
    """The first GPU JAX sees, else its CPU."""
    import jax

    try:
        gpus = jax.devices("gpu")
    except RuntimeError:
        gpus = []
    return gpus[0] if gpus else jax.devices("cpu")[0]


def _object_arrays(obj):
    """Host arrays of the object, prepared once: template vertices, per-part faces, pseudo-normals."""
    from egophi.sim.geometry.mesh_check import analyze_object
    from egophi.sim.label.backends.cpu import part_pseudonormals

    if analyze_object(obj).rule != "pseudonormal":
        raise InputError(f"jax-brute labels closed, consistent meshes only ({obj.name} takes "
                         "the winding-number rule)")
    verts = np.asarray(obj.verts, np.float64)
    faces = np.asarray(obj.faces, np.int64)
    pseudo = part_pseudonormals(verts, faces, obj.parts)
    fparts = np.asarray(obj.face_parts)
    good = np.linalg.norm(pseudo.face, axis=1) > 0  # degenerate or part-spanning: no surface
    parts = [np.flatnonzero((fparts == p) & good) for p in range(obj.num_parts)]
    return verts, faces, pseudo, [p for p in parts if len(p)], np.asarray(obj.parts, np.int64)


def _nearest_triangle(points, tri):
    """Index of the nearest triangle (T, 3, 3) of each point (N, 3), by brute force."""
    import jax.numpy as jnp

    from egophi.sim.physics.surface_query import closest_point_on_triangle_jax

    p = points[:, None, :]
    q, _ = closest_point_on_triangle_jax(p, tri[None, :, 0], tri[None, :, 1], tri[None, :, 2])
    d2 = jnp.sum((p - q) ** 2, axis=-1)
    return jnp.argmin(d2, axis=1)


def make_labeller(obj, left_faces, right_faces, params):
    """The jitted chunk labeller `fn(left (C,V_L,3), right (C,V_R,3), tf (C,P,4,4)) -> dict`.

    `tf` are the parts' world <- template transforms (`ArticulatedObject.part_transforms`).
    """
    import jax
    import jax.numpy as jnp

    from egophi.sim.physics import surface_query as sq
    from egophi.sim.physics.contact import penalty_forces, spread_reaction

    verts, faces, pseudo, parts, vert_part = _object_arrays(obj)
    dt = jnp.float32
    V_O = len(verts)
    tv = jnp.asarray(verts, dt)
    faces_j = jnp.asarray(faces, jnp.int32)
    pseudo_j = sq.PseudoNormals(*(jnp.asarray(x, dt) for x in pseudo))
    part_ids = [jnp.asarray(ids, jnp.int32) for ids in parts]
    part_of = [int(np.asarray(obj.face_parts)[ids[0]]) for ids in parts]
    part_tri = [tv[faces_j[ids]] for ids in part_ids]
    vp = jnp.asarray(vert_part, jnp.int32)
    hand_faces = {"left": np.asarray(left_faces, np.int64),
                  "right": np.asarray(right_faces, np.int64)}
    p = params.resolved(np.float32)

    def frame(lv, rv, tf):
        pts = jnp.concatenate([lv, rv]).astype(dt)
        tf = tf.astype(dt)
        queries, rots = [], []
        for ids, tri, k in zip(part_ids, part_tri, part_of):
            R, t = tf[k, :3, :3], tf[k, :3, 3]
            local = (pts - t) @ R  # R^T (x - t): the part's template frame
            j = _nearest_triangle(local, tri)
            queries.append(sq.query_candidates_jax(local, tv, faces_j, ids[j][:, None], pseudo_j))
            rots.append(R)
        d = jnp.stack([q.dist for q in queries])  # (P, N) signed, each part on its own
        inside = jnp.any(d < 0, axis=0)
        part, dmin = sq.tie_part(jnp, jnp.abs(d))
        pick = lambda xs: jnp.stack(xs)[part, jnp.arange(pts.shape[0])]  # noqa: E731
        normal = pick([q.normal @ R.T for q, R in zip(queries, rots)])
        own = pick([q.dist for q in queries])
        face = pick([q.face for q in queries])
        bary = pick([q.bary for q in queries])
        sign = jnp.where(inside, -1.0, 1.0).astype(dt)
        # a point inside another part than its nearest: the nearest part's normal, turned in
        flip = (jnp.sign(own) != sign) & (dmin > sq.FEATURE_EPS)
        normal = jnp.where(flip[:, None], -normal, normal)
        dist = jnp.where(dmin == 0, 0.0, sign * dmin)
        force, contact, dist_out = penalty_forces(dist, normal, jnp.ones_like(inside), p, jnp)
        obj_force = spread_reaction(force[None], face[None], bary[None], faces_j, V_O, jnp)[0]
        ok = contact[:, None] & (face >= 0)[:, None] & (bary > 0)
        hits = jnp.zeros(V_O, jnp.int32).at[faces_j[jnp.maximum(face, 0)]].add(ok.astype(jnp.int32))
        mask = hits > 0
        # object mask: every posed object vertex against every triangle of each hand
        ov = jnp.einsum("vij,vj->vi", tf[vp, :3, :3], tv) + tf[vp, :3, 3]
        for hv, side in ((lv, "left"), (rv, "right")):
            hv = hv.astype(dt)
            hf = hand_faces[side]
            hp = sq.mesh_pseudonormals(hv, hf, xp=jnp)
            j = _nearest_triangle(ov, hv[jnp.asarray(hf)])
            near = sq.query_candidates_jax(ov, hv, jnp.asarray(hf), j[:, None], hp).dist < p.tau
            # outside the hand's box + tau nothing is near or inside (the definition's box: on
            # an open hand, e.g. MANO's wrist, the closest feature's sign means nothing there)
            box = jnp.all((ov >= hv.min(0) - p.tau) & (ov <= hv.max(0) + p.tau), axis=1)
            mask |= near & box
        n_l = lv.shape[0]
        out = {key_of("object", "force"): obj_force, key_of("object", "contact"): mask}
        for side, sl in (("left", slice(0, n_l)), ("right", slice(n_l, None))):
            out[key_of(side, "force")] = force[sl]
            out[key_of(side, "contact")] = contact[sl]
            out[key_of(side, "dist")] = dist_out[sl]
        return out

    return jax.jit(jax.vmap(frame))


def _compiled_chunk(fn, host, device, batch: int, budget: int | None):
    """(compiled labeller, frames per call): `batch` frames, fewer (one recompile) where XLA's
    memory analysis of the call passes the budget."""
    import jax

    if budget is None:
        stats = getattr(device, "memory_stats", lambda: None)() or {}
        limit = stats.get("bytes_limit")
        budget = int(limit // 4) if limit else 1 << 30
    chunk = batch
    while True:
        args = tuple(jax.device_put(a[:1].repeat(chunk, 0), device) for a in host)
        call = fn.lower(*args).compile()
        mem = call.memory_analysis()
        need = 0 if mem is None else int(mem.temp_size_in_bytes + mem.output_size_in_bytes
                                         + mem.argument_size_in_bytes)
        if need <= budget or chunk == 1:
            return call, chunk
        chunk = max(1, min(chunk - 1, int(chunk * budget // need)))


def brute_labels(frames, params, batch: int = 256, repeats: int = 1, device=None,
                 memory_budget: int | None = None) -> BruteRun:
    """Dense labels of the bench frames by the brute-force JAX labeller (module docstring).

    Args:
      frames: `BenchFrames`; params: `ContactParams`.
      batch: most frames per jitted call.
      repeats: timed passes over every frame after the first (compile) pass.
      device: `jax.Device` (default: the first GPU, else the CPU).
      memory_budget: bytes a chunk may take on the device (default: a quarter of the device's
        memory, 1 GiB where JAX does not say).

    Raises:
      InputError: the object's sign rule is not "pseudonormal".
    """
    import jax

    seq, obj = frames.sequence, frames.object
    device = device or default_device()
    fn = make_labeller(obj, seq.left_faces, seq.right_faces, params)
    tf = np.asarray(obj.part_transforms(seq.object_arti, seq.object_rot, seq.object_trans),
                    np.float32)
    host = (np.asarray(seq.left_verts, np.float32), np.asarray(seq.right_verts, np.float32), tf)
    F = seq.num_frames
    with jax.default_device(device):
        t0 = time.perf_counter()
        call, chunk = _compiled_chunk(fn, host, device, max(1, min(int(batch), F)), memory_budget)
        compile_s = time.perf_counter() - t0

        def run_all():
            res = []
            for lo in range(0, F, chunk):
                hi = min(F, lo + chunk)
                idx = np.minimum(np.arange(lo, lo + chunk), hi - 1)  # pad: one shape, one compile
                out = jax.device_get(call(*(jax.device_put(a[idx], device) for a in host)))
                res.append({k: np.asarray(v)[:hi - lo] for k, v in out.items()})
            return {k: np.concatenate([r[k] for r in res]) for k in res[0]}

        out, first, secs = first_and_timed(run_all, repeats)
    return BruteRun(labels=out, device=device, chunk=chunk, first_s=compile_s + first,
                    seconds=secs)
