"""The graph attention equals the implementation it replaced, on fixed inputs (issue 34).

`data/gat_reference.npz` holds the outputs and gradients of the scatter-add implementation
(commit dfe566a, `learn.model.graph` with `index_add_` in the aggregate's backward) on fixed,
stored inputs: one `GraphAttention` layer in float32 and under CPU bf16 autocast, and the tiny
`EgoPHI` network (seeded weights, a `synthetic_batch`, float32). Regenerate it only on purpose:
`python tests/learn/test_gat_numerics.py` writes it from the code of the tree it runs in.
"""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
import torch

from egophi.learn.model.config import model_config
from egophi.learn.model.egophi import EgoPHI
from egophi.learn.model.graph import GraphAttention, build_neighbor_table
from egophi.learn.testing import synthetic_batch

REFERENCE = pathlib.Path(__file__).parent / "data" / "gat_reference.npz"
MESHES = ("left", "right", "object")
_LAYER_PARAMS = ("score_src.weight", "score_dst.weight", "proj.weight", "proj.bias")
# The tiny network's GAT parameters whose gradients are compared.
_NET_PARAMS = tuple(f"pose_blocks.0.layers.{m}.gat.{p}" for m in MESHES for p in _LAYER_PARAMS)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _layer_inputs() -> dict[str, np.ndarray]:
    """Fixed inputs of the layer check: a 40-vertex graph with degrees 0..9, features, weights."""
    g = torch.Generator().manual_seed(34)
    edges = torch.randint(0, 40, (2, 110), generator=g)
    layer = GraphAttention(32, 4)
    with torch.no_grad():
        for p in layer.parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=g))
    return {"edges": edges.numpy(), "x": torch.randn(3, 40, 32, generator=g).numpy(),
            "grad_out": torch.randn(3, 40, 32, generator=g).numpy(),
            **{f"param/{k}": v.detach().numpy() for k, v in layer.state_dict().items()}}


def _run_layer(inputs: dict, bf16: bool, device: str = "cpu") -> dict[str, np.ndarray]:
    """Forward and gradients of the layer on `inputs` (float32, or bf16 autocast)."""
    layer = GraphAttention(32, 4)
    layer.load_state_dict({k: torch.from_numpy(np.asarray(inputs[f"param/{k}"]))
                           for k in _LAYER_PARAMS})
    layer.to(device)
    table = build_neighbor_table(torch.from_numpy(np.asarray(inputs["edges"])).to(device), 40)
    x = torch.from_numpy(np.asarray(inputs["x"])).to(device).requires_grad_()
    with torch.autocast(device, dtype=torch.bfloat16, enabled=bf16):
        out = layer(x, table)
    out.float().backward(torch.from_numpy(np.asarray(inputs["grad_out"])).to(device))
    tag = "bf16" if bf16 else "fp32"
    res = {f"{tag}/out": out.detach().float().cpu().numpy(),
           f"{tag}/grad_x": x.grad.float().cpu().numpy()}
    for name, p in layer.named_parameters():
        res[f"{tag}/grad/{name}"] = p.grad.float().cpu().numpy()
    return res


def _run_network() -> dict[str, np.ndarray]:
    """The tiny network's outputs and GAT gradients on a fixed batch (float32)."""
    torch.manual_seed(0)
    net = EgoPHI(model_config("tiny"))
    batch = synthetic_batch(2, object_verts=60, hand_verts=40, seed=3)
    batch["left_valid"] = torch.tensor([True, False])
    out = net(batch)
    loss = sum(out[m]["force"].square().sum() + out[m]["contact_logit"].sum() for m in MESHES)
    (loss + out["pose"][-1]["verts"].sum()).backward()
    params = dict(net.named_parameters())
    res = {"net/batch_image_sum": np.float64(batch["image"].double().sum()),
           "net/pose_verts": out["pose"][-1]["verts"].detach().numpy()}
    for m in MESHES:
        for k in ("force", "contact_logit"):
            res[f"net/{m}/{k}"] = out[m][k].detach().numpy()
    for name in _NET_PARAMS:
        res[f"net/grad/{name}"] = params[name].grad.numpy()
    return res


@pytest.fixture(scope="module")
def reference():
    with np.load(REFERENCE) as f:
        return dict(f)


def _close(new: np.ndarray, old: np.ndarray, rel: float, name: str) -> None:
    """`new` equals `old` within `rel` of `old`'s largest magnitude (element-wise)."""
    err = float(np.abs(new - old).max())
    scale = float(np.abs(old).max())
    assert err <= rel * scale, f"{name}: max |new - old| = {err:.3g}, scale {scale:.3g}"


def test_layer_float32_equals_the_old_implementation(reference):
    new = _run_layer(reference, bf16=False)
    for key, value in new.items():
        _close(value, reference[key], 1e-5, key)


def test_layer_bf16_equals_the_old_implementation(reference):
    """Under bf16 autocast: within bf16 tolerance (2^-8 relative, a few roundings)."""
    new = _run_layer(reference, bf16=True)
    for key, value in new.items():
        _close(value, reference[key], 2e-2, key)


def test_network_equals_the_old_implementation(reference):
    batch = synthetic_batch(2, object_verts=60, hand_verts=40, seed=3)
    if abs(float(batch["image"].double().sum()) - float(reference["net/batch_image_sum"])) > 1e-6:
        pytest.fail("synthetic_batch changed: the stored network outputs no longer apply; "
                    "regenerate data/gat_reference.npz from the old GAT code")
    new = _run_network()
    for key, value in new.items():
        _close(value, reference[key], 1e-4, key)


_TRITON_CHECK = """
import torch
from egophi.learn.model.graph import _NeighborAggregate, build_neighbor_table
from egophi.learn.model.graph_kernels import TritonAggregate

g = torch.Generator().manual_seed(0)
V, B, H, D = 45, 2, 3, 70  # neither V nor D a multiple of the kernels' blocks (32, 64)
table = build_neighbor_table(torch.randint(0, V, (2, 130), generator=g), V)
K = table.index.shape[1]
for dtype, rel in ((torch.float32, 1e-6), (torch.bfloat16, 2 ** -7)):
    alpha = torch.rand(B, V, K, H, generator=g).to(dtype).requires_grad_()
    x = torch.randn(B, V, D, generator=g).to(dtype).requires_grad_()
    grad = torch.randn(B, V, H, D, generator=g).to(dtype)
    res = []
    for fn, order in ((_NeighborAggregate, table.position), (TritonAggregate, table.reverse)):
        out = fn.apply(alpha, x, table.index, order)
        res.append((out, *torch.autograd.grad(out, (alpha, x), grad)))
    for name, new, old in zip(("out", "grad_alpha", "grad_x"), res[1], res[0]):
        err = float((new.float() - old.float()).abs().max())
        scale = float(old.float().abs().max())
        assert err <= rel * scale, (str(dtype), name, err, scale)
        assert new.dtype == old.dtype and new.shape == old.shape

# The attention weights (one kernel) against GraphAttention.attention's torch path, with
# their gradients into the scores; float32, and bf16 scores (the torch path adds them in bf16).
from egophi.learn.model.graph import GraphAttention
from egophi.learn.model.graph_kernels import TritonAttention

layer = GraphAttention(D, H)
for dtype, rel in ((torch.float32, 1e-5), (torch.bfloat16, 3e-2)):
    layer.to(dtype)
    x = torch.randn(B, V, D, generator=g).to(dtype).requires_grad_()
    grad = torch.randn(B, V, K, H, generator=g)
    res = []
    for triton_path in (False, True):
        s_src, s_dst = layer.score_src(x), layer.score_dst(x)
        alpha = (TritonAttention.apply(s_src, s_dst, table.index, table.mask, table.reverse,
                                       layer.negative_slope)
                 if triton_path else layer.attention(x, table))
        res.append((alpha, *torch.autograd.grad(alpha, (x, layer.score_src.weight,
                                                        layer.score_dst.weight), grad)))
    assert (res[1][0][:, ~table.mask] == 0).all()
    for name, new, old in zip(("alpha", "grad_x", "grad_src", "grad_dst"), res[1], res[0]):
        err = float((new.float() - old.float()).abs().max())
        scale = float(old.float().abs().max())
        assert err <= rel * scale, ("attention", str(dtype), name, err, scale)
        assert new.dtype == old.dtype and new.shape == old.shape, (name, new.dtype, old.dtype)
print("ok")
"""


def test_triton_kernels_equal_the_torch_path():
    """The Triton kernels (`graph_kernels`, picked on CUDA) of the aggregate and of the
    attention weights give the torch paths' outputs and gradients: float32 to rounding, bf16
    within bf16 roundings. On CPU
    through Triton's interpreter (`TRITON_INTERPRET=1`, read when the kernels are defined,
    hence the subprocess)."""
    import os
    import subprocess
    import sys

    pytest.importorskip("triton")
    if torch.cuda.is_available():  # the compiled kernels are tested there (the gpu tests below);
        # the interpreter is the check for machines without a GPU (it failed inside triton 3.6's
        # interpreter on an H200 host whose compiled kernels pass)
        pytest.skip("CUDA present: the gpu tests check the compiled kernels")
    env = {**os.environ, "TRITON_INTERPRET": "1", "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, "-c", _TRITON_CHECK], env=env, capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0 and run.stdout.strip() == "ok", run.stderr[-3000:]


@pytest.mark.gpu
def test_cuda_layer_equals_the_old_implementation(reference):
    """On CUDA (the Triton aggregate, unless EGOPHI_GAT_KERNEL=torch) the layer under bf16
    autocast equals the old CPU implementation within bf16 tolerance."""
    new = _run_layer(reference, bf16=True, device="cuda")
    for key, value in new.items():
        _close(value, reference[key], 2e-2, key)


@pytest.mark.gpu
def test_cuda_kernels_equal_the_torch_path_at_paper_width(monkeypatch):
    """On CUDA at the paper's widths (d 512, 4 heads, a 1000-vertex kNN mesh, bf16 features):
    the Triton GAT (default) against the torch path (`EGOPHI_GAT_KERNEL=torch`), forward and
    gradients of one layer."""
    from egophi.learn.testing import knn_edges, sphere_points

    torch.manual_seed(0)
    layer = GraphAttention(512, 4).cuda()
    table = build_neighbor_table(knn_edges(sphere_points(1000, (0.07, 0.05, 0.04), 1)).cuda(),
                                 1000)
    x = torch.randn(2, 1000, 512, device="cuda", requires_grad=True)
    grad = torch.randn(2, 1000, 512, device="cuda")
    res = []
    for kernel in ("auto", "torch"):
        monkeypatch.setenv("EGOPHI_GAT_KERNEL", kernel)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            out = layer(x, table)
        res.append((out.float(), *torch.autograd.grad(out.float(), (x, *layer.parameters()),
                                                      grad)))
    for new, old in zip(*res, strict=True):
        _close(new.detach().cpu().numpy(), old.detach().cpu().numpy(), 2e-2, "cuda")


if __name__ == "__main__":
    torch.set_num_threads(1)
    inputs = _layer_inputs()
    REFERENCE.parent.mkdir(exist_ok=True)
    np.savez_compressed(REFERENCE, **inputs, **_run_layer(inputs, False),
                        **_run_layer(inputs, True), **_run_network())
    print(f"wrote {REFERENCE}")
