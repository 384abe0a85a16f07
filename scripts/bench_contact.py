"""Time `physics.reference.reference_query` on a hand-like point cloud around ~16k-triangle meshes (CPU).

Reports the median wall time and process CPU time per frame (on a shared machine the CPU time
is the steadier number). Run with OMP_NUM_THREADS=1 for single-core figures.

Points mimic two hands around an object: 1556 points, ~70% 2-10 cm outside the surface, ~20% in
the 0-2 cm zone, ~10% up to 1 cm inside. Prints one table row per mesh / max_dist.

    python scripts/bench_contact.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def hand_like_points(mesh, n: int, rng) -> np.ndarray:
    """Surface samples pushed along their normals by a hand-like offset mix (m)."""
    import trimesh

    pts, fid = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(1 << 31)))
    normal = mesh.face_normals[fid]
    u = rng.uniform(size=n)
    off = np.where(u < 0.7, rng.uniform(0.02, 0.10, n),
                   np.where(u < 0.9, rng.uniform(0.0, 0.02, n), -rng.uniform(0.0, 0.01, n)))
    return pts + off[:, None] * normal


def meshes():
    import trimesh

    box = trimesh.creation.box(extents=[0.12, 0.08, 0.06])
    for _ in range(5):
        box = box.subdivide()
    yield "box 12k tris", box
    yield "icosphere 20k tris", trimesh.creation.icosphere(subdivisions=5, radius=0.05)
    try:  # the project's own revolved cylinder: near-uniform edges like the built-in objects
        from egophi.sim.geometry.shapes import capped_cylinder

        cv, cf = capped_cylinder(0.035, 0.12, 0.004, 0.0021)
        cyl = trimesh.Trimesh(cv, cf, process=False)
        yield f"fillet cyl {len(cf) // 1000}k tris", cyl
    except ImportError:
        pass
    # Stress case: every triangle a long sliver (aspect ~150:1 on the side, fans on the caps).
    cyl = trimesh.creation.cylinder(radius=0.035, height=0.12, sections=256)
    cyl = cyl.subdivide().subdivide()
    yield f"sliver cyl {len(cyl.faces) // 1000}k tris", cyl


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per row (default 5)")
    parser.add_argument("--points", type=int, default=1556, help="query points (default 1556)")
    args = parser.parse_args()
    from egophi.sim.physics.reference import reference_query

    rng = np.random.default_rng(0)
    print(f"{'mesh':<22} {'max_dist':>8} {'points':>6} {'resolved':>8} {'wall s':>8} {'cpu s':>8}")
    for name, mesh in meshes():
        v = np.asarray(mesh.vertices, np.float64)
        f = np.asarray(mesh.faces, np.int64)
        p = hand_like_points(mesh, args.points, rng)
        for md in (0.02, np.inf):
            reference_query(p, v, f, max_dist=md)  # warm caches (topology)
            wall, cpu = [], []
            for _ in range(args.repeats):
                t, c = time.perf_counter(), time.process_time()
                q = reference_query(p, v, f, max_dist=md)
                wall.append(time.perf_counter() - t)
                cpu.append(time.process_time() - c)
            print(f"{name:<22} {md:>8.3g} {len(p):>6} {int(np.isfinite(q.dist).sum()):>8} "
                  f"{np.median(wall):>8.3f} {np.median(cpu):>8.3f}")
    # Full reference labels: two sphere "hands" (642 vertices each) grasping the 12k box.
    import trimesh

    from egophi.sim.physics.contact import ContactParams, reference_labels

    name, mesh = next(meshes())
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces, np.int64)
    hand = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    hv = np.asarray(hand.vertices)
    frames = 5
    shift = np.linspace(0, 0.01, frames)[:, None, None]
    left = hv[None] + [0.0, 0.0, 0.03 + 0.035] - shift * [0, 0, 1]
    right = hv[None] + [0.06 + 0.045, 0.0, 0.0] - shift * [1, 0, 0]
    hands = {"left": (left, hand.faces, None), "right": (right, hand.faces, None)}
    t, c = time.perf_counter(), time.process_time()
    out = reference_labels(hands, np.repeat(v[None], frames, 0), f, ContactParams())
    wall, cpu = (time.perf_counter() - t) / frames, (time.process_time() - c) / frames
    n_contact = int(out["left_contact"].sum() + out["right_contact"].sum())
    print(f"{'labels ' + name:<22} {0.02:>8.3g} {2 * len(hv):>6} {n_contact:>8} "
          f"{wall:>8.3f} {cpu:>8.3f}   (reference_labels per frame; resolved = contacts)")


if __name__ == "__main__":
    main()
