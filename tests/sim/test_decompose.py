"""Convex decomposition: hull cleaning, CoACD + cache, quality metrics, bad meshes."""

import itertools
import time

import numpy as np
import pytest
import trimesh

from egophi.sim.core.errors import InputError
from egophi.sim.scene import convex_hull as hull
from egophi.sim.scene import decompose as dec
from egophi.sim.scene.hull_quality import decomposition_quality

# Low-resolution CoACD for tests (seconds per part); the default is what build-scene uses.
FAST = dec.DecompositionSettings(threshold=0.1, resolution=400, mcts_iterations=20,
                                 mcts_nodes=10, mcts_max_depth=2)


def u_shape(scale=0.03, height=0.03):
    """Closed, outward, concave U prism (3 x 2 cells of `scale`, `height` tall)."""
    poly = np.array([(0, 0), (3, 0), (3, 2), (2, 2), (2, 1), (1, 1), (1, 2), (0, 2)], float) * scale
    caps = np.array([(0, 1, 4), (0, 4, 5), (1, 2, 3), (1, 3, 4), (0, 5, 6), (0, 6, 7)])
    n = len(poly)
    verts = np.concatenate([np.c_[poly, np.zeros(n)], np.c_[poly, np.full(n, height)]])
    faces = [caps[:, ::-1], caps + n]
    for i in range(n):
        j = (i + 1) % n
        faces.append([(i, j, j + n), (i, j + n, i + n)])
    return verts, np.concatenate([np.asarray(f) for f in faces]).astype(np.int64)


def _is_extreme(piece):
    eq = piece.equations
    heights = piece.verts @ eq[:, :3].T + eq[:, 3]  # (N, K), <= 0
    # every vertex lies on at least 3 facet planes that are not all parallel: it is a corner
    return all(np.linalg.matrix_rank(eq[np.abs(h) < 1e-9, :3]) == 3 for h in heights)


def test_clean_hull_drops_collinear_and_coplanar_points():
    corners = np.array(list(itertools.product((-0.02, 0.02), repeat=3)))
    mids = 0.5 * (corners[:, None] + corners[None]).reshape(-1, 3)  # edge/face midpoints, centre
    jitter = np.random.default_rng(0).normal(scale=1e-7, size=mids.shape)  # nearly coplanar
    piece = hull.clean_hull(np.concatenate([corners, mids + jitter]))
    assert len(piece.verts) == 8
    assert np.allclose(np.sort(np.abs(piece.verts), 0), 0.02, atol=1e-6)
    assert piece.volume == pytest.approx(0.04 ** 3, rel=1e-4)  # outward faces: positive volume
    assert _is_extreme(piece)
    # facet planes are unit and every vertex is inside or on them
    assert np.allclose(np.linalg.norm(piece.equations[:, :3], axis=1), 1)
    assert (piece.verts @ piece.equations[:, :3].T + piece.equations[:, 3]).max() < 1e-12


def test_clean_hull_caps_vertices_and_stays_close():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)  # 642 extreme points
    piece = hull.clean_hull(sphere.vertices, max_verts=64)
    assert 4 <= len(piece.verts) <= 64
    # greedy inner approximation: no original point far outside the reduced hull
    outside = (sphere.vertices @ piece.equations[:, :3].T + piece.equations[:, 3]).max(1)
    assert outside.max() < 0.004
    assert 0.9 < piece.volume / (4 / 3 * np.pi * 0.05 ** 3) <= 1.0


def test_clean_hull_thickens_flat_pieces():
    flat = np.random.default_rng(1).uniform(-0.03, 0.03, (50, 3))
    flat[:, 2] = 0.0
    piece = hull.clean_hull(flat)
    extent = np.ptp(piece.verts[:, 2])
    assert extent == pytest.approx(hull.MIN_THICKNESS, rel=1e-6)
    assert piece.volume > 0


def test_decompose_concave_part_and_cache_hit(tmp_path):
    verts, faces = u_shape()
    first = dec.decompose(verts, faces, FAST, cache_dir=tmp_path)
    assert not first.cache_hit and len(first.pieces) >= 2  # a U is not convex
    for p in first.pieces:
        assert len(p.verts) <= FAST.max_hull_verts and _is_extreme(p)
    second = dec.decompose(verts, faces, FAST, cache_dir=tmp_path)
    assert second.cache_hit and second.key == first.key
    assert second.seconds * 5 <= first.seconds
    for a, b in zip(first.pieces, second.pieces):
        np.testing.assert_array_equal(a.verts, b.verts)
        np.testing.assert_array_equal(a.faces, b.faces)
    # other settings -> other key, no hit
    other = dec.decompose(verts, faces, FAST.__class__(**{**FAST.__dict__, "seed": 3}),
                          cache_dir=tmp_path)
    assert not other.cache_hit and other.key != first.key
    q = decomposition_quality(verts, faces, first.pieces, num_samples=1500)
    assert q.num_pieces == len(first.pieces)
    assert q.hausdorff_true_to_hulls_mm < 2.0 and q.hausdorff_hulls_to_true_mm < 10.0
    assert 0.95 < q.volume_ratio < 1.3


def test_quality_of_exact_hull_is_zero():
    box = trimesh.creation.box((0.05, 0.04, 0.03))
    pieces = dec.decompose(box.vertices, box.faces, FAST, use_cache=False).pieces
    assert len(pieces) == 1
    q = decomposition_quality(box.vertices, box.faces, pieces, num_samples=1000)
    assert q.hausdorff_true_to_hulls_mm < 1e-3 and q.hausdorff_hulls_to_true_mm < 1e-3
    assert q.volume_ratio == pytest.approx(1.0, abs=0.02)
    # a shrunken hull misses material: true->hulls sees it
    small = hull.clean_hull(box.vertices * 0.8)
    q2 = decomposition_quality(box.vertices, box.faces, [small], num_samples=1000)
    corner_gap_mm = 1e3 * 0.1 * np.linalg.norm([0.05, 0.04, 0.03])  # farthest true point
    assert 0.85 * corner_gap_mm < q2.hausdorff_true_to_hulls_mm <= corner_gap_mm + 1e-6
    assert q2.volume_ratio == pytest.approx(0.8 ** 3, abs=0.02)


def test_thin_concave_blade_does_not_vanish(tmp_path):
    verts, faces = u_shape(scale=0.02, height=0.002)  # 2 mm thick, like a scissor blade
    pieces = dec.decompose(verts, faces, FAST, cache_dir=tmp_path).pieces
    q = decomposition_quality(verts, faces, pieces, num_samples=1500)
    assert q.hausdorff_true_to_hulls_mm < 0.5
    assert 0.9 < q.volume_ratio < 2.0
    assert all(np.ptp(p.verts[:, 2]) > 0.0019 for p in pieces)  # full thickness kept


def test_cache_dir_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("EGOPHI_CACHE", str(tmp_path))
    assert dec.default_cache_dir() == tmp_path / "coacd"
    monkeypatch.delenv("EGOPHI_CACHE")
    assert dec.default_cache_dir().parts[-3:] == (".cache", "egophi", "coacd")


def test_cached_quality_round_trip(tmp_path):
    verts, faces = u_shape()
    d = dec.decompose(verts, faces, FAST, cache_dir=tmp_path)
    q1 = dec.cached_quality(verts, faces, d, num_samples=800, cache_dir=tmp_path)
    assert list(tmp_path.glob(f"{d.key}.quality-800-0.json"))
    q2 = dec.cached_quality(verts, faces, d, num_samples=800, cache_dir=tmp_path)
    assert q1 == q2


@pytest.mark.parametrize("case, message", [
    ("nan", "NaN"), ("open", "not watertight"), ("flat", "degenerate"), ("few", "at least 4"),
    ("index", "outside"), ("flipped", "inconsistently oriented")])
def test_bad_meshes_are_input_errors(case, message):
    box = trimesh.creation.box((0.05, 0.04, 0.03))
    verts, faces = np.array(box.vertices), np.array(box.faces)
    if case == "nan":
        verts[3] = np.nan
    elif case == "open":
        faces = faces[1:]
    elif case == "flat":
        verts[:, 2] = 0.0
    elif case == "few":
        faces = faces[:3]
    elif case == "index":
        faces[0, 0] = 99
    elif case == "flipped":
        faces[0] = faces[0, ::-1]
    with pytest.raises(InputError, match=message):
        dec.decompose(verts, faces, FAST, use_cache=False)


def test_bad_settings():
    with pytest.raises(InputError, match="coacd-threshold"):
        dec.DecompositionSettings(threshold=0)
    with pytest.raises(InputError, match="max-hull-verts"):
        dec.DecompositionSettings(max_hull_verts=3)


def test_decompose_part_signature(tmp_path):
    box = trimesh.creation.box((0.05, 0.04, 0.03))
    pieces = dec.decompose_part(box.vertices, box.faces, threshold=0.1, max_hull_verts=32,
                                cache_dir=tmp_path, resolution=400, mcts_iterations=20)
    assert len(pieces) == 1 and len(pieces[0].verts) == 8
    with pytest.raises(TypeError):
        dec.decompose_part(box.vertices, box.faces, not_an_option=1)


def test_timing_sanity():
    # hull cleaning of a 64-point cloud must stay cheap beside CoACD
    pts = np.random.default_rng(2).normal(size=(64, 3))
    t = time.perf_counter()
    hull.clean_hull(pts)
    assert time.perf_counter() - t < 2.0


def test_fit_pieces_splits_round_hulls_until_the_miss_is_small():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    single = hull.fit_pieces(sphere.vertices, max_verts=32, max_miss=1e-3, max_depth=0)
    assert len(single) == 1
    pieces = hull.fit_pieces(sphere.vertices, max_verts=32, max_miss=1e-3, max_depth=4)
    assert len(pieces) > 1 and all(len(p.verts) <= 32 for p in pieces)

    def miss(ps):
        return np.min([(sphere.vertices @ p.equations[:, :3].T + p.equations[:, 3]).max(1)
                       for p in ps], axis=0).max()

    assert miss(single) > 2e-3 and miss(pieces) <= 1e-3 + 1e-9
    # the halves meet: their volumes add up to about the sphere's (no gap, little overlap)
    total = sum(p.volume for p in pieces)
    assert 0.97 < total / (4 / 3 * np.pi * 0.05 ** 3) < 1.01


def test_flat_facets_keep_at_most_mjx_polygon_corners():
    cyl = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=64)  # 64-gon caps
    piece = hull.clean_hull(cyl.vertices, max_verts=64)
    assert len(hull._largest_facet(piece.verts)) <= hull.MAX_FACET_VERTS
    # the cap polygon lost corners, not the cylinder: points within 1.5 mm (3x a regular
    # 20-gon's sagitta on this 4 cm radius: greedy removal is not perfectly even)
    outside = (cyl.vertices @ piece.equations[:, :3].T + piece.equations[:, 3]).max(1)
    assert outside.max() < 3 * 0.04 * (1 - np.cos(np.pi / 20))
    assert np.ptp(piece.verts[:, 2]) == pytest.approx(0.1)  # full height kept
