"""A culled scene never labels a sequence it does not cover (egophi.sim.label.scene_guard).

The demo's case: `data/box_lid_0000.npz` and `data/box_lid_0001.npz` are the first two box_lid
sequences of the demo dataset (`egophi-sim synth --frames 8`, seed 0; hand vertices stored as
float32). In 0000 only the right hand touches the lid, in 0001 only the left one, so a scene
culled for 0000 keeps no left-hand sphere: labelling 0001 with it gave 0 contacts where the
exact reference finds many.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from egophi.sim.core.errors import InputError
from egophi.sim.formats.sequence import read_sequence
from egophi.sim.label.compute import compute_labels
from egophi.sim.label.scene_guard import coverage, scene_for_sequence
from egophi.sim.scene.build import build_scene
from egophi.sim.scene.decompose import DecompositionSettings
from egophi.sim.scene.model import load_scene

DATA = Path(__file__).parent / "data"
FAST = DecompositionSettings(threshold=0.1, resolution=400, mcts_iterations=20, mcts_nodes=10,
                             mcts_max_depth=2)


@pytest.fixture(scope="module")
def demo_case(tmp_path_factory):
    root = tmp_path_factory.mktemp("guard")
    a, b = (read_sequence(DATA / f"box_lid_000{i}.npz") for i in (0, 1))
    scene = build_scene("box_lid", root / "scene_box_lid", sequence=a, decomposition=FAST,
                        cache_dir=root / "cache", progress=False)
    return root, a, b, scene


def _contacts(labels) -> int:
    return int(labels.left_contact.sum() + labels.right_contact.sum())


def test_manifest_records_the_culled_for_sequence(demo_case):
    _, a, _, scene = demo_case
    culling = scene.manifest["culling"]
    assert culling["enabled"] and culling["vertices_kept"]["left"] == 0
    assert [r["name"] for r in culling["sequences"]] == ["box_lid_0000"]
    assert len(culling["sequences"][0]["sha256"]) == 64
    assert all("bounds_m" in pc for pc in scene.manifest["pieces"])  # kept or not
    assert scene_for_sequence(a, scene) is scene  # its own sequence: nothing to check


def test_other_sequence_is_recognised_as_not_covered(demo_case):
    _, _, b, scene = demo_case
    cov = coverage(b, scene)
    assert not cov.covered and cov.dropped_verts["left"] > 0
    assert "left-hand vertices" in cov.describe()


def test_demo_case_recull_gives_the_reference_contacts(demo_case, caplog):
    """scene culled for box_lid_0000, label box_lid_0001: the labels' scene check
    (`prepare_scene`, what `compute_labels` runs for a scene backend) re-culls it, and a
    labeller that reads the scene's culling (the C MuJoCo bench peer) then gives the
    reference's contacts."""
    from egophi.sim.bench.c_mujoco import label_sequence
    from egophi.sim.label.compute import prepare_scene

    def label(seq, scene):
        scene, params = prepare_scene(seq, scene)
        return label_sequence(seq, scene, params, progress=False)[0]

    root, _, b, scene = demo_case
    reference = compute_labels(b, None, backend="reference", progress=False)
    assert _contacts(reference) > 50
    with caplog.at_level(logging.INFO, logger="egophi.sim.label.scene_guard"):
        labels = label(b, scene)
    lines = [r.getMessage() for r in caplog.records if r.name == "egophi.sim.label.scene_guard"]
    assert len(lines) == 1 and "re-culling" in lines[0] and "box_lid_0000" in lines[0]
    np.testing.assert_array_equal(labels["left_contact"], reference.left_contact)
    np.testing.assert_array_equal(labels["right_contact"], reference.right_contact)
    recull_dir = scene.root / "recull"
    (cached,) = list(recull_dir.iterdir())
    assert cached.name.startswith("box_lid_0001-")
    manifest = json.loads((cached / "manifest.json").read_text())
    assert manifest["culling"]["sequences"][0]["name"] == "box_lid_0001"
    assert manifest["params"]["sphere_radius_m"] == scene.manifest["params"]["sphere_radius_m"]
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="egophi.sim.label.scene_guard"):
        again = label(b, load_scene(scene.root))
    lines = [r.getMessage() for r in caplog.records if r.name == "egophi.sim.label.scene_guard"]
    assert len(lines) == 1 and "(cached)" in lines[0]
    np.testing.assert_array_equal(again["left_contact"], labels["left_contact"])


def test_demo_case_refused_without_recull(demo_case):
    _, _, b, scene = demo_case
    with pytest.raises(InputError) as e:
        compute_labels(b, scene, backend="mjx", progress=False, recull=False)
    msg = str(e.value)
    assert "\n" not in msg and "culled for box_lid_0000" in msg and "--no-cull" in msg


def test_covered_sequence_uses_the_scene_as_is(demo_case):
    """Frames of the culled-for sequence form another sequence, inside what culling kept."""
    _, a, _, scene = demo_case
    part = a.slice(2, 6)
    assert coverage(part, scene).covered
    assert scene_for_sequence(part, scene, recull=False) is scene


def test_cli_no_recull_is_one_line_exit_2(demo_case, capsys):
    from egophi.sim.cli import main

    root, _, _, scene = demo_case
    rc = main(["label", "--scene", str(scene.root), "--sequence", str(DATA / "box_lid_0001.npz"),
               "--backend", "mjx", "--out", str(root / "out"), "--no-recull", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "culled for box_lid_0000" in err[0]
    assert not (root / "out" / "labels" / "box_lid_0001.npz").exists()
