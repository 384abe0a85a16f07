"""build-scene runs the mesh check: one line, the manifest record, open meshes accepted."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import trimesh

from egophi.sim import cli
from egophi.sim.core.errors import InputError
from egophi.sim.objects.load import load_object
from egophi.sim.scene.build import build_scene
from egophi.sim.scene.decompose import DecompositionSettings
from egophi.sim.scene.model import load_scene, scene_sign_rule

# CoACD's manifold pre-processing of open or overlapping meshes is slow at default settings
FAST = DecompositionSettings(threshold=0.2, resolution=400, mcts_iterations=20, mcts_nodes=10,
                             mcts_max_depth=2, preprocess_resolution=20)


def _stl(tmp_path, mesh, name):
    path = tmp_path / f"{name}.stl"
    mesh.export(path)
    (tmp_path / "object.json").write_text(json.dumps({"mass": 0.2}))
    return path


def _build(tmp_path, capsys, monkeypatch, obj, *extra):
    monkeypatch.setenv("EGOPHI_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "scene"
    rc = cli.main(["build-scene", "--object", str(obj), "--out", str(out), "--no-progress",
                   "--coacd-threshold", "0.2", *extra])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    return load_scene(out), captured.out.splitlines(), captured.err.splitlines()


def _build_fast(tmp_path, mesh, name):
    obj = load_object(_stl(tmp_path, mesh, name))
    return build_scene(obj, tmp_path / "scene", decomposition=FAST, cache_dir=tmp_path / "cache",
                       progress=False, quality_samples=500)


def test_open_mesh_builds_with_the_winding_rule(tmp_path, caplog):
    box = trimesh.creation.box((0.06, 0.05, 0.04))
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2], process=False)  # one side missing
    with caplog.at_level("INFO", logger="egophi"):
        scene = _build_fast(tmp_path, open_box, "tray")
    # an open surface encloses no volume: mass properties from the convex pieces (the open
    # cup of the zoo crashed MjSpec.compile with a non-positive-definite inertia before)
    notes = [r.getMessage() for r in caplog.records if "not a closed surface" in r.getMessage()]
    assert len(notes) == 1 and "convex pieces" in notes[0]
    body = scene.manifest["object"]["bodies"][0]
    assert body["mass_kg"] == pytest.approx(0.2)  # object.json
    assert np.linalg.norm(np.asarray(body["com_m"]) - box.centroid) < 0.01
    record = load_scene(tmp_path / "scene").manifest["mesh_check"]
    assert record["rule"] == "winding" and record["parts"][0]["open_edges"] == 4
    assert record["problems"] == ["4 open edges"]
    assert scene_sign_rule(scene) == "winding"
    assert scene.manifest["decomposition"]["require_closed"] is False


def test_closed_mesh_and_the_deprecated_flag(tmp_path, capsys, monkeypatch):
    path = _stl(tmp_path, trimesh.creation.box((0.06, 0.05, 0.04)), "brick")
    scene, out, err = _build(tmp_path, capsys, monkeypatch, path, "--allow-open-mesh")
    assert "mesh check: closed, consistently oriented -> pseudo-normal sign" in out
    assert scene_sign_rule(scene) == "pseudonormal"
    warned = [ln for ln in err if "--allow-open-mesh" in ln]
    assert len(warned) == 1 and "deprecated" in warned[0]
    # a scene built before the mesh check was recorded: computed from its object
    old = dataclasses.replace(scene, manifest={k: v for k, v in scene.manifest.items()
                                               if k != "mesh_check"})
    assert scene_sign_rule(old) == "pseudonormal"
    with pytest.raises(InputError, match="records no mesh check"):
        scene_sign_rule(dataclasses.replace(old, object=None, manifest={
            **old.manifest, "object_source": str(tmp_path / "gone.stl")}))


def test_overlapping_shells_are_reported(tmp_path):
    a = trimesh.creation.box((0.06, 0.05, 0.04))
    b = trimesh.creation.box((0.03, 0.03, 0.08))
    b.apply_translation((0.01, 0.005, 0.01))
    both = trimesh.Trimesh(np.concatenate([a.vertices, b.vertices]),
                           np.concatenate([a.faces, b.faces + len(a.vertices)]), process=False)
    scene = _build_fast(tmp_path, both, "two")
    assert scene.manifest["mesh_check"]["problems"] == ["1 overlapping shell pairs"]
    assert scene.manifest["mesh_check"]["parts"][0]["shells"] == 2
    assert scene_sign_rule(scene) == "winding"
