"""Convex decomposition of object parts for MuJoCo/MJX collision (CoACD + hull cleaning + cache).

MuJoCo collides a mesh geom as its convex hull, so every non-convex object part is split into
convex pieces with CoACD (Wei et al., "Approximate convex decomposition for 3D meshes with
collision-aware concavity and tree search", SIGGRAPH 2022). Each piece is then *cleaned*: only
extreme points are kept and vertices that are (nearly) collinear or coplanar with their
neighbours are removed, because MJX's face-normal SAT (`mjx/_src/collision_convex.py`, polygons
from `mjx/_src/mesh.py:_merge_coplanar`) is wrong for hulls with such extra points; a piece has
at most `max_hull_verts` vertices (MJX performance and DESIGN.md), chosen greedily from inside
(CoACD's own decimation loses several mm), and each flat facet at most 20 corners (MJX
subsamples larger polygons). Where the vertex cap still misses more than `max_miss` of the
piece, the piece is cut in two and refitted (`fit_pieces`). Thin parts are kept: flat pieces
are thickened to `MIN_THICKNESS`.

Decompositions are cached on disk, keyed by a hash of the mesh arrays, the settings, the CoACD
version and the cleaning revision, so rebuilding a scene does not rerun CoACD. The cache lives in
`$EGOPHI_CACHE/coacd` (default `~/.cache/egophi/coacd`).

Quality is measured per part (`decomposition_quality`): piece count, one-sided Hausdorff
distances true→hulls and hulls→true (sampled surface points, mm) and hull-union volume over the
true volume.

This module runs CoACD and keeps the cache; the hull cleaning is `egophi.sim.scene.convex_hull`, the
quality `egophi.sim.scene.hull_quality` and the pieces' scene geometry (faces near a hull,
inertia, broad-phase pad) `egophi.sim.scene.piece_geometry`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import json
import os
import time
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.core.fileio import load_npz, save_npz

# The pieces, their quality and their scene geometry live in modules of their own; the names are
# re-exported here, where `egophi.sim.scene.build` reads them (`decompose.<name>`).
from egophi.sim.scene.convex_hull import (
    CLEAN_TOLERANCE,
    MIN_THICKNESS,
    ConvexPiece,
    clean_hull,
    fit_pieces,
    signed_volume,
)
from egophi.sim.scene.hull_quality import DecompositionQuality, decomposition_quality

# Bump when the cleaning (`egophi.sim.scene.convex_hull`) changes, so that stale cache entries are not
# reused.
CLEANING_REVISION = 4


@dataclasses.dataclass(frozen=True)
class Decomposition:
    """Result of decomposing one part.

    Attributes:
      pieces: the cleaned convex pieces.
      cache_hit: True if read from the on-disk cache.
      seconds: wall time of the call, s.
      key: cache key (hex sha256).
    """

    pieces: list[ConvexPiece]
    cache_hit: bool
    seconds: float
    key: str


@dataclasses.dataclass(frozen=True)
class DecompositionSettings:
    """CoACD settings (see `coacd.run_coacd`) plus ours.

    Attributes:
      threshold: CoACD concavity threshold (0.01–1; lower = more, tighter pieces).
      max_hull_verts: most vertices per cleaned hull (MJX: keep <= 64).
      preprocess_mode: CoACD manifold pre-processing: "auto", "on" or "off".
      preprocess_resolution: voxel resolution of that pre-processing.
      resolution: CoACD surface sampling resolution.
      mcts_nodes: CoACD tree-search nodes.
      mcts_iterations: CoACD tree-search iterations.
      mcts_max_depth: CoACD tree-search depth.
      seed: CoACD random seed.
      single_hull_below: parts whose bounding-box diagonal is below this (m) become one hull.
      max_miss: a piece whose vertex cap leaves CoACD's hull points farther than this outside
        (m) is split in two across its longest axis (`fit_pieces`), ...
      max_split_depth: ... at most this many times (<= 2**depth pieces per CoACD piece).
    """

    threshold: float = 0.05
    max_hull_verts: int = 64
    preprocess_mode: str = "auto"
    preprocess_resolution: int = 50
    resolution: int = 2000
    mcts_nodes: int = 20
    mcts_iterations: int = 150
    mcts_max_depth: int = 3
    seed: int = 0
    single_hull_below: float = 0.01
    max_miss: float = 1e-3
    max_split_depth: int = 3

    def __post_init__(self):
        if not 0.0 < self.threshold <= 1.0:
            raise InputError(f"--coacd-threshold must be in (0, 1], got {self.threshold}")
        if self.max_hull_verts < 4:
            raise InputError(f"--max-hull-verts must be >= 4, got {self.max_hull_verts}")
        if self.preprocess_mode not in ("auto", "on", "off"):
            raise InputError(f"preprocess_mode must be auto/on/off, got {self.preprocess_mode!r}")


def coacd_version() -> str:
    """Installed CoACD version (part of the cache key)."""
    try:
        return importlib.metadata.version("coacd")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - coacd is a dependency
        return "unknown"


def default_cache_dir() -> Path:
    """`$EGOPHI_CACHE/coacd`, default `~/.cache/egophi/coacd`."""
    root = os.environ.get("EGOPHI_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "egophi") / "coacd"


# --------------------------------------------------------------------------- mesh checks


def validate_part_mesh(verts: np.ndarray, faces: np.ndarray, require_closed: bool = True,
                       what: str = "part") -> tuple[np.ndarray, np.ndarray]:
    """Check a part mesh before decomposition; return (verts float64, faces int64).

    Args:
      verts: (V, 3) vertices, metres.
      faces: (T, 3) triangles into `verts`.
      require_closed: also require a closed, consistently oriented surface (every edge used
        exactly twice, once per direction, after merging duplicate vertex positions).
      what: name used in error messages.

    Raises:
      InputError: NaN/inf vertices, empty or out-of-range faces, zero area or volume, or an
        open surface.
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces)
    if verts.ndim != 2 or verts.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"{what}: expected verts (V,3) and faces (T,3), got {verts.shape} "
                         f"and {faces.shape}")
    if len(faces) < 4:
        raise InputError(f"{what}: has {len(faces)} faces; a closed surface needs at least 4")
    if not np.all(np.isfinite(verts)):
        raise InputError(f"{what}: {int((~np.isfinite(verts)).any(1).sum())} vertices are "
                         "NaN or infinite")
    faces = faces.astype(np.int64)
    if faces.min() < 0 or faces.max() >= len(verts):
        raise InputError(f"{what}: face indices outside [0, {len(verts)})")
    cross = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    area = 0.5 * np.linalg.norm(cross, axis=1).sum()
    if not area > 1e-12:
        raise InputError(f"{what}: degenerate mesh (surface area {area:.3g} m²)")
    volume = signed_volume(verts, faces)
    if not abs(volume) > 1e-12:
        raise InputError(f"{what}: degenerate mesh (enclosed volume {volume:.3g} m³)")
    if require_closed:
        _, inverse = np.unique(verts, axis=0, return_inverse=True)
        welded = inverse.reshape(-1)[faces]
        directed = np.concatenate([welded[:, [0, 1]], welded[:, [1, 2]], welded[:, [2, 0]]])
        directed = directed[directed[:, 0] != directed[:, 1]]
        undirected = np.sort(directed, axis=1)
        _, counts = np.unique(undirected, axis=0, return_counts=True)
        _, dcounts = np.unique(directed, axis=0, return_counts=True)
        if (counts != 2).any() or (dcounts != 1).any():
            raise InputError(f"{what}: mesh is not watertight ({int((counts != 2).sum())} edges "
                             "not shared by exactly two faces, "
                             f"{int((dcounts != 1).sum())} inconsistently oriented)")
    return verts, faces


# --------------------------------------------------------------------------- decomposition


def _cache_key(verts: np.ndarray, faces: np.ndarray, settings: DecompositionSettings) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(verts, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    h.update(json.dumps(dataclasses.asdict(settings), sort_keys=True).encode())
    h.update(f"coacd={coacd_version()};clean={CLEANING_REVISION};tol={CLEAN_TOLERANCE};"
             f"thick={MIN_THICKNESS}".encode())
    return h.hexdigest()


def _read_cache(path: Path) -> list[ConvexPiece] | None:
    if not path.is_file():
        return None
    try:
        arrays = load_npz(path)
        n = int(arrays["num_pieces"])
        return [ConvexPiece(arrays[f"verts_{i}"], arrays[f"faces_{i}"].astype(np.int32),
                            arrays[f"equations_{i}"]) for i in range(n)]
    except (InputError, KeyError, ValueError):
        return None  # a corrupt entry is recomputed and overwritten


def _write_cache(path: Path, pieces: list[ConvexPiece]) -> None:
    arrays = {"num_pieces": np.array(len(pieces))}
    for i, p in enumerate(pieces):
        arrays[f"verts_{i}"], arrays[f"faces_{i}"], arrays[f"equations_{i}"] = (
            p.verts, p.faces, p.equations)
    save_npz(path, **arrays)


def _run_coacd(verts: np.ndarray, faces: np.ndarray,
               settings: DecompositionSettings) -> list[np.ndarray]:
    import coacd

    coacd.set_log_level("error")
    result = coacd.run_coacd(
        coacd.Mesh(verts, faces.astype(np.int32)),
        threshold=settings.threshold,
        preprocess_mode=settings.preprocess_mode,
        preprocess_resolution=settings.preprocess_resolution,
        resolution=settings.resolution,
        mcts_nodes=settings.mcts_nodes,
        mcts_iterations=settings.mcts_iterations,
        mcts_max_depth=settings.mcts_max_depth,
        # No CoACD decimation (it loses several mm on a cylinder): clean_hull reduces the
        # full hulls to max_hull_verts, greedily from inside.
        decimate=False,
        seed=settings.seed,
    )
    return [np.asarray(v, dtype=np.float64) for v, _ in result]


def decompose(verts: np.ndarray, faces: np.ndarray,
              settings: DecompositionSettings = DecompositionSettings(),
              cache_dir: str | os.PathLike | None = None, use_cache: bool = True,
              require_closed: bool = True, what: str = "part") -> Decomposition:
    """Decompose one part into cleaned convex pieces, using the on-disk cache.

    Args:
      verts: (V, 3) part vertices, metres.
      faces: (T, 3) part triangles.
      settings: CoACD and cleaning settings.
      cache_dir: cache directory; default `default_cache_dir()`.
      use_cache: read and write the cache.
      require_closed: reject open surfaces (see `validate_part_mesh`).
      what: name used in error messages.

    Returns:
      The pieces, whether the cache was hit, the time taken and the cache key.

    Raises:
      InputError: bad mesh (see `validate_part_mesh`).
    """
    start = time.perf_counter()
    verts, faces = validate_part_mesh(verts, faces, require_closed=require_closed, what=what)
    key = _cache_key(verts, faces, settings)
    path = Path(cache_dir if cache_dir is not None else default_cache_dir()) / f"{key}.npz"
    if use_cache:
        pieces = _read_cache(path)
        if pieces is not None:
            return Decomposition(pieces, True, time.perf_counter() - start, key)
    used = np.unique(faces)
    diagonal = float(np.linalg.norm(np.ptp(verts[used], axis=0)))
    clouds = [] if diagonal < settings.single_hull_below else _run_coacd(verts, faces, settings)
    pieces = []
    for cloud in clouds:
        try:
            pieces += fit_pieces(cloud, settings.max_hull_verts, settings.max_miss,
                                 settings.max_split_depth)
        except ValueError:
            continue  # a degenerate sliver: the remaining pieces (or the fallback) cover it
    if not pieces:
        # Tiny part, or CoACD returned nothing usable: one hull of the whole part.
        pieces = [clean_hull(verts[used], settings.max_hull_verts)]
    if use_cache:
        _write_cache(path, pieces)
    return Decomposition(pieces, False, time.perf_counter() - start, key)


def decompose_part(verts: np.ndarray, faces: np.ndarray, threshold: float = 0.05,
                   max_hull_verts: int = 64, preprocess_resolution: int = 50, seed: int = 0,
                   cache_dir: str | os.PathLike | None = None, **coacd_options) -> list[ConvexPiece]:
    """Decompose one closed part mesh into cleaned convex pieces (cached).

    Args:
      verts: (V, 3) vertices, metres.
      faces: (T, 3) triangles.
      threshold: CoACD concavity threshold.
      max_hull_verts: most vertices per hull.
      preprocess_resolution: CoACD pre-processing voxel resolution.
      seed: CoACD seed.
      cache_dir: cache directory (default `default_cache_dir()`).
      **coacd_options: other `DecompositionSettings` fields (resolution, mcts_iterations, ...).

    Returns:
      The pieces, each with at most `max_hull_verts` extreme vertices.

    Raises:
      InputError: bad mesh or settings.
      TypeError: unknown option.
    """
    settings = DecompositionSettings(threshold=threshold, max_hull_verts=max_hull_verts,
                                     preprocess_resolution=preprocess_resolution, seed=seed,
                                     **coacd_options)
    return decompose(verts, faces, settings, cache_dir=cache_dir).pieces


def cached_quality(verts: np.ndarray, faces: np.ndarray, decomposition: Decomposition,
                   num_samples: int = 4000, seed: int = 0,
                   cache_dir: str | os.PathLike | None = None,
                   use_cache: bool = True) -> DecompositionQuality:
    """`decomposition_quality`, stored beside the decomposition's cache entry.

    The quality depends only on the part mesh and settings (both in the decomposition's key)
    and on the sampling, so a rebuild reads it back instead of re-measuring.
    """
    from egophi.sim.core.fileio import save_json

    path = (Path(cache_dir if cache_dir is not None else default_cache_dir())
            / f"{decomposition.key}.quality-{num_samples}-{seed}.json")
    if use_cache and path.is_file():
        try:
            return DecompositionQuality(**json.loads(path.read_text()))
        except (OSError, ValueError, TypeError):
            pass  # corrupt entry: measure again
    quality = decomposition_quality(verts, faces, decomposition.pieces, num_samples, seed)
    if use_cache:
        save_json(path, {k: float(v) if k != "num_pieces" else int(v)
                         for k, v in dataclasses.asdict(quality).items()})
    return quality
