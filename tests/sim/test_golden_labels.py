"""Golden labels of seeded bench frames, on every backend, one set for every CPU (issue #14, #32).

Four seeded `make_frames` frames of `box_lid` (both built-in 634-vertex hands), one scene (one
hull per part, no culling), each backend and candidate mode. Their labels are stored in
`data/golden_labels.npz` and compared within `TOLERANCE` (DESIGN.md, "Exactness contract"):
far above the last-bit differences between CPUs (XLA's and OpenBLAS's AVX2 / AVX-512 kernels
round float32 sums differently: ~1e-8 m of distance, ~1e-4 N of force) and far below any real
label change (a 0.1 mm depth is 0.5 N, a flipped normal or contact flag 87.5 N or more). Masks
must match exactly: the frames hold no vertex within `THRESHOLD_GAP` of tau or delta, where
rounding could flip the law's own thresholds (checked below). A deliberate change of the label
maths re-records the file (`python tests/sim/test_golden_labels.py --write`) and says so in
its commit. (The `cpu-grid` arrays are those the retired `mujoco` backend recorded, renamed
unchanged: `cpu`'s labels equalled them bitwise, issue #30.)
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from egophi.sim.bench.frames import make_frames
from egophi.sim.formats.label_schema import ARRAY_KEYS
from egophi.sim.label.compute import compute_labels
from egophi.sim.objects.load import load_object
from egophi.sim.scene.build import build_scene
from egophi.sim.scene.decompose import DecompositionSettings

CASES = (("reference", "grid"), ("cpu", "grid"), ("mjx", "grid"), ("mjx", "knn"))
GOLDEN = Path(__file__).parent / "data" / "golden_labels.npz"
# (absolute, relative) tolerance per kind of label array; masks: exact
TOLERANCE = {"force": (1e-2, 1e-5), "dist": (1e-6, 0.0)}  # N, m
THRESHOLD_GAP = 1e-6  # m: no golden vertex this close to tau or delta (masks are then exact)


def golden_inputs(root: Path):
    """The four seeded box_lid frames and their scene (built under `root`)."""
    obj = load_object("box_lid")
    seq = make_frames(obj, 4, seed=0).sequence
    scene = build_scene(obj, root / "box_lid", sequence=seq, cull=False, progress=False,
                        quality_samples=200,
                        decomposition=DecompositionSettings(single_hull_below=10.0))
    return seq, scene


def label_mismatch(labels, golden, case: str) -> list[str]:
    """The label arrays of `labels` that differ from the golden ones beyond `TOLERANCE`."""
    bad = []
    for key in ARRAY_KEYS:
        got, want = np.asarray(getattr(labels, key)), golden[f"{case}:{key}"]
        if got.shape != want.shape or got.dtype != want.dtype:
            bad.append(f"{key}: {got.dtype}{got.shape} != {want.dtype}{want.shape}")
        elif want.dtype == bool:
            if (n := int(np.sum(got != want))):
                bad.append(f"{key}: {n} flags differ")
        else:
            atol, rtol = TOLERANCE["force" if key.endswith("_force") else "dist"]
            fin = np.isfinite(want)
            if not np.array_equal(fin, np.isfinite(got)):
                bad.append(f"{key}: other entries in the zone")
                continue
            err = np.abs(got[fin].astype(np.float64) - want[fin])
            over = err > atol + rtol * np.abs(want[fin])
            if over.any():
                bad.append(f"{key}: {int(over.sum())} entries off, up to {err.max():.3g}")
    return bad


@pytest.fixture(scope="module")
def frames_and_scene(tmp_path_factory):
    return golden_inputs(tmp_path_factory.mktemp("golden"))


@pytest.fixture(scope="module")
def golden():
    with np.load(GOLDEN) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize(("backend", "candidates"), CASES)
def test_labels_match_the_golden_labels(frames_and_scene, golden, backend, candidates):
    seq, scene = frames_and_scene
    labels = compute_labels(seq, scene, backend=backend, candidates=candidates, device="cpu",
                            progress=False)
    assert not label_mismatch(labels, golden, f"{backend}-{candidates}")


def test_the_golden_frames_are_away_from_the_thresholds(frames_and_scene, golden):
    """No golden distance within THRESHOLD_GAP of tau or delta: exact masks are well posed."""
    scene = frames_and_scene[1]
    tau, delta = scene.params.tau, scene.params.delta
    for case in CASES:
        for side in ("left", "right"):
            d = golden[f"{'-'.join(case)}:{side}_dist"].astype(np.float64)
            d = d[np.isfinite(d)]
            assert len(d) > 50
            assert np.abs(d - tau).min() > THRESHOLD_GAP and np.abs(d - delta).min() > THRESHOLD_GAP


def test_the_comparison_passes_rounding_and_sees_a_real_change(frames_and_scene, golden):
    """A few ulps on every float label pass; a depth 0.1 mm off on one vertex, one flipped
    contact flag, or one object force turned by 1 degree do not."""
    seq, scene = frames_and_scene
    labels = compute_labels(seq, scene, backend="reference", progress=False)
    case = "reference-grid"
    assert not label_mismatch(labels, golden, case)
    rng = np.random.default_rng(0)
    noisy = {k: (getattr(labels, k) * (1 + rng.integers(-4, 5, getattr(labels, k).shape)
                                       * np.finfo(np.float32).eps)).astype(np.float32)
             for k in ARRAY_KEYS if getattr(labels, k).dtype == np.float32}
    assert not label_mismatch(dataclasses.replace(labels, **noisy), golden, case)
    dist = labels.right_dist.copy()
    dist.reshape(-1)[np.flatnonzero(np.isfinite(dist))[0]] += 1e-4
    assert label_mismatch(dataclasses.replace(labels, right_dist=dist), golden, case)
    contact = labels.object_contact.copy()
    contact.reshape(-1)[np.flatnonzero(~contact)[0]] = True
    assert label_mismatch(dataclasses.replace(labels, object_contact=contact), golden, case)
    force = labels.object_force.copy()
    f, v = np.argwhere(np.abs(force).sum(-1) > 10)[0]
    c, s = np.cos(np.radians(1)), np.sin(np.radians(1))
    force[f, v] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32) @ force[f, v]
    assert label_mismatch(dataclasses.replace(labels, object_force=force), golden, case)


if __name__ == "__main__" and "--write" in sys.argv:
    import tempfile

    from egophi.sim.core.fileio import save_npz

    with tempfile.TemporaryDirectory() as tmp:
        seq, scene = golden_inputs(Path(tmp))
        out = {}
        for backend, candidates in CASES:
            lab = compute_labels(seq, scene, backend=backend, candidates=candidates, device="cpu",
                                 progress=False)
            out.update({f"{backend}-{candidates}:{k}": np.asarray(getattr(lab, k))
                        for k in ARRAY_KEYS})
    save_npz(GOLDEN, compress=True, **out)
    print(f"{len(out)} arrays -> {GOLDEN}")
