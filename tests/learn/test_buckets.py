"""Shape buckets (`learn.data.buckets`): padding changes nothing on the real vertices, and a
compiled step compiles once per bucket."""

import pytest
import torch

from egophi.learn.data.buckets import bucket_shapes, neighbor_width, pad_batch
from egophi.learn.model.config import loss_config, model_config
from egophi.learn.model.egophi import EgoPHI
from egophi.learn.model.graph import build_neighbor_table
from egophi.learn.model.losses import compute_losses
from egophi.learn.testing import synthetic_batch

MESHES = ("left", "right", "object")
OUTPUTS = ("contact_logit", "contact", "force_mag", "force_dir", "force")

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _batch(n: int = 3, object_verts: int = 70, seed: int = 1) -> dict:
    """A synthetic batch with train statistics (every prior reads them) and one invalid hand."""
    b = synthetic_batch(n, object_verts=object_verts, hand_verts=40, seed=seed)
    g = torch.Generator().manual_seed(seed)
    b["left_valid"] = torch.tensor([True, False, True][:n])
    sizes = {"left": 40, "right": 40, "object": object_verts}
    b["contact_freq"] = {m: torch.rand(v, generator=g) * 0.2 for m, v in sizes.items()}
    b["force_mean"] = {m: torch.rand(v, generator=g) for m, v in sizes.items()}
    b["contact_ratio"] = {m: 0.05 for m in MESHES}
    b["force_typical"] = {m: 0.3 for m in MESHES}
    b["rot_init"] = torch.eye(3)
    b["stats"] = {k: b[k] for k in ("contact_freq", "force_mean", "contact_ratio",
                                    "force_typical", "rot_init")}
    return b


def _model(**changes) -> EgoPHI:
    torch.manual_seed(0)
    return EgoPHI(model_config("tiny", **changes))


ALL_PRIORS = dict(force_proximity=True, contact_prior=True, force_prior=True,
                  object_force_prior="vertex", rot_prior=True, box_anchor=True)


def test_bucket_shapes_and_padding():
    b = _batch()
    width = neighbor_width(b["edges"]["object"], 70)
    assert width == build_neighbor_table(b["edges"]["object"], 70).index.shape[1]
    shapes = bucket_shapes(70, b["edges"]["object"], 64)
    assert shapes["object_verts"] == 128 and shapes["neighbor_width"] % 8 == 0
    assert shapes["object_edges"] == (shapes["neighbor_width"] - 1) * 128
    p = pad_batch(b, 64, batch_size=5)
    assert p["obj_template"].shape == (5, 128, 3) and p["image"].shape[0] == 5
    assert p["sample_valid"].tolist() == [True] * 3 + [False] * 2
    assert p["obj_vertex_valid"].sum(1).tolist() == [70] * 5
    assert torch.equal(p["obj_template"][:3, 70:], b["obj_template"][:, :1].expand(3, 58, 3))
    assert p["object_contact"][:, 70:].abs().sum() == 0
    assert p["edges"]["object"].shape[1] == shapes["object_edges"]
    assert int(p["edge_valid"]["object"].sum()) == b["edges"]["object"].shape[1]
    assert p["contact_freq"]["object"].shape == (128,) and p["stats"]["force_mean"]["object"].shape == (128,)
    assert b["obj_template"].shape == (3, 70, 3)              # the input is left as it was
    with pytest.raises(ValueError, match="padded already"):
        pad_batch(p, 64)
    with pytest.raises(ValueError, match="smaller"):
        pad_batch(b, 64, batch_size=2)


@pytest.mark.parametrize("changes", [{}, ALL_PRIORS], ids=["paper", "all-priors"])
def test_padding_leaves_outputs_losses_and_gradients_equal(changes):
    """On the real vertices of the real samples the padded batch gives the unpadded batch's
    outputs, every loss term and every parameter gradient (float32 rounding)."""
    net = _model(**changes).train()
    b = _batch()
    p = pad_batch(b, 64, batch_size=5)
    cfg = loss_config("paper")
    runs = []
    for batch in (b, p):
        net.zero_grad(set_to_none=True)
        out = net(batch)
        total, terms = compute_losses(out, batch, cfg)
        total.backward()
        runs.append((out, terms, {n: q.grad.clone() for n, q in net.named_parameters()
                                  if q.grad is not None}))
    (out, terms, grads), (out_p, terms_p, grads_p) = runs
    for m in MESHES:
        v = out[m]["contact"].shape[1]
        for k in OUTPUTS:
            assert torch.allclose(out_p[m][k][:3, :v], out[m][k], atol=1e-5, rtol=1e-4), (m, k)
    for it, it_p in zip(out["pose"], out_p["pose"], strict=True):
        assert torch.allclose(it_p["verts"][:3, :70], it["verts"], atol=1e-6)
        assert torch.allclose(it_p["t"][:3], it["t"], atol=1e-6)
    assert terms.keys() == terms_p.keys()
    for k in terms:
        assert float(terms_p[k]) == pytest.approx(float(terms[k]), rel=1e-4, abs=1e-7), k
    assert grads.keys() == grads_p.keys()
    for n, g in grads.items():
        assert torch.allclose(grads_p[n], g, atol=1e-6, rtol=1e-3), n


def test_padding_without_invalid_hands_uses_the_object_mask():
    """With every hand valid the unpadded batch takes the mask-free attention; the padded one
    masks its padded object keys and still agrees."""
    net = _model().eval()
    b = _batch()
    b["left_valid"] = torch.ones(3, dtype=torch.bool)
    p = pad_batch(b, 64)
    assert all(m is None for m in net.prepare(b)[1].values())
    assert all(m is not None for m in net.prepare(p)[1].values())
    with torch.no_grad():
        out, out_p = net(b), net(p)
    assert torch.allclose(out_p["object"]["force"][:, :70], out["object"]["force"], atol=1e-5)
    assert torch.allclose(out_p["left"]["force"], out["left"]["force"], atol=1e-5)


@pytest.mark.slow  # two dynamo traces of the tiny step: about 30 CPU-seconds
def test_compiled_step_compiles_once_per_bucket():
    """Two object sizes of one bucket, and a short last batch padded to the batch size, run
    through `compile_step` (dynamic=False) with one compilation, its blocks nested regions;
    another bucket adds one."""
    from egophi.learn.model.compile import compile_step, regions_supported

    compiles = []

    def backend(gm, example_inputs):  # counts the graphs dynamo hands over; runs them eagerly
        compiles.append(gm)
        return gm.forward

    net = _model().train()
    step = compile_step(net, compute_losses, loss_config("paper"), backend=backend)
    torch._dynamo.reset()
    batches = [_batch(3, 70, seed=1), _batch(3, 90, seed=2), _batch(2, 80, seed=3)]
    padded = [pad_batch(x, 128, batch_size=3) for x in batches]
    assert len({tuple(sorted(x["bucket"].items())) for x in padded}) == 1  # one bucket
    for x in padded:
        total, _ = step(x, net.prepare(x))
        total.backward()
    assert len(compiles) == 1
    # The blocks are nested regions (`mark_regions`): one subgraph per block kind (interaction,
    # ViT), called once per block run (2 IRM iterations + 1 force run; 2 ViT blocks).
    gm = compiles[0]
    calls = [n for n in gm.graph.nodes if "invoke_subgraph" in str(n.target)]
    subgraphs = [name for name, _ in gm.named_children() if name.startswith("subgraph")]
    assert (len(calls), len(subgraphs)) == ((3 + 2, 2) if regions_supported() else (0, 0))
    other = pad_batch(_batch(3, 150, seed=4), 128, batch_size=3)
    step(other, net.prepare(other))[0].backward()
    assert len(compiles) == 2
