"""Golden hashes of the labels of seeded bench frames, on every backend (issue #14).

The restructuring of the label core must leave every label bit unchanged. These hashes were
recorded from the code before it (2026-12-16, CPU, JAX on CPU): four seeded `make_frames` frames
of `box_lid` (both built-in 634-vertex hands), one scene (one hull per part, no culling), each
backend and candidate mode. A change of the label math must re-record them deliberately, and say
so in its commit (re-recorded once for mjx: the device closest point's barycentrics from cross
products, the float32 sliver fix of issue 15); a hash that moves during a refactor is a bug of the refactor. The hashes cover
every label array in `ARRAY_KEYS` order: its name, dtype, shape and bytes.
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest

from egophi.sim.bench.frames import make_frames
from egophi.sim.decompose import DecompositionSettings
from egophi.sim.labels import ARRAY_KEYS, compute_labels
from egophi.sim.objects import load_object
from egophi.sim.scene import build_scene

GOLDEN = {
    ("reference", "grid"): "2eb958f03a5640b25564d8b72f7d4d51c18095a45f5d2a08c5c89406bb60aff7",
    ("mujoco", "grid"): "2eb958f03a5640b25564d8b72f7d4d51c18095a45f5d2a08c5c89406bb60aff7",
    ("mjx", "grid"): "f9d2e5968a4fd9ab4f99b007282d116b8b5a9b1f39a82f70b3c5a2faddbbcdb3",
    ("mujoco", "knn"): "79eb97d4d44430c6fdb07c14c408116cfa4d2fbe937035f89a7d14bc561460e8",
    ("mjx", "knn"): "9b422571bae5ba8ce04676bf7d671f07e804502e8001c2ba0b759e5d6e8f8197",
}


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


@pytest.fixture(scope="module")
def frames_and_scene(tmp_path_factory):
    obj = load_object("box_lid")
    seq = make_frames(obj, 4, seed=0).sequence
    scene = build_scene(obj, tmp_path_factory.mktemp("golden") / "box_lid", sequence=seq,
                        cull=False, progress=False, quality_samples=200,
                        decomposition=DecompositionSettings(single_hull_below=10.0))
    return seq, scene


@pytest.mark.parametrize(("backend", "candidates"), list(GOLDEN))
def test_labels_match_the_golden_hash(frames_and_scene, backend, candidates):
    seq, scene = frames_and_scene
    labels = compute_labels(seq, scene, backend=backend, candidates=candidates, device="cpu",
                            progress=False)
    assert labels_hash(labels) == GOLDEN[backend, candidates]


def test_the_hash_sees_one_flipped_bit(frames_and_scene):
    seq, scene = frames_and_scene
    labels = compute_labels(seq, scene, backend="reference", progress=False)
    assert labels_hash(labels) == GOLDEN["reference", "grid"]
    dist = labels.right_dist.copy()
    dist.view(np.uint32).reshape(-1)[np.flatnonzero(np.isfinite(dist))[0]] ^= 1
    assert labels_hash(dataclasses.replace(labels, right_dist=dist)) != GOLDEN["reference", "grid"]
