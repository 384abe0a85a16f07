"""`egophi-sim synth`: grasp optimization, a small dataset end to end, splits, resume, errors.

The dataset test labels with `--label-backend reference` (exact, no MJX compile on a 2-core CI).
"""

import json

import numpy as np
import pytest
from PIL import Image, ImageDraw

from egophi.sim.cli import main

MAX_P99_DEPTH_MM = 5.0
IOU_MIN = 0.90
FRAMES, SEQS = 8, 2


def rasterize(uv: np.ndarray, faces: np.ndarray, size, ss: int = 4) -> np.ndarray:
    """(H,W) bool: pixels at least half covered by projected triangles (as in test_render)."""
    img = Image.new("L", (size[0] * ss, size[1] * ss), 0)
    draw = ImageDraw.Draw(img)
    for tri in (uv[faces] + 0.5) * ss - 0.5:
        draw.polygon([tuple(p) for p in tri], fill=255)
    cov = np.asarray(img, np.float64).reshape(size[1], ss, size[0], ss).mean(axis=(1, 3)) / 255
    return cov >= 0.5


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "ds"
    rc = main(["synth", "--objects", "box_lid", "--sequences", str(SEQS), "--frames", str(FRAMES),
               "--out", str(out), "--label-backend", "reference", "--iters", "150", "--seed", "1",
               "--no-progress"])
    assert rc == 0
    return out


def test_layout_and_images(dataset):
    from egophi.sim.formats.dataset import DatasetLayout, read_dataset_info

    info = read_dataset_info(dataset)
    layout = DatasetLayout(dataset)
    names = info.sequences()
    assert len(names) == SEQS
    for name in names:
        for f in range(FRAMES):
            img = np.asarray(Image.open(layout.image(name, f)))
            mask = np.asarray(Image.open(layout.mask(name, f)))
            assert img.shape == (224, 224, 3) and mask.shape == (224, 224)
            assert img.std() > 10, "blank image"
            assert set(np.unique(mask)) <= {0, 255}
    assert info.K is not None and info.image_size == [224, 224]


def test_mask_matches_projected_object(dataset):
    """The stored object mask covers the projected object (camera stored in the sequence)."""
    from egophi.sim.core.camera import project, transform_points
    from egophi.sim.formats.dataset import DatasetLayout, read_dataset_info
    from egophi.sim.formats.sequence import read_sequence
    from egophi.sim.objects.load import load_object

    info = read_dataset_info(dataset)
    layout = DatasetLayout(dataset)
    name = info.sequences()[0]
    seq = read_sequence(layout.sequence(name))
    obj = load_object(seq.object)
    f = 0  # hands are still approaching: little occlusion
    verts = obj.pose(seq.object_arti[f:f + 1], seq.object_rot[f:f + 1], seq.object_trans[f:f + 1])[0]
    uv = project(transform_points(seq.world2cam[f], verts), seq.K)
    raster = rasterize(uv, obj.faces, tuple(seq.image_size))
    mask = np.asarray(Image.open(layout.mask(name, f))) > 127
    hand = np.zeros_like(mask)
    for side in ("left", "right"):
        if getattr(seq, f"{side}_valid")[f]:
            huv = project(transform_points(seq.world2cam[f], getattr(seq, f"{side}_verts")[f]), seq.K)
            hand |= rasterize(huv, getattr(seq, f"{side}_faces"), tuple(seq.image_size))
    # Where a hand covers the object the mask is (correctly) empty: compare outside the hands.
    assert iou(mask & ~hand, raster & ~hand) >= IOU_MIN


def test_labels_contact_and_depth(dataset):
    from egophi.sim.formats.dataset import DatasetLayout, read_dataset_info
    from egophi.sim.formats.labels import read_labels

    info = read_dataset_info(dataset)
    layout = DatasetLayout(dataset)
    contact_frames, depths = [], []
    for name in info.sequences():
        labels = read_labels(layout.labels(name))
        assert labels.num_frames == FRAMES
        any_contact = np.zeros(FRAMES, bool)
        for side in ("left", "right"):
            _, contact, dist = labels.hand(side)
            any_contact |= contact.any(1)
            depths.append(-dist[np.isfinite(dist) & (dist < 0)])
        contact_frames.append(any_contact.mean())
        assert labels.object_contact.any()
        assert info.extra["sequences"][name]["touch_type"]
    assert np.mean(contact_frames) > 0.5, "most frames should have contact"
    depth = np.concatenate(depths)
    assert depth.size > 0
    assert 1e3 * np.percentile(depth, 99) <= MAX_P99_DEPTH_MM


def test_splits_consistent(dataset):
    from egophi.sim.formats.dataset import read_dataset_info

    info = read_dataset_info(dataset)
    names = [n for split in ("train", "val", "test") for n in info.splits[split]]
    assert sorted(names) == sorted(set(names)) == sorted(info.sequences())
    assert info.splits["ood"] == []


def test_split_rule_with_held_out_objects():
    from egophi.sim.synth.jobs import SynthJob, split_sequences

    jobs = [SynthJob(f"a_{i:04d}", "a", i, False) for i in range(10)]
    jobs += [SynthJob(f"b_{i:04d}", "b", i, False) for i in range(3)]
    jobs += [SynthJob(f"c_{i:04d}", "c", i, True) for i in range(4)]
    splits = split_sequences(jobs, seed=0)
    seen = [n for s in ("train", "val", "test") for n in splits[s]]
    assert len(seen) == len(set(seen)) == 13
    assert sorted(splits["ood"]) == [f"c_{i:04d}" for i in range(4)]
    assert not any(n.startswith("c_") for n in seen)
    assert len(splits["test"]) == 2 and len(splits["val"]) == 1  # a: 1 test 1 val, b: 1 test
    assert split_sequences(jobs, seed=0) == splits


def test_resume_skips_finished(dataset, capsys):
    from egophi.sim.formats.dataset import DatasetLayout

    layout = DatasetLayout(dataset)
    stamp = {p: p.stat().st_mtime_ns for p in (layout.root / "labels").iterdir()}
    rc = main(["synth", "--objects", "box_lid", "--sequences", str(SEQS), "--frames", str(FRAMES),
               "--out", str(dataset), "--label-backend", "reference", "--no-progress"])
    assert rc == 0
    assert {p: p.stat().st_mtime_ns for p in (layout.root / "labels").iterdir()} == stamp
    info = json.loads(layout.info_path.read_text())
    assert len(info["extra"]["sequences"]) == SEQS


def test_bad_object_is_one_line_error(tmp_path, capsys):
    rc = main(["synth", "--objects", "no_such_object", "--sequences", "1", "--frames", "2",
               "--out", str(tmp_path / "ds"), "--label-backend", "reference", "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("egophi-sim: error:") and "no_such_object" in err[0]
    assert not (tmp_path / "ds" / "dataset.json").exists()


def test_press_grasp_reaches_target_without_penetration():
    """One optimized press on the cube: the index pad reaches its target, hand stays outside."""
    from egophi.sim.hands.load import load_hand
    from egophi.sim.objects.load import load_object
    from egophi.sim.physics.reference import reference_query
    from egophi.sim.synth import grasp_optimize as grasp
    from egophi.sim.synth import grasp_plan, hand_rig

    obj = load_object("cube")
    hand = load_hand("builtin", "right")
    rig = hand_rig.build_rig(hand)
    rng = np.random.default_rng(0)
    verts = obj.pose(np.zeros(1), np.zeros((1, 3)), np.zeros((1, 3)))[0]
    samples = grasp_plan.sample_surface(rng, verts, obj.faces, obj.face_parts)
    plan = grasp_plan.plan_grasp(rng, rig, samples, "press", np.array([0.0, 1.0, 0.0]), max_depth=0.003)
    res = grasp.optimize_grasp(hand, rig, plan, samples, iters=150)  # same compile as the dataset
    assert res.anchor_error[hand_rig.FINGERS.index("index")] < 0.005
    posed = hand.forward(res.global_orient[None], grasp.model_pose(hand, rig.pose(res.q)[None]),
                         transl=res.transl[None]).vertices[0]
    dist = reference_query(posed, verts, obj.faces).dist
    assert -dist.min() <= 0.005  # deepest vertex at most 5 mm inside
    assert (dist < 0.0025).sum() >= 3  # in contact
    assert np.all(res.q >= rig.lower - 1e-9) and np.all(res.q <= rig.upper + 1e-9)


def test_interrupted_sequence_is_redone_identically(dataset):
    """A sequence without its label file (interrupted run) is regenerated, bit for bit."""
    import shutil

    from egophi.sim.core.fileio import load_npz
    from egophi.sim.formats.dataset import DatasetLayout, read_dataset_info

    layout = DatasetLayout(dataset)
    name = read_dataset_info(dataset).sequences()[-1]
    before = load_npz(layout.sequence(name))
    image_before = np.asarray(Image.open(layout.image(name, 3)))
    layout.labels(name).unlink()
    shutil.rmtree(layout.image(name, 0).parent)
    rc = main(["synth", "--objects", "box_lid", "--sequences", str(SEQS), "--frames", str(FRAMES),
               "--out", str(dataset), "--label-backend", "reference", "--iters", "150", "--seed", "1",
               "--no-progress"])
    assert rc == 0 and layout.labels(name).is_file()
    after = load_npz(layout.sequence(name))
    assert before.keys() == after.keys()
    for key in before:
        np.testing.assert_array_equal(before[key], after[key], err_msg=key)
    image_after = np.asarray(Image.open(layout.image(name, 3)))
    assert np.abs(image_after.astype(int) - image_before).mean() < 1.0


def test_workers_label_with_host_backends_bitwise(tmp_path):
    """With a host backend each worker labels its own sequence on its one process (`cpu`
    forks no pool inside the worker pool: its meta says one worker; no scene is built): the
    label arrays equal those the main process computes on every CPU, bit for bit."""
    from egophi.sim.datasets.writer import SceneCache
    from egophi.sim.formats.dataset import DatasetLayout, read_dataset_info
    from egophi.sim.formats.label_schema import ARRAY_KEYS
    from egophi.sim.formats.labels import read_labels
    from egophi.sim.formats.sequence import read_sequence

    out = tmp_path / "ds"
    rc = main(["synth", "--objects", "box_lid", "--sequences", "2", "--frames", "4", "--out",
               str(out), "--label-backend", "cpu", "--iters", "60", "--workers", "2",
               "--image-size", "64", "64", "--no-progress"])
    assert rc == 0
    layout = DatasetLayout(out)
    names = read_dataset_info(out).sequences()
    assert len(names) == 2
    for name in names:
        got = read_labels(layout.labels(name))
        want = SceneCache(out, "builtin").label(read_sequence(layout.sequence(name)), "box_lid",
                                                "cpu", workers=2)
        assert got.meta["backend"] == "cpu" and got.meta["workers"] == 1
        assert want.meta["workers"] == 2
        for key in ARRAY_KEYS:
            assert np.asarray(getattr(got, key)).tobytes() == \
                np.asarray(getattr(want, key)).tobytes(), (name, key)
    assert not (out / ".scenes").exists()
