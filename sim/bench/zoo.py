"""Exact candidates against the approximate knn mode on the mesh zoo (`egophi-sim bench-zoo`).

Per zoo object (`mesh_zoo`): both built-in hands (778 vertices) against it on seeded frames
(`bench.frames.make_frames`), a scene with one convex hull per part (the exact path does not
use the pieces; the knn mode's broad phase does, which is its weakness on such meshes), then
every backend and candidate mode against the brute-force float64 reference: in-zone vertices
missed and added, depth error p50/p99/max, relative force error p99, hand and object contact
F1, the grid build (seconds, leaves, MB) and the labelling seconds, side by side in one run.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egophi.sim.formats.label_schema import key_of
from egophi.sim.formats.sequence import SIDES

MODES = ("cpu/grid", "mjx/grid", "mjx/knn")


@dataclass(frozen=True)
class ZooRow:
    """One object and mode against the reference (depths in mm, seconds of labelling)."""

    object: str
    mode: str
    triangles: int
    sign_rule: str
    zone: int
    missed: int
    added: int
    depth_p50_mm: float
    depth_p99_mm: float
    depth_max_mm: float
    force_rel_p99: float
    hand_f1: float
    object_f1: float
    seconds: float
    reference_seconds: float
    grid_build_s: float | None
    grid_leaves: int | None
    grid_mb: float | None
    fallback_frames: int | None


def _arrays(labels) -> dict:
    from egophi.sim.formats.label_schema import ARRAY_KEYS

    return {k: np.asarray(getattr(labels, k)) for k in ARRAY_KEYS}


def _grid_stats(obj, r_cap: float) -> tuple[float, int, float]:
    """(build seconds, leaves, MB) of the object's grids (built here, not read from a cache)."""
    import tempfile

    from egophi.sim.geometry import tri_grid_build
    from egophi.sim.geometry.mesh_check import analyze_object

    rule = analyze_object(obj).rule
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        _, stats = tri_grid_build.build_object_grids(obj, r_cap, rule, cache_dir=tmp)
    return (time.perf_counter() - t, sum(s.leaves for s in stats),
            sum(s.bytes for s in stats) / 2**20)


def bench_object(name: str, frames: int, root: Path, modes=MODES, seed: int = 0) -> list[ZooRow]:
    """Rows of one zoo object (see the module docstring)."""
    from egophi.sim.bench.frames import make_frames
    from egophi.sim.bench.metrics import f1_score, label_errors
    from egophi.sim.label.compute import compute_labels
    from egophi.sim.objects.zoo import zoo_object
    from egophi.sim.scene.build import build_scene
    from egophi.sim.scene.decompose import DecompositionSettings

    obj = zoo_object(name)
    seq = make_frames(obj, frames, seed=seed, hand_verts=778).sequence
    scene = build_scene(obj, root / name, sequence=seq, cull=False, progress=False,
                        decomposition=DecompositionSettings(single_hull_below=10.0),
                        quality_samples=200)
    p = scene.params
    build_s, leaves, mb = _grid_stats(obj, float(p.delta))
    t = time.perf_counter()
    ref = compute_labels(seq, scene, backend="reference", progress=False)
    t_ref = time.perf_counter() - t
    R = _arrays(ref)
    rows = []
    for mode in modes:
        backend, candidates = mode.split("/")
        t = time.perf_counter()
        lab = compute_labels(seq, scene, backend=backend, candidates=candidates, progress=False)
        seconds = time.perf_counter() - t
        T = _arrays(lab)
        e = label_errors(T, R, p.delta, p.tau, p.spring_constant)
        missed = sum(int(np.sum(np.isfinite(R[key_of(s, "dist")]) & ~np.isfinite(T[key_of(s, "dist")])))
                     for s in SIDES)
        added = sum(int(np.sum(~np.isfinite(R[key_of(s, "dist")]) & np.isfinite(T[key_of(s, "dist")])))
                    for s in SIDES)
        grid = candidates == "grid"
        rows.append(ZooRow(
            object=name, mode=mode, triangles=len(obj.faces),
            sign_rule=str(ref.meta.get("sign_rule", "")), zone=e.num_zone, missed=missed,
            added=added, depth_p50_mm=e.depth_p50_mm, depth_p99_mm=e.depth_p99_mm,
            depth_max_mm=e.depth_max_mm, force_rel_p99=e.force_rel_p99, hand_f1=e.hand_f1,
            object_f1=f1_score(*(x[key_of("object", "contact")] for x in (T, R))), seconds=seconds,
            reference_seconds=t_ref, grid_build_s=build_s if grid else None,
            grid_leaves=leaves if grid else None, grid_mb=mb if grid else None,
            fallback_frames=(int(lab.meta["fallback_frames"])
                             if "fallback_frames" in lab.meta else None)))
    return rows


def format_table(rows: list[ZooRow]) -> str:
    """Markdown table of the rows."""
    head = ("| object | T | sign | mode | zone | missed | added | depth p99 mm | depth max mm | "
            "force rel p99 | hand F1 | object F1 | label s | reference s | grid build s |")
    lines = [head, "|" + "---|" * 15]
    for r in rows:
        build = "-" if r.grid_build_s is None else (f"{r.grid_build_s:.1f} "
                                                      f"({r.grid_leaves} leaves, {r.grid_mb:.0f} MB)")
        lines.append(f"| {r.object} | {r.triangles} | {r.sign_rule} | {r.mode} | {r.zone} | "
                     f"{r.missed} | {r.added} | {r.depth_p99_mm:.4f} | {r.depth_max_mm:.4f} | "
                     f"{r.force_rel_p99:.1e} | {r.hand_f1:.4f} | {r.object_f1:.4f} | "
                     f"{r.seconds:.1f} | {r.reference_seconds:.1f} | {build} |")
    return "\n".join(lines)


def to_json(rows: list[ZooRow]) -> list[dict]:
    return [dataclasses.asdict(r) for r in rows]
