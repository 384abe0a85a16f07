"""Settings of the bench and the one-axis-at-a-time grid around the default setting."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from egophi.sim.label.backends.registry import bench_names, parse_bench_name

BACKENDS = bench_names()  # JAX backends on GPU and CPU (`mjx-gpu`, `mjx-cpu`), then the others
SCENELESS = tuple(b for b in BACKENDS if not parse_bench_name(b)[0].needs_scene)  # no scene

# ---------------------------------------------------------------------------------------------
# Settings and the grid
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BenchSetting:
    """One point of the grid.

    Attributes:
      backend:         a name of `BACKENDS` ("mjx-gpu", "mjx-cpu", "reference", "cpu"), or a
                       peer of `bench.peers.PEERS` ("mujoco", "open3d", ..., default only).
      coacd_threshold: CoACD concavity threshold of the scene (more pieces when lower).
      max_hull_verts:  vertex cap of each convex piece.
      refine:          exact point-triangle refinement (False: MJX's raw sphere-piece depth and
                       contact normal; `mjx-*` only).
      cull:            scene culled to the vertices / pieces that come within delta.
      max_pairs:       MJX `max_geom_pairs` cap of the scene (None: no cap).
      num_near_verts:  K, nearest object vertices whose one-rings are the exact candidates.
      batch:           frames per jitted call (`mjx-*`).
      dtype:           "float32" | "float64" (`mjx-*`; the C backends are float64).
      varied:          the axis this point varies from the default ("default" for none).
    """

    backend: str
    coacd_threshold: float = 0.05
    max_hull_verts: int = 64
    refine: bool = True
    cull: bool = True
    max_pairs: int | None = None
    num_near_verts: int = 8
    batch: int = 256
    dtype: str = "float32"
    varied: str = "default"

    @property
    def scene_key(self) -> tuple:
        return (self.coacd_threshold, self.max_hull_verts, self.cull, self.max_pairs)

    @property
    def label(self) -> str:
        if self.varied == "default":
            return "default"
        return f"{self.varied}={getattr(self, self.varied)}"


# axis -> values tried (one at a time around the default); quick grid below
FULL_AXES = {"refine": [False], "cull": [False], "num_near_verts": [4, 16],
             "max_pairs": [64], "max_hull_verts": [16, 32], "coacd_threshold": [0.1, 0.03],
             "dtype": ["float64"]}
QUICK_AXES = {"refine": [False]}
SCENE_AXES = ("coacd_threshold", "max_hull_verts", "cull", "max_pairs")
MJX_ONLY_AXES = ("refine", "dtype", "batch", "max_pairs")


def make_grid(backends, batches, quick: bool = False, default: BenchSetting | None = None,
              axes: dict | None = None) -> list[BenchSetting]:
    """The settings to run: the default of each backend, then one axis varied at a time.

    Args:
      backends: subset of `BACKENDS`.
      batches: batch sizes for the `mjx-*` backends (the first is the default batch).
      quick: small grid (`QUICK_AXES`; the host backends only at the default).
      default: the default point (backend field ignored).
      axes: axis -> values (default `QUICK_AXES` / `FULL_AXES`).

    Returns:
      Settings: the `reference` first, then the float64 points.
    """
    default = default or BenchSetting("reference", batch=int(batches[0]))
    axes = axes if axes is not None else (QUICK_AXES if quick else FULL_AXES)
    out = []
    for b in sorted(backends, key=lambda b: b != "reference"):
        base = dataclasses.replace(default, backend=b)
        out.append(base)
        if b in SCENELESS:  # no scene or batch axes
            continue
        mjx = b.startswith("mjx")
        if mjx:
            out += [dataclasses.replace(base, batch=int(n), varied="batch") for n in batches[1:]]
        for axis, values in axes.items():
            if (axis in MJX_ONLY_AXES and not mjx) or (quick and not mjx):
                continue
            out += [dataclasses.replace(base, varied=axis, **{axis: v}) for v in values]
    # float64 points first: MJX caches traced constants process-wide, and once a float32
    # model has been traced, tracing again under x64 mixes int32 and int64 indices
    return sorted(out, key=lambda s: (s.backend != "reference", s.dtype != "float64"))
