"""The mesh zoo: every generated object has the property it claims, and the query placement."""

from __future__ import annotations

import numpy as np
import pytest

from egophi.sim.core.errors import InputError
from egophi.sim.geometry.mesh_check import analyze_object
from egophi.sim.geometry.triangles import closest_point
from egophi.sim.geometry.winding import winding_numbers
from egophi.sim.objects import zoo as mesh_zoo
from egophi.sim.objects.load import load_object


@pytest.fixture(scope="module")
def zoo():
    return {name: mesh_zoo.zoo_object(name) for name in mesh_zoo.zoo_names()}


def _edges(obj):
    return np.linalg.norm(obj.verts[obj.faces] - obj.verts[np.roll(obj.faces, 1, axis=1)], axis=-1)


def _volume(obj):
    tri = obj.verts[obj.faces]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6)


def test_names_and_container(zoo):
    assert len(zoo) >= 10 and len(set(mesh_zoo.zoo_names())) == len(zoo)
    for name, obj in zoo.items():
        size = np.ptp(obj.verts, axis=0)
        assert 0.05 <= size.max() <= 0.30, (name, size)  # 5-30 cm
        assert abs(obj.verts[:, 2].min()) < 1e-12, name  # resting on z = 0
        assert obj.num_parts == 1 and obj.source == f"zoo:{name}" and obj.mass > 0
        assert np.isfinite(obj.verts).all() and obj.faces.min() >= 0
        assert obj.faces.max() < obj.num_verts
        assert len(np.unique(obj.faces)) == obj.num_verts, f"{name}: unused vertices"


@pytest.mark.parametrize("name", mesh_zoo.zoo_names())
def test_mesh_check_finds_the_claimed_property(zoo, name):
    entry, report = mesh_zoo.ZOO[name], analyze_object(zoo[name])
    assert report.rule == entry.rule, report.line()
    if entry.problem:
        assert entry.problem in report.line(), report.line()
    else:
        assert report.problems == [], report.line()
        assert _volume(zoo[name]) > 0


def test_open_overlapping_self_intersecting(zoo):
    cup = analyze_object(zoo["open_cup"]).parts[0]
    assert cup.open_edges == 96 and cup.nonmanifold_edges == 0  # the bottom rim ring
    shells = analyze_object(zoo["two_shells"]).parts[0]
    assert shells.shells == 2 and shells.overlapping_shells == 1 and shells.open_edges == 0
    knot = analyze_object(zoo["self_intersecting"]).parts[0]
    assert knot.shells == 1 and knot.self_intersections > 0 and knot.open_edges == 0
    # T-junctions: topologically open (coarse edge vs 50 fine ones, 6 box edges x 51) ...
    tj = analyze_object(zoo["mixed_box_tjunction"]).parts[0]
    assert tj.open_edges == 6 * 51
    # ... yet geometrically closed: winding number exactly 1 inside, 0 outside
    box = zoo["mixed_box_tjunction"]
    w = winding_numbers(np.array([[0.06, 0.045, 0.03], [0.01, 0.01, 0.01], [0.2, 0.0, 0.0]]),
                        box.verts, box.faces, beta=1e9)  # beta: no far-field terms, exact
    np.testing.assert_allclose(w, [1.0, 1.0, 0.0], atol=1e-9)


def test_cad_meshes_have_long_thin_triangles(zoo):
    for name, longest in (("cad_rod", 0.30), ("cad_link", 0.09)):
        e = _edges(zoo[name])
        assert e.min() <= 0.001 and e.max() >= longest - 1e-9, (name, e.min(), e.max())
        assert e.max() / e.min() > 100
    # fans: one rim vertex is shared by every cap triangle of a cap
    rod = zoo["cad_rod"]
    counts = np.bincount(rod.faces.reshape(-1), minlength=rod.num_verts)
    assert counts.max() >= 62  # 61 fan triangles + 2 wall triangles + ...
    np.testing.assert_allclose(_volume(rod), 64 / 2 * np.sin(2 * np.pi / 64) * 0.008**2 * 0.30,
                               rtol=1e-9)


def test_mixed_box_tessellation(zoo):
    for name in ("mixed_box", "mixed_box_tjunction"):
        box = zoo[name]
        z = box.verts[box.faces][:, :, 2]
        top, bottom = (z > 0.06 - 1e-12).all(1), (z < 1e-12).all(1)
        assert top.sum() == 2 and bottom.sum() == 2 * 50 * 50, name
        np.testing.assert_allclose(_volume(box), 0.12 * 0.09 * 0.06, rtol=1e-9)


def test_thin_plate_scan_and_handle(zoo):
    plate = zoo["thin_plate"]
    np.testing.assert_allclose(np.ptp(plate.verts, axis=0), [0.15, 0.10, 0.001], atol=1e-12)
    np.testing.assert_allclose(_volume(plate), 0.15 * 0.10 * 0.001, rtol=1e-9)
    assert 95_000 <= len(zoo["scan_blob"].faces) <= 105_000
    blob = zoo["scan_blob"]
    assert analyze_object(blob).parts[0].self_intersections == 0
    from scipy.spatial import ConvexHull

    handle = zoo["concave_handle"]
    assert _volume(handle) < 0.5 * ConvexHull(handle.verts).volume  # concave


def test_load_object_resolves_zoo_names():
    assert load_object("zoo:thin_plate").name == "thin_plate"
    with pytest.raises(InputError, match="unknown zoo object"):
        load_object("zoo:nope")


def test_surface_queries_geometry(zoo):
    obj = zoo["cad_link"]  # convex: an outward offset d has true distance exactly d
    q = mesh_zoo.surface_queries(obj, frames=3, verts_per_frame=200, seed=1)
    assert q.points.shape == (3, 200, 3) and q.offsets.shape == (3, 200)
    assert q.offsets.min() >= -0.010 and q.offsets.max() <= 0.025
    assert q.offsets.min() < -0.005 and q.offsets.max() > 0.02  # the range is used
    np.testing.assert_allclose(np.linalg.norm(q.normals, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(q.points, q.feet + q.offsets[..., None] * q.normals, atol=1e-15)
    p, off = q.points.reshape(-1, 3), q.offsets.reshape(-1)
    tri = obj.verts[obj.faces]
    c, _ = closest_point(np, p[:, None], tri[None, :, 0], tri[None, :, 1], tri[None, :, 2])
    dist = np.linalg.norm(p[:, None] - c, axis=-1).min(1)
    out = off > 0
    np.testing.assert_allclose(dist[out], off[out], atol=1e-9)
    w = winding_numbers(p, obj.verts, obj.faces)
    assert (w[off < -1e-6] > 0.5).all() and (w[off > 1e-6] < 0.5).all()
    again = mesh_zoo.surface_queries(obj, frames=3, verts_per_frame=200, seed=1)
    np.testing.assert_array_equal(again.points, q.points)


def test_surface_queries_are_hand_sized_patches(zoo):
    q = mesh_zoo.surface_queries(zoo["scan_blob"], frames=4, verts_per_frame=778, seed=0)
    for feet in q.feet:
        centre_spread = np.linalg.norm(feet - feet.mean(0), axis=1).max()
        assert centre_spread <= 0.12  # within 2 x patch_radius
    assert not np.allclose(q.feet[0].mean(0), q.feet[1].mean(0))  # patches move between frames
    with pytest.raises(ValueError):
        mesh_zoo.surface_queries(zoo["cad_rod"], lo=0.01, hi=0.0)
