"""ARCTIC converter on a fixture download in ARCTIC's exact layout (labels: `reference` backend).

What is shown: millimetres → metres (object translation and template), world → ego camera
(a known world point lands on the optical axis; hands and object agree with an independent
computation), articulation of the top part, the image-index offset, the egocentric split rules,
a dataset the readers accept, resumability, and one-line CLI errors with exit status 2.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from egophi.sim.cli import main
from egophi.sim.core.errors import InputError
from egophi.sim.datasets.arctic import convert_arctic
from egophi.sim.datasets.arctic_files import ego_frames
from egophi.sim.datasets.fixtures.arctic import (
    SIZE,
    fixture_K,
    image_colour,
    read_pickled,
    write_arctic_fixture,
)
from egophi.sim.datasets.fixtures.mano import write_mano_fixture
from egophi.sim.datasets.silhouette import distort_points, rasterize_silhouette
from egophi.sim.formats.dataset import DatasetLayout, read_dataset_info
from egophi.sim.formats.labels import read_labels
from egophi.sim.formats.sequence import read_sequence
from egophi.sim.hands.mano import load_mano
from egophi.sim.objects.load import load_object

F = 26
OFFSETS = {"s01": 1, "s03": 1, "s05": 3}
OUT_SIZE = (28, 20)
SEQS = {"s01": ["box_grab_01"], "s03": ["box_use_02"], "s05": ["box_use_01"]}


@pytest.fixture(scope="module")
def mano_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("mano")
    write_mano_fixture(d / "MANO_RIGHT.pkl", "right")
    write_mano_fixture(d / "MANO_LEFT.pkl", "left")
    return d


@pytest.fixture(scope="module")
def arctic(tmp_path_factory):
    return write_arctic_fixture(tmp_path_factory.mktemp("dl"), SEQS, num_frames=F, ioi_offset=OFFSETS)


@pytest.fixture(scope="module")
def converted(arctic, mano_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    info = convert_arctic(arctic, mano_dir, out, image_size=OUT_SIZE, label_backend="reference",
                          progress=False)
    return out, info


def _raw(arctic, sid, name):
    base = arctic / "raw_seqs" / sid / name
    return (read_pickled(f"{base}.mano.npy"), np.load(f"{base}.object.npy"),
            read_pickled(f"{base}.egocam.dist.npy"))


def test_world_point_lands_in_camera_frame(arctic, converted):
    out, _ = converted
    seq = read_sequence(DatasetLayout(out).sequence("s01_box_grab_01"))
    _, obj, ego = _raw(arctic, "s01", "box_grab_01")
    R, T = ego["R_k_cam_np"], ego["T_k_cam_np"][..., 0]
    # The fixture camera looks at the object origin: it ends on the optical axis, in metres.
    np.testing.assert_allclose(seq.object_trans[:, :2], 0.0, atol=1e-6)
    dist = np.linalg.norm([0.05 * np.cos(np.linspace(0, 1, F)), np.full(F, -0.35), np.full(F, 0.28)], axis=0)
    np.testing.assert_allclose(seq.object_trans[:, 2], dist, atol=1e-5)
    # General rule: x_cam = R x_world + T with the translation converted from mm.
    want = np.einsum("fij,fj->fi", R, obj[:, 4:7] * 1e-3) + T
    np.testing.assert_allclose(seq.object_trans, want, atol=1e-6)
    np.testing.assert_allclose(seq.world2cam, np.tile(np.eye(4), (F, 1, 1)))


def test_template_units_and_articulation_of_the_top_part(arctic, converted):
    out, _ = converted
    layout = DatasetLayout(out)
    seq = read_sequence(layout.sequence("s01_box_grab_01"))
    obj = load_object(layout.object_dir("box"))
    raw_mm = np.array([[float(x) for x in line.split()[1:]] for line in
                       (arctic / "meta/object_vtemplates/box/mesh.obj").read_text().splitlines()
                       if line.startswith("v ")])
    np.testing.assert_allclose(obj.verts, raw_mm * 1e-3)
    parts = json.loads((arctic / "meta/object_vtemplates/box/parts.json").read_text())
    top, bottom = parts.index(0), parts.index(1)
    _, params, ego = _raw(arctic, "s01", "box_grab_01")
    R, T = ego["R_k_cam_np"], ego["T_k_cam_np"][..., 0]
    posed = obj.pose(seq.object_arti, seq.object_rot, seq.object_trans)
    for f in (0, F // 2, F - 1):
        arti, rot, trans = params[f, 0], params[f, 1:4], params[f, 4:7] * 1e-3
        lid = Rotation.from_rotvec([0.0, 0.0, -arti]).apply(raw_mm[top] * 1e-3)  # about -z
        for v_obj, vid in ((lid, top), (raw_mm[bottom] * 1e-3, bottom)):
            world = Rotation.from_rotvec(rot).apply(v_obj) + trans
            np.testing.assert_allclose(posed[f, vid], R[f] @ world + T[f], atol=1e-6)
    assert params[-1, 0] > 0.9  # the lid really turned: the test above would catch a dropped arti


def test_hands_match_mano_in_the_camera_frame(arctic, converted, mano_dir):
    out, _ = converted
    seq = read_sequence(DatasetLayout(out).sequence("s01_box_grab_01"))
    mano, _, ego = _raw(arctic, "s01", "box_grab_01")
    R, T = ego["R_k_cam_np"], ego["T_k_cam_np"][..., 0]
    for side in ("left", "right"):
        model = load_mano(mano_dir / f"MANO_{side.upper()}.pkl", use_pca=False, flat_hand_mean=False)
        d = mano[side]
        world = model.forward(d["rot"], d["pose"], np.tile(d["shape"], (F, 1)), d["trans"]).vertices
        want = np.einsum("fij,fvj->fvi", R, world) + T[:, None]
        np.testing.assert_allclose(getattr(seq, f"{side}_verts"), want, atol=1e-9)
        np.testing.assert_array_equal(getattr(seq, f"{side}_faces"), model.faces)


def test_image_offset_and_protocol_frames(converted):
    out, info = converted
    layout = DatasetLayout(out)
    for sid, name in (("s01", "s01_box_grab_01"), ("s05", "s05_box_use_01")):
        off = OFFSETS[sid]
        want = [i - off for i in range(10, F - 10)]  # ARCTIC: image indices 10 .. F-11
        assert info.frames[name] == want == ego_frames(F, off)
        for f in (want[0], want[-1]):
            rgb = np.asarray(Image.open(layout.image(name, f))).reshape(-1, 3).mean(axis=0)
            np.testing.assert_allclose(rgb, image_colour(f + off), atol=4)
            assert not np.allclose(rgb, image_colour(f), atol=4)
        assert not layout.image(name, want[0] - 1).exists()
        assert not layout.image(name, want[-1] + 1).exists()


def test_split_rules(converted):
    _, info = converted
    assert info.splits["test"] == ["s05_box_use_01"]
    assert info.splits["train"] == ["s01_box_grab_01"]
    assert info.splits["val"] == []
    assert all("s03" not in s for s in info.sequences())


def test_dataset_is_readable_and_labelled(converted):
    out, _ = converted
    info = read_dataset_info(out)
    layout = DatasetLayout(out)
    assert info.source == "arctic" and info.objects == {"box": "objects/box"}
    assert info.image_size == list(OUT_SIZE)
    assert "distortion" in info.extra and "ignored" in info.extra["distortion"]["projection"]
    for name in info.sequences():
        seq = read_sequence(layout.sequence(name))
        assert seq.object == "objects/box" and seq.num_frames == F
        np.testing.assert_array_equal(seq.image_size, OUT_SIZE)
        sx = OUT_SIZE[0] / SIZE[0]
        K0 = fixture_K()
        np.testing.assert_allclose(seq.K[0, 0], K0[0, 0] * sx)
        np.testing.assert_allclose(seq.K[0, 2], sx * (K0[0, 2] + 0.5) - 0.5)
        labels = read_labels(layout.labels(name))
        assert labels.right_contact.shape == (F, 778)
        assert labels.right_contact.any(), "the fixture's right hand touches the box"
        assert labels.meta["backend"] == "reference"
        np.testing.assert_allclose(labels.object_force.sum(axis=1), -labels.right_force.sum(axis=1)
                                   - labels.left_force.sum(axis=1), rtol=1e-5, atol=1e-3)
        for f in info.frames[name]:
            mask = np.asarray(Image.open(layout.mask(name, f)))
            assert mask.shape == (OUT_SIZE[1], OUT_SIZE[0]) and set(np.unique(mask)) <= {0, 255}
            # The projected object origin lies inside the silhouette.
            u, v = (seq.K @ seq.object_trans[f])[:2] / seq.object_trans[f, 2]
            assert mask[int(round(v)), int(round(u))] == 255
            assert Image.open(layout.image(name, f)).size == OUT_SIZE


def test_resume_skips_finished_sequences(arctic, mano_dir, converted):
    out, info = converted
    layout = DatasetLayout(out)
    stamp = layout.labels("s01_box_grab_01").stat().st_mtime_ns
    again = convert_arctic(arctic, mano_dir, out, image_size=OUT_SIZE, label_backend="reference",
                           progress=False)
    assert layout.labels("s01_box_grab_01").stat().st_mtime_ns == stamp
    assert again.splits == info.splits and again.frames == info.frames


def test_seq_only_writes_sequences_in_source_pixels(arctic, mano_dir, tmp_path):
    files = convert_arctic(arctic, mano_dir, tmp_path, sequences=["s05/box_use_01"], seq_only=True,
                           progress=False)
    assert [p.name for p in files] == ["s05_box_use_01.npz"]
    seq = read_sequence(files[0])
    np.testing.assert_allclose(seq.K, fixture_K())
    np.testing.assert_array_equal(seq.image_size, SIZE)
    assert not (tmp_path / "labels").exists() and not (tmp_path / "dataset.json").exists()
    assert (tmp_path / "objects" / "box" / "mesh.obj").is_file()


def test_rasterizer_and_distortion_kernels():
    K = np.array([[10.0, 0, 4.5], [0, 10.0, 4.5], [0, 0, 1]])
    # A quad spanning pixel centres 2..6 in x and 3..5 in y at depth 1 (corners 0.45 px beyond).
    z = 1.0
    x0, x1, y0, y1 = (1.55 - 4.5) / 10, (6.45 - 4.5) / 10, (2.55 - 4.5) / 10, (5.45 - 4.5) / 10
    pts = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
    mask = rasterize_silhouette(pts, np.array([[0, 1, 2], [0, 2, 3]]), K, (10, 10))
    want = np.zeros((10, 10), bool)
    want[3:6, 2:7] = True
    np.testing.assert_array_equal(mask, want)
    behind = pts * [1, 1, -1]
    assert not rasterize_silhouette(behind, np.array([[0, 1, 2]]), K, (10, 10)).any()
    p = np.array([[0.1, -0.2, 2.0]])
    np.testing.assert_allclose(distort_points(p, np.zeros(8)), p)
    k1 = 0.5
    r2 = 0.05 ** 2 + 0.1 ** 2
    np.testing.assert_allclose(distort_points(p, [k1, 0, 0, 0, 0, 0, 0, 0]),
                               [[0.1 * (1 + k1 * r2), -0.2 * (1 + k1 * r2), 2.0]])


def test_cli_errors_are_one_line(arctic, mano_dir, tmp_path, capsys):
    rc = main(["convert", "arctic", "--root", str(tmp_path / "nope"), "--mano-dir", str(mano_dir),
               "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "nope" in err and "not found" in err
    bad = write_arctic_fixture(tmp_path / "bad", {"s01": ["box_grab_01"]}, num_frames=F)
    np.save(bad / "raw_seqs/s01/box_grab_01.object.npy", np.zeros((F, 6)))
    rc = main(["convert", "arctic", "--root", str(bad), "--mano-dir", str(mano_dir),
               "--out", str(tmp_path / "o"), "--label-backend", "reference", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0
    assert "box_grab_01.object.npy" in err and "(26, 6)" in err and "(F, 7)" in err.replace("26", "F")
    assert not (tmp_path / "o" / "sequences").exists()  # nothing half-written
    with pytest.raises(InputError, match="image-size"):
        convert_arctic(arctic, mano_dir, tmp_path / "o2", image_size=(0, 10), progress=False)


def test_one_scene_per_object_is_built_and_reused(arctic, mano_dir, tmp_path, monkeypatch):
    import egophi.sim.label.compute as labels_mod
    import egophi.sim.scene.build as scene_mod

    built, seen = [], []
    real = labels_mod.compute_labels

    def fake_build(obj, out_dir, **kw):
        built.append((obj, str(out_dir), kw.get("hands")))
        return "scene"

    def fake_labels(seq, scene, backend="mjx", **kw):
        seen.append((scene, backend))
        return real(seq, None, backend="reference", **kw)

    monkeypatch.setattr(scene_mod, "build_scene", fake_build)
    monkeypatch.setattr(labels_mod, "compute_labels", fake_labels)
    convert_arctic(arctic, mano_dir, tmp_path, image_size=OUT_SIZE, label_backend="mjx", progress=False)
    assert len(built) == 1 and built[0][0].endswith("objects/box") and built[0][1].endswith(".scenes/box")
    assert built[0][2] == str(mano_dir)
    assert seen == [("scene", "mjx"), ("scene", "mjx")]  # two box sequences, one scene


def test_cpu_backend_end_to_end(arctic, mano_dir, tmp_path):
    """`cpu` labels the converted sequence without a scene (none is built)."""
    info = convert_arctic(arctic, mano_dir, tmp_path, sequences=["box_grab_01"], image_size=OUT_SIZE,
                          label_backend="cpu", progress=False)
    labels = read_labels(DatasetLayout(tmp_path).labels("s01_box_grab_01"))
    assert labels.meta["backend"] == "cpu" and labels.right_contact.any()
    assert not (tmp_path / ".scenes").exists() and info.splits["train"] == ["s01_box_grab_01"]
    assert read_dataset_info(tmp_path).extra["label_backend"] == "cpu"
