"""Articulated objects: posing, templates (ours and ARCTIC's), built-in assets, bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist
from scipy.spatial.transform import Rotation

from egophi.sim.core.errors import InputError
from egophi.sim.geometry import shapes
from egophi.sim.objects import builtin as builtin_objects
from egophi.sim.objects.load import list_builtin_objects, load_object, load_template
from egophi.sim.objects.model import ArticulatedObject, check_watertight

POSE_TOL64 = 1e-9  # numpy float64 vs an independent formula
JAX_TOL64 = 1e-6  # pose_jax (x64) vs pose
JAX_TOL32 = 2e-5  # pose_jax (float32) vs pose, metres, for ~0.3 m objects

BUILTINS = ["box_lid", "laptop", "waffle_iron", "scissors", "bottle", "notebook", "cube", "cylinder"]
ARTICULATED = [n for n in BUILTINS if n not in ("cube", "cylinder")]
# Nominal outer dimensions (cm) from the task description, and the analytic volume of the
# nominal solid (cm^3); measured volumes must fall within [0.6, 1.05] of it.
NOMINAL = {
    "box_lid": ((12, 9, 7), 12 * 9 * 7),
    "laptop": ((30, 21, 2.3), 30 * 21 * 2.3),
    "waffle_iron": ((20, 20, 8), 2 * math.pi * 10**2 * 4),
    "scissors": ((17, 7, 0.55), 2 * 0.25 * (9 * 1.3 + 5 * 0.8 + 2 * math.pi * 1.4 * 0.48)),
    "bottle": ((7, 7, 20), math.pi * 3.5**2 * 20),
    "notebook": ((21, 15, 1.6), 21 * 15 * 1.6),
    "cube": ((8, 8, 8), 8**3),
    "cylinder": ((7, 7, 12), math.pi * 3.5**2 * 12),
}


def _box(lo, hi):
    v, f = shapes.rounded_box(np.subtract(hi, lo), 0.0, 1e9, np.add(lo, hi) / 2)  # 8 corners
    return v, f


@pytest.fixture
def hinged():
    """Two boxes, the upper one moving about a skew axis through an arbitrary pivot."""
    v, f, ids = builtin_objects.merge_parts([_box((0, 0, 0), (0.1, 0.05, 0.03)),
                                    _box((0, 0, 0.031), (0.1, 0.05, 0.04))])
    axis = np.array([1.0, 2.0, 0.5]) / np.linalg.norm([1.0, 2.0, 0.5])
    return ArticulatedObject("hinged", v, f, ids, axis, (0.02, -0.01, 0.035), (0, 2), 0.3, "test")


def _solid_angle_winding(points, verts, faces, chunk=256):
    """Generalized winding number of points w.r.t. a closed mesh (van Oosterom-Strackee)."""
    out = []
    for s in range(0, len(points), chunk):
        p = points[s:s + chunk, None]
        a, b, c = (verts[faces[:, i]][None] - p for i in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        num = np.einsum("...i,...i", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("...i,...i", a, b) * lc + np.einsum("...i,...i", b, c) * la
               + np.einsum("...i,...i", c, a) * lb)
        out.append(2 * np.arctan2(num, den).sum(axis=1) / (4 * math.pi))
    return np.concatenate(out)


# ---------------------------------------------------------------------------- posing
def test_articulation_moves_only_the_moving_part_rigidly_about_the_hinge(hinged):
    angle = 0.7
    posed = hinged.pose(np.array([angle]), np.zeros((1, 3)), np.zeros((1, 3)))[0]
    static, moving = ~hinged.moving_mask, hinged.moving_mask
    np.testing.assert_array_equal(posed[static], hinged.verts[static])
    assert np.abs(posed[moving] - hinged.verts[moving]).max() > 1e-3  # it did move
    np.testing.assert_allclose(pdist(posed[moving]), pdist(hinged.verts[moving]), atol=1e-12)
    # Each moving vertex turns by +angle about the axis (right-hand rule) through the pivot.
    before, after = hinged.verts[moving] - hinged.pivot, posed[moving] - hinged.pivot
    ax = hinged.axis
    np.testing.assert_allclose(after @ ax, before @ ax, atol=1e-12)
    b_perp, a_perp = before - np.outer(before @ ax, ax), after - np.outer(after @ ax, ax)
    np.testing.assert_allclose(np.linalg.norm(a_perp, axis=1), np.linalg.norm(b_perp, axis=1), atol=1e-12)
    signed = np.arctan2(np.cross(b_perp, a_perp) @ ax, np.einsum("ij,ij->i", b_perp, a_perp))
    np.testing.assert_allclose(signed, angle, atol=1e-9)


def test_rotation_and_translation_follow_the_formula(hinged):
    rng = np.random.default_rng(0)
    F = 4
    arti, rot, trans = rng.uniform(0, 2, F), rng.normal(size=(F, 3)), rng.normal(size=(F, 3))
    posed = hinged.pose(arti, rot, trans)
    assert posed.shape == (F, hinged.num_verts, 3) and posed.dtype == np.float64
    for f in range(F):
        ra = Rotation.from_rotvec(hinged.axis * arti[f]).as_matrix()
        local = hinged.verts.copy()
        m = hinged.moving_mask
        local[m] = (local[m] - hinged.pivot) @ ra.T + hinged.pivot
        want = local @ Rotation.from_rotvec(rot[f]).as_matrix().T + trans[f]
        np.testing.assert_allclose(posed[f], want, atol=POSE_TOL64)


def test_pose_broadcasts_scalars_and_single_poses(hinged):
    a = hinged.pose(0.3, np.zeros(3), np.array([0.0, 0.0, 1.0]))
    b = hinged.pose(np.array([0.3]), np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))
    np.testing.assert_array_equal(a, b)
    assert hinged.pose(np.zeros(3), np.zeros(3), np.zeros(3)).shape == (3, hinged.num_verts, 3)
    with pytest.raises(ValueError):
        hinged.pose(np.zeros(3), np.zeros((2, 3)), np.zeros(3))


def test_part_transforms_reproduce_pose(hinged):
    rng = np.random.default_rng(1)
    arti, rot, trans = rng.uniform(0, 2, 3), rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    tf = hinged.part_transforms(arti, rot, trans)
    assert tf.shape == (3, 2, 4, 4)
    np.testing.assert_allclose(tf[:, :, 3], np.broadcast_to([0, 0, 0, 1], (3, 2, 4)))
    posed = hinged.pose(arti, rot, trans)
    for p in (0, 1):
        m = hinged.parts == p
        v = hinged.verts[m] @ tf[:, p, :3, :3].transpose(0, 2, 1) + tf[:, p, None, :3, 3]
        np.testing.assert_allclose(v, posed[:, m], atol=1e-12)


def test_pose_jax_matches_pose_and_differentiates(hinged):
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(2)
    arti, rot, trans = rng.uniform(0, 2, 3), rng.normal(size=(3, 3)), rng.normal(size=(3, 3)) * 0.1
    want = hinged.pose(arti, rot, trans)
    with jax.enable_x64(True):
        got = jax.jit(hinged.pose_jax)(arti, rot, trans)  # eager dispatch is slow on CPU
        assert got.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(got), want, atol=JAX_TOL64)
        # d(sum of posed coordinates · w)/d(arti) against central differences of numpy pose
        w = rng.normal(size=want.shape[1:])
        loss = lambda a, r, t: jnp.sum(hinged.pose_jax(a, r, t) * w)  # noqa: E731
        g_arti, g_rot, g_trans = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(arti, rot, trans)
        eps = 1e-6
        for f in range(3):
            d = np.zeros(3)
            d[f] = eps
            fd = (np.sum(hinged.pose(arti + d, rot, trans) * w)
                  - np.sum(hinged.pose(arti - d, rot, trans) * w)) / (2 * eps)
            assert abs(float(g_arti[f]) - fd) < 1e-5 * max(1.0, abs(fd))
            dr = np.zeros((3, 3))
            dr[f, 1] = eps
            fd = (np.sum(hinged.pose(arti, rot + dr, trans) * w)
                  - np.sum(hinged.pose(arti, rot - dr, trans) * w)) / (2 * eps)
            assert abs(float(g_rot[f, 1]) - fd) < 1e-5 * max(1.0, abs(fd))
        np.testing.assert_allclose(np.asarray(g_trans), np.broadcast_to(w.sum(0), (3, 3)), rtol=1e-10)
    got32 = jax.jit(hinged.pose_jax)(arti.astype(np.float32), rot.astype(np.float32),
                                     trans.astype(np.float32))
    assert got32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got32), want, atol=JAX_TOL32)


def test_structure_properties(hinged):
    assert hinged.num_parts == 2
    assert hinged.face_parts.shape == (len(hinged.faces),)
    np.testing.assert_array_equal(hinged.face_parts, hinged.parts[hinged.faces[:, 0]])
    v, f, ids = hinged.part_mesh(1)
    np.testing.assert_array_equal(v, hinged.verts[ids])
    assert (hinged.parts[ids] == 1).all() and f.max() == len(v) - 1
    with pytest.raises(ValueError):
        hinged.verts[0, 0] = 1.0  # read-only arrays: the container is immutable
    check_watertight(hinged)


# ---------------------------------------------------------------------------- built-ins
def test_builtin_list():
    assert list_builtin_objects() == sorted(BUILTINS)


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_object(name):
    import trimesh

    obj = load_object(name)
    assert obj.name == name and obj.source == f"builtin:{name}"
    assert obj.num_verts <= 8000
    assert obj.num_parts == (2 if name in ARTICULATED else 1)
    check_watertight(obj)
    volume = 0.0
    for p in range(obj.num_parts):
        v, f, _ = obj.part_mesh(p)
        m = trimesh.Trimesh(v, f, process=False)
        assert m.is_watertight and m.is_winding_consistent, (name, p)
        assert m.volume > 0, (name, p)
        volume += m.volume
    dims, nominal = NOMINAL[name]
    assert 0.6 < volume * 1e6 / nominal < 1.05, (name, volume * 1e6, nominal)
    extent = (obj.verts.max(0) - obj.verts.min(0)) * 100
    np.testing.assert_allclose(extent, dims, rtol=0.12, err_msg=name)
    edges = np.linalg.norm(obj.verts[obj.faces] - obj.verts[np.roll(obj.faces, 1, axis=1)], axis=-1)
    assert edges.max() <= 0.015, (name, edges.max())
    assert obj.mass > 0 and obj.description
    assert obj.arti_range[0] <= obj.arti_range[1]
    assert np.allclose(obj.verts.min(0)[2], 0.0, atol=1e-9)  # rests on z = 0


@pytest.mark.parametrize("name", ARTICULATED)
def test_builtin_hinge_opens_without_overlap(name):
    obj = load_object(name)
    lo, hi = obj.arti_range
    assert lo == 0 and 0.9 <= hi <= math.pi + 1e-9
    parts = [obj.part_mesh(p) for p in (0, 1)]
    # At arti = 0 the parts are apart by the clearance.
    d = cKDTree(parts[0][0]).query(parts[1][0])[0]
    assert d.min() >= 0.5e-3, (name, d.min())

    # Scissors open by spreading their finger rings; everything else lifts its far end.
    far = obj.verts[:, 0] < -0.04 if name == "scissors" else np.ones(obj.num_verts, bool)

    def centroid_gap(a):
        v = obj.pose(a, np.zeros(3), np.zeros(3))[0]
        return np.linalg.norm(v[far & obj.moving_mask].mean(0) - v[far & ~obj.moving_mask].mean(0))

    assert centroid_gap(0.3 * hi) > centroid_gap(0.0) + 1e-3  # positive arti opens
    static_faces = obj.faces[obj.face_parts == 0]
    lo_box, hi_box = parts[0][0].min(0), parts[0][0].max(0)

    def max_winding(a):
        """Largest winding number of a moving vertex w.r.t. the static part (> 0.5: inside)."""
        v = obj.pose(a, np.zeros(3), np.zeros(3))[0]
        moving = v[parts[1][2]]
        moving = moving[((moving > lo_box) & (moving < hi_box)).all(axis=1)]  # others are outside
        if len(moving) == 0:
            return 0.0
        moving = moving[:: max(1, len(moving) // 300)]
        return _solid_angle_winding(moving, v, static_faces).max()

    for a in (0.5 * hi, hi):
        assert max_winding(a) < 0.5, (name, a)
    if name != "scissors":  # lids, screens, covers and caps would sink into the base
        assert max_winding(-0.3) > 0.5, name


@pytest.mark.parametrize("name", BUILTINS)
def test_assets_match_the_generator(name):
    spec = builtin_objects.BUILDERS[name]()
    verts, faces, ids = builtin_objects.merge_parts(spec.parts)
    obj = load_object(name)
    np.testing.assert_allclose(obj.verts, verts, atol=1e-6)  # 6 decimals in mesh.obj
    np.testing.assert_array_equal(obj.faces, faces)
    np.testing.assert_array_equal(obj.raw_parts, ids)
    np.testing.assert_allclose(obj.pivot, spec.pivot, atol=1e-6)
    np.testing.assert_allclose(obj.axis, spec.axis)


def test_write_template_round_trip(tmp_path):
    spec = builtin_objects.make_cube()
    builtin_objects.write_template(tmp_path / "c", spec)
    obj = load_template(tmp_path / "c")
    assert obj.name == "c" and obj.num_parts == 1 and obj.source == str((tmp_path / "c").resolve())
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["mesh.obj", "object.json", "parts.json"]


# ---------------------------------------------------------------------------- ARCTIC layout
def _write_arctic(root, top_id=0, quads=False):
    """mm-unit two-box template with ARCTIC's conventions (parts.json: 0 = top), no object.json."""
    v, f, ids = builtin_objects.merge_parts([_box((-50, -40, 0), (50, 40, 30)), _box((-50, -40, 31), (50, 40, 40))])
    raw = np.where(ids == 1, top_id, 1 - top_id)
    root.mkdir()
    lines = [f"v {x} {y} {z}" for x, y, z in v] + ["vt 0.5 0.5", "vn 0 0 1"]
    if quads:  # the first box's first quad (triangles 0 and n/2) as one `f` line with v/vt/vn
        half = len(f) // 2 // 2  # rounded_box lists all (0,1,2) halves, then all (0,2,3) halves
        a, b, c = f[0] + 1
        d = f[half][2] + 1
        assert (f[half] + 1).tolist() == [a, c, d]
        lines.append(f"f {a}/1/1 {b}/1/1 {c}/1/1 {d}/1/1")
        rest = np.delete(f, [0, half], axis=0)
        lines += [f"f {p} {q} {r}" for p, q, r in rest + 1]
        f = np.concatenate([f[[0, half]], rest])
    else:
        lines += [f"f {p}//1 {q}//1 {r}//1" for p, q, r in f + 1]
    (root / "mesh.obj").write_text("\n".join(lines) + "\n")
    (root / "parts.json").write_text(json.dumps(raw.tolist()))
    return v, f, raw


def test_arctic_template_loads_in_metres_and_turns_its_top_about_minus_z(tmp_path):
    v_mm, f, raw = _write_arctic(tmp_path / "box", quads=True)
    obj = load_object(tmp_path / "box")
    np.testing.assert_allclose(obj.verts, v_mm / 1000)
    np.testing.assert_array_equal(obj.faces, f)  # the quad splits into the original two triangles
    np.testing.assert_array_equal(obj.raw_parts, raw)
    np.testing.assert_array_equal(obj.parts, (raw == 0).astype(int))  # raw 0 = top = moving
    np.testing.assert_allclose(obj.axis, (0, 0, -1))
    np.testing.assert_allclose(obj.pivot, 0)
    angle = 0.4
    posed = obj.pose(angle, np.zeros(3), np.zeros(3))[0]
    rz = Rotation.from_rotvec([0, 0, -angle]).as_matrix()
    top = raw == 0
    np.testing.assert_allclose(posed[top], obj.verts[top] @ rz.T, atol=1e-12)
    np.testing.assert_array_equal(posed[~top], obj.verts[~top])
    # clockwise seen from +z: top vertices on the +x side move towards -y
    east = top & (obj.verts[:, 0] > 0)
    assert east.any() and (posed[east, 1] < obj.verts[east, 1]).all()


def test_rigid_directory_without_parts_json(tmp_path):
    _write_arctic(tmp_path / "r")
    (tmp_path / "r" / "parts.json").unlink()
    obj = load_object(tmp_path / "r")
    assert obj.num_parts == 1 and not obj.moving_mask.any()
    np.testing.assert_array_equal(obj.pose(1.0, np.zeros(3), np.zeros(3))[0], obj.verts)
    assert obj.part_transforms(np.zeros(2), np.zeros((2, 3)), np.zeros((2, 3))).shape == (2, 1, 4, 4)


def test_watertight_check_rejects_open_parts(tmp_path):
    v, f, raw = _write_arctic(tmp_path / "o")
    obj = load_object(tmp_path / "o")
    check_watertight(obj)
    opened = ArticulatedObject("o", obj.verts, obj.faces[1:], obj.parts, obj.axis, obj.pivot,
                               obj.arti_range, 1.0, "o-src")
    with pytest.raises(InputError, match="o-src: .*not watertight: 3 open edges"):
        check_watertight(opened)
    flipped = ArticulatedObject("o", obj.verts, obj.faces[:, ::-1], obj.parts, obj.axis,
                                obj.pivot, obj.arti_range, 1.0, "o-src")
    with pytest.raises(InputError, match="non-positive volume"):
        check_watertight(flipped)


# ---------------------------------------------------------------------------- bad input
def test_unknown_name_lists_builtins():
    with pytest.raises(InputError, match="teapot.*built-ins: .*box_lid.*laptop"):
        load_object("teapot")
    with pytest.raises(InputError, match="unknown built-in object; available: .*scissors"):
        load_object("builtin:teapot")


def test_missing_mesh(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"empty/mesh\.obj: missing mesh\.obj"):
        load_object(tmp_path / "empty")


def test_parts_length_mismatch(tmp_path):
    _, _, raw = _write_arctic(tmp_path / "b")
    (tmp_path / "b" / "parts.json").write_text(json.dumps(raw[:-3].tolist()))
    with pytest.raises(InputError, match=rf"parts\.json: has {len(raw) - 3} part ids but mesh\.obj has {len(raw)}"):
        load_object(tmp_path / "b")


def test_nan_vertex(tmp_path):
    _write_arctic(tmp_path / "b")
    p = tmp_path / "b" / "mesh.obj"
    lines = p.read_text().splitlines()
    lines[4] = "v 1.0 nan 2.0"
    p.write_text("\n".join(lines))
    with pytest.raises(InputError, match=r"mesh\.obj: vertex 5 is not finite"):
        load_object(tmp_path / "b")


def test_face_index_out_of_range_and_no_faces(tmp_path):
    v, _, _ = _write_arctic(tmp_path / "b")
    p = tmp_path / "b" / "mesh.obj"
    p.write_text(p.read_text() + f"f 1 2 {len(v) + 7}\n")
    with pytest.raises(InputError, match=rf"mesh\.obj: face index {len(v) + 7} out of range"):
        load_object(tmp_path / "b")
    p.write_text("\n".join(ln for ln in p.read_text().splitlines() if not ln.startswith("f")))
    with pytest.raises(InputError, match="no faces"):
        load_object(tmp_path / "b")


def test_empty_part_and_bad_object_json(tmp_path, caplog):
    _, _, raw = _write_arctic(tmp_path / "b")
    for one_id in (1, 0):  # an ARCTIC parts.json with one part id: rigid, with a one-line note
        (tmp_path / "b" / "parts.json").write_text(json.dumps([one_id] * len(raw)))
        caplog.clear()
        with caplog.at_level("INFO", logger="egophi"):
            rigid = load_object(tmp_path / "b")
        assert rigid.num_parts == 1 and not rigid.parts.any()
        np.testing.assert_array_equal(rigid.arti_range, [0.0, 0.0])
        np.testing.assert_array_equal(rigid.raw_parts, one_id)
        notes = [r.getMessage() for r in caplog.records]
        assert len(notes) == 1 and "parts.json" in notes[0] and "rigid" in notes[0]
    (tmp_path / "b" / "parts.json").write_text(json.dumps(raw.tolist()))
    meta = {"units": "mm", "mass": 1.0, "axis": [1, 0, 0], "pivot": [0, 0, 0], "moving_part": 5}
    (tmp_path / "b" / "object.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match=r"part moving \(raw id 5\) has no vertices"):
        load_object(tmp_path / "b")
    (tmp_path / "b" / "object.json").write_text(json.dumps({**meta, "moving_part": 0, "units": "cm"}))
    with pytest.raises(InputError, match=r"object\.json: 'units' must be one of"):
        load_object(tmp_path / "b")
    (tmp_path / "b" / "object.json").write_text(json.dumps({**meta, "moving_part": 0, "pivot": [0, 0]}))
    with pytest.raises(InputError, match="'pivot' must be a list of 3 finite numbers"):
        load_object(tmp_path / "b")
    (tmp_path / "b" / "object.json").write_text(json.dumps({**meta, "moving_part": 0, "pivot": [0, 0, 31]}))
    obj = load_object(tmp_path / "b")  # our layout: explicit axis/pivot in mesh units
    np.testing.assert_allclose(obj.pivot, (0, 0, 0.031))
    np.testing.assert_array_equal(obj.parts, raw == 0)


def test_shapes_command_writes_templates(tmp_path, capsys):
    assert builtin_objects.main(["--out", str(tmp_path), "cylinder"]) == 0
    obj = load_object(tmp_path / "cylinder")
    assert obj.num_verts == load_object("cylinder").num_verts
    with pytest.raises(SystemExit) as e:
        builtin_objects.main(["--out", str(tmp_path), "teapot"])
    assert e.value.code == 2 and "unknown object(s) teapot" in capsys.readouterr().err


def test_texture_seams_follow_arctics_trimesh_reading(tmp_path):
    """parts.json counting trimesh's seam-split vertices (ARCTIC's loader) is honoured."""
    root = tmp_path / "tet"
    root.mkdir()
    (root / "mesh.obj").write_text(
        "v 0 0 0\nv 10 0 0\nv 0 10 0\nv 0 0 10\n"
        "vt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\nvt 0.5 0.5\n"
        "f 2/1 3/2 4/3\nf 1/4 3/5 2/1\nf 1/4 4/3 3/2\nf 1/4 2/1 4/3\n")  # vertex 3 has two vt
    (root / "parts.json").write_text(json.dumps([1, 0, 1, 1]))
    assert load_object(root).num_verts == 4  # file order
    (root / "parts.json").write_text(json.dumps([1, 0, 1, 1, 1]))
    obj = load_object(root)
    assert obj.num_verts == 5 and obj.faces.max() == 4
    np.testing.assert_allclose(obj.verts[obj.parts == 1], [[0.01, 0, 0]])
    (root / "parts.json").write_text(json.dumps([1, 0, 1]))
    with pytest.raises(InputError, match="has 3 part ids but mesh.obj has 4 vertices"):
        load_object(root)
