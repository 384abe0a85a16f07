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

from egophi.sim.errors import InputError
from egophi.sim.fileio import load_npz, save_npz

# Bump when the cleaning below changes, so that stale cache entries are not reused.
CLEANING_REVISION = 4
# Vertices whose removal moves the hull surface by less than this are dropped (m): they are
# collinear/coplanar with their neighbours up to noise. 50 µm is far below the contact zone.
CLEAN_TOLERANCE = 5e-5
# MJX subsamples coplanar hull facets with more corners than this (mjx/_src/mesh.py).
MAX_FACET_VERTS = 20
# Pieces thinner than this are thickened symmetrically (m), so that a flat piece of a thin part
# (a 2 mm scissor blade) still has volume and a hull.
MIN_THICKNESS = 5e-4
# The automatic broad-phase pad of a scene is a multiple of this, at least one step (m).
PAD_STEP = 5e-4


@dataclasses.dataclass(frozen=True)
class ConvexPiece:
    """One cleaned convex piece of a part, in the part's template frame.

    Attributes:
      verts: (N, 3) float64 hull vertices, metres; every vertex is extreme, N <= max_hull_verts.
      faces: (M, 3) int32 outward-oriented hull triangles into `verts`.
      equations: (M, 4) float64 facet planes `n·x + b <= 0` inside, unit outward normals `n`.
    """

    verts: np.ndarray
    faces: np.ndarray
    equations: np.ndarray

    @property
    def volume(self) -> float:
        """Enclosed volume, m³."""
        return float(_signed_volume(self.verts, self.faces))

    @property
    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """(centre (3,), radius) of a sphere holding every vertex (centre of the bounding box)."""
        centre = 0.5 * (self.verts.min(0) + self.verts.max(0))
        return centre, float(np.linalg.norm(self.verts - centre, axis=1).max())


@dataclasses.dataclass(frozen=True)
class DecompositionQuality:
    """How well the pieces of one part approximate its true surface.

    Attributes:
      num_pieces: number of convex pieces.
      hausdorff_true_to_hulls_mm: max distance of sampled true-surface points to the hull union
        (material the hulls miss), mm.
      hausdorff_hulls_to_true_mm: max distance of sampled hull-union surface points to the true
        surface ("phantom" material the hulls add), mm.
      mean_hulls_to_true_mm: mean of the latter, mm.
      volume_ratio: hull-union volume / true volume (Monte Carlo; > 1 means added material).
    """

    num_pieces: int
    hausdorff_true_to_hulls_mm: float
    hausdorff_hulls_to_true_mm: float
    mean_hulls_to_true_mm: float
    volume_ratio: float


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
    volume = _signed_volume(verts, faces)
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


def _signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    tri = verts[faces]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


# --------------------------------------------------------------------------- hull cleaning


def _hull(points: np.ndarray):
    from scipy.spatial import ConvexHull

    return ConvexHull(points)


def _thicken(points: np.ndarray, min_thickness: float) -> np.ndarray:
    """Offset a (nearly) flat point set along its thin direction to `min_thickness`."""
    centred = points - points.mean(0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    normal = vt[-1]
    heights = centred @ normal
    extent = float(heights.max() - heights.min())
    if extent >= min_thickness:
        return points
    pad = 0.5 * (min_thickness - extent)
    return np.concatenate([points + pad * normal, points - pad * normal])


def _cap_height(points: np.ndarray, i: int) -> float:
    """How far vertex i sticks out of the hull of the other points (m, >= 0)."""
    from scipy.spatial import QhullError

    rest = np.delete(points, i, axis=0)
    try:
        eq = _hull(rest).equations
    except QhullError:
        return np.inf  # the others are flat: vertex i carries all the volume
    return max(0.0, float((eq[:, :3] @ points[i] + eq[:, 3]).max()))


def _greedy_subset(points: np.ndarray, max_verts: int, tolerance: float) -> np.ndarray:
    """Up to `max_verts` of the (extreme) `points` whose hull approximates theirs from inside.

    Starts from a large tetrahedron and repeatedly adds the point farthest outside the current
    hull (the quickhull order), so the missed material shrinks as fast as the greedy order
    allows; stops early once every point is within `tolerance`.
    """
    from scipy.spatial import QhullError

    centred = points - points.mean(0)
    first = [int(np.argmax(centred @ np.linalg.svd(centred, full_matrices=False)[2][0]))]
    first.append(int(np.argmax(np.linalg.norm(points - points[first[0]], axis=1))))
    line = points[first[1]] - points[first[0]]
    off = np.cross(points - points[first[0]], line)
    first.append(int(np.argmax(np.linalg.norm(off, axis=1))))
    normal = np.cross(line, points[first[2]] - points[first[0]])
    first.append(int(np.argmax(np.abs((points - points[first[0]]) @ normal))))
    chosen = list(dict.fromkeys(first))
    while len(chosen) < max_verts:
        try:
            eq = _hull(points[chosen]).equations
        except QhullError:  # not yet full-dimensional: add the point farthest from the set
            far = np.linalg.norm(points[:, None] - points[chosen][None], axis=-1).min(1)
            chosen.append(int(np.argmax(far)))
            continue
        outside = (points @ eq[:, :3].T + eq[:, 3]).max(1)
        best = int(np.argmax(outside))
        if outside[best] < tolerance:
            break
        chosen.append(best)
    return points[chosen]


def _largest_facet(verts: np.ndarray) -> np.ndarray | None:
    """Vertex indices of the hull's coplanar facet with the most corners (trimesh's facets,
    as MJX groups them), or None when every facet is a triangle."""
    import trimesh

    hull = _hull(verts)
    mesh = trimesh.Trimesh(verts, hull.simplices, process=False)
    facets = [np.unique(mesh.faces[f]) for f in mesh.facets]
    return max(facets, key=len) if facets else None


def clean_hull(points: np.ndarray, max_verts: int = 64, tolerance: float = CLEAN_TOLERANCE,
               min_thickness: float = MIN_THICKNESS) -> ConvexPiece:
    """Convex hull of `points` with only extreme, non-redundant vertices.

    Hulls with more than `max_verts` extreme points are first reduced greedily from inside
    (`_greedy_subset`). Then the vertex whose removal moves the hull surface least is dropped
    while that is below `tolerance` (it is collinear/coplanar with its neighbours), and flat
    facets keep at most `MAX_FACET_VERTS` corners (MJX's polygon limit).

    Args:
      points: (N, 3) points, metres.
      max_verts: most hull vertices kept.
      tolerance: removal threshold, m.
      min_thickness: flatter point sets are first thickened to this, m.

    Returns:
      The cleaned piece.

    Raises:
      ValueError: fewer than 4 affinely independent points.
    """
    from scipy.spatial import QhullError

    points = np.asarray(points, dtype=np.float64)
    if len(points) < 4:
        raise ValueError(f"need at least 4 points for a hull, got {len(points)}")
    points = _thicken(points, min_thickness)
    try:
        verts = points[_hull(points).vertices]
    except QhullError as e:
        raise ValueError(f"degenerate point set: {e}") from None
    if len(verts) > max_verts:
        verts = _greedy_subset(verts, max_verts, tolerance)
    while len(verts) > 4:
        heights = np.array([_cap_height(verts, i) for i in range(len(verts))])
        i = int(np.argmin(heights))
        if heights[i] >= tolerance and len(verts) <= max_verts:
            break
        candidate = np.delete(verts, i, axis=0)
        verts = candidate[_hull(candidate).vertices]
    # MJX turns each coplanar facet into one polygon and subsamples polygons with more than
    # MAX_FACET_VERTS corners (mjx/_src/mesh.py:_merge_coplanar), which makes it inexact:
    # drop the least important corners of such facets (e.g. a cylinder's flat caps).
    while (facet := _largest_facet(verts)) is not None and len(facet) > MAX_FACET_VERTS:
        heights = np.array([_cap_height(verts, i) for i in facet])
        candidate = np.delete(verts, facet[int(np.argmin(heights))], axis=0)
        verts = candidate[_hull(candidate).vertices]
    hull = _hull(verts)
    verts = hull.points[hull.vertices]
    remap = np.full(len(hull.points), -1, dtype=np.int64)
    remap[hull.vertices] = np.arange(len(hull.vertices))
    faces = remap[hull.simplices]
    eq = hull.equations
    # qhull's simplices are not oriented: flip those whose normal disagrees with the facet's.
    tri = verts[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", normal, eq[:, :3]) < 0
    faces[flip] = faces[flip][:, ::-1]
    return ConvexPiece(verts=verts, faces=faces.astype(np.int32), equations=eq.copy())


def _clip(points: np.ndarray, normal: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Split the convex hull of `points` by the plane `normal . x = offset`.

    Returns the point sets whose hulls are the two halves: the points on each side plus the
    points where hull edges cross the plane (so the halves meet without a gap).
    """
    hull = _hull(points)
    height = points @ normal - offset
    edges = np.concatenate([hull.simplices[:, [0, 1]], hull.simplices[:, [1, 2]],
                            hull.simplices[:, [2, 0]]])
    a, b = edges[:, 0], edges[:, 1]
    cross = (height[a] < 0) != (height[b] < 0)
    a, b = a[cross], b[cross]
    w = height[a] / (height[a] - height[b])
    cut = points[a] + w[:, None] * (points[b] - points[a])
    return (np.concatenate([points[height < 0], cut]), np.concatenate([points[height >= 0], cut]))


def _miss(points: np.ndarray, piece: ConvexPiece) -> float:
    """Largest distance of a point outside `piece` (m, >= 0; a lower bound per point)."""
    return max(0.0, float((points @ piece.equations[:, :3].T + piece.equations[:, 3]).max(1).max()))


def fit_pieces(points: np.ndarray, max_verts: int = 64, max_miss: float = 1e-3,
               max_depth: int = 3) -> list[ConvexPiece]:
    """Cleaned hull(s) of `points` leaving no point more than `max_miss` outside.

    A vertex cap (`clean_hull`) approximates a round hull from inside; where that misses more
    than `max_miss` (a 64-vertex hull of a rounded box misses ~3 mm), the hull is cut in two
    through its centre across its longest axis and each half is fitted again, as long as the
    cut reduces the miss by a fifth (cutting a cylinder along its axis would not).

    Args:
      points: (N, 3) points of one convex piece, metres.
      max_verts: most vertices per hull.
      max_miss: tolerated distance of a point outside the fitted hull(s), m.
      max_depth: most recursive cuts.

    Returns:
      One or more pieces.
    """
    piece = clean_hull(points, max_verts)
    extreme = points[_hull(points).vertices] if len(points) > 4 else points
    miss = _miss(extreme, piece)
    if max_depth <= 0 or miss <= max_miss:
        return [piece]
    centred = extreme - extreme.mean(0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0]
    halves = []
    for half in _clip(extreme, axis, float(extreme.mean(0) @ axis)):
        try:
            halves.append((half, clean_hull(half, max_verts)))
        except ValueError:
            continue  # a sliver: the other half covers it
    if not halves or max(_miss(h, p) for h, p in halves) > 0.8 * miss:
        return [piece]
    out = []
    for half, half_piece in halves:
        if _miss(half, half_piece) <= max_miss:
            out.append(half_piece)
        else:
            out += fit_pieces(half, max_verts, max_miss, max_depth - 1)
    return out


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


# --------------------------------------------------------------------------- quality


def _sample_surface(verts: np.ndarray, faces: np.ndarray, n: int,
                    rng: np.random.Generator) -> np.ndarray:
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(faces), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    swap = u + v > 1
    u[swap], v[swap] = 1 - u[swap], 1 - v[swap]
    t = tri[pick]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def _inside_any(points: np.ndarray, pieces: list[ConvexPiece], skip: np.ndarray | None = None,
                tol: float = 0.0) -> np.ndarray:
    """(N,) True where a point is inside some hull (other than `skip[i]`) by more than `tol`.

    A negative `tol` also counts points up to `-tol` outside a hull.
    """
    inside = np.zeros(len(points), dtype=bool)
    for j, p in enumerate(pieces):
        depth = (points @ p.equations[:, :3].T + p.equations[:, 3]).max(1)
        hit = depth < -tol
        if skip is not None:
            hit &= skip != j
        inside |= hit
    return inside


def _signed_distance(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact signed distance to a mesh (`egophi.sim.contact.reference_query`), m."""
    from egophi.sim.contact import reference_query

    if not len(points):
        return np.zeros(0)
    return np.asarray(reference_query(points, verts, faces).dist, np.float64)


def decomposition_quality(verts: np.ndarray, faces: np.ndarray, pieces: list[ConvexPiece],
                          num_samples: int = 4000, seed: int = 0) -> DecompositionQuality:
    """Measure how well `pieces` approximate the closed part surface (verts, faces).

    Args:
      verts: (V, 3) true part vertices, metres.
      faces: (T, 3) true part triangles.
      pieces: its convex pieces.
      num_samples: surface samples per direction (and x20 volume samples).
      seed: sampling seed.

    Returns:
      Piece count, both one-sided Hausdorff distances (mm), mean phantom distance (mm) and the
      hull-union / true volume ratio.
    """
    rng = np.random.default_rng(seed)
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    # true -> hulls: 0 inside a hull, else distance to the nearest hull surface.
    true_points = _sample_surface(verts, faces, num_samples, rng)
    hull_v = np.concatenate([p.verts for p in pieces])
    offsets = np.cumsum([0] + [len(p.verts) for p in pieces[:-1]])
    hull_f = np.concatenate([p.faces.astype(np.int64) + o for p, o in zip(pieces, offsets)])
    # (the union of overlapping hulls is not a manifold: use |distance| and the hull test)
    d_true = np.abs(_signed_distance(true_points, hull_v, hull_f))
    d_true[_inside_any(true_points, pieces)] = 0.0
    # hulls -> true: points of the union's boundary (hull surface not inside another hull).
    owner = np.repeat(np.arange(len(pieces)), [len(p.faces) for p in pieces])
    tri = hull_v[hull_f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(hull_f), size=num_samples, p=area / area.sum())
    u, v = rng.random(num_samples), rng.random(num_samples)
    swap = u + v > 1
    u[swap], v[swap] = 1 - u[swap], 1 - v[swap]
    t = tri[pick]
    hull_points = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    # Cut faces shared by neighbouring pieces lie on both hulls; cleaning may have moved them by
    # up to CLEAN_TOLERANCE, so "inside another hull" allows that much slack.
    boundary = ~_inside_any(hull_points, pieces, skip=owner[pick], tol=-2 * CLEAN_TOLERANCE)
    # Phantom material is what lies outside the true surface; boundary points inside it are cut
    # faces between pieces (or missed material, which true->hulls measures).
    d_hull = _signed_distance(hull_points[boundary], verts, faces)
    d_hull = d_hull[d_hull > 0]
    # volume: Monte Carlo in the hulls' box, against the exact enclosed volume.
    lo, hi = hull_v.min(0), hull_v.max(0)
    n_vol = 20 * num_samples
    box_points = lo + (hi - lo) * rng.random((n_vol, 3))
    union = float(np.prod(hi - lo)) * _inside_any(box_points, pieces).mean()
    true_volume = abs(_signed_volume(verts, faces))
    return DecompositionQuality(
        num_pieces=len(pieces),
        hausdorff_true_to_hulls_mm=1e3 * float(d_true.max()),
        hausdorff_hulls_to_true_mm=1e3 * float(d_hull.max()) if d_hull.size else 0.0,
        mean_hulls_to_true_mm=1e3 * float(d_hull.mean()) if d_hull.size else 0.0,
        volume_ratio=union / true_volume,
    )


def cached_quality(verts: np.ndarray, faces: np.ndarray, decomposition: Decomposition,
                   num_samples: int = 4000, seed: int = 0,
                   cache_dir: str | os.PathLike | None = None,
                   use_cache: bool = True) -> DecompositionQuality:
    """`decomposition_quality`, stored beside the decomposition's cache entry.

    The quality depends only on the part mesh and settings (both in the decomposition's key)
    and on the sampling, so a rebuild reads it back instead of re-measuring.
    """
    from egophi.sim.fileio import save_json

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


# --------------------------------------------------------------------------- piece geometry


def triangles_near_hull(verts: np.ndarray, faces: np.ndarray, equations: np.ndarray,
                        distance: float, slack: float = 1e-6) -> np.ndarray:
    """Indices of the faces whose distance to a convex hull may be <= `distance`.

    Uses the bound `dist(tri, hull) >= max_k min_{v in tri} (n_k . v + b_k)`: a face is dropped
    only when one facet plane separates all its vertices from the hull by more than `distance`.

    Args:
      verts: (V, 3) vertices; faces: (T, 3) triangles; equations: (K, 4) hull facet planes.
      distance: m.
      slack: added to `distance` (m), for float32 copies of the hull.

    Returns:
      (T_near,) int64 face indices.
    """
    tri = verts[faces]  # (T, 3, 3)
    heights = np.einsum("tvi,ki->tvk", tri, equations[:, :3]) + equations[:, 3]
    bound = heights.min(1).max(1)
    return np.flatnonzero(bound <= distance + slack)


def mass_properties(verts: np.ndarray, faces: np.ndarray, mass: float):
    """(com (3,), inertia about com (3,3)) of a closed mesh of uniform density and `mass`."""
    import trimesh

    mesh = trimesh.Trimesh(verts, faces, process=False)
    volume = float(mesh.volume)
    if not abs(volume) > 1e-15:
        mesh = mesh.convex_hull
        volume = float(mesh.volume)
    mesh.density = mass / abs(volume)
    inertia = np.asarray(mesh.moment_inertia, np.float64) * np.sign(volume)
    return np.asarray(mesh.center_mass, np.float64), inertia


def part_inertials(parts: list[tuple[np.ndarray, np.ndarray]], mass: float) -> list[dict]:
    """Mass (total split by true part volume), COM and full inertia of each closed part.

    Args:
      parts: (verts (V, 3), faces (T, 3)) of each part, template frame, metres.
      mass: total mass, kg.

    Returns:
      Per part a dict: `mass` kg, `com` [3] m, `fullinertia` [Ixx, Iyy, Izz, Ixy, Ixz, Iyz]
      kg m² about the COM (MuJoCo's order).
    """
    volumes = np.array([abs(_signed_volume(v, f)) for v, f in parts])
    out = []
    for (verts, faces), vol in zip(parts, volumes):
        m_part = mass * vol / volumes.sum()
        com, inertia = mass_properties(verts, faces, m_part)
        out.append(dict(mass=m_part, com=com.tolist(),
                        fullinertia=[inertia[0, 0], inertia[1, 1], inertia[2, 2],
                                     inertia[0, 1], inertia[0, 2], inertia[1, 2]]))
    return out


def auto_broad_pad(misses_mm, step: float = PAD_STEP) -> float:
    """Automatic broad-phase padding from the parts' measured true->hull misses.

    CoACD hulls can miss true material (`DecompositionQuality.hausdorff_true_to_hulls_mm`), so
    a vertex within delta of the true surface may lie farther than delta from every hull. The
    pad is the largest miss rounded up to `step`, at least `step` (the miss is sampled, so it
    can underestimate the true maximum by a little).

    Args:
      misses_mm: per-part true->hull Hausdorff distances, mm.
      step: rounding step and minimum, m.

    Returns:
      Pad in metres.
    """
    worst = max([0.0, *(float(m) * 1e-3 for m in misses_mm)])
    # a 1e-9 tolerance keeps an exact multiple (1.0 mm) from rounding up to the next step
    return float(step * max(1, int(np.ceil(worst / step - 1e-9))))
