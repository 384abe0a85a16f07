"""The shared dataset writer (`egophi.sim.datasets.writer`) and what the converters write with it.

`test_converted_datasets_match_the_manifest` converts tiny ARCTIC and H2O fixtures and compares
every file written (every array of every .npz; label metadata without its timings) with
`data/converted_manifest.json`, written by the converters before they shared the writer (issue
14): the on-disk output is bitwise the same. Float arithmetic differs in its last bits between
CPUs (`fingerprints`): an array whose digest is new must then match its fingerprint in
`data/converted_fingerprints.json`, recorded with the digests of a second machine class (a third
class's new digests are under "also": `--add-machine`). Regenerate the manifest only for an
intended change of the output: `python tests/sim/test_dataset_writer.py --write-manifest`
(`--write-fingerprints` rewrites the fingerprints alone).

Known defect (2026-12-24): the reference labels of the ARCTIC fixture's box are not a function of
the geometry alone. Its lid and base have coincident faces; a hand vertex inside near them is as
close to one as to the other, and rounding picks which part's vertices get the reaction. A 1-ulp
change of the hand vertices moves up to ~970 N between the parts' corners (test_contact_ties.py,
xfail until a tie rule lands). So `object_force_values` here can differ between CPUs by more
than the fingerprint tolerances; each machine class's digests are recorded.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

MANIFEST = Path(__file__).parent / "data" / "converted_manifest.json"
FINGERPRINTS = Path(__file__).parent / "data" / "converted_fingerprints.json"
SPARSE = ("_index", "_values")  # label files: one row per non-zero entry

sys.path.insert(0, str(Path(__file__).parent))
from fingerprints import fingerprint, mismatch  # noqa: E402


def convert_fixtures(tmp: Path) -> Path:
    """Tiny ARCTIC and H2O fixtures converted under `tmp/out` (reference labels)."""
    from egophi.sim.datasets.arctic import convert_arctic
    from egophi.sim.datasets.fixtures.arctic import write_arctic_fixture
    from egophi.sim.datasets.fixtures.h2o import write_h2o_fixture
    from egophi.sim.datasets.fixtures.mano import write_mano_fixture
    from egophi.sim.datasets.h2o import convert_h2o

    src, out = tmp / "src", tmp / "out"
    mano = src / "mano"
    mano.mkdir(parents=True)
    for side in ("right", "left"):
        write_mano_fixture(mano / f"MANO_{side.upper()}.pkl", side)
    arctic = write_arctic_fixture(src / "arctic", {"s01": ["box_grab_01"], "s05": ["box_use_01"]},
                                  num_frames=26, ioi_offset={"s01": 1, "s05": 3})
    convert_arctic(arctic, mano, out / "arctic", image_size=(28, 20), label_backend="reference",
                   progress=False)
    convert_arctic(arctic, mano, out / "arctic_seq", seq_only=True, progress=False)
    data, objects = write_h2o_fixture(src / "h2o", {"subject1_ego": [("h1", 0, "book")],
                                                    "subject4_ego": [("k1", 0, "milk")]},
                                      num_frames=26)
    convert_h2o(data, mano, objects, out / "h2o", image_size=(32, 18), label_backend="reference",
                progress=False)
    return out


def manifest(out: Path, tmp: Path, prints: dict | None = None) -> dict[str, str]:
    """Relative path (":key" for an array of an .npz) -> sha256; `tmp` reads as "<TMP>".
    `prints`, if given, receives every numeric array's `fingerprint` under the same key."""
    digests = {}
    for path in sorted(p for p in out.rglob("*") if p.is_file()):
        rel = path.relative_to(out).as_posix()
        if path.suffix != ".npz":
            data = path.read_bytes().replace(str(tmp).encode(), b"<TMP>")
            digests[rel] = hashlib.sha256(data).hexdigest()
            continue
        with np.load(path, allow_pickle=False) as npz:
            for key in sorted(npz.files):
                a = npz[key]
                if key == "meta" and rel.startswith(("arctic/labels", "h2o/labels")):
                    meta = {k: v for k, v in json.loads(str(a)).items() if k != "timing"}
                    blob = json.dumps(meta, sort_keys=True).replace(str(tmp), "<TMP>").encode()
                else:
                    blob = f"{a.dtype.str}{a.shape}".encode() + np.ascontiguousarray(a).tobytes()
                    if prints is not None and a.dtype.kind in "biuf":
                        prints[f"{rel}:{key}"] = fingerprint(a)
                digests[f"{rel}:{key}"] = hashlib.sha256(blob).hexdigest()
    return digests


def manifest_mismatch(got: dict, prints: dict, want: dict, known: dict) -> list[str]:
    """Entries whose digest is neither the manifest's nor the second machine class's, and whose
    array misses its recorded fingerprint, with why."""
    bad = []
    for k in sorted(want):
        rec = known.get(k, {})
        if got[k] in (want[k], rec.get("sha256"), *rec.get("also", [])):
            continue
        fp = known.get(k, {}).get("fingerprint")
        why = "differs" if fp is None or k not in prints else mismatch(prints[k], fp, k.endswith(SPARSE))
        if why:
            bad.append(f"{k}: {why}")
    return bad


def test_converted_datasets_match_the_manifest(tmp_path):
    prints = {}
    got = manifest(convert_fixtures(tmp_path), tmp_path, prints)
    want = json.loads(MANIFEST.read_text())
    assert sorted(got) == sorted(want), "files written differ"
    bad = manifest_mismatch(got, prints, want, json.loads(FINGERPRINTS.read_text()))
    assert not bad, f"{len(bad)} of {len(want)} entries differ: {bad[:10]}"


def test_write_frames_writes_both_folders_atomically(tmp_path):
    from PIL import Image

    from egophi.sim.datasets.writer import write_frames
    from egophi.sim.formats.dataset import DatasetLayout

    layout = DatasetLayout(tmp_path)
    rng = np.random.default_rng(0)
    rgb = [rng.integers(0, 256, (12, 16, 3), dtype=np.uint8) for _ in range(3)]
    masks = [rng.random((12, 16)) > 0.5 for _ in range(3)]
    frames = [(f, Image.fromarray(rgb[i]) if i % 2 else rgb[i], masks[i])
              for i, f in enumerate((0, 4, 7))]
    assert write_frames(layout, "seq", frames, jpeg_quality=80) == 3
    for i, f in enumerate((0, 4, 7)):
        ref = tmp_path / "ref.jpg"
        Image.fromarray(rgb[i]).save(ref, quality=80)
        assert layout.image("seq", f).read_bytes() == ref.read_bytes()
        np.testing.assert_array_equal(np.asarray(Image.open(layout.mask("seq", f))), masks[i] * 255)

    def failing():
        yield 0, rgb[0], masks[0]
        raise RuntimeError("render failed")

    with pytest.raises(RuntimeError):
        write_frames(layout, "seq", failing())
    assert sorted(p.name for p in layout.image("seq", 0).parent.iterdir()) == \
        ["00000.jpg", "00004.jpg", "00007.jpg"]  # the earlier folders are untouched
    assert not [p for p in layout.image("seq", 0).parent.parent.iterdir() if ".tmp" in p.name]


def test_scene_cache_builds_one_scene_per_object(tmp_path, monkeypatch):
    import egophi.sim.scene.build as scene_mod
    from egophi.sim.datasets.writer import SceneCache

    built = []
    monkeypatch.setattr(scene_mod, "load_or_build_scene",
                        lambda obj, out_dir, **kw: built.append((obj, out_dir, kw)) or len(built))
    cache = SceneCache(tmp_path, "builtin", cull=False)
    assert cache.get("box_lid") == cache.get("box_lid") == 1
    assert cache.get(tmp_path / "objects" / "mug") == 2
    assert built[0] == ("box_lid", tmp_path / ".scenes" / "box_lid",
                        {"hands": "builtin", "progress": False, "cull": False})
    assert built[1][1] == tmp_path / ".scenes" / "mug"


if __name__ == "__main__" and {"--write-manifest", "--write-fingerprints", "--add-machine"} & set(sys.argv):
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        MANIFEST.parent.mkdir(exist_ok=True)
        prints = {}
        digests = manifest(convert_fixtures(Path(tmp)), Path(tmp), prints)
        if "--add-machine" in sys.argv:  # this machine's new digests, beside the recorded ones
            known = json.loads(FINGERPRINTS.read_text())
            want = json.loads(MANIFEST.read_text())
            new = [k for k in digests if digests[k] not in (want.get(k), known[k]["sha256"],
                                                            *known[k].get("also", []))]
            for k in new:
                known[k]["also"] = sorted({*known[k].get("also", []), digests[k]})
            FINGERPRINTS.write_text(json.dumps(known, indent=1, sort_keys=True) + "\n")
            print(f"{len(new)} new digests -> {FINGERPRINTS}")
            sys.exit(0)
        if "--write-manifest" in sys.argv:
            MANIFEST.write_text(json.dumps(digests, indent=1, sort_keys=True) + "\n")
            print(f"{len(digests)} entries -> {MANIFEST}")
        known = {k: {"sha256": digests[k], "fingerprint": prints.get(k)} for k in digests}
        FINGERPRINTS.write_text(json.dumps(known, indent=1, sort_keys=True) + "\n")
        print(f"{len(known)} fingerprints -> {FINGERPRINTS}")
