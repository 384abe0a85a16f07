"""Issue 17: the `small` recipe learns; curves, --max-seconds, best.pt, overrides, oracle row."""

import json

import numpy as np
import pytest
import torch

from egophi.learn.evaluate.evaluation import evaluate_split
from egophi.learn.model.config import loss_config, model_config
from egophi.learn.model.losses import contact_bce, magnitude_loss
from egophi.learn.train.fit import LRFactor, TrainConfig, fit, load_checkpoint, parse_overrides
from egophi.sim.core.errors import InputError


@pytest.fixture(scope="module")
def data(synthetic_dataset):
    return synthetic_dataset(3, 6)


def test_plain_bce_is_calibrated_and_balanced_is_not():
    """At a 5% positive rate the plain BCE's best constant probability is 0.05; the balanced
    BCE's is 0.5 (its implied positive weight N_neg / N_pos = 19 marks contact everywhere)."""
    target = torch.zeros(1, 100)
    target[0, :5] = 1.0
    valid = torch.ones(1, 1)
    best = {}
    for kind, cfg in (("plain", loss_config("small", pos_weight=1.0)),
                      ("balanced", loss_config("small", contact_bce="balanced")),
                      ("small", loss_config("small"))):
        grid = torch.linspace(-6, 6, 241)
        losses = [float(contact_bce(torch.full((1, 100), float(g)), target, valid, cfg)) for g in grid]
        best[kind] = float(torch.sigmoid(grid[int(np.argmin(losses))]))
    assert best["plain"] == pytest.approx(0.05, abs=0.01)
    assert best["balanced"] == pytest.approx(0.5, abs=0.01)
    assert best["small"] == pytest.approx(0.1 / 1.05, abs=0.01)  # pos_weight 2: odds doubled
    focal = loss_config("small", contact_bce="focal")
    easy = contact_bce(torch.full((1, 100), -5.0), target * 0, valid, focal)
    assert float(easy) < 1e-4  # well-classified negatives contribute ~nothing


def test_log_l1_force_loss_only_scores_contact_and_is_scale_free():
    cfg = loss_config("small", force_loss="log_l1")
    target = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    gt = torch.tensor([[0.02, 0.04, 0.0, 0.0]])
    valid = torch.ones(1, 1)
    wild = torch.tensor([[0.04, 0.02, 50.0, 1e-9]])  # non-contact entries are not scored
    a = magnitude_loss(wild, gt, target, valid, cfg)
    b = magnitude_loss(wild * torch.tensor([[100.0, 100.0, 1.0, 1.0]]), gt * 100, target, valid, cfg)
    assert float(a) == pytest.approx(np.log(2.0), rel=1e-5) and float(a) == pytest.approx(float(b), rel=1e-5)
    assert float(magnitude_loss(gt, gt, target, valid, cfg)) == 0.0


def test_rel_l1_force_loss_scores_zero_force_contact_and_is_scale_free():
    """rel_l1 is minimized by the median over ALL target contact vertices (zeros included, as
    the masked MAE counts them), not by the median of the positive ones as log_l1 is."""
    cfg = loss_config("small", force_loss="rel_l1")
    target = torch.tensor([[1.0, 1.0, 1.0, 1.0, 1.0, 0.0]])
    gt = torch.tensor([[0.0, 0.0, 0.0, 0.2, 0.4, 0.0]])   # median 0; positives' median 0.3
    valid = torch.ones(1, 1)
    grid = torch.linspace(0.0, 0.5, 51)
    losses = [float(magnitude_loss(torch.full((1, 6), float(g)), gt, target, valid, cfg)) for g in grid]
    assert float(grid[int(np.argmin(losses))]) == pytest.approx(0.0)
    a = magnitude_loss(torch.full((1, 6), 0.1), gt, target, valid, cfg)
    b = magnitude_loss(torch.full((1, 6), 10.0), gt * 100, target, valid, cfg)
    assert float(a) == pytest.approx(float(b), rel=1e-5)
    wild = torch.tensor([[0.0, 0.0, 0.0, 0.2, 0.4, 99.0]])  # the non-contact entry is not scored
    assert float(magnitude_loss(wild, gt, target, valid, cfg)) == 0.0


def test_priors_make_an_untrained_head_predict_the_statistics():
    """With the contact head's last layer zeroed, contact = train frequency and magnitude = the
    typical in-contact magnitude: the model starts at the constant baseline."""
    from egophi.learn.model.egophi import EgoPHI
    from egophi.learn.testing import synthetic_batch

    torch.manual_seed(0)
    model = EgoPHI(model_config("small", backbone_depth=1, object_force_prior="mesh")).eval()
    for head in (model.hand_head, model.object_head):
        for mlp in (head.contact, head.magnitude):
            torch.nn.init.zeros_(mlp[2].weight)
            torch.nn.init.zeros_(mlp[2].bias)
    batch = synthetic_batch(2, object_verts=50, hand_verts=30, seed=1)
    batch["image"] = torch.randn(2, 3, 128, 128)  # the small config's input size
    batch["contact_freq"] = {m: torch.rand(batch[f"{m}_contact"].shape[1]) * 0.5 + 0.01
                             for m in ("left", "right", "object")}
    batch["force_typical"] = {"left": 0.03, "right": 0.05, "object": 0.01}
    batch["rot_init"] = torch.eye(3)
    batch["force_mean"] = {m: torch.rand(batch[f"{m}_contact"].shape[1]) * 0.02
                           for m in ("left", "right", "object")}
    with torch.no_grad():
        out = model(batch)
    for m in ("left", "right", "object"):
        torch.testing.assert_close(out[m]["contact"], batch["contact_freq"][m].expand(2, -1),
                                   rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(out[m]["force_mag"],
                                   torch.full_like(out[m]["force_mag"], batch["force_typical"][m]))
    # The per-vertex object prior: the constant baseline's force, floored at 0.1 x typical.
    model.cfg = model.cfg.replace(object_force_prior="vertex")
    with torch.no_grad():
        mag = model(batch)["object"]["force_mag"]
    floor = torch.clamp_min(batch["force_mean"]["object"], 0.1 * 0.01)
    torch.testing.assert_close(mag, floor.expand(2, -1))
    del batch["force_typical"]
    with pytest.raises(ValueError, match="force_typical"):
        model(batch)


def test_pose_prior_starts_at_the_mean_rotation_on_the_box_ray():
    """With zeroed pose heads, iteration 0 returns R_0 = rot_init and the object centroid at
    the box-centre ray point whose depth is the mean depth of the hand vertices inside the box;
    without hand vertices in the box, at the hands' mean depth."""
    from egophi.learn.model.egophi import EgoPHI, project_points
    from egophi.learn.model.rotation6d import rotation_6d_to_matrix
    from egophi.learn.testing import synthetic_batch

    torch.manual_seed(0)
    model = EgoPHI(model_config("small", backbone_depth=1)).eval()
    for head in (model.head_rot, model.head_trans):
        torch.nn.init.zeros_(head.weight)
    batch = synthetic_batch(2, object_verts=50, hand_verts=30, seed=1)
    batch["image"] = torch.randn(2, 3, 128, 128)
    batch["contact_freq"] = {m: torch.full((batch[f"{m}_contact"].shape[1],), 0.1)
                             for m in ("left", "right", "object")}
    batch["force_typical"] = {"left": 0.03, "right": 0.05, "object": 0.01}
    batch["rot_init"] = rotation_6d_to_matrix(torch.randn(1, 6))[0]
    batch["force_mean"] = {m: torch.full((batch[f"{m}_contact"].shape[1],), 0.01)
                           for m in ("left", "right", "object")}
    K, box = batch["K"], batch["box"].clone()
    hands = torch.cat([batch["left_verts"], batch["right_verts"]], dim=1)
    uv = project_points(hands, K) + 0.5
    lo, hi = uv.min(dim=1).values, uv.max(dim=1).values
    box[0] = torch.cat([lo[0] - 1.0, hi[0] + 1.0])          # every hand vertex inside
    box[1] = torch.tensor([1e4, 1e4, 1e4 + 8.0, 1e4 + 8.0])  # none inside
    batch["box"] = box
    with torch.no_grad():
        out = model(batch)
    R = out["pose"][0]["R"]
    torch.testing.assert_close(R, batch["rot_init"].expand(2, 3, 3))
    centroid = out["pose"][0]["t"] + (R @ batch["obj_template"].mean(dim=1)[..., None])[..., 0]
    depth = torch.stack([hands[0, :, 2].mean(),
                         (batch["left_verts"][1].mean(0)[2] + batch["right_verts"][1].mean(0)[2]) / 2])
    torch.testing.assert_close(centroid[:, 2], depth)
    pix = project_points(centroid[:, None], K)[:, 0] + 0.5
    torch.testing.assert_close(pix, (box[:, :2] + box[:, 2:]) / 2, rtol=1e-5, atol=1e-3)
    del batch["rot_init"]
    with pytest.raises(ValueError, match="rot_init"):
        model(batch)


def test_rot_mean_statistic(data):
    from egophi.learn.data.data_stats import DatasetStats, chordal_mean, compute_stats
    from egophi.learn.data.dataset import EgoPHIDataset

    stats = compute_stats(data)
    train = EgoPHIDataset(data, "train", stats=stats)
    rots = np.stack([train[i]["obj_rot"] for i in range(len(train))])
    np.testing.assert_allclose(stats.rot_mean, chordal_mean(rots), atol=1e-5)
    np.testing.assert_allclose(stats.rot_mean @ stats.rot_mean.T, np.eye(3), atol=1e-5)
    raw = stats.to_json()
    np.testing.assert_allclose(DatasetStats.from_json(raw).rot_mean, stats.rot_mean)
    del raw["rot_mean"]  # statistics from before the field: identity
    np.testing.assert_allclose(DatasetStats.from_json(raw).rot_mean, np.eye(3))
    np.testing.assert_allclose(chordal_mean(rots[:1]), rots[0], atol=1e-5)


def test_overrides_and_schedule():
    model_changes, loss_changes = parse_overrides("contact_prior=false,pos_weight=3,contact_bce=focal")
    assert model_changes == {"contact_prior": False} and loss_changes == {"pos_weight": 3.0,
                                                                         "contact_bce": "focal"}
    for bad in ("nope=1", "contact_prior=maybe", "pos_weight"):
        with pytest.raises(InputError):
            parse_overrides(bad)
    f = LRFactor("cosine", total=100, warmup=10)
    assert f(0) == pytest.approx(0.1) and LRFactor("constant", 100, warmup=10)(9) == 1.0
    assert f(50) == pytest.approx(0.5, abs=0.01) and f(100) == pytest.approx(0.0, abs=1e-6)
    timed = LRFactor("cosine", total=10_000, max_seconds=10.0)
    timed.elapsed = 5.0
    assert timed(1) == pytest.approx(0.5, abs=0.01)  # half the time budget: half-way down


def test_max_seconds_val_every_curves_and_oracle(data, tmp_path, capsys):
    from egophi.learn.cli import main
    from egophi.learn.evaluate.plot import read_scalars

    run = tmp_path / "run"
    base = dict(data=str(data), out=str(run), config="small", epochs=1000, batch=2, lr=1e-3,
                val_every=2, log_every=1, threads=1)
    result = fit(TrainConfig(max_seconds=1e-3, **base))
    assert result.step == 1  # the budget ran out after the first step; resumable checkpoint
    resumed = fit(TrainConfig(max_steps=4, resume=True, **base))
    assert resumed.step == 4
    scalars = read_scalars(run)
    for tag in ("train/contact_bce", "train/pose_verts_it2", "train/grad_norm/total", "train/lr",
                "val/loss", "val/hand_force_mae_n", "val/mpv_mm_it0", "train/steps_per_s"):
        assert tag in scalars, tag
    assert list(scalars["val/loss"][0]) == [1, 2, 4]  # 1: the time budget stopped it there
    assert (run / "best.pt").is_file()
    assert load_checkpoint(run / "best.pt")["state"]["step"] in (1, 2, 4)
    assert main(["plot", "--run", str(run), "--out", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"
    res = evaluate_split(data, "test", run / "checkpoint.pt", stride=2)
    assert set(res["results"]) == {"EgoPHI", "constant", "proximity", "oracle"}
    assert res["frames"] == 3  # 6 frames, every 2nd
    gt = evaluate_split(data, "test", None, stride=2)["results"]["proximity"]
    assert json.dumps(res["results"]["oracle"]) == json.dumps(gt)  # the GT-pose rule


def _learns(data, tmp_path, steps):
    result = fit(TrainConfig(data=str(data), out=str(tmp_path / "run"), config="small", epochs=10_000,
                             batch=2, lr=3e-3, warmup_steps=10, schedule="cosine", max_steps=steps,
                             threads=1))
    res = evaluate_split(data, "val", tmp_path / "run" / "checkpoint.pt", proximity=False)["results"]
    return result.losses, res["EgoPHI"], res["constant"]


def test_small_learns_short(data, tmp_path):
    """The default-run variant of the 300-step test: 60 steps of `small` on the fixture
    (52 s on the shared 2-core CPU beside one training run, 2026-12-16): the loss falls by a
    third (measured: 2.40 -> 1.44), validation hand contact F1 rises above the constant
    baseline's (0.19 against 0.00) and the hand forces beat the train-mean predictor."""
    losses, model, const = _learns(data, tmp_path, 60)
    print({"first10": np.mean(losses[:10]), "last10": np.mean(losses[-10:]),
           "model": model["hand_contact"], "constant": const["hand_contact"]})
    assert np.mean(losses[-10:]) < 0.67 * np.mean(losses[:10])
    assert model["hand_contact"]["f1"] > const["hand_contact"]["f1"]
    assert model["hand_force"]["mae_n"] < const["hand_force"]["mae_n"]


@pytest.mark.slow
def test_small_learns_300_steps(data, tmp_path):
    """300 steps of `small`: training loss -50 %, validation hand contact F1 above the constant
    baseline's (measured 2026-12-16, 258 s on the shared 2-core CPU: 2.40 -> 0.62, F1 1.00
    against 0.00)."""
    losses, model, const = _learns(data, tmp_path, 300)
    print({"first10": np.mean(losses[:10]), "last10": np.mean(losses[-10:]),
           "model": model["hand_contact"], "constant": const["hand_contact"]})
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])
    assert model["hand_contact"]["f1"] > const["hand_contact"]["f1"]
    assert model["hand_force"]["mae_n"] < const["hand_force"]["mae_n"]


def test_proximity_offsets_nearest_vertex_and_invalid_hands():
    from egophi.learn.model.egophi import proximity_offsets

    obj = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    hands = {"left": torch.tensor([[[0.0, 0.01, 0.0]]]), "right": torch.tensor([[[0.9, 0.0, 0.0]]])}
    valid = {"left": torch.tensor([True]), "right": torch.tensor([False])}
    near, hand = proximity_offsets(obj, hands, valid)
    # object vertex 1 ignores the (closer) invalid right hand: offset (-1, 0.01, 0)
    r = torch.tensor([-1.0, 0.01, 0.0])
    torch.testing.assert_close(near[0, 1], r / (0.02 + r.norm()))
    torch.testing.assert_close(near[0, 0], torch.tensor([0.0, 0.01, 0.0]) / 0.03)
    assert torch.all(hand["right"] == 0)
    torch.testing.assert_close(hand["left"][0, 0], torch.tensor([0.0, -0.01, 0.0]) / 0.03)
    none = {"left": torch.tensor([False]), "right": torch.tensor([False])}
    assert torch.all(proximity_offsets(obj, hands, none)[0] == 0)


def test_force_proximity_model_runs_and_pose_gets_its_gradient():
    from egophi.learn.model.egophi import EgoPHI
    from egophi.learn.testing import synthetic_batch

    torch.manual_seed(0)
    model = EgoPHI(model_config("small", backbone_depth=1, force_proximity=True,
                                contact_prior=False, force_prior=False, rot_prior=False))
    batch = synthetic_batch(2, object_verts=40, hand_verts=20, seed=2)
    batch["image"] = torch.randn(2, 3, 128, 128)
    out = model(batch)
    out["object"]["contact_logit"].sum().backward()
    assert model.hand_proximity.weight.grad.abs().sum() > 0
    assert model.force_embed.geometry[1].weight.grad.abs().sum() > 0
