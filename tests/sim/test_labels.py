"""Label container and label file: sparse round trip, dense files, validation."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from egophi.sim.core.errors import InputError
from egophi.sim.formats.label_schema import ARRAY_KEYS
from egophi.sim.formats.labels import Labels, read_labels, write_labels


def _random_labels(F=6, VL=50, VR=40, VO=70, seed=0) -> Labels:
    rng = np.random.default_rng(seed)
    out = {}
    for side, V in (("left", VL), ("right", VR)):
        dist = rng.uniform(-0.01, 0.05, (F, V)).astype(np.float32)
        zone = dist < 0.02
        dist = np.where(zone, dist, np.inf).astype(np.float32)
        contact = dist < 0.0025
        force = np.where(contact[..., None], rng.normal(size=(F, V, 3)), 0).astype(np.float32)
        out.update({f"{side}_force": force, f"{side}_contact": contact, f"{side}_dist": dist})
    of = np.where(rng.uniform(size=(F, VO, 1)) < 0.1, rng.normal(size=(F, VO, 3)), 0)
    out["object_force"] = of.astype(np.float32)
    oc = np.any(of != 0, -1) | (rng.uniform(size=(F, VO)) < 0.05)
    out["object_contact"] = oc
    return Labels(**out, meta={"schema": "egophi-labels/1", "k": 5000.0})


def _assert_same(a: Labels, b: Labels):
    for key in ARRAY_KEYS:
        x, y = getattr(a, key), getattr(b, key)
        assert x.shape == y.shape, key
        assert x.dtype == y.dtype, key
        np.testing.assert_array_equal(x, y, err_msg=key)


def test_sparse_round_trip_is_exact(tmp_path):
    labels = _random_labels()
    path = write_labels(tmp_path / "labels" / "seq.npz", labels)
    assert path.is_file()
    back = read_labels(path)
    _assert_same(labels, back)
    assert back.meta == labels.meta
    # only the sparse layout is on disk, and no temporary file is left behind
    with np.load(path) as z:
        assert "left_force" not in z.files and str(z["layout"]).startswith("egophi-labels-sparse")
    assert [p.name for p in path.parent.iterdir()] == ["seq.npz"]


def test_empty_and_all_zone_labels_round_trip(tmp_path):
    lab = _random_labels(F=3)
    zeros = {k: np.zeros_like(getattr(lab, k)) for k in ARRAY_KEYS}
    zeros.update(left_dist=np.full_like(lab.left_dist, np.inf),
                 right_dist=np.full_like(lab.right_dist, np.inf))
    empty = lab.replace(**zeros)
    _assert_same(empty, read_labels(write_labels(tmp_path / "e.npz", empty)))
    zero_frames = Labels(**{k: getattr(lab, k)[:0] for k in ARRAY_KEYS})
    back = read_labels(write_labels(tmp_path / "z.npz", zero_frames))
    assert back.left_force.shape == (0, 50, 3)


def test_dense_file_from_others_reads(tmp_path):
    labels = _random_labels(seed=1)
    dense = {k: getattr(labels, k) for k in ARRAY_KEYS}
    dense["left_force"] = dense["left_force"].astype(np.float64)  # any float is accepted
    np.savez_compressed(tmp_path / "d.npz", meta=np.array(json.dumps({"backend": "x"})), **dense)
    back = read_labels(tmp_path / "d.npz")
    _assert_same(labels, back)
    assert back.meta == {"backend": "x"}


@pytest.mark.parametrize("mutate, needle", [
    (lambda d: d.pop("right_contact"), "right_contact"),
    (lambda d: d.__setitem__("object_force", d["object_force"][:2]), "object_force"),
    (lambda d: d.__setitem__("left_contact", d["left_contact"].astype(np.float32)), "left_contact"),
    (lambda d: d.__setitem__("left_force", np.full_like(d["left_force"], np.nan)), "left_force"),
    (lambda d: d.__setitem__("right_dist", d["right_dist"][:, :3]), "right_dist"),
    (lambda d: d.__setitem__("meta", np.array("{not json")), "meta"),
])
def test_bad_dense_files_raise_input_error_naming_file_and_key(tmp_path, mutate, needle):
    labels = _random_labels(seed=2)
    d = {k: getattr(labels, k) for k in ARRAY_KEYS}
    d["meta"] = np.array("{}")
    mutate(d)
    np.savez(tmp_path / "bad.npz", **d)
    with pytest.raises(InputError) as e:
        read_labels(tmp_path / "bad.npz")
    assert "bad.npz" in str(e.value) and needle in str(e.value)


def test_bad_sparse_files_raise(tmp_path):
    path = write_labels(tmp_path / "s.npz", _random_labels(seed=3))
    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    d["left_index"] = d["left_index"] + 10**7  # out of range
    np.savez(tmp_path / "s2.npz", **d)
    with pytest.raises(InputError, match="left_index"):
        read_labels(tmp_path / "s2.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="junk.npz"):
        read_labels(tmp_path / "junk.npz")
    with pytest.raises(InputError, match="file not found"):
        read_labels(tmp_path / "missing.npz")


def test_sparse_write_is_fast_and_small(tmp_path):
    """ARCTIC-like density: ~3% of hand vertices in the zone. Writing must beat dense npz."""
    F, V, VO = 400, 778, 4000
    rng = np.random.default_rng(4)
    dist = np.where(rng.uniform(size=(F, V)) < 0.03, rng.uniform(-0.005, 0.02, (F, V)), np.inf)
    dist = dist.astype(np.float32)
    contact = dist < 0.0025
    force = np.where(np.isfinite(dist)[..., None], rng.normal(size=(F, V, 3)), 0).astype(np.float32)
    of = np.zeros((F, VO, 3), np.float32)
    of[:, :50] = 1.0
    lab = Labels(force, force, contact, contact, dist, dist, of, np.any(of != 0, -1))
    t0 = time.perf_counter()
    path = write_labels(tmp_path / "big.npz", lab)
    t_sparse = time.perf_counter() - t0
    dense_bytes = sum(getattr(lab, k).nbytes for k in ARRAY_KEYS)
    assert path.stat().st_size < 0.15 * dense_bytes
    _assert_same(lab, read_labels(path))
    assert t_sparse < 2.0
