"""Which XLA formulation of "nearest triangle of each point, per frame" runs fast on a GPU.

  python3 scripts/gpu_nearest_kernels.py [--frames 1024] [--points 384] [--tris 1538] [--out F]

The exact object mask and the brute-force peer both compute, for P points of each of B frames,
the nearest of that frame's T triangles (squared distance and index). The same float32 formula
(`geometry.triangles.closest_point_project_xp`) is written several ways and each is jitted,
checked against the first and timed; rates are point-triangle pairs per second. Random data:
only the shapes matter for speed.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1024)
    ap.add_argument("--points", type=int, default=384)
    ap.add_argument("--tris", type=int, default=1538)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp

    from egophi.sim.geometry.triangles import closest_point_project_xp

    B, P, T = args.frames, args.points, args.tris
    rng = np.random.default_rng(0)
    pts = jnp.asarray(rng.normal(size=(B, P, 3)) * 0.05, jnp.float32)
    tri = jnp.asarray(rng.normal(size=(B, T, 3, 3)) * 0.05, jnp.float32)

    def d2(p, a, b, c):
        q, _ = closest_point_project_xp(jnp, p, a, b, c)
        r = p - q
        return jnp.sum(r * r, -1)

    def dense(pts, tri):  # (B, P, T) in one expression, min and argmin as plain reductions
        a, b, c = (tri[:, None, :, i] for i in range(3))
        e = d2(pts[:, :, None], a, b, c)
        return jnp.min(e, -1), jnp.argmin(e, -1).astype(jnp.int32)

    def dense_map(pts, tri, chunk=64):  # frames in chunks (bounded memory if XLA materialises)
        pb = pts.reshape(-1, chunk, P, 3)
        tb = tri.reshape(-1, chunk, T, 3, 3)
        m, i = jax.lax.map(lambda x: dense(*x), (pb, tb))
        return m.reshape(B, P), i.reshape(B, P)

    def scan_tris(pts, tri, chunk=128):  # running min over triangle chunks (a sequential scan)
        n = -(-T // chunk)
        pad = n * chunk - T
        t = jnp.pad(tri, ((0, 0), (0, pad), (0, 0), (0, 0)), constant_values=jnp.nan)
        t = jnp.moveaxis(t.reshape(B, n, chunk, 3, 3), 1, 0)

        def body(carry, xs):
            best, idx = carry
            tc, k = xs
            a, b, c = (tc[:, None, :, i] for i in range(3))
            e = d2(pts[:, :, None], a, b, c)
            e = jnp.where(jnp.isnan(e), jnp.inf, e)
            m, j = jnp.min(e, -1), jnp.argmin(e, -1).astype(jnp.int32) + k * chunk
            take = m < best
            return (jnp.where(take, m, best), jnp.where(take, j, idx)), None

        init = (jnp.full((B, P), jnp.inf, jnp.float32), jnp.zeros((B, P), jnp.int32))
        (m, i), _ = jax.lax.scan(body, init, (t, jnp.arange(n, dtype=jnp.int32)))
        return m, i

    def fori_tris(pts, tri):  # one triangle per step, every point of the batch at once
        def body(k, carry):
            best, idx = carry
            a, b, c = (tri[:, k, i][:, None] for i in range(3))
            e = d2(pts, a, b, c)
            take = e < best
            return jnp.where(take, e, best), jnp.where(take, k, idx)

        init = (jnp.full((B, P), jnp.inf, jnp.float32), jnp.zeros((B, P), jnp.int32))
        return jax.lax.fori_loop(0, T, body, init, unroll=8)

    def min_only(pts, tri):  # the distance alone: one reduction, no index
        a, b, c = (tri[:, None, :, i] for i in range(3))
        return jnp.min(d2(pts[:, :, None], a, b, c), -1), None

    def comp_d2(px, py, pz, t):
        """Squared distance by the projection formula, written on components."""
        ax, ay, az, bx, by, bz, cx, cy, cz = t
        abx, aby, abz = bx - ax, by - ay, bz - az
        acx, acy, acz = cx - ax, cy - ay, cz - az
        bcx, bcy, bcz = cx - bx, cy - by, cz - bz
        apx, apy, apz = px - ax, py - ay, pz - az
        d00 = abx * abx + aby * aby + abz * abz
        d11 = acx * acx + acy * acy + acz * acz
        d22 = bcx * bcx + bcy * bcy + bcz * bcz
        nx, ny, nz = aby * acz - abz * acy, abz * acx - abx * acz, abx * acy - aby * acx
        den = nx * nx + ny * ny + nz * nz
        lmax = jnp.maximum(jnp.maximum(d00, d11), d22)
        ok = den > float(np.finfo(np.float32).eps) * lmax * lmax
        inv = 1.0 / jnp.where(ok, den, 1.0)
        v = ((apy * acz - apz * acy) * nx + (apz * acx - apx * acz) * ny
             + (apx * acy - apy * acx) * nz) * inv
        w = ((aby * apz - abz * apy) * nx + (abz * apx - abx * apz) * ny
             + (abx * apy - aby * apx) * nz) * inv
        inside = ok & (v >= 0) & (w >= 0) & (v + w <= 1)

        def edge(qx, qy, qz, ex, ey, ez, ee):
            s = (qx * ex + qy * ey + qz * ez) / jnp.where(ee != 0, ee, 1.0)
            s = jnp.clip(jnp.where(ee != 0, s, 0.0), 0.0, 1.0)
            rx, ry, rz = qx - s * ex, qy - s * ey, qz - s * ez
            return rx * rx + ry * ry + rz * rz

        e0 = edge(apx, apy, apz, abx, aby, abz, d00)
        e1 = edge(px - bx, py - by, pz - bz, bcx, bcy, bcz, d22)
        e2 = edge(apx, apy, apz, acx, acy, acz, d11)
        u = 1 - v - w
        rx = px - (u * ax + v * bx + w * cx)
        ry = py - (u * ay + v * by + w * cy)
        rz = pz - (u * az + v * bz + w * cz)
        return jnp.where(inside, rx * rx + ry * ry + rz * rz, jnp.minimum(jnp.minimum(e0, e1), e2))

    def dense_comp(pts, tri):  # the component formula as one XLA expression
        t = tuple(tri[:, None, :, r // 3, r % 3] for r in range(9))
        e = comp_d2(pts[:, :, None, 0], pts[:, :, None, 1], pts[:, :, None, 2], t)
        return jnp.min(e, -1), jnp.argmin(e, -1).astype(jnp.int32)

    ways = {"dense": dense, "dense_comp": dense_comp, "dense_map64": dense_map, "scan128": scan_tris,
            "fori_unroll8": fori_tris, "min_only": min_only}
    dev = jax.devices()[0]
    res = {"device": getattr(dev, "device_kind", str(dev)), "B": B, "P": P, "T": T, "rows": []}
    ref = None
    for name, fn in ways.items():
        f = jax.jit(fn)
        try:
            t0 = time.perf_counter()
            out = jax.block_until_ready(f(pts, tri))
            comp = time.perf_counter() - t0
            secs = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(f(pts, tri))
                secs.append(time.perf_counter() - t0)
        except Exception as e:  # out of memory for the dense forms at large sizes
            print(f"{name:14s} failed: {type(e).__name__}: {str(e)[:120]}")
            res["rows"].append({"way": name, "error": str(e)[:200]})
            continue
        m = np.asarray(out[0])
        if ref is None:
            ref = (m, None if out[1] is None else np.asarray(out[1]))
        same_i = None if out[1] is None or ref[1] is None else float(np.mean(np.asarray(out[1]) == ref[1]))
        err = float(np.max(np.abs(m - ref[0])))
        rate = B * P * T / min(secs)
        row = {"way": name, "first_call_s": round(comp, 2), "call_s": round(min(secs), 5),
               "pairs_per_s": rate, "max_abs_diff": err, "same_index": same_i}
        res["rows"].append(row)
        print(f"{name:14s} {min(secs) * 1e3:9.2f} ms  {rate / 1e9:9.4f} Gpair/s  first {comp:6.2f} s  "
              f"max diff {err:.2e}  same index {same_i}")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(res, fh, indent=1)


if __name__ == "__main__":
    main()
