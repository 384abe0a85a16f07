"""EgoPHI network: shapes, gradients, masking, baseline parity, backbone weights, bench."""

import json
import math

import pytest
import torch

from egophi.learn.cli import main as learn_main
from egophi.learn.model.backbone import ViTBackbone
from egophi.learn.model.baseline_loop import BaselineEgoPHI, gat_edges
from egophi.learn.model.config import loss_config, model_config
from egophi.learn.model.egophi import EgoPHI, image_grid, project_points
from egophi.learn.model.graph import (
    GraphAttention,
    build_neighbor_table,
    neighbor_aggregate,
    neighbor_gather,
)
from egophi.learn.model.losses import compute_losses
from egophi.learn.testing import synthetic_batch
from egophi.sim.core.errors import InputError

MESHES = ("left", "right", "object")
_PARITY_TOL = 1e-4


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return EgoPHI(model_config("tiny")).eval()


@pytest.fixture(scope="module")
def batch():
    b = synthetic_batch(3, object_verts=70, hand_verts=45, seed=1)
    # Sample 1 lacks its left hand, sample 2 both hands.
    b["left_valid"] = torch.tensor([True, False, False])
    b["right_valid"] = torch.tensor([True, True, False])
    return b


# ------------------------------------------------------------------------- graph kernels
def test_neighbor_table_exact():
    # Triangle 0-1-2 plus pendant 3 on 2, given one-directional with a duplicate.
    edges = torch.tensor([[0, 1, 2, 2, 1], [1, 2, 0, 3, 0]])
    table = build_neighbor_table(edges, 5)
    assert table.index.shape == (5, 4)          # vertex 2 has 3 neighbours + self
    assert table.num_edges == 2 * 4 + 5
    rows = [sorted(table.index[i][table.mask[i]].tolist()) for i in range(5)]
    assert rows == [[0, 1, 2], [0, 1, 2], [0, 1, 2, 3], [2, 3], [4]]
    assert (table.index[:, 0] == torch.arange(5)).all()
    assert (table.index[~table.mask] == torch.arange(5)[:, None].expand(5, 4)[~table.mask]).all()
    with pytest.raises(ValueError, match="must lie in"):
        build_neighbor_table(torch.tensor([[0], [5]]), 5)
    with pytest.raises(ValueError, match="shape"):
        build_neighbor_table(torch.tensor([0, 1, 2]), 5)


@pytest.mark.parametrize("chunk_bytes", [1, 1 << 28])
def test_neighbor_aggregate_gradcheck(monkeypatch, chunk_bytes):
    from egophi.learn.model import graph

    monkeypatch.setattr(graph, "_CHUNK_BYTES", chunk_bytes)  # 1 byte: one vertex per chunk
    g = torch.Generator().manual_seed(0)
    table = build_neighbor_table(torch.randint(0, 6, (2, 12), generator=g), 6)
    alpha = torch.rand(2, 6, table.index.shape[1], 2, generator=g, dtype=torch.float64)
    alpha = (alpha * table.mask[None, :, :, None]).requires_grad_()
    x = torch.randn(2, 6, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, y: neighbor_aggregate(a, y, table), (alpha, x))
    dense = (alpha[..., None] * x[:, table.index][:, :, :, None, :]).sum(2)
    assert torch.allclose(neighbor_aggregate(alpha, x, table), dense)
    s = torch.randn(2, 6, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda y: neighbor_gather(y, table), (s,))
    assert torch.equal(neighbor_gather(s, table), s[:, table.index])


def test_reverse_table_is_the_inverse_of_the_neighbour_table():
    """Row j of `reverse` lists, ascending, every slot (i, k) of `index` that holds j, and
    every vertex fills exactly K slots (so the reverse is dense); an isolated vertex and a
    high-degree hub included."""
    edges = torch.tensor([[0, 0, 0, 0, 1, 2, 5], [1, 2, 3, 4, 2, 3, 5]])  # 5: self-edge only
    table = build_neighbor_table(edges, 7)
    v, k = table.index.shape
    assert table.reverse.shape == (v, k)
    assert sorted(table.reverse.flatten().tolist()) == list(range(v * k))
    for j in range(v):
        expected = [i * k + c for i in range(v) for c in range(k) if table.index[i, c] == j]
        assert table.reverse[j].tolist() == expected
    # position is the inverse permutation
    assert torch.equal(table.reverse.flatten()[table.position.flatten()], torch.arange(v * k))


def test_gat_matches_per_edge_reference():
    torch.manual_seed(0)
    layer = GraphAttention(16, 4).double()
    edges = torch.randint(0, 30, (2, 90))
    table = build_neighbor_table(edges, 30)
    x = torch.randn(2, 30, 16, dtype=torch.float64)
    fast = layer(x, table)
    src, dst = table.edge_list()
    for b in range(2):
        assert torch.allclose(fast[b], gat_edges(layer, x[b], src, dst), atol=1e-10)
    # Attention weights of every vertex sum to one over its real neighbours.
    alpha = layer.attention(x, table)
    assert torch.allclose(alpha.sum(2), torch.ones(2, 30, 4, dtype=torch.float64))
    assert (alpha[:, ~table.mask] == 0).all()


def test_projection_conventions():
    K = torch.tensor([[[100.0, 0.0, 50.0], [0.0, 80.0, 40.0], [0.0, 0.0, 1.0]]])
    uv = project_points(torch.tensor([[[0.1, -0.2, 2.0], [0.0, 0.0, 1.0]]]), K)
    assert torch.allclose(uv, torch.tensor([[[55.0, 32.0], [50.0, 40.0]]]))
    # Pixel centre 7.5 of a 16-px cell grid: the centre of feature cell 0 for 224 px / 14.
    grid = image_grid(torch.tensor([[[7.5, 7.5]]]), 224)
    assert torch.allclose(grid, torch.full((1, 1, 2), -1 + 1 / 14))


# ------------------------------------------------------------------------- the model
def test_output_shapes_and_ranges(model, batch):
    B, VL, VO = 3, 45, 70
    fmap = model.backbone(batch["image"])
    assert fmap.shape == (B, 64, 14, 14)
    with torch.no_grad():
        out = model(batch)
    assert len(out["pose"]) == 2
    for pose in out["pose"]:
        assert pose["R"].shape == (B, 3, 3) and pose["t"].shape == (B, 3)
        assert pose["verts"].shape == (B, VO, 3)
        eye = torch.eye(3).expand(B, 3, 3)
        assert torch.allclose(pose["R"] @ pose["R"].transpose(1, 2), eye, atol=1e-5)
        posed = batch["obj_template"] @ pose["R"].transpose(1, 2) + pose["t"][:, None]
        assert torch.allclose(posed, pose["verts"], atol=1e-5)
    for m, v in zip(MESHES, (VL, VL, VO)):
        o = out[m]
        assert o["contact_logit"].shape == o["contact"].shape == o["force_mag"].shape == (B, v)
        assert o["force_dir"].shape == o["force"].shape == (B, v, 3)
        assert all(torch.isfinite(t).all() for t in o.values())
        assert ((o["contact"] > 0) & (o["contact"] < 1)).all()
        assert (o["force_mag"] >= 0).all()
        assert torch.allclose(o["force_dir"].norm(dim=-1), torch.ones(B, v), atol=1e-5)
        gated = (o["contact"] * o["force_mag"])[..., None] * o["force_dir"]
        assert torch.allclose(o["force"], gated, atol=1e-6)


def test_first_pose_near_identity_at_hand_anchor(model, batch):
    with torch.no_grad():
        pose = model(batch)["pose"][0]
    assert torch.allclose(pose["R"], torch.eye(3).expand(3, 3, 3), atol=0.05)
    # Sample 0 has both hands: the object centroid starts at the mean hand centroid.
    hands = 0.5 * (batch["left_verts"][0].mean(0) + batch["right_verts"][0].mean(0))
    assert (pose["verts"][0].mean(0) - hands).norm() < 0.02
    # Sample 2 has no hands: it starts on the box-centre ray, 0.5 m deep.
    centre = pose["verts"][2].mean(0)
    assert abs(float(centre[2]) - 0.5) < 0.02


def test_anchor_ray_is_the_inverse_intrinsics(model):
    """The closed-form K^-1 of the anchor (no host sync, so CUDA graphs capture it) equals
    `linalg.solve` with the skew and principal point of `project_points`' K."""
    K = torch.tensor([[[900.0, 3.0, 112.0], [0.0, 880.0, 100.0], [0.0, 0.0, 1.0]],
                      [[250.0, 0.0, 64.5], [0.0, 260.0, 63.0], [0.0, 0.0, 1.0]]],
                     dtype=torch.float64)
    box = torch.tensor([[10.0, 20.0, 90.0, 70.0], [0.0, 0.0, 128.0, 128.0]], dtype=torch.float64)
    hands = {m: torch.zeros(2, 4, 3, dtype=torch.float64) for m in ("left", "right")}
    valid = {m: torch.zeros(2, dtype=torch.bool) for m in ("left", "right")}
    got = model._anchor(hands, valid, K, box)
    centre = torch.stack([(box[:, 0] + box[:, 2]) * 0.5 - 0.5, (box[:, 1] + box[:, 3]) * 0.5 - 0.5,
                          torch.ones(2, dtype=torch.float64)], dim=-1)
    ray = torch.linalg.solve(K, centre[..., None])[..., 0]
    expected = ray / ray[:, 2:3] * model.cfg.default_depth_m
    assert torch.allclose(got, expected, atol=1e-12)
    # and it projects back onto the box centre
    uv = project_points(got[:, None], K)[:, 0]
    assert torch.allclose(uv, centre[:, :2], atol=1e-9)


def test_samples_are_independent_and_invalid_hands_ignored(model, batch):
    with torch.no_grad():
        full = model(batch)
        one = model({k: (v[1:2] if torch.is_tensor(v) else v) for k, v in batch.items()})
        moved = dict(batch, left_verts=batch["left_verts"] + torch.tensor([0.0, 0.0, 0.3]))
        moved_out = model(moved)
    for m in MESHES:
        assert torch.allclose(full[m]["force"][1:2], one[m]["force"], atol=1e-5)
    # Moving sample 1's (invalid) left hand changes nothing of sample 1.
    assert torch.allclose(full["object"]["contact"][1], moved_out["object"]["contact"][1],
                          atol=1e-6)
    assert torch.allclose(full["pose"][-1]["t"][1], moved_out["pose"][-1]["t"][1], atol=1e-6)
    # ... but moving sample 0's valid left hand does change sample 0.
    assert not torch.allclose(full["object"]["contact"][0], moved_out["object"]["contact"][0],
                              atol=1e-6)


def test_every_parameter_gets_a_gradient(batch):
    torch.manual_seed(1)
    model = EgoPHI(model_config("tiny"))
    total, terms = compute_losses(model(batch), batch, loss_config())
    total.backward()
    assert torch.isfinite(total)
    no_grad = [n for n, p in model.named_parameters() if p.grad is None]
    bad = [n for n, p in model.named_parameters()
           if p.grad is not None and not torch.isfinite(p.grad).all()]
    zero = [n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().max() == 0]
    assert not no_grad and not bad and not zero, (no_grad, bad, zero)


def test_baseline_loop_matches_batched(model, batch):
    baseline = BaselineEgoPHI(model.cfg).eval()
    baseline.load_state_dict(model.state_dict())
    with torch.no_grad():
        a, b = model(batch), baseline(batch)
    for m in MESHES:
        for k in a[m]:
            assert torch.allclose(a[m][k], b[m][k], atol=_PARITY_TOL), (m, k)
    for pa, pb in zip(a["pose"], b["pose"]):
        assert torch.allclose(pa["verts"], pb["verts"], atol=_PARITY_TOL)
    # Gradients agree as well.
    grads = []
    for net in (model, baseline):
        net.zero_grad()
        compute_losses(net(batch), batch, loss_config())[0].backward()
        grads.append({n: p.grad.clone() for n, p in net.named_parameters()})
        net.zero_grad()
    for n in grads[0]:
        assert torch.allclose(grads[0][n], grads[1][n], atol=1e-4, rtol=1e-3), n


def test_bf16_autocast_and_checkpointing(batch):
    torch.manual_seed(0)
    net = EgoPHI(model_config("tiny", activation_checkpointing=True)).train()
    ref = EgoPHI(model_config("tiny"))
    ref.load_state_dict(net.state_dict())
    # Recomputation changes nothing numerically.
    grads = []
    for m in (net, ref):
        compute_losses(m(batch), batch, loss_config())[0].backward()
        grads.append([p.grad for p in m.parameters()])
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(*grads))
    # bf16 autocast (CPU here; the same code path as CUDA): finite outputs and gradients.
    net.zero_grad()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(batch)
    assert out["object"]["force"].dtype == torch.float32
    total, _ = compute_losses(out, batch, loss_config())
    total.backward()
    assert torch.isfinite(total)
    assert all(torch.isfinite(p.grad).all() for p in net.parameters())


def test_without_irm(batch):
    torch.manual_seed(0)
    net = EgoPHI(model_config("tiny", use_irm=False))
    out = net(batch)
    assert len(out["pose"]) == 1
    total, _ = compute_losses(out, batch, loss_config())
    total.backward()
    assert torch.isfinite(total)


def test_force_pose_moves_only_the_force_stage(model, batch):
    """`force_pose` at the refinement's own last pose changes nothing; another pose changes the
    per-vertex outputs but not the refinement's iterations."""
    with torch.no_grad():
        out = model(batch)
        last = out["pose"][-1]
        same = model(batch, force_pose=(last["R"], last["t"]))
        moved = model(batch, force_pose=(last["R"], last["t"] + 0.05))
    for m in ("left", "right", "object"):
        assert torch.allclose(same[m]["force"], out[m]["force"], atol=1e-5)
    assert not torch.allclose(moved["object"]["contact"], out["object"]["contact"])
    assert torch.equal(moved["pose"][-1]["verts"], last["verts"])


def test_forward_flops_count(model):
    flops = model.forward_flops({"left": 45, "right": 45, "object": 70},
                                {"left": 300, "right": 300, "object": 500})
    assert flops["total"] == sum(v for k, v in flops.items() if k != "total")
    # Tiny ViT (depth 2, C 64, 197 tokens): patch embed + 2 layers, 2 FLOPs per MAC.
    c, t = 64, 197
    layer = 2 * t * c * 3 * c + 4 * t * t * c + 2 * t * c * c + 4 * t * c * 4 * c
    assert flops["backbone"] == 2 * 196 * 768 * c + 2 * layer


# ------------------------------------------------------------------------- backbone weights
def test_backbone_weights_from_disk(tmp_path):
    from safetensors.torch import save_file

    kwargs = {"depth": 1, "embed_dim": 32, "num_heads": 2}
    torch.manual_seed(0)
    src = ViTBackbone("vit_tiny_patch16_224", **kwargs)
    x = torch.randn(1, 3, 224, 224)
    expected = src(x)
    pth, st = tmp_path / "vit.pth", tmp_path / "vit.safetensors"
    torch.save({"state_dict": {f"module.{k}": v for k, v in src.vit.state_dict().items()}}, pth)
    save_file({k: v.contiguous() for k, v in src.vit.state_dict().items()}, str(st))
    for path in (pth, st):
        torch.manual_seed(5)
        dst = ViTBackbone("vit_tiny_patch16_224", weights=path, **kwargs)
        assert torch.allclose(dst(x), expected, atol=1e-6)
    with pytest.raises(InputError, match="not found"):
        ViTBackbone("vit_tiny_patch16_224", weights=tmp_path / "none.pth", **kwargs)
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="cannot read"):
        ViTBackbone("vit_tiny_patch16_224", weights=tmp_path / "junk.pth", **kwargs)
    with pytest.raises(InputError, match="do not fit"):
        ViTBackbone("vit_tiny_patch16_224", weights=pth, depth=1, embed_dim=64, num_heads=2)


# ------------------------------------------------------------------------- bench + paper
def test_bench_tiny_cpu(tmp_path, capsys):
    out = tmp_path / "bench.json"
    rc = learn_main(["bench", "--config", "tiny", "--device", "cpu", "--batch", "2",
                     "--object-verts", "60", "--hand-verts", "40", "--steps", "1",
                     "--warmup", "0", "--predict-steps", "1", "--out", str(out),
                     "--profile", str(tmp_path / "prof.txt"), "--profile-top", "5"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert {r["model"] for r in res["train"]} == {"batched", "baseline"}
    # --profile: every training row's top operators, in the JSON and in the table file
    for row in res["train"]:
        assert len(row["profile"]["top"]) == 5 and row["profile"]["total_ms"] > 0
    table = (tmp_path / "prof.txt").read_text()
    assert table.count("operator calls") == 2 and "aten::" in table
    assert all(r["samples_per_s"] > 0 and math.isfinite(r["loss"]) for r in res["train"])
    assert res["speedup"]["60"]["2"] > 0
    assert res["flops"]["60"]["total"] > res["flops"]["60"]["backbone"] > 0
    assert "samples/s" in capsys.readouterr().out


def test_bench_rejects_bad_options(capsys):
    assert learn_main(["bench", "--config", "tiny", "--steps", "0"]) == 2
    assert "--steps" in capsys.readouterr().err
    assert learn_main(["bench", "--data", ".", "--workers", "-1"]) == 2
    assert "--workers" in capsys.readouterr().err


def test_bench_data_times_the_loader(tmp_path, capsys):
    from egophi.learn.testing import write_synthetic_dataset

    write_synthetic_dataset(tmp_path / "ds", num_sequences=3, num_frames=4)
    out = tmp_path / "loader.json"
    rc = learn_main(["bench", "--data", str(tmp_path / "ds"), "--batch", "2", "--workers", "0",
                     "--data-batches", "5", "--device", "cpu", "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["samples_per_s"] > 0 and res["batches"] == 5 and res["frames"] > 0
    assert "loader:" in capsys.readouterr().out


@pytest.mark.slow
def test_paper_config_forward_backward():
    torch.manual_seed(0)
    net = EgoPHI(model_config("paper"))
    assert sum(p.numel() for p in net.parameters()) == 191_904_019
    b = synthetic_batch(1, object_verts=1000, hand_verts=778)
    out = net(b)
    total, _ = compute_losses(out, b, loss_config())
    total.backward()
    assert torch.isfinite(total)
    assert all(p.grad is not None for p in net.parameters())
    assert len(out["pose"]) == 3 and out["object"]["force"].shape == (1, 1000, 3)


def _old_cross_attention(layer, x, context, key_mask):
    """The cross-attention math before the mask-free path (frozen here): a boolean attn_mask."""
    q, k, v = layer.project(x, context)
    mask = torch.nn.functional.pad(key_mask, (1, 0), value=True)[:, None, None, :]
    o = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    b, h, lq, dh = o.shape
    return layer.out(o.transpose(1, 2).reshape(b, lq, h * dh))


@pytest.mark.parametrize("spread", [1.0, 30.0])
def test_mask_free_cross_attention_equals_the_masked_one(spread):
    """The bias-channel path drops invalid keys exactly as the boolean mask did, also with
    scores far larger than the network's (`spread` scales the inputs)."""
    from egophi.learn.model.blocks import CrossAttention

    torch.manual_seed(0)
    layer = CrossAttention(32, 4).double()
    x = spread * torch.randn(3, 11, 32, dtype=torch.float64)
    context = spread * torch.randn(3, 17, 32, dtype=torch.float64)
    key_mask = torch.ones(3, 17, dtype=torch.bool)
    key_mask[1, :9] = False   # one hand of sample 1 invalid
    key_mask[2] = False       # sample 2: only the null key is left
    new = layer(x, context, key_mask)
    old = _old_cross_attention(layer, x, context, key_mask)
    assert torch.allclose(new, old, atol=1e-10, rtol=1e-10)
    # Changing the invalid keys changes nothing (their weight is exactly zero).
    moved = context.clone()
    moved[1, :9] += 5.0
    moved[2] *= -3.0
    assert torch.equal(layer(x, moved, key_mask)[1:], new[1:])
    # Gradients agree too.
    for out in (new, old):
        out.square().sum().backward()
    grads = [p.grad.clone() for p in layer.parameters()]
    layer.zero_grad()
    _old_cross_attention(layer, x, context, key_mask).square().sum().backward()
    for g, p in zip(grads, layer.parameters(), strict=True):
        assert torch.allclose(g, 2 * p.grad, atol=1e-8)


def test_network_matches_the_boolean_mask_forward(model, batch):
    """The whole forward with invalid hands equals the old boolean-mask math (float32)."""
    import egophi.learn.model.blocks as blocks

    with torch.no_grad():
        new = model(batch)
        original = blocks.CrossAttention.forward
        try:
            blocks.CrossAttention.forward = (lambda self, x, c, key_mask=None:
                                             _old_cross_attention(self, x, c, key_mask)
                                             if key_mask is not None else original(self, x, c))
            old = model(batch)
        finally:
            blocks.CrossAttention.forward = original
    for m in MESHES:
        assert torch.allclose(new[m]["force"], old[m]["force"], atol=1e-5)
        assert torch.allclose(new[m]["contact_logit"], old[m]["contact_logit"], atol=1e-5)
    assert torch.allclose(new["pose"][-1]["verts"], old["pose"][-1]["verts"], atol=1e-5)


def test_compiled_regions_are_whole_graphs(batch):
    """`compile_regions` compiles every block with fullgraph=True (a graph break would raise)
    and leaves the forward, its gradients and the state-dict keys as they were."""
    torch.manual_seed(0)
    eager = EgoPHI(model_config("tiny"))
    compiled = EgoPHI(model_config("tiny"))
    compiled.load_state_dict(eager.state_dict())
    from egophi.learn.model.compile import compile_regions

    regions = compile_regions(compiled, backend="aot_eager")
    assert len(regions) == 2 + len(compiled.backbone.vit.blocks)
    assert list(compiled.state_dict()) == list(eager.state_dict())
    outs = []
    for net in (eager, compiled):
        out = net(batch)
        (out["object"]["force"].square().sum() + out["pose"][-1]["verts"].sum()).backward()
        outs.append(out)
    assert torch.allclose(outs[0]["object"]["force"], outs[1]["object"]["force"], atol=1e-5)
    for (name, p), q in zip(eager.named_parameters(), compiled.parameters(), strict=True):
        a, b = (torch.zeros_like(p) if g is None else g for g in (p.grad, q.grad))
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-4), name


def test_compiled_step_traces_as_one_graph(batch):
    """The forward and losses of a training step (`compile_step`) trace as one graph with no
    break (`torch._dynamo.explain` on the function `compile_step` compiles)."""
    from egophi.learn.model.compile import compile_step

    torch.manual_seed(0)
    net = EgoPHI(model_config("tiny")).train()
    step = compile_step(net, compute_losses, loss_config("paper"))
    explained = torch._dynamo.explain(step._torchdynamo_orig_callable)(batch, net.prepare(batch))
    assert (explained.graph_count, explained.graph_break_count) == (1, 0), explained.break_reasons


@pytest.mark.slow
def test_compiled_step_equals_the_eager_step(batch):
    """`compile_step` (fullgraph, AOTAutograd) gives the eager loss and gradients."""
    from egophi.learn.model.compile import compile_step

    torch.manual_seed(0)
    net = EgoPHI(model_config("tiny")).train()
    prepared = net.prepare(batch)
    cfg = loss_config("paper")
    grads = []
    for run in (lambda b, p: compute_losses(net(b, prepared=p), b, cfg),
                compile_step(net, compute_losses, cfg, backend="aot_eager")):
        net.zero_grad(set_to_none=True)
        total, terms = run(batch, prepared)
        total.backward()
        grads.append((float(total), {n: p.grad.clone() for n, p in net.named_parameters()
                                     if p.grad is not None}))
    assert grads[0][0] == pytest.approx(grads[1][0], rel=1e-5)
    assert grads[0][1].keys() == grads[1][1].keys()
    for name, g in grads[0][1].items():
        assert torch.allclose(g, grads[1][1][name], atol=1e-5, rtol=1e-4), name


@pytest.mark.slow
def test_bench_compiled_rows(monkeypatch):
    """`bench --compile --compile-regions` rows run (aot_eager here: inductor takes minutes on
    CPU): the compiled training step, the compiled predict forward, the compiled regions."""
    import functools

    from egophi.learn.commands.bench import run_benchmark

    monkeypatch.setattr(torch, "compile", functools.partial(torch.compile, backend="aot_eager"))
    res = run_benchmark("tiny", [2], [60], 40, "cpu", "fp32", 1, 1, 1, compile_model=True,
                        baseline=False, compile_regions_too=True, progress=False)
    assert [r["model"] for r in res["train"]] == ["batched", "compiled", "regions"]
    assert all(r["samples_per_s"] > 0 and r["compile_s"] >= 0 for r in res["train"])
    assert [r["model"] for r in res["predict"]] == ["batched", "compiled", "regions"]
    losses = [r["loss"] for r in res["train"]]
    assert losses == pytest.approx([losses[0]] * 3, rel=1e-4)  # same weights, same batch


def _saved_bytes(net, batch) -> tuple[int, dict]:
    """Bytes of the distinct non-parameter storages one training forward saves for backward,
    and the losses' gradients."""
    seen = {p.untyped_storage().data_ptr() for p in net.parameters()}
    total = [0]

    def pack(t):
        s = t.untyped_storage()
        if s.data_ptr() not in seen:
            seen.add(s.data_ptr())
            total[0] += s.nbytes()
        return t

    net.zero_grad(set_to_none=True)
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss, _ = compute_losses(net(batch), batch, loss_config("paper"))
    loss.backward()
    return total[0], {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}


def test_selective_recompute_saves_less_and_changes_nothing(batch, monkeypatch):
    """`selective_recompute` keeps the matmul outputs and recomputes the GELU and the GAT
    aggregate in backward: less saved for backward, the same losses and gradients."""
    import functools

    from egophi.learn.model import blocks

    # Route what SAC keeps (the matmul outputs, held outside the autograd graph) through the
    # counting hooks too, so that both sides count everything kept for backward.
    monkeypatch.setattr(blocks, "checkpoint", functools.partial(
        blocks.checkpoint, respect_saved_tensors_hooks=True))
    torch.manual_seed(0)
    plain = EgoPHI(model_config("tiny")).train()
    lean = EgoPHI(model_config("tiny", selective_recompute=True)).train()
    lean.load_state_dict(plain.state_dict())
    (b_plain, g_plain), (b_lean, g_lean) = _saved_bytes(plain, batch), _saved_bytes(lean, batch)
    # At the fixture's few vertices the backbone holds most of it (at 400 object and 778 hand
    # vertices the tiny config saves 18 % less; RESULTS.md has the paper-size table).
    assert b_lean < 0.95 * b_plain, (b_lean, b_plain)
    assert g_plain.keys() == g_lean.keys()
    for name, g in g_plain.items():
        assert torch.allclose(g_lean[name], g, atol=1e-7, rtol=1e-5), name


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_selective_recompute_on_cuda():
    """On CUDA (the Triton GAT kernels, bf16 autocast) `selective_recompute` gives the plain
    gradients to bf16 rounding and a lower peak of a training step's forward and backward."""
    torch.manual_seed(0)
    plain = EgoPHI(model_config("tiny")).cuda().train()
    lean = EgoPHI(model_config("tiny", selective_recompute=True)).cuda().train()
    lean.load_state_dict(plain.state_dict())
    batch = synthetic_batch(4, object_verts=2000, hand_verts=778, device="cuda", seed=1)
    res = []
    for net in (plain, lean):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        with torch.autocast("cuda", dtype=torch.bfloat16):
            loss, _ = compute_losses(net(batch), batch, loss_config("paper"))
        loss.backward()
        torch.cuda.synchronize()
        res.append((torch.cuda.max_memory_allocated(),
                    {n: p.grad.float() for n, p in net.named_parameters() if p.grad is not None}))
    assert res[1][0] < res[0][0]
    for name, g in res[0][1].items():
        assert torch.allclose(res[1][1][name], g, atol=1e-3, rtol=2e-2), name
