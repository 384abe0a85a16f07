"""`egophi-sim show` and `show_frame`: a readable PNG of the expected size."""

import numpy as np
import pytest
from PIL import Image

from egophi.sim.cli import main
from egophi.sim.datasets.show import DPI, FIGSIZE, show_frame

EXPECTED_SIZE = (int(FIGSIZE[0] * DPI), int(FIGSIZE[1] * DPI))  # (W, H) = (1500, 520)


def _box(centre, half):
    import trimesh

    m = trimesh.creation.box(extents=2 * np.asarray(half, float))
    return np.asarray(m.vertices) + centre, np.asarray(m.faces)


def test_show_frame_size_and_content(tmp_path):
    from egophi.sim.core.camera import intrinsics

    K = intrinsics((224, 224))
    image = np.full((224, 224, 3), 90, np.uint8)
    ov, of = _box([0.0, 0.0, 0.4], [0.05, 0.04, 0.03])
    hv, hf = _box([0.0, -0.05, 0.37], [0.02, 0.01, 0.02])
    contact = np.zeros(len(hv), bool)
    contact[:4] = True
    force = np.zeros((len(hv), 3))
    force[:4] = [0.0, -3.0, 0.0]
    meshes = {"right": (hv, hf, contact, force),
              "object": (ov, of, np.ones(len(ov)), np.linalg.norm(force[:8], axis=1))}
    out = show_frame(image, K, meshes, tmp_path / "a.png", title="test")
    img = np.asarray(Image.open(out).convert("RGB"))
    assert (img.shape[1], img.shape[0]) == EXPECTED_SIZE
    assert img.std() > 20
    # The contact view paints red where contact is; the colour bar adds plasma colours.
    red = (img[..., 0] > 180) & (img[..., 1] < 80) & (img[..., 2] < 80)
    assert red.sum() > 50
    with pytest.raises(ValueError, match="must agree"):
        show_frame(image, K, {"bad": (hv, hf, contact[:3], force)}, tmp_path / "b.png")
    assert not (tmp_path / "b.png").exists()


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    """One-frame dataset written directly through the sequence / label / dataset APIs."""
    from egophi.sim.core.camera import intrinsics, look_at
    from egophi.sim.formats.dataset import DatasetInfo, DatasetLayout, write_dataset_info
    from egophi.sim.formats.labels import write_labels
    from egophi.sim.formats.sequence import Sequence, write_sequence
    from egophi.sim.hands.load import load_hand
    from egophi.sim.label.compute import compute_labels

    root = tmp_path_factory.mktemp("show") / "ds"
    layout = DatasetLayout(root)
    hands = {s: load_hand("builtin", s) for s in ("left", "right")}
    rest = {s: h.forward(np.zeros((1, 3)), np.zeros((1, 45))).vertices for s, h in hands.items()}
    # Right hand lowered onto the cube top (8 cm) so that it touches; left hand far away.
    right = rest["right"] - rest["right"][0].mean(0) + [0.0, 0.0, 0.08]
    right[..., 2] += 0.08 - right[0, :, 2].min() - 0.002
    left = rest["left"] + [0.0, 0.0, 1.0]
    K = intrinsics((224, 224))
    seq = Sequence(object="cube", object_arti=np.zeros(1), object_rot=np.zeros((1, 3)),
                   object_trans=np.zeros((1, 3)), left_verts=left, right_verts=right,
                   left_faces=hands["left"].faces, right_faces=hands["right"].faces,
                   left_valid=np.array([False]), right_valid=np.array([True]), K=K,
                   image_size=np.array([224, 224]),
                   world2cam=look_at([0.0, -0.3, 0.35], [0.0, 0.0, 0.05])[None], name="s0")
    write_sequence(layout.sequence("s0"), seq)
    write_labels(layout.labels("s0"), compute_labels(seq, None, backend="reference", progress=False))
    layout.image("s0", 0).parent.mkdir(parents=True)
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (224, 224, 3), dtype=np.uint8)).save(layout.image("s0", 0))
    write_dataset_info(root, DatasetInfo(name="ds", source="synth", objects={"cube": "builtin:cube"},
                                         splits={"train": ["s0"], "val": [], "test": [], "ood": []},
                                         K=K.tolist(), image_size=[224, 224]))
    return root


def test_show_cli(tiny_dataset, tmp_path):
    out = tmp_path / "frame.png"
    assert main(["show", "--dataset", str(tiny_dataset), "--sequence", "s0", "--frame", "0",
                 "--out", str(out)]) == 0
    img = np.asarray(Image.open(out).convert("RGB"))
    assert (img.shape[1], img.shape[0]) == EXPECTED_SIZE
    assert img.std() > 20


@pytest.mark.parametrize("args, needle", [(["--sequence", "nope"], "no sequence 'nope'"),
                                          (["--sequence", "s0", "--frame", "5"], "out of range")])
def test_show_cli_errors(tiny_dataset, tmp_path, capsys, args, needle):
    out = tmp_path / "x.png"
    rc = main(["show", "--dataset", str(tiny_dataset), "--out", str(out), *args])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]
    assert not out.exists()
