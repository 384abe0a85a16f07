"""Plain mesh files as rigid objects: formats, units, object.json, bad input through build-scene."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from egophi.sim import cli
from egophi.sim.core.errors import InputError
from egophi.sim.objects.load import load_object
from egophi.sim.scene.model import load_scene

FORMATS = ("obj", "stl", "ply", "glb", "off")


def _box():
    return trimesh.creation.box((0.05, 0.04, 0.03))


def _write(tmp_path, fmt, mesh=None, name="box"):
    path = tmp_path / f"{name}.{fmt}"
    (mesh or _box()).export(path)
    return path


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_format_loads_as_a_rigid_object(tmp_path, fmt):
    box = _box()
    obj = load_object(_write(tmp_path, fmt))
    assert obj.name == "box" and obj.num_parts == 1 and obj.num_verts == 8  # STL soup welded
    assert len(obj.faces) == 12 and obj.source == str((tmp_path / f"box.{fmt}").resolve())
    np.testing.assert_allclose(np.sort(obj.verts, axis=0), np.sort(box.vertices, axis=0), atol=1e-7)
    tri = obj.verts[obj.faces]
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    assert vol == pytest.approx(0.05 * 0.04 * 0.03, rel=1e-5)  # winding kept
    np.testing.assert_array_equal(obj.arti_range, [0, 0])


def test_obj_keeps_file_vertex_order(tmp_path):
    path = tmp_path / "tri.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 2 3 4\nf 1 4 3\n")
    obj = load_object(path)
    np.testing.assert_array_equal(obj.verts, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])


def test_units_object_json_and_source_round_trip(tmp_path):
    path = _write(tmp_path, "stl")
    mm = load_object(path, units="mm")
    np.testing.assert_allclose(mm.verts, load_object(path).verts * 1e-3)
    assert mm.source.endswith("box.stl#units=mm")
    np.testing.assert_array_equal(load_object(mm.source).verts, mm.verts)  # scene reloads
    (tmp_path / "object.json").write_text(json.dumps({"units": "mm", "mass": 0.2, "name": "mug",
                                                      "description": "a test"}))
    meta = load_object(path)
    assert meta.name == "mug" and meta.mass == 0.2 and meta.description == "a test"
    np.testing.assert_allclose(meta.verts, mm.verts)
    assert meta.source == str(path.resolve())  # units come from object.json: nothing to add
    assert load_object(path, units="mm").source == meta.source
    with pytest.raises(InputError, match="object.json says 'mm'"):
        load_object(path, units="m")
    (tmp_path / "object.json").write_text(json.dumps({"units": "mm", "moving_part": 1}))
    with pytest.raises(InputError, match="plain mesh file is rigid"):
        load_object(path)
    (tmp_path / "object.json").write_text(json.dumps({"mass": -1}))
    with pytest.raises(InputError, match="'mass' must be a positive number"):
        load_object(path)
    with pytest.raises(InputError, match="apply to plain mesh files"):
        load_object("cube", units="mm")


def _bad_mesh(tmp_path, case):
    if case == "nan":
        path = tmp_path / "nan.obj"
        path.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 2 3 4\nf 1 3 4\n")
    elif case == "range":
        path = tmp_path / "range.ply"
        box = _box()
        faces = np.array(box.faces)
        faces[3, 1] = 99
        header = ("ply\nformat ascii 1.0\nelement vertex 8\nproperty float x\nproperty float y\n"
                  "property float z\nelement face 12\nproperty list uchar int vertex_indices\n"
                  "end_header\n")
        path.write_text(header + "".join(f"{x:g} {y:g} {z:g}\n" for x, y, z in box.vertices)
                        + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces))
    elif case == "flat":
        path = tmp_path / "flat.obj"  # collinear and repeated-vertex triangles only
        path.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 2 3 4\nf 1 1 4\n")
    elif case == "empty":
        path = tmp_path / "empty.stl"
        path.write_bytes(b"")
    elif case == "junk":
        path = tmp_path / "junk.ply"
        path.write_text("this is not a ply file\n")
    elif case == "format":
        path = tmp_path / "mesh.xyz"
        path.write_text("1 2 3\n")
    else:
        path = tmp_path / "missing.stl"
    return path


BAD = [("nan", "not finite"), ("range", "face index 100 out of range 1..8"),
       ("flat", "zero area"), ("empty", "empty file"), ("junk", "not a readable PLY file"),
       ("format", "unknown mesh format '.xyz'"), ("missing", "no such mesh file")]


@pytest.mark.parametrize("case, message", BAD)
def test_bad_mesh_files_are_one_line_errors_and_leave_no_scene(case, message, tmp_path, capsys,
                                                               monkeypatch):
    monkeypatch.setenv("EGOPHI_CACHE", str(tmp_path / "cache"))
    path = _bad_mesh(tmp_path, case)
    out = tmp_path / "scenes" / "out"
    rc = cli.main(["build-scene", "--object", str(path), "--out", str(out), "--no-progress"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("egophi-sim: error: ") and message in err[0]
    assert path.name in err[0]
    assert not out.exists() and not (tmp_path / "scenes").exists()  # nothing written at all


def test_bad_mesh_file_in_a_fresh_process_has_no_traceback(tmp_path):
    path = _bad_mesh(tmp_path, "empty")
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "egophi.sim.cli", "build-scene", "--object",
                        str(path), "--out", str(out), "--no-progress"], capture_output=True,
                       text=True, timeout=300, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"{path}: empty file" in r.stderr and not out.exists()


def test_build_scene_from_a_mesh_file_in_millimetres(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("EGOPHI_CACHE", str(tmp_path / "cache"))
    mesh = trimesh.creation.box((50.0, 40.0, 30.0))  # mm
    path = _write(tmp_path, "stl", mesh, name="brick")
    rc = cli.main(["build-scene", "--object", str(path), "--units", "mm", "--out",
                   str(tmp_path / "scene"), "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    scene = load_scene(tmp_path / "scene")
    assert scene.object is not None and scene.object.name == "brick"
    np.testing.assert_allclose(np.ptp(scene.object.verts, axis=0), [0.05, 0.04, 0.03])
    assert scene.manifest["object_source"].endswith("brick.stl#units=mm")
    assert "no mass given" in capsys.readouterr().err  # the assumed mass is said once


def test_a_sequence_may_name_the_mesh_file_by_any_path(tmp_path, monkeypatch):
    import types

    from egophi.sim.scene.build import build_scene

    monkeypatch.chdir(tmp_path)
    _write(tmp_path, "stl", trimesh.creation.box((50.0, 40.0, 30.0)), name="brick")
    obj = load_object("brick.stl", units="mm")
    ico = trimesh.creation.icosphere(subdivisions=1, radius=0.02)
    hand = ico.vertices[None] + np.array([0.0, 0.0, 0.03])
    seq = types.SimpleNamespace(object_arti=np.zeros(1), object_rot=np.zeros((1, 3)),
                                object_trans=np.zeros((1, 3)), left_verts=hand, right_verts=hand,
                                left_faces=ico.faces, right_faces=ico.faces, path=None)
    for name in ("./brick.stl#units=mm", str(tmp_path / "brick.stl"), "brick"):
        seq.object = name
        scene = build_scene(obj, tmp_path / "scene", sequence=seq, progress=False,
                            cache_dir=str(tmp_path / "cache"), quality_samples=300)
        assert scene.manifest["culling"]["enabled"]
    seq.object = "other.stl"
    with pytest.raises(InputError, match="sequence is for object 'other.stl'"):
        build_scene(obj, tmp_path / "s2", sequence=seq, progress=False)
