"""Dataset, batch contract, sampler and statistics on the synthetic fixture dataset."""

import json

import numpy as np
import pytest
import torch

from egophi.learn.data import data_reader
from egophi.learn.data import dataset as data
from egophi.learn.data.dataset import (
    INPUT_SIZE,
    MESHES,
    DatasetStats,
    EgoPHIDataset,
    ObjectBatchSampler,
    balanced_weights,
    compute_stats,
    enlarge_box,
    make_loader,
    mesh_edges,
    project,
    rescale_intrinsics,
)
from egophi.learn.testing import FIXTURE_OBJECTS, TAU
from egophi.sim.core.errors import InputError
from egophi.sim.core.fileio import load_npz

TOL = 1e-4  # float32 geometry, metres / relative pixels


@pytest.fixture(scope="module")
def root(synthetic_dataset):
    return synthetic_dataset(4, 6)


@pytest.fixture(scope="module")
def train(root):
    return EgoPHIDataset(root, "train")


def test_batch_shapes_and_types(train):
    loader, _ = make_loader(train, 4, shuffle=False)
    batch = next(iter(loader))
    B = len(batch["meta"])
    VO = batch["obj_template"].shape[1]
    assert batch["image"].shape == (B, 3, INPUT_SIZE, INPUT_SIZE) and batch["image"].dtype == torch.float32
    assert batch["K"].shape == (B, 3, 3) and batch["box"].shape == (B, 4)
    assert batch["left_verts"].shape == (B, 42, 3) and batch["left_valid"].dtype == torch.bool
    assert batch["obj_rot"].shape == (B, 3, 3) and batch["obj_trans"].shape == (B, 3)
    assert batch["obj_verts"].shape == (B, VO, 3)
    for m in MESHES:
        V = batch[f"{m}_contact"].shape[1]
        assert batch[f"{m}_force"].shape == (B, V, 3) and batch[f"{m}_force_dir"].shape == (B, V, 3)
        assert batch[f"{m}_force_mag"].shape == (B, V)
        assert batch["stats"]["contact_freq"][m].shape == (V,)
        e = batch["edges"][m]
        assert e.dtype == torch.int64 and e.shape[0] == 2 and int(e.max()) < V
    # ImageNet normalization: a mid-grey background is near zero, not in [0, 1].
    assert float(batch["image"].mean()).__abs__() < 2.0 and float(batch["image"].min()) < 0


def test_intrinsics_rescale_keeps_relative_pixel(root, train):
    seq = load_npz(root / "sequences" / "seq01.npz")  # camera-frame sequence
    K, (W, H) = seq["K"], seq["image_size"]
    points = np.array([[0.01, -0.02, 0.4], [0.05, 0.03, 0.5], [-0.04, 0.0, 0.3]])
    K224 = rescale_intrinsics(K, (W, H), (INPUT_SIZE, INPUT_SIZE))
    uv, uv224 = project(points, K), project(points, K224)
    np.testing.assert_allclose((uv224 + 0.5) / INPUT_SIZE, (uv + 0.5) / np.array([W, H]), atol=1e-9)
    i = next(i for i, (s, _) in enumerate(train.index) if s == "seq01")
    np.testing.assert_allclose(train[i]["K"], K224, rtol=1e-6)


def test_camera_frame_geometry_matches_labels(train):
    """Hands in contact lie within tau of the (analytic sphere) object, in both frame layouts."""
    seen = set()
    for i in range(len(train)):
        x = train[i]
        seq = x["meta"][0]
        seen.add(seq)
        radius = FIXTURE_OBJECTS[x["object"]][1]
        np.testing.assert_allclose(x["obj_verts"], x["obj_template"] @ x["obj_rot"].T + x["obj_trans"], atol=TOL)
        np.testing.assert_allclose(np.linalg.norm(x["obj_verts"] - x["obj_trans"], axis=-1), radius, atol=TOL)
        for side in ("left", "right"):
            c = x[f"{side}_contact"] > 0
            if c.any():
                s = np.linalg.norm(x[f"{side}_verts"][c] - x["obj_trans"], axis=-1) - radius
                assert np.all(s < TAU + TOL), seq
        # Box: projected object vertices inside the (enlarged) box in 224 px.
        uv = project(x["obj_verts"], x["K"]) + 0.5
        x0, y0, x1, y1 = x["box"]
        assert np.all((uv[:, 0] >= x0 - 1) & (uv[:, 0] <= x1 + 1) & (uv[:, 1] >= y0 - 1) & (uv[:, 1] <= y1 + 1))
    assert {"seq00", "seq01"} <= seen  # world2cam and camera-frame sequences both covered


def test_force_normalization(train):
    stats = train.stats
    peak = {m: 0.0 for m in MESHES}
    for i in range(len(train)):
        x = train[i]
        for m in MESHES:
            mag, d = x[f"{m}_force_mag"], x[f"{m}_force_dir"]
            np.testing.assert_allclose(x[f"{m}_force"], mag[:, None] * d, atol=1e-6)
            np.testing.assert_allclose(np.linalg.norm(d[mag > 0], axis=-1), 1.0, atol=1e-5)
            assert np.all(d[mag == 0] == 0)
            peak[m] = max(peak[m], float(mag.max()))
    for m in MESHES:
        assert stats.force_scale[m] > 1.0  # newtons
        assert peak[m] == pytest.approx(1.0, abs=1e-5)  # the train maximum maps to 1


def test_frames_subset_and_stats_roundtrip(root, train):
    info = json.loads((root / "dataset.json").read_text())
    assert [f for s, f in train.index if s == "seq00"] == info["frames"]["seq00"]
    back = DatasetStats.from_json(json.loads(json.dumps(train.stats.to_json())))
    assert back.force_scale == train.stats.force_scale
    np.testing.assert_allclose(back.contact_freq("object", "ball"), train.stats.contact_freq("object", "ball"))
    assert compute_stats(root).frames == len(train)


def test_sampler_groups_objects_and_replays():
    objects = ["a"] * 5 + ["b"] * 3
    s = ObjectBatchSampler(objects, batch_size=2, seed=3)
    s.set_epoch(1)
    batches = list(s)
    assert all(len({objects[i] for i in b}) == 1 for b in batches)
    assert sorted(i for b in batches for i in b) == list(range(8))
    assert len(s) == len(batches) == 5
    s.set_epoch(1, skip=2)
    assert list(s) == batches[2:]
    s.set_epoch(2)
    assert list(s) != batches
    w = balanced_weights(np.array([0, 0, 0, 5]))
    assert w[3] == pytest.approx(0.5) and w[:3].sum() == pytest.approx(0.5)


def test_mesh_edges_both_directions():
    e = mesh_edges(np.array([[0, 1, 2], [0, 2, 3]]))
    pairs = set(map(tuple, e.T.tolist()))
    assert len(pairs) == 10 and (0, 2) in pairs and (2, 0) in pairs and (1, 3) not in pairs


def test_enlarge_box_clips():
    np.testing.assert_allclose(enlarge_box([10, 10, 30, 50], 1.1, (224, 224)), [9, 8, 31, 52])
    np.testing.assert_allclose(enlarge_box([0, 0, 224, 100], 1.1, (224, 224)), [0, 0, 224, 105])


def test_bad_inputs(root, tmp_path):
    with pytest.raises(InputError, match="no split"):
        EgoPHIDataset(root, "nope")
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    (copy / "labels" / "seq01.npz").unlink()
    with pytest.raises(InputError, match="labels") as e:
        EgoPHIDataset(copy, "train")
    assert "seq01.npz" in str(e.value)
    (copy / "images" / "seq00" / "00002.jpg").unlink()
    with pytest.raises(InputError, match="image not found") as e:
        EgoPHIDataset(copy, "val", stats=EgoPHIDataset(root, "val").stats)
    assert "00002.jpg" in str(e.value)


def test_box_without_masks_matches_mask_box(train, synthetic_dataset):
    """With no mask the box comes from projected vertices; both agree within a few pixels."""
    bare = synthetic_dataset(4, 6, masks=False)
    no_mask = EgoPHIDataset(bare, "train", train.stats)
    for i in range(0, len(train), 3):
        np.testing.assert_allclose(no_mask[i]["box"], train[i]["box"], atol=6.0)  # 224-px units


def test_balanced_loader_keeps_one_object_per_batch(train):
    loader, sampler = make_loader(train, 3, shuffle=True, balanced=True)
    assert sampler.weights is not None
    for batch in loader:
        assert len({train.object_of[train.index.index(m)] for m in batch["meta"]}) == 1


# ---------------------------------------------------------------------------------------------
# learn.data.dataset once had its own rotation, projection and intrinsics kernels; it now uses
# egophi.sim's (issue 14). These are the former kernels, verbatim, as the reference.


def _former_axis_angle_matrix(aa):
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    axis = aa / np.maximum(theta, 1e-12)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    kmat = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(aa.shape[:-1] + (3, 3))
    t = theta[..., None]
    return np.eye(3) + np.sin(t) * kmat + (1.0 - np.cos(t)) * (kmat @ kmat)


def _former_project(K, points):  # note the argument order: (K, points)
    uvw = np.asarray(points, np.float64) @ np.asarray(K, np.float64).T
    return uvw[..., :2] / np.maximum(uvw[..., 2:], 1e-9)


def _former_rescale_intrinsics(K, size_from, size_to):
    K = np.asarray(K, np.float64).copy()
    for axis in (0, 1):
        s = float(size_to[axis]) / float(size_from[axis])
        K[axis, axis] *= s
        K[axis, 1 - axis] *= s
        K[axis, 2] = s * (K[axis, 2] + 0.5) - 0.5
    return K


@pytest.mark.parametrize("masks", [True, False])  # without masks the box is projected
def test_samples_equal_those_of_the_former_kernels(synthetic_dataset, monkeypatch, masks):
    """Every array of every sample is bitwise what learn's former kernels gave."""
    root = synthetic_dataset(4, 6, masks=masks)
    stats = compute_stats(root)
    now = [EgoPHIDataset(root, split, stats)[i] for split in ("train", "val")
           for i in range(len(EgoPHIDataset(root, split, stats)))]
    monkeypatch.setattr(data_reader, "axis_angle_to_matrix", _former_axis_angle_matrix)
    monkeypatch.setattr(data, "project", lambda points, K, min_depth: _former_project(K, points))
    monkeypatch.setattr(data, "rescale_intrinsics", _former_rescale_intrinsics)
    before = [EgoPHIDataset(root, split, stats)[i] for split in ("train", "val")
              for i in range(len(EgoPHIDataset(root, split, stats)))]
    assert len(now) == len(before) > 0
    for a, b in zip(now, before):
        assert a.keys() == b.keys()
        for key in a:
            if isinstance(a[key], np.ndarray):
                assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), key
            else:
                assert a[key] == b[key], key


def test_sim_kernels_agree_with_the_former_ones_on_hard_inputs():
    """Skewed intrinsics, points at and behind the camera, tiny and large rotation angles."""
    rng = np.random.default_rng(0)
    K = np.array([[500.0, 3.0, 320.5], [0.0, 480.0, 240.25], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(rescale_intrinsics(K, (640, 480), (224, 224)),
                                  _former_rescale_intrinsics(K, (640, 480), (224, 224)))
    points = np.concatenate([rng.normal(0, 0.2, (50, 3)) + [0, 0, 0.5],
                             [[0.1, 0.1, 0.0], [0.1, -0.2, -0.3], [0.0, 0.0, 1e-12]]])
    got, ref = project(points, K, data.MIN_DEPTH), _former_project(K, points)
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, ref, rtol=1e-12)
    aa = np.concatenate([rng.normal(0, 1.0, (50, 3)), [[0, 0, 0], [1e-9, 0, 0], [0, 3.14159, 0]]])
    np.testing.assert_allclose(data_reader.axis_angle_to_matrix(aa), _former_axis_angle_matrix(aa),
                               atol=1e-15)
