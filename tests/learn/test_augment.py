"""Camera-roll augmentation (learn.data.augment) and the label frame of the learning dataset."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egophi.learn.data.augment import roll_homography, roll_matrix, roll_vectors, warp_image
from egophi.learn.data.dataset import EgoPHIDataset, read_label_arrays, read_sequence_arrays
from egophi.learn.testing import write_synthetic_dataset
from egophi.sim.core.camera import project
from egophi.sim.core.errors import InputError
from egophi.sim.formats.dataset import DatasetLayout


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("aug") / "data"
    write_synthetic_dataset(root, num_sequences=4, num_frames=4, image_size=(96, 72))
    return root


def test_warp_identity_is_exact():
    img = np.random.default_rng(0).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    assert np.array_equal(warp_image(img, np.eye(3)), img)


@pytest.mark.parametrize("deg", [-35.0, 10.0, 90.0])
def test_rolled_image_shows_the_rolled_point(deg):
    """A dot drawn at the projection of p is found, after the warp, at the projection of R p."""
    K = np.array([[70.0, 0, 39.5], [0, 72.0, 29.5], [0, 0, 1]])  # fx != fy, off-centre
    p = np.array([0.03, -0.02, 0.4])
    R = roll_matrix(np.deg2rad(deg))
    img = np.zeros((60, 80), np.float64)
    u, v = project(p[None], K)[0]
    yy, xx = np.mgrid[0:60, 0:80]
    img[:] = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 1.5 ** 2))
    out = warp_image(img, roll_homography(K, R))
    uv_new = project((R @ p)[None], K)[0]
    w = out / out.sum()
    centroid = np.array([(w * xx).sum(), (w * yy).sum()])
    assert np.allclose(centroid, uv_new, atol=0.15)


def test_roll_vectors_keeps_dtype_and_norm():
    x = np.random.default_rng(1).normal(size=(5, 3)).astype(np.float32)
    y = roll_vectors(x, roll_matrix(0.7))
    assert y.dtype == np.float32
    assert np.allclose(np.linalg.norm(y, axis=1), np.linalg.norm(x, axis=1), atol=1e-6)
    assert np.array_equal(roll_vectors(x, np.eye(3)), x)


def test_rolled_sample_is_one_consistent_frame(dataset):
    plain = EgoPHIDataset(dataset, "train", input_size=64)
    rolled = EgoPHIDataset(dataset, "train", stats=plain.stats, input_size=64, roll_deg=60)
    torch.manual_seed(0)
    angles = []
    for i in range(len(plain)):
        a, b = plain[i], rolled[i]
        R = b["obj_rot"].astype(np.float64) @ a["obj_rot"].astype(np.float64).T
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.allclose(R[2], [0, 0, 1], atol=1e-5)
        angles.append(np.degrees(np.arctan2(R[1, 0], R[0, 0])))
        assert np.allclose(b["obj_trans"], R @ a["obj_trans"], atol=1e-6)
        assert np.allclose(b["obj_verts"], a["obj_verts"] @ R.T, atol=1e-6)
        for side in ("left", "right"):
            assert np.allclose(b[f"{side}_verts"], a[f"{side}_verts"] @ R.T, atol=1e-6)
        for m in ("left", "right", "object"):
            assert np.array_equal(b[f"{m}_contact"], a[f"{m}_contact"])
            assert np.allclose(b[f"{m}_force"], a[f"{m}_force"] @ R.T, atol=1e-6)
            assert np.allclose(b[f"{m}_force_mag"], a[f"{m}_force_mag"], atol=1e-6)
        # the box is the rolled object's box: its projection lies inside it (10 % margin)
        uv = project(b["obj_verts"].astype(np.float64), b["K"].astype(np.float64))
        box = b["box"]
        inside = ((uv >= box[:2] - 1) & (uv <= box[2:] + 1)).all(1).mean()
        assert inside > 0.97
        assert np.array_equal(a["image"], plain[i]["image"])  # no roll: untouched
    assert max(np.abs(angles)) <= 60 and np.std(angles) > 5
    torch.manual_seed(0)
    again = [rolled[i]["obj_rot"] for i in range(len(plain))]
    torch.manual_seed(0)
    assert all(np.array_equal(x, rolled[i]["obj_rot"]) for i, x in enumerate(again))


def test_label_forces_come_into_the_camera_frame(dataset):
    """Labels are in the sequence's frame; samples carry them in the camera frame."""
    ds = EgoPHIDataset(dataset, "train", input_size=64)
    layout = DatasetLayout(dataset)
    seen_world = False
    for i, (seq, frame) in enumerate(ds.index):
        raw = read_sequence_arrays(layout.sequence(seq))
        lab = read_label_arrays(layout.labels(seq))
        r = raw["world2cam"][frame][:3, :3] if "world2cam" in raw else np.eye(3)
        seen_world |= "world2cam" in raw
        s = ds[i]
        for m in ("left", "right", "object"):
            want = lab[f"{m}_force"][frame] @ r.T / ds.stats.force_scale[m]
            assert np.allclose(s[f"{m}_force"], want, atol=1e-5)
        # the fixture's hand forces point away from the object centre (closed form, camera frame)
        c = s["obj_trans"]
        for side in ("left", "right"):
            f, v = s[f"{side}_force"], s[f"{side}_verts"]
            on = np.linalg.norm(f, axis=1) > 0
            if on.any():
                radial = (v[on] - c) / np.linalg.norm(v[on] - c, axis=1, keepdims=True)
                cos = (f[on] * radial).sum(1) / np.linalg.norm(f[on], axis=1)
                assert np.all(cos > 0.999)
    assert seen_world


def test_roll_out_of_range_is_an_input_error(dataset):
    with pytest.raises(InputError, match="roll augmentation"):
        EgoPHIDataset(dataset, "train", input_size=64, roll_deg=200)
