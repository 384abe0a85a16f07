"""SceneConfig: scene outputs byte-identical to the keyword API it replaced, flags, field errors."""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import types

import pytest
import trimesh

from egophi.sim import cli
from egophi.sim.commands import build_scene as command
from egophi.sim.core.errors import InputError
from egophi.sim.objects.load import load_object
from egophi.sim.physics.contact import ContactParams
from egophi.sim.scene.build import build_scene
from egophi.sim.scene.config import SceneConfig, field_docs
from egophi.sim.scene.decompose import DecompositionSettings
from tests.sim.test_scene import tiny_sequence

FAST = DecompositionSettings(threshold=0.1, resolution=400, mcts_iterations=20, mcts_nodes=10,
                             mcts_max_depth=2)
# manifest entries that legitimately differ between two builds of the same scene
VOLATILE = {("build_seconds",), ("versions",), ("decomposition", "cache_dir"),
            ("decomposition", "cache_hits"), ("decomposition", "cache_misses")}
VOLATILE_PART = ("cache_hit", "seconds")
# Digests of the two scenes below as the 17-keyword build_scene wrote them (commit 6daf746, with
# the pinned mujoco and coacd): SceneConfig must reproduce them byte for byte. A version bump
# that changes MjSpec.to_xml or CoACD's pieces changes them for both APIs alike.
GOLDEN = {
    "cube": {
        "manifest": "299ee00bf9bd43cd13a5ec46873777a2bcbb4f2042ef24cadbc36c4fdf9e16a1",
        "scene.xml": "f808763b92af0fcf504e82b6b57a82e892e66547e59dbf79ba411bddedee926e",
        "arrays.npz": "97b5a3165e120e4f9ba7665fd6bd9e7fa4c703a05f2901789e65bacd9e960c1f"
    },
    "box_lid": {
        "manifest": "a641a1499eb719c20972b8e8e71da7067db67a73e00f19dbd9444fe2f0e3b992",
        "scene.xml": "2833fbddf3cf6ae058f82e954be14819cb040bf5d15aca68bc5fe8b04bcb807f",
        "arrays.npz": "cd0c4b1e61d3a1af75df9f402b1ab1332acb87231fd6b55cb80e4e824ea8e695"
    }
}


def _sequence(obj):
    return tiny_sequence(obj, frames=3, name="box_lid", subdivisions=1, arti_max=0.4,
                         offset=(0.05, 0.0, 0.02), right_every=1)


def _normalized(manifest: dict) -> dict:
    out = json.loads(json.dumps(manifest))
    for path in VOLATILE:
        node = out
        for key in path[:-1]:
            node = node[key]
        node.pop(path[-1], None)
    for part in out["decomposition"]["parts"]:
        for key in VOLATILE_PART:
            part.pop(key)
    return out


def _digest(scene) -> dict:
    root = scene.root
    manifest = json.loads((root / "manifest.json").read_text())
    return {"manifest": hashlib.sha256(json.dumps(_normalized(manifest)).encode()).hexdigest(),
            "scene.xml": hashlib.sha256((root / "scene.xml").read_bytes()).hexdigest(),
            "arrays.npz": manifest["files"]["arrays.npz"]}


def _hands():
    ico = trimesh.creation.icosphere(1, 0.03)
    return {s: types.SimpleNamespace(v_template=ico.vertices, faces=ico.faces)
            for s in ("left", "right")}


def legacy_scenes(root):
    """The two reference scenes built through the old keyword arguments."""
    cube = build_scene("cube", root / "cube", hands=_hands(), decomposition=FAST,
                       cache_dir=root / "cache", progress=False, quality_samples=600)
    lid = load_object("box_lid")
    box = build_scene(lid, root / "box_lid", sequence=_sequence(lid),
                      params=ContactParams(delta=0.015, tau=0.002, k=2000.0), decomposition=FAST,
                      cache_dir=root / "cache", progress=False, quality_samples=600,
                      broad_pad=0.001, max_pairs=50, max_contacts=100, pair_mode="contype")
    return {"cube": cube, "box_lid": box}


def config_scenes(root):
    """The same two scenes built from SceneConfig values."""
    base = SceneConfig(decomposition=FAST, cache_dir=str(root / "cache"), quality_samples=600)
    cube = build_scene("cube", root / "cube", hands=_hands(), config=base, progress=False)
    lid = load_object("box_lid")
    config = dataclasses.replace(base, contact=ContactParams(delta=0.015, tau=0.002, k=2000.0),
                                 broad_pad=0.001, max_pairs=50, max_contacts=100,
                                 pair_mode="contype")
    box = build_scene(lid, root / "box_lid", sequence=_sequence(lid), config=config,
                      progress=False)
    return {"cube": cube, "box_lid": box}


def digests(root):
    return {name: _digest(scene) for name, scene in legacy_scenes(root).items()}


def test_scene_outputs_are_byte_identical_to_the_keyword_api(tmp_path):
    assert {n: _digest(s) for n, s in config_scenes(tmp_path / "new").items()} == GOLDEN
    assert digests(tmp_path / "old") == GOLDEN  # the keyword names still work, same bytes


def test_overrides_by_field_name():
    base = SceneConfig()
    assert base.replace(delta=0.01).contact.delta == 0.01
    assert base.replace(threshold=0.2, seed=3).decomposition == DecompositionSettings(
        threshold=0.2, seed=3)
    assert base.replace(pair_mode="contype").pair_mode == "contype"
    with pytest.raises(TypeError, match="no field 'bogus'"):
        base.replace(bogus=1)


@pytest.mark.parametrize("change, field", [
    (dict(pair_mode="bodies"), "SceneConfig.pair_mode"),
    (dict(broad_pad=0.5), "SceneConfig.broad_pad"), (dict(broad_pad=-1e-3), "SceneConfig.broad_pad"),
    (dict(max_pairs=0), "SceneConfig.max_pairs"), (dict(max_contacts=-2), "SceneConfig.max_contacts"),
    (dict(quality_samples=0), "SceneConfig.quality_samples"),
    (dict(contact=ContactParams(delta=-1.0)), "ContactParams.delta")])
def test_errors_name_the_field(change, field, tmp_path):
    with pytest.raises(InputError, match=field.replace(".", r"\.")) as e:
        build_scene("cube", tmp_path / "s", config=dataclasses.replace(SceneConfig(), **change))
    assert "--" not in str(e.value)  # a field, not a flag
    assert not (tmp_path / "s").exists()


def _parse(*argv):
    parser = argparse.ArgumentParser(formatter_class=cli.HelpFormatter)
    command.add_arguments(parser)
    return parser.parse_args(["--object", "cube", "--out", "x", *argv])


def test_cli_options_are_generated_from_the_config():
    assert command.config_from_args(_parse()) == SceneConfig()
    config = command.config_from_args(_parse(
        "--delta", "0.01", "--k", "2000", "--coacd-threshold", "0.1", "--coacd-mcts-iterations",
        "20", "--seed", "4", "--broad-pad", "0.001", "--pair-mode", "contype", "--no-cull",
        "--max-pairs", "9", "--no-cache", "--require-closed", "--quality-samples", "500",
        "--cache-dir", "/tmp/c"))
    assert config == SceneConfig(
        contact=ContactParams(delta=0.01, k=2000.0),
        decomposition=DecompositionSettings(threshold=0.1, mcts_iterations=20, seed=4),
        broad_pad=0.001, pair_mode="contype", cull=False, max_pairs=9, use_cache=False,
        require_closed=True, quality_samples=500, cache_dir="/tmp/c")
    # every field of SceneConfig and of its nested settings has an option with its docstring
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    dests = {a.dest: a for a in parser._actions}
    for group, cls in (("contact", ContactParams), ("decomposition", DecompositionSettings),
                       (None, SceneConfig)):
        docs = field_docs(cls)
        for f in dataclasses.fields(cls):
            if group is None and f.name in ("contact", "decomposition"):
                continue
            action = dests[f.name if group is None else f"{group}__{f.name}"]
            assert docs[f.name] and docs[f.name].rstrip(".")[:20] in action.help, f.name
