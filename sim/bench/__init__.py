"""egophi.sim.bench: speed against error of the labelling backends (`egophi-sim bench`, `bench-zoo`,
`bench-balance`).

Modules: `frames` (seeded contact-rich frames), `settings` (the setting grid), `metrics` (scores
against the reference), `core` (runs the grid), `report` (tables, `bench.json`, plot, stage
breakdown), `sources` (realistic frames: datasets, sequence files, the ARCTIC fixture), `peers`
(the labellers a user would write: C MuJoCo, Open3D, libigl), `c_mujoco` (the C MuJoCo peer's
executor) and `brute` (the brute-force JAX kernel),
`zoo` (exact candidates against knn on the mesh zoo), `balance` (equilibrium solver).
The names below are re-exported lazily (PEP 562), so importing the package loads nothing.
"""

from __future__ import annotations

from egophi.sim.core.lazy_exports import lazy_exports

# public name -> module under egophi.sim.bench
_EXPORTS: dict[str, str] = {
    **dict.fromkeys(("DISTANCE_MIX", "MANO_VERTS", "BenchFrames", "EdgeSplit", "edge_split",
                     "make_frames", "midpoint_subdivide", "upsample_object"), "frames"),
    **dict.fromkeys(("BACKENDS", "FULL_AXES", "QUICK_AXES", "SCENE_AXES", "MJX_ONLY_AXES",
                     "BenchSetting", "make_grid"), "settings"),
    **dict.fromkeys(("ErrorStats", "f1_score", "label_errors", "pareto_front", "PeakRSS",
                     "device_peak_mb", "device_call_seconds"), "metrics"),
    **dict.fromkeys(("BenchPoint", "BenchConfig", "run_reference", "raw_frame_labels",
                     "run_point", "run_bench"), "core"),
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
