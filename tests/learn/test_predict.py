"""predict / evaluate: documented outputs, and one-line errors (exit 2) on bad input."""

import json

import numpy as np
import pytest

from egophi.learn.cli import main
from egophi.learn.data.dataset import MESHES
from egophi.learn.train.fit import TrainConfig, fit
from egophi.sim.core.fileio import load_npz, save_npz


@pytest.fixture(scope="module")
def setup(tmp_path_factory, synthetic_dataset):
    root = tmp_path_factory.mktemp("predict")
    data = synthetic_dataset(2, 4)
    fit(TrainConfig(data=str(data), out=str(root / "run"), config="tiny", epochs=1, batch=2))
    seq = load_npz(data / "sequences" / "seq01.npz")  # camera-frame sequence
    hands = root / "hands.npz"
    save_npz(hands, left_verts=seq["left_verts"][0], right_verts=seq["right_verts"][0],
             left_valid=np.array(True), right_valid=np.array(True))
    K = root / "K.json"
    K.write_text(json.dumps({"K": seq["K"].tolist(), "image_size": seq["image_size"].tolist()}))
    return {"data": data, "ckpt": root / "run" / "checkpoint.pt", "hands": hands, "K": K,
            "image": data / "images" / "seq01" / "00000.jpg", "object": data / "objects" / "pebble",
            "root": root}


def _cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return rc, captured.err.strip().splitlines()


def _predict_args(s, out, **over):
    args = {"--checkpoint": s["ckpt"], "--image": s["image"], "--object": s["object"],
            "--hands": s["hands"], "--intrinsics": s["K"], "--out": out}
    args.update(over)
    return ["predict"] + [x for kv in args.items() for x in kv]


def test_predict_single_image(setup, tmp_path, capsys):
    out = tmp_path / "pred"
    rc, err = _cli(capsys, *_predict_args(setup, out), "--box", 20, 10, 70, 60, "--arti", 0.2)
    assert rc == 0, err
    pred = load_npz(out / "00000.npz")
    assert (out / "00000.png").stat().st_size > 1000
    scale = pred["force_scale"]
    for i, m in enumerate(MESHES):
        V = 162 if m == "object" else 42
        assert pred[f"{m}_contact"].shape == (V,) and pred[f"{m}_force"].shape == (V, 3)
        assert np.all((pred[f"{m}_contact"] >= 0) & (pred[f"{m}_contact"] <= 1))
        np.testing.assert_allclose(pred[f"{m}_force"], pred[f"{m}_force_normalized"] * scale[i], rtol=1e-5)
        assert pred[f"{m}_force_mag"].shape == (V,)
    R = pred["obj_rot"]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-4)
    assert pred["obj_verts"].shape == (162, 3) and pred["obj_trans_iters"].shape[1:] == (3,)
    assert pred["obj_rot_iters"].shape[0] == pred["obj_trans_iters"].shape[0] >= 1


def test_predict_split_and_evaluate(setup, tmp_path, capsys):
    out = tmp_path / "split"
    rc, err = _cli(capsys, "predict", "--checkpoint", setup["ckpt"], "--dataset", setup["data"],
                   "--split", "test", "--out", out, "--max-pictures", 1)
    assert rc == 0, err
    assert sorted(p.name for p in out.glob("*.npz")) == [f"seq01_{f:05d}.npz" for f in range(4)]
    assert len(list(out.glob("*.png"))) == 1
    report = tmp_path / "eval.json"
    rc, err = _cli(capsys, "evaluate", "--checkpoint", setup["ckpt"], "--data", setup["data"],
                   "--split", "test", "--out", report)
    assert rc == 0, err
    res = json.loads(report.read_text())
    assert set(res["results"]) == {"EgoPHI", "constant", "proximity", "oracle"} and res["frames"] == 4
    sec = res["seconds"]  # where an evaluation's time goes (the GPU runs' timeouts)
    assert min(sec.values()) >= 0 and sec["model"] > 0 and sec["baselines"] > 0
    assert sec["setup"] + sec["model"] + sec["baselines"] <= sec["total"] + 0.02
    model = res["results"]["EgoPHI"]
    for key in ("hand_force", "object_force", "hand_contact", "object_contact"):
        assert key in model
    assert {"mae_n", "rmse_n", "mae_x100", "rmse_x100", "viou"} <= set(model["hand_force"])
    assert len(model["mpv_mm"]) >= 1
    assert len(model["mpv_sym_mm"]) == len(model["mpv_mm"])
    assert all(s <= p + 1e-6 for s, p in zip(model["mpv_sym_mm"], model["mpv_mm"], strict=True))
    # The pose fit row: the refinement's iterations, then the fit.
    rc, err = _cli(capsys, "evaluate", "--checkpoint", setup["ckpt"], "--data", setup["data"],
                   "--split", "test", "--out", report, "--fit-pose", "--fit-iterations", 20,
                   "--no-proximity")
    assert rc == 0, err
    res = json.loads(report.read_text())["results"]
    assert set(res) == {"EgoPHI", "EgoPHI+fit", "constant"}
    assert res["EgoPHI+fit"]["mpv_mm"][:-1] == res["EgoPHI"]["mpv_mm"]
    assert len(res["EgoPHI+fit"]["mpv_mm"]) == len(res["EgoPHI"]["mpv_mm"]) + 1
    # Baselines alone, under the ground-truth pose.
    rc, err = _cli(capsys, "evaluate", "--data", setup["data"], "--split", "ood", "--out", report)
    assert rc == 0 and set(json.loads(report.read_text())["results"]) == {"constant", "proximity"}


def test_bad_inputs_exit_2_with_one_line(setup, tmp_path, capsys):
    out = tmp_path / "bad"
    not_image = tmp_path / "x.jpg"
    not_image.write_text("not an image")
    wrong = tmp_path / "wrong.npz"
    save_npz(wrong, left_verts=np.zeros((10, 3)), right_verts=np.zeros((42, 3)))
    no_key = tmp_path / "nokey.json"
    no_key.write_text(json.dumps({"K": np.eye(3).tolist()}))
    cases = [
        (_predict_args(setup, out, **{"--image": not_image}), "x.jpg"),
        (_predict_args(setup, out, **{"--hands": wrong}), "wrong.npz"),
        (_predict_args(setup, out, **{"--intrinsics": tmp_path / "missing.json"}), "missing.json"),
        (_predict_args(setup, out, **{"--intrinsics": no_key}), "image_size"),
        (["evaluate", "--checkpoint", setup["ckpt"], "--data", setup["data"], "--split", "nope"], "nope"),
        (["predict", "--checkpoint", tmp_path / "none.pt", "--dataset", setup["data"], "--out", out], "none.pt"),
        (["evaluate", "--data", setup["data"], "--fit-pose"], "--checkpoint"),
        (["evaluate", "--checkpoint", setup["ckpt"], "--data", setup["data"], "--fit-pose",
          "--fit-iterations", 0], "--fit-iterations"),
    ]
    for argv, needle in cases:
        rc, err = _cli(capsys, *argv)
        assert rc == 2, (argv, err)
        assert len(err) == 1 and needle in err[0] and err[0].startswith("egophi-learn"), err
    assert not out.exists()  # nothing half-written


def test_fit_pose_without_masks_names_the_file(setup, tmp_path, capsys):
    from egophi.learn.testing import write_synthetic_dataset

    data = tmp_path / "nomask"
    write_synthetic_dataset(data, num_sequences=2, num_frames=4, masks=False)
    out = tmp_path / "eval.json"
    rc, err = _cli(capsys, "evaluate", "--checkpoint", setup["ckpt"], "--data", data, "--split", "test",
                   "--fit-pose", "--no-proximity", "--out", out)
    assert rc == 2 and len(err) == 1 and "object mask not found" in err[0] and ".png" in err[0], err
    assert not out.exists()


def test_predict_with_pose_fit(setup, tmp_path, capsys):
    mask = setup["data"] / "masks" / "seq01" / "00000.png"
    out = tmp_path / "fit"
    rc, err = _cli(capsys, *_predict_args(setup, out), "--fit-pose", "--mask", mask, "--fit-iterations", 20)
    assert rc == 0, err
    pred = load_npz(out / "00000.npz")
    assert bool(pred["pose_fitted"])
    R, t = pred["obj_rot"], pred["obj_trans"]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-5)
    assert not np.allclose(R, pred["obj_rot_iters"][-1]) or not np.allclose(t, pred["obj_trans_iters"][-1])
    split = tmp_path / "split"
    rc, err = _cli(capsys, "predict", "--checkpoint", setup["ckpt"], "--dataset", setup["data"],
                   "--split", "test", "--out", split, "--max-pictures", 0, "--fit-pose",
                   "--fit-iterations", 10)
    assert rc == 0, err
    assert all(bool(load_npz(p)["pose_fitted"]) for p in split.glob("*.npz"))
    rc, err = _cli(capsys, *_predict_args(setup, tmp_path / "a"), "--fit-pose")
    assert rc == 2 and len(err) == 1 and "--mask" in err[0]
    rc, err = _cli(capsys, *_predict_args(setup, tmp_path / "b"), "--mask", mask)
    assert rc == 2 and len(err) == 1 and "--fit-pose" in err[0]
    rc, err = _cli(capsys, *_predict_args(setup, tmp_path / "c"), "--fit-pose", "--mask", tmp_path / "no.png")
    assert rc == 2 and len(err) == 1 and "no.png" in err[0]
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG\r\n not an image")
    rc, err = _cli(capsys, *_predict_args(setup, tmp_path / "d"), "--fit-pose", "--mask", broken)
    assert rc == 2 and len(err) == 1 and "broken.png" in err[0], err
    assert not any((tmp_path / d).exists() for d in "abcd")
