"""Sequence files: round trip, frame selection, and one-line errors for every bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from egophi.sim.core.errors import InputError
from egophi.sim.core.fileio import save_npz
from egophi.sim.formats.sequence import Sequence, read_sequence, validate_sequence, write_sequence

F, VL, VR = 5, 12, 9


def _arrays(rng=None) -> dict[str, np.ndarray]:
    rng = rng or np.random.default_rng(0)
    w2c = np.tile(np.eye(4), (F, 1, 1))
    w2c[:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(F, 3))).as_matrix()
    w2c[:, :3, 3] = rng.normal(size=(F, 3))
    return {
        "object": np.asarray("box_lid"),
        "object_arti": rng.uniform(0, 1, F),
        "object_rot": rng.normal(size=(F, 3)),
        "object_trans": rng.normal(size=(F, 3)),
        "left_verts": rng.normal(size=(F, VL, 3)).astype(np.float32),
        "right_verts": rng.normal(size=(F, VR, 3)),
        "left_faces": rng.integers(0, VL, size=(20, 3)),
        "right_faces": rng.integers(0, VR, size=(14, 3)).astype(np.int32),
        "left_valid": np.array([True, True, False, True, True]),
        "right_valid": np.ones(F, bool),
        "K": np.array([[300.0, 0, 112], [0, 300, 112], [0, 0, 1]]),
        "image_size": np.array([224, 224]),
        "world2cam": w2c,
    }


def _write(path, **changes):
    arrays = _arrays()
    arrays.update(changes)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    save_npz(path, **arrays)
    return path


def test_round_trip(tmp_path):
    arrays = _arrays()
    seq = read_sequence(_write(tmp_path / "s01.npz"))
    assert seq.name == "s01" and seq.path == str(tmp_path / "s01.npz")
    assert seq.num_frames == F and seq.object == "box_lid"
    for key, want in arrays.items():
        if key == "object":
            continue
        got = getattr(seq, key)
        np.testing.assert_array_equal(got, want, err_msg=key)
    assert seq.left_verts.dtype == np.float64 and seq.right_faces.dtype == np.int64
    out = write_sequence(tmp_path / "copy.npz", seq)
    again = read_sequence(out)
    for key in arrays:
        np.testing.assert_array_equal(np.asarray(getattr(again, key)), np.asarray(getattr(seq, key)))
    write_sequence(tmp_path / "z.npz", seq, compress=True)
    np.testing.assert_array_equal(read_sequence(tmp_path / "z.npz").right_verts, seq.right_verts)


def test_optional_keys_default(tmp_path):
    seq = read_sequence(_write(tmp_path / "s.npz", left_valid=None, right_valid=None, K=None,
                               image_size=None, world2cam=None))
    assert seq.left_valid.dtype == bool and seq.left_valid.all() and seq.right_valid.shape == (F,)
    assert seq.K is None and seq.image_size is None and seq.world2cam is None
    direct = Sequence(**{k: v for k, v in _arrays().items()
                         if k not in ("left_valid", "right_valid", "K", "image_size", "world2cam")})
    assert direct.left_valid.all() and direct.num_frames == F
    assert validate_sequence(direct).object_arti.dtype == np.float64


def test_slice_and_select(tmp_path):
    seq = read_sequence(_write(tmp_path / "s.npz"))
    sub = seq.slice(1, 4)
    assert sub.num_frames == 3 and sub.name == "s"
    np.testing.assert_array_equal(sub.left_verts, seq.left_verts[1:4])
    np.testing.assert_array_equal(sub.world2cam, seq.world2cam[1:4])
    np.testing.assert_array_equal(sub.left_valid, seq.left_valid[1:4])
    np.testing.assert_array_equal(sub.left_faces, seq.left_faces)  # topology is not per frame
    np.testing.assert_array_equal(sub.K, seq.K)
    pick = seq.select([4, 0])
    np.testing.assert_array_equal(pick.object_arti, seq.object_arti[[4, 0]])
    masked = seq.select(seq.left_valid)
    assert masked.num_frames == 4 and masked.left_valid.all()
    with pytest.raises(ValueError):
        seq.slice(3, 3)
    with pytest.raises(IndexError):
        seq.select([F])


@pytest.mark.parametrize("changes, message", [
    ({"left_verts": np.zeros((4, 778))},
     r"s\.npz: key 'left_verts' has shape \(4, 778\) but expected \(F, V, 3\)$"),
    ({"object_rot": np.zeros((F, 4))}, r"key 'object_rot' has shape \(5, 4\) but expected \(F, 3\)"),
    ({"right_verts": np.zeros((F + 1, VR, 3))}, r"key 'right_verts' has 6 frames but 'object_arti' has 5"),
    ({"right_faces": np.array([[0, 1, VR]])}, rf"key 'right_faces' has vertex index {VR} outside 0\.\.{VR - 1}"),
    ({"left_faces": np.array([[0, -1, 2]])}, r"key 'left_faces' has vertex index -1"),
    ({"left_faces": np.zeros((3, 3))}, r"key 'left_faces' has dtype float64 but expected an integer"),
    ({"object_arti": np.zeros(0), "object_rot": np.zeros((0, 3)), "object_trans": np.zeros((0, 3))},
     r"key 'object_arti' has 0 frames"),
    ({"object_trans": np.full((F, 3), np.inf)}, r"key 'object_trans' is not finite in frame 0"),
    ({"object": np.asarray("")}, r"key 'object' is empty"),
    ({"object": np.zeros(2)}, r"key 'object' must be a string"),
    ({"left_valid": np.ones(F - 1, bool)}, r"key 'left_valid' has shape \(4,\) but expected \(5,\)"),
    ({"image_size": None}, r"key 'K' is given without 'image_size'"),
    ({"K": np.zeros((3, 3))}, r"key 'K' must be finite intrinsics"),
    ({"world2cam": np.tile(2 * np.eye(4), (F, 1, 1))}, r"key 'world2cam' is not a rigid transform in frame 0"),
    ({"right_faces": None}, r"missing key 'right_faces'"),
    ({"object_arti": None}, r"missing key 'object_arti'"),
])
def test_validation_errors(tmp_path, changes, message):
    path = _write(tmp_path / "s.npz", **changes)
    with pytest.raises(InputError, match=message) as e:
        read_sequence(path)
    assert "\n" not in str(e.value) and str(path) in str(e.value)


def test_nan_allowed_only_in_invalid_frames(tmp_path):
    verts = _arrays()["left_verts"]
    verts[2, 3] = np.nan  # frame 2 is invalid in left_valid
    seq = read_sequence(_write(tmp_path / "ok.npz", left_verts=verts))
    assert np.isnan(seq.left_verts[2, 3]).all()
    verts[3, 0, 1] = np.nan  # frame 3 is valid
    with pytest.raises(InputError, match=r"key 'left_verts' is not finite in valid frame 3 \(1 frames; "
                                         r"mark them invalid in 'left_valid'"):
        read_sequence(_write(tmp_path / "bad.npz", left_verts=verts))


def test_truncated_and_missing_files(tmp_path):
    path = _write(tmp_path / "s.npz")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"s\.npz: not a readable \.npz file"):
        read_sequence(path)
    with pytest.raises(InputError, match="file not found"):
        read_sequence(tmp_path / "nope.npz")


def test_unknown_key_warns(tmp_path):
    with pytest.warns(UserWarning, match="unknown key 'left_pose' ignored"):
        seq = read_sequence(_write(tmp_path / "s.npz", left_pose=np.zeros((F, 48))))
    assert not hasattr(seq, "left_pose")


def test_write_rejects_invalid_sequence_and_leaves_no_file(tmp_path):
    seq = read_sequence(_write(tmp_path / "s.npz"))
    bad = seq.replace(right_verts=seq.right_verts[:, :, :2])
    with pytest.raises(InputError, match=r"out\.npz: key 'right_verts' has shape \(5, 9, 2\)"):
        write_sequence(tmp_path / "out.npz", bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.npz"]
    with pytest.raises(InputError, match=r"mem\.npz: key 'right_verts'"):
        validate_sequence(bad, path="mem.npz")
