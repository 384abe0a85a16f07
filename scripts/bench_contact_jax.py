"""Throughput of the JAX exact refinement (`query_candidates_jax` + `penalty_forces`).

The GPU-side cost that the `mjx` backend adds after MJX's broad phase: per frame, N points each
tested against C candidate triangles of the true mesh, under `jax.jit(jax.vmap(...))`. Prints
compile time and steady frames/s for a few batch sizes, forward and with gradients (w.r.t. a
translation of the mesh and k), on whatever device JAX picks (GPU when present).

    python scripts/bench_contact_jax.py [--points 1556] [--cand 32] [--batches 64,256,1024]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--points", type=int, default=1556, help="points per frame (default 1556)")
    parser.add_argument("--cand", type=int, default=32,
                        help="candidate triangles per point (default 32)")
    parser.add_argument("--batches", default="64,256,1024",
                        help="comma-separated frame batch sizes (default 64,256,1024)")
    parser.add_argument("--repeats", type=int, default=10, help="timed calls per row (default 10)")
    args = parser.parse_args()

    import jax
    import jax.numpy as jnp
    import trimesh
    from scipy.spatial import cKDTree

    from egophi.sim.physics import contact as C
    from egophi.sim.physics import surface_query

    mesh = trimesh.creation.box(extents=[0.12, 0.08, 0.06])
    for _ in range(5):
        mesh = mesh.subdivide()
    v = np.asarray(mesh.vertices, np.float32)
    f = np.asarray(mesh.faces, np.int32)
    rng = np.random.default_rng(0)
    pts, fid = trimesh.sample.sample_surface(mesh, args.points, seed=0)
    pts = (pts + rng.uniform(-0.01, 0.02, (args.points, 1)) * mesh.face_normals[fid]).astype(
        np.float32)
    _, cand = cKDTree(v[f].mean(1)).query(pts, k=args.cand)  # nearest centroids as candidates
    cand = cand.astype(np.int32)
    pseudo = surface_query.PseudoNormals(*(np.asarray(x, np.float32) for x in surface_query.mesh_pseudonormals(v, f)))
    params = C.ContactParams()

    def frame(p, t, k):
        q = surface_query.query_candidates_jax(p, jnp.asarray(v) + t, f, cand, pseudo)
        force, contact, dist = C.penalty_forces(q.dist, q.normal, jnp.isfinite(q.dist),
                                                C.ContactParams(k=k, delta=params.delta,
                                                                tau=params.tau), xp=jnp)
        return force, contact, dist

    def loss(p, t, k):
        return jnp.sum(frame(p, t, k)[0] ** 2)

    fwd = jax.jit(jax.vmap(frame))
    grad = jax.jit(jax.vmap(jax.grad(loss, argnums=(1, 2))))
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}); "
          f"points={args.points} cand={args.cand} tris={len(f)}")
    print(f"{'mode':<8} {'batch':>6} {'compile s':>10} {'ms/batch':>9} {'frames/s':>10}")
    for batch in (int(b) for b in args.batches.split(",")):
        p = jnp.asarray(np.repeat(pts[None], batch, 0))
        t = jnp.zeros((batch, 3), jnp.float32)
        k = jnp.full((batch,), params.spring_constant, jnp.float32)
        for mode, fn in (("forward", fwd), ("grad", grad)):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(p, t, k))
            compile_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            for _ in range(args.repeats):
                out = fn(p, t, k)
            jax.block_until_ready(out)
            ms = (time.perf_counter() - t0) / args.repeats * 1e3
            print(f"{mode:<8} {batch:>6} {compile_s:>10.2f} {ms:>9.2f} {batch / ms * 1e3:>10.0f}")


if __name__ == "__main__":
    main()
