"""Golden hashes of the labels of seeded bench frames, on every backend (issue #14).

The restructuring of the label core must leave every label bit unchanged. These hashes were
recorded from the code before it (2026-12-16, CPU, JAX on CPU): four seeded `make_frames` frames
of `box_lid` (both built-in 634-vertex hands), one scene (one hull per part, no culling), each
backend and candidate mode. A change of the label math must re-record them deliberately, and say
so in its commit (re-recorded once for mjx: the device closest point's barycentrics from cross
products, the float32 sliver fix of issue 15); a hash that moves during a refactor is a bug of the refactor. The hashes cover
every label array in `ARRAY_KEYS` order: its name, dtype, shape and bytes.

Float arithmetic differs in its last bits between CPUs (`fingerprints`), so a backend may have
one hash per machine class seen; on a machine whose hash is new, every label array must match
its fingerprint in `data/golden_fingerprints.json` within the tolerances of `fingerprints`.
Rewrite that file only with the hashes: `python tests/sim/test_golden_labels.py --write`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from fingerprints import fingerprint, mismatch  # noqa: E402

from egophi.sim.bench.frames import make_frames
from egophi.sim.formats.labels import ARRAY_KEYS
from egophi.sim.label.compute import compute_labels
from egophi.sim.objects.load import load_object
from egophi.sim.scene.build import build_scene
from egophi.sim.scene.decompose import DecompositionSettings

# (backend, candidates) -> the hashes recorded, one per machine class: the first on the
# AVX-512 machine of 2026-12-16, a second where an AVX2 AMD EPYC (2026-12-23) differs.
GOLDEN = {
    ("reference", "grid"): ("2eb958f03a5640b25564d8b72f7d4d51c18095a45f5d2a08c5c89406bb60aff7",),
    ("mujoco", "grid"): ("2eb958f03a5640b25564d8b72f7d4d51c18095a45f5d2a08c5c89406bb60aff7",),
    ("mjx", "grid"): ("f9d2e5968a4fd9ab4f99b007282d116b8b5a9b1f39a82f70b3c5a2faddbbcdb3",
                      "f633d0c47400bdd9f788ba6bad057de880b764ec3cefffa0706846adc13f736d"),
    ("mujoco", "knn"): ("79eb97d4d44430c6fdb07c14c408116cfa4d2fbe937035f89a7d14bc561460e8",),
    ("mjx", "knn"): ("9b422571bae5ba8ce04676bf7d671f07e804502e8001c2ba0b759e5d6e8f8197",
                     "f0de2e528551ada41e2eeef77abe141e71faf4c16a6adeaa9abb1961d4e1da2f"),
}
FINGERPRINTS = Path(__file__).parent / "data" / "golden_fingerprints.json"


def labels_hash(labels) -> str:
    """sha256 over every label array (name, dtype, shape, bytes) in `ARRAY_KEYS` order."""
    h = hashlib.sha256()
    for key in ARRAY_KEYS:
        a = np.ascontiguousarray(getattr(labels, key))
        h.update(key.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def golden_inputs(root: Path):
    """The four seeded box_lid frames and their scene (built under `root`)."""
    obj = load_object("box_lid")
    seq = make_frames(obj, 4, seed=0).sequence
    scene = build_scene(obj, root / "box_lid", sequence=seq, cull=False, progress=False,
                        quality_samples=200,
                        decomposition=DecompositionSettings(single_hull_below=10.0))
    return seq, scene


def labels_mismatch(labels, prints: dict) -> list[str]:
    """The label arrays that miss their fingerprint (`fingerprints.mismatch`), with why."""
    bad = []
    for key in ARRAY_KEYS:
        why = mismatch(fingerprint(getattr(labels, key)), prints[key])
        if why:
            bad.append(f"{key}: {why}")
    return bad


@pytest.fixture(scope="module")
def frames_and_scene(tmp_path_factory):
    return golden_inputs(tmp_path_factory.mktemp("golden"))


@pytest.mark.parametrize(("backend", "candidates"), list(GOLDEN))
def test_labels_match_the_golden_hash(frames_and_scene, backend, candidates):
    seq, scene = frames_and_scene
    labels = compute_labels(seq, scene, backend=backend, candidates=candidates, device="cpu",
                            progress=False)
    if labels_hash(labels) in GOLDEN[backend, candidates]:
        return
    prints = json.loads(FINGERPRINTS.read_text())[f"{backend}-{candidates}"]
    assert not labels_mismatch(labels, prints), "labels moved beyond last-bit noise"


def test_the_fingerprints_see_a_real_change(frames_and_scene):
    """A depth 0.1 mm off on one in-zone vertex, or one contact flag more than the flips allowed,
    fails the fingerprint check that a new machine's labels go through."""
    seq, scene = frames_and_scene
    labels = compute_labels(seq, scene, backend="reference", progress=False)
    prints = json.loads(FINGERPRINTS.read_text())["reference-grid"]
    assert not labels_mismatch(labels, prints)
    dist = labels.right_dist.copy()
    dist.reshape(-1)[np.flatnonzero(np.isfinite(dist))[0]] += 1e-4
    assert labels_mismatch(dataclasses.replace(labels, right_dist=dist), prints)
    contact = labels.object_contact.copy()
    contact.reshape(-1)[np.flatnonzero(~contact)[:3]] = True
    assert labels_mismatch(dataclasses.replace(labels, object_contact=contact), prints)


def test_the_hash_sees_one_flipped_bit(frames_and_scene):
    seq, scene = frames_and_scene
    labels = compute_labels(seq, scene, backend="reference", progress=False)
    assert labels_hash(labels) in GOLDEN["reference", "grid"]
    dist = labels.right_dist.copy()
    dist.view(np.uint32).reshape(-1)[np.flatnonzero(np.isfinite(dist))[0]] ^= 1
    assert labels_hash(dataclasses.replace(labels, right_dist=dist)) not in GOLDEN["reference", "grid"]


if __name__ == "__main__" and "--write" in sys.argv:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        seq, scene = golden_inputs(Path(tmp))
        out = {}
        for backend, candidates in GOLDEN:
            lab = compute_labels(seq, scene, backend=backend, candidates=candidates, device="cpu",
                                 progress=False)
            out[f"{backend}-{candidates}"] = {k: fingerprint(getattr(lab, k)) for k in ARRAY_KEYS}
            print(backend, candidates, labels_hash(lab))
    FINGERPRINTS.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
    print(f"-> {FINGERPRINTS}")
