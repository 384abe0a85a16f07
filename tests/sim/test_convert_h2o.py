"""H2O converter on a fixture download in H2O's exact ego layout (labels: `reference` backend).

Shown: object poses and meshes in metres (and a millimetre mesh detected), hands equal to
MANO(flat_hand_mean=True) in cam4 with the per-hand valid flags, frames without the take's
object left out, images taken from the same file number, the subject-4 test split, a
readable labelled dataset, and one-line CLI errors with exit status 2.
"""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from egophi.sim.cli import main
from egophi.sim.datasets.fixtures.arctic import box_corners, image_colour
from egophi.sim.datasets.fixtures.h2o import BOX_M, fixture_K, object_pose, write_h2o_fixture
from egophi.sim.datasets.fixtures.mano import write_mano_fixture
from egophi.sim.datasets.h2o import convert_h2o, h2o_split, object_track
from egophi.sim.formats.dataset import DatasetLayout, read_dataset_info
from egophi.sim.formats.labels import read_labels
from egophi.sim.formats.sequence import read_sequence
from egophi.sim.hands.mano import load_mano
from egophi.sim.objects.load import load_object

F = 26
OUT_SIZE = (32, 18)
TAKES = {"subject1_ego": [("h1", 0, "book")], "subject3_ego": [("k2", 1, "milk")],
         "subject4_ego": [("k1", 0, "milk")]}


@pytest.fixture(scope="module")
def mano_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("mano")
    write_mano_fixture(d / "MANO_RIGHT.pkl", "right")
    write_mano_fixture(d / "MANO_LEFT.pkl", "left")
    return d


@pytest.fixture(scope="module")
def h2o(tmp_path_factory):
    return write_h2o_fixture(tmp_path_factory.mktemp("dl"), TAKES, num_frames=F)


@pytest.fixture(scope="module")
def converted(h2o, mano_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    info = convert_h2o(h2o[0], mano_dir, h2o[1], out, image_size=OUT_SIZE,
                       label_backend="reference", progress=False)
    return out, info


def _hand_rows(h2o, subject, seq, take):
    cam = h2o[0] / subject / seq / str(take) / "cam4"
    return np.stack([np.loadtxt(cam / "hand_pose_mano" / f"{f:06d}.txt") for f in range(F)])


def test_object_pose_and_units(converted):
    out, _ = converted
    layout = DatasetLayout(out)
    seq = read_sequence(layout.sequence("subject1_h1_0"))
    obj = load_object(layout.object_dir("book"))
    np.testing.assert_allclose(obj.verts, box_corners(*BOX_M))  # metres, as written
    assert obj.num_parts == 1
    posed = obj.pose(seq.object_arti, seq.object_rot, seq.object_trans)
    for f in (1, F // 2, F - 1):
        M = object_pose(f / (F - 1))
        want = box_corners(*BOX_M) @ M[:3, :3].T + M[:3, 3]
        np.testing.assert_allclose(posed[f], want, atol=1e-6)
    np.testing.assert_allclose(seq.object_arti, 0.0)


def test_millimetre_mesh_is_detected(mano_dir, tmp_path):
    data, objects = write_h2o_fixture(tmp_path, {"subject2_ego": [("o1", 0, "lotion")]},
                                      num_frames=F, mesh_scale=1000.0)
    convert_h2o(data, mano_dir, objects, tmp_path / "out", seq_only=True, progress=False)
    obj = load_object(tmp_path / "out" / "objects" / "lotion")
    np.testing.assert_allclose(obj.verts, box_corners(*BOX_M), atol=1e-9)


def test_hands_and_valid_flags(h2o, converted, mano_dir):
    out, _ = converted
    seq = read_sequence(DatasetLayout(out).sequence("subject1_h1_0"))
    rows = _hand_rows(h2o, "subject1_ego", "h1", 0)
    assert rows.shape == (F, 124)
    for k, side in enumerate(("left", "right")):
        b = rows[:, 62 * k:62 * (k + 1)]
        model = load_mano(mano_dir / f"MANO_{side.upper()}.pkl", flat_hand_mean=True,
                          fix_left_shapedirs=False)
        want = model.forward(b[:, 4:7], b[:, 7:52], b[:, 52:62], b[:, 1:4]).vertices
        np.testing.assert_allclose(getattr(seq, f"{side}_verts"), want, atol=1e-9)
        np.testing.assert_array_equal(getattr(seq, f"{side}_valid"), b[:, 0] != 0)
    assert not seq.left_valid[0] and seq.left_valid[1] and seq.right_valid.all()


def test_frames_images_and_intrinsics(converted):
    out, info = converted
    layout = DatasetLayout(out)
    name = "subject4_k1_0"
    assert info.frames[name] == list(range(1, F))  # frame 0 shows no object (class 0)
    for f in (1, F - 1):
        rgb = np.asarray(Image.open(layout.image(name, f))).reshape(-1, 3).mean(axis=0)
        np.testing.assert_allclose(rgb, image_colour(f), atol=4)
        mask = np.asarray(Image.open(layout.mask(name, f)))
        assert mask.shape == (OUT_SIZE[1], OUT_SIZE[0]) and (mask == 255).any()
    seq = read_sequence(layout.sequence(name))
    s = OUT_SIZE[0] / 64
    np.testing.assert_allclose(seq.K[0, 0], fixture_K()[0, 0] * s)
    np.testing.assert_array_equal(seq.image_size, OUT_SIZE)


def test_splits_and_dataset(converted):
    out, _ = converted
    info = read_dataset_info(out)
    assert info.splits == {"train": ["subject1_h1_0"], "val": ["subject3_k2_1"],
                           "test": ["subject4_k1_0"]}
    assert h2o_split(4, "h1") == "test" and h2o_split(3, "h1") == "train"
    assert info.source == "h2o" and info.objects == {"book": "objects/book", "milk": "objects/milk"}
    layout = DatasetLayout(out)
    for name in info.sequences():
        seq = read_sequence(layout.sequence(name))
        labels = read_labels(layout.labels(name))
        assert labels.right_contact.shape == (seq.num_frames, 778)
        assert labels.right_contact.any()
        assert not labels.left_contact[~seq.left_valid].any()


def test_object_track_fills_missing_frames():
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, 0, 3] = [0, 1, 2, 3]
    cls, valid, filled = object_track(np.array([0, 5, 5, 2]), poses, np.array([True, True, True, True]))
    assert cls == 5 and valid.tolist() == [False, True, True, False]
    np.testing.assert_allclose(filled[:, 0, 3], [1, 1, 2, 2])
    with pytest.raises(ValueError):
        object_track(np.zeros(3, int), poses[:3], np.ones(3, bool))


def test_cli_errors_are_one_line(h2o, mano_dir, tmp_path, capsys):
    rc = main(["convert", "h2o", "--root", str(tmp_path / "nope"), "--objects", str(h2o[1]),
               "--mano-dir", str(mano_dir), "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "nope" in err
    data, objects = write_h2o_fixture(tmp_path / "bad", {"subject1_ego": [("h1", 0, "book")]}, num_frames=F)
    bad = data / "subject1_ego/h1/0/cam4/hand_pose_mano/000007.txt"
    bad.write_text(" ".join(["0.1"] * 123) + "\n")
    rc = main(["convert", "h2o", "--root", str(data), "--objects", str(objects), "--mano-dir",
               str(mano_dir), "--out", str(tmp_path / "o"), "--label-backend", "reference",
               "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0
    assert "000007.txt" in err and "123 values" in err and "124" in err
    assert not (tmp_path / "o" / "sequences").exists()


def test_readme_capitalized_folders_are_accepted(mano_dir, tmp_path):
    data, objects = write_h2o_fixture(tmp_path, {"subject2_ego": [("o1", 0, "book")]}, num_frames=F)
    cam = data / "subject2_ego/o1/0/cam4"
    (cam / "hand_pose_mano").rename(cam / "hand_pose_MANO")
    (cam / "obj_pose_rt").rename(cam / "obj_pose_RT")
    files = convert_h2o(data, mano_dir, objects, tmp_path / "out", seq_only=True, progress=False)
    assert read_sequence(files[0]).num_frames == F
