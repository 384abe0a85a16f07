"""EgoPHI training losses: finite, minimal at the targets, masking, and trainability."""

import pytest
import torch

from egophi.learn.data.dataset import MESHES
from egophi.learn.model.config import loss_config, model_config
from egophi.learn.model.egophi import EgoPHI
from egophi.learn.model.losses import (
    TERMS,
    compute_losses,
    edge_smoothness,
    vcb_class_weights,
    weighted_bce,
)
from egophi.learn.testing import synthetic_batch

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def batch():
    torch.manual_seed(0)
    return synthetic_batch(3, object_verts=60, hand_verts=40, seed=3)


def _perfect_output(batch, logit=30.0):
    """Predictions equal to the targets."""
    out = {"pose": [{"R": batch["obj_rot"], "t": batch["obj_trans"],
                     "verts": batch["obj_verts"]}] * 2}
    for m in MESHES:
        c = batch[f"{m}_contact"]
        lg = (2 * c - 1) * logit
        mag, d = batch[f"{m}_force_mag"], batch[f"{m}_force_dir"]
        out[m] = {"contact_logit": lg, "contact": torch.sigmoid(lg), "force_mag": mag,
                  "force_dir": d, "force": torch.sigmoid(lg)[..., None] * mag[..., None] * d}
    return out


def _random_output(batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = _perfect_output(batch)
    R = torch.linalg.qr(torch.randn(3, 3, 3, generator=g))[0]
    R = R * torch.det(R)[:, None, None]
    t = batch["obj_trans"] + 0.05 * torch.randn(3, 3, generator=g)
    out["pose"] = [{"R": R, "t": t, "verts": batch["obj_template"] @ R.transpose(1, 2)
                    + t[:, None]}] * 2
    for m in MESHES:
        shape = batch[f"{m}_contact"].shape
        lg = torch.randn(shape, generator=g)
        d = torch.nn.functional.normalize(torch.randn(*shape, 3, generator=g), dim=-1)
        out[m] = {"contact_logit": lg, "contact": torch.sigmoid(lg),
                  "force_mag": torch.rand(shape, generator=g), "force_dir": d}
    return out


def test_terms_finite_and_named(batch):
    total, terms = compute_losses(_random_output(batch), batch, loss_config())
    iters = {f"pose_{k}_it{i}" for k in ("verts", "rot", "trans") for i in range(2)}
    assert set(terms) == set(TERMS) | {"total"} | iters
    assert torch.isfinite(total) and total > 0
    assert all(torch.isfinite(v) for v in terms.values())
    assert terms["total"] == pytest.approx(float(total))


def test_minimal_at_targets(batch):
    cfg = loss_config()
    _, perfect = compute_losses(_perfect_output(batch), batch, cfg)
    _, rand = compute_losses(_random_output(batch), batch, cfg)
    for name in ("contact_bce", "contact_vcb", "force_mag", "force_dir", "pose_verts",
                 "pose_trans"):
        assert perfect[name] < 1e-6, name
        assert rand[name] > 1e-3, name
    assert perfect["pose_rot"] < 2e-3  # acos clamp margin, see geodesic_distance
    assert perfect["total"] < 0.5 * rand["total"]


def test_invalid_hands_excluded(batch):
    cfg = loss_config()
    b = dict(batch, left_valid=torch.tensor([True, False, False]))
    out = _random_output(b)
    base, _ = compute_losses(out, b, cfg)
    spoiled = {**out, "left": {k: v.clone() for k, v in out["left"].items()}}
    for k in ("contact_logit", "force_mag"):
        spoiled["left"][k][1:] = 1e3
    spoiled["left"]["force_dir"][1:] = torch.tensor([0.0, 0.0, 1.0])
    again, _ = compute_losses(spoiled, b, cfg)
    assert torch.allclose(base, again)
    # A valid sample's error does count.
    spoiled["left"]["force_mag"][0] = 1e3
    assert compute_losses(spoiled, b, cfg)[0] > base + 1.0


def test_weighted_bce_balances_classes():
    target = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    valid = torch.ones(1, 1)
    # Missing the single positive costs as much as missing all three negatives.
    miss_pos = weighted_bce(torch.tensor([[-3.0, -9.0, -9.0, -9.0]]), target, valid)
    miss_neg = weighted_bce(torch.tensor([[9.0, 3.0, 3.0, 3.0]]), target, valid)
    assert miss_pos == pytest.approx(float(miss_neg), rel=1e-3)


def test_vcb_weights_favour_rare_class():
    freq = torch.tensor([0.01, 0.5, 0.9])
    w = vcb_class_weights(freq, loss_config())
    assert torch.allclose(w.sum(-1), torch.ones(3))
    assert w[0, 1] > w[0, 0]          # rarely touched vertex: contact weighs more
    assert w[0, 1] > w[1, 1]          # ... more than at a vertex touched half the time
    assert torch.isfinite(w).all()


def test_vcb_and_regularization_use_stats(batch):
    cfg = loss_config()
    out = _random_output(batch)
    stats = {m: torch.full((batch[f"{m}_contact"].shape[1],), 0.1) for m in MESHES}
    _, plain = compute_losses(out, batch, cfg)
    _, with_freq = compute_losses(out, dict(batch, contact_freq=stats), cfg)
    _, with_ratio = compute_losses(out, dict(batch, contact_ratio=dict.fromkeys(MESHES, 0.1)),
                                   cfg)
    assert plain["contact_reg"] == 0
    assert with_freq["contact_reg"] > 0 and with_ratio["contact_reg"] > 0
    assert with_freq["contact_vcb"] != plain["contact_vcb"]


def test_smoothness():
    edges = torch.tensor([[0, 1, 2], [1, 2, 3]])
    valid = torch.ones(1, 1)
    assert edge_smoothness(torch.full((1, 4), 0.7), edges, valid) == 0
    spike = torch.tensor([[0.0, 1.0, 0.0, 0.0]])
    assert edge_smoothness(spike, edges, valid) == pytest.approx(2 / 3)


def test_bad_inputs(batch):
    out = _random_output(batch)
    with pytest.raises(ValueError, match="obj_rot"):
        compute_losses(out, {k: v for k, v in batch.items() if k != "obj_rot"}, loss_config())
    with pytest.raises(ValueError, match="iteration_weights"):
        compute_losses(out, batch, loss_config(iteration_weights=(1.0, 2.0, 3.0)))


def test_losses_decrease_on_one_batch(batch):
    torch.manual_seed(0)
    model = EgoPHI(model_config("tiny"))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    cfg = loss_config()
    history = []
    for _ in range(6):
        opt.zero_grad()
        total, _ = compute_losses(model(batch), batch, cfg)
        total.backward()
        opt.step()
        history.append(float(total.detach()))
    assert all(map(lambda x: x == x, history))
    assert history[-1] < 0.8 * history[0], history
