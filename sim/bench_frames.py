"""Old place of `egophi.sim.bench.frames` (moved under issue #14); re-exports its public names."""

from egophi.sim.bench.frames import (  # noqa: F401
    DISTANCE_MIX,
    MANO_VERTS,
    BenchFrames,
    EdgeSplit,
    edge_split,
    make_frames,
    midpoint_subdivide,
    upsample_object,
)
