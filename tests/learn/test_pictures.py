"""Prediction pictures: which frames get one, and that a picture is written with both rows."""

import numpy as np
from PIL import Image

from egophi.learn.evaluate.pictures import (
    PictureInfo,
    model_description,
    render_prediction,
    spread_picks,
)


def _index(objects_and_lengths):
    index, objects = [], []
    for obj, seqs in objects_and_lengths:
        for s, frames in enumerate(seqs):
            index += [(f"{obj}_{s:04d}", f) for f in range(frames)]
            objects += [obj] * frames
    return index, objects


def test_pictures_spread_over_objects_sequences_and_frames():
    index, objects = _index([("box", [8, 8]), ("cube", [8, 8]), ("mug", [8])])
    picks = spread_picks(index, objects, 6)
    assert len(picks) == 6
    chosen = [index[i] for i in sorted(picks)]
    assert {objects[i] for i in picks} == {"box", "cube", "mug"}  # every object, not the first
    assert len({seq for seq, _ in chosen}) >= 4  # several sequences
    assert len({f for _, f in chosen}) >= 2 and 0 not in {f for _, f in chosen}  # not the first frames
    assert spread_picks(index, objects, 0) == set()
    assert spread_picks(index, objects, 1000) == set(range(len(index)))


def test_one_picture_per_object_first():
    index, objects = _index([("a", [4]), ("b", [4]), ("c", [4])])
    assert {objects[i] for i in spread_picks(index, objects, 3)} == {"a", "b", "c"}


def _frame(rng, V=30, VO=40):
    K = np.array([[200.0, 0, 112], [0, 200.0, 112], [0, 0, 1]])
    pred = {"K": K, "box": np.array([40.0, 40, 180, 180]), "obj_verts": rng.normal(0, 0.03, (VO, 3)) + [0, 0, 0.4]}
    for m, n in (("left", V), ("right", V), ("object", VO)):
        pred[f"{m}_contact"] = rng.uniform(0, 1, n)
        pred[f"{m}_force"] = rng.normal(0, 10, (n, 3))
    for side in ("left", "right"):
        pred[f"{side}_verts"] = rng.normal(0, 0.03, (V, 3)) + [0.05, 0, 0.4]
    pred["left_valid"] = np.asarray(False)
    pred["right_valid"] = np.asarray(True)
    gt = {"obj_verts": pred["obj_verts"] + 0.01}
    for m, n in (("left", V), ("right", V), ("object", VO)):
        gt[f"{m}_contact"] = (rng.uniform(0, 1, n) > 0.8).astype(np.float32)
        gt[f"{m}_force_mag"] = gt[f"{m}_contact"] * 90.0
    return pred, gt


def test_render_prediction_writes_both_rows(tmp_path):
    rng = np.random.default_rng(0)
    pred, gt = _frame(rng)
    rgb = (rng.uniform(0, 255, (120, 160, 3))).astype(np.uint8)
    info = PictureInfo("box_0001", 3, "run/checkpoint.pt (config tiny, step 5)", "test")
    render_prediction(tmp_path / "a.png", pred, rgb, info, gt=gt)
    render_prediction(tmp_path / "b.png", pred, rgb, info)
    a, b = Image.open(tmp_path / "a.png"), Image.open(tmp_path / "b.png")
    assert a.size[0] == b.size[0] and a.size[1] > 1.6 * b.size[1]  # ground-truth row added


def test_model_description():
    ckpt = {"config": {"config": "tiny"}, "state": {"step": 150}}
    assert model_description("runs/demo/run/checkpoint.pt", ckpt) == "run/checkpoint.pt (config tiny, step 150)"
