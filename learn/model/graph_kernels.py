"""Triton kernels of the GAT neighbour aggregate (`learn.model.graph.neighbor_aggregate`).

`out[b, i, h] = sum_k alpha[b, i, k, h] * x[b, index[i, k]]` and its backward, each one kernel
launch, with no `(B, V, K, D)` gather in memory and no atomics:
- forward: per (sample, head, block of vertices, block of features), a float32 sum over K of
  the gathered neighbour rows;
- `grad_alpha[b, i, k, h] = x[b, index[i, k]] . grad_out[b, i, h]`;
- `grad_x[b, j] = sum over the reverse table's slots (i, k) of j, sum_h alpha[b, i, k, h] *
  grad_out[b, i, h]` (`NeighborTable.reverse`): each vertex sums its own K slots, so the
  result is deterministic.

`neighbor_aggregate` picks these on CUDA when Triton imports and the code is not being traced
by `torch.compile` (inductor fuses the torch path itself); `EGOPHI_GAT_KERNEL=torch` forces the
torch path. `tests/learn/test_gat_numerics.py` checks them against the torch path on CPU under
`TRITON_INTERPRET=1`.
"""

from __future__ import annotations

import os

import torch
from torch import Tensor

try:
    import triton
    import triton.language as tl
except ImportError:  # an optional dependency: the torch path runs without it
    triton = None

_BLOCK_V = 32
_BLOCK_D = 64


def available(x: Tensor) -> bool:
    """Whether the Triton aggregate serves `x`: CUDA, Triton importable, not under
    `torch.compile`, and `EGOPHI_GAT_KERNEL` not `torch`."""
    return (triton is not None and x.is_cuda and not torch.compiler.is_compiling()
            and os.environ.get("EGOPHI_GAT_KERNEL", "auto") != "torch")


if triton is not None:
    @triton.jit
    def _aggregate_fwd(alpha, x, index, out, V, D, K: tl.constexpr, H: tl.constexpr,
                       BLOCK_V: tl.constexpr, BLOCK_D: tl.constexpr):
        bh, pv, pd = tl.program_id(0), tl.program_id(1), tl.program_id(2)
        b, h = (bh // H).to(tl.int64), bh % H
        rows = (pv * BLOCK_V + tl.arange(0, BLOCK_V)).to(tl.int64)
        cols = pd * BLOCK_D + tl.arange(0, BLOCK_D)
        rmask, cmask = rows < V, cols < D
        m2 = rmask[:, None] & cmask[None, :]
        acc = tl.zeros((BLOCK_V, BLOCK_D), dtype=tl.float32)
        for k in range(K):
            nb = tl.load(index + rows * K + k, mask=rmask, other=0)
            a = tl.load(alpha + ((b * V + rows) * K + k) * H + h, mask=rmask, other=0.0)
            xv = tl.load(x + (b * V + nb)[:, None] * D + cols[None, :], mask=m2, other=0.0)
            acc += a.to(tl.float32)[:, None] * xv.to(tl.float32)
        tl.store(out + ((b * V + rows) * H + h)[:, None] * D + cols[None, :],
                 acc.to(out.dtype.element_ty), mask=m2)

    @triton.jit
    def _aggregate_bwd_alpha(x, index, grad, grad_alpha, V, D, K: tl.constexpr,
                             H: tl.constexpr, BLOCK_V: tl.constexpr, BLOCK_D: tl.constexpr):
        bh, pv = tl.program_id(0), tl.program_id(1)
        b, h = (bh // H).to(tl.int64), bh % H
        rows = (pv * BLOCK_V + tl.arange(0, BLOCK_V)).to(tl.int64)
        rmask = rows < V
        for k in range(K):
            nb = tl.load(index + rows * K + k, mask=rmask, other=0)
            acc = tl.zeros((BLOCK_V,), dtype=tl.float32)
            for d0 in range(0, D, BLOCK_D):
                cols = d0 + tl.arange(0, BLOCK_D)
                m2 = rmask[:, None] & (cols < D)[None, :]
                xv = tl.load(x + (b * V + nb)[:, None] * D + cols[None, :], mask=m2, other=0.0)
                gv = tl.load(grad + ((b * V + rows) * H + h)[:, None] * D + cols[None, :],
                             mask=m2, other=0.0)
                acc += tl.sum(xv.to(tl.float32) * gv.to(tl.float32), axis=1)
            tl.store(grad_alpha + ((b * V + rows) * K + k) * H + h,
                     acc.to(grad_alpha.dtype.element_ty), mask=rmask)

    @triton.jit
    def _aggregate_bwd_x(alpha, grad, reverse, grad_x, V, D, K: tl.constexpr, H: tl.constexpr,
                         BLOCK_V: tl.constexpr, BLOCK_D: tl.constexpr):
        pb, pv, pd = tl.program_id(0), tl.program_id(1), tl.program_id(2)
        b = pb.to(tl.int64)
        rows = (pv * BLOCK_V + tl.arange(0, BLOCK_V)).to(tl.int64)
        cols = pd * BLOCK_D + tl.arange(0, BLOCK_D)
        rmask, cmask = rows < V, cols < D
        m2 = rmask[:, None] & cmask[None, :]
        acc = tl.zeros((BLOCK_V, BLOCK_D), dtype=tl.float32)
        for k in range(K):
            slot = tl.load(reverse + rows * K + k, mask=rmask, other=0)   # i * K + c
            src = slot // K
            for h in tl.static_range(H):
                a = tl.load(alpha + (b * V * K + slot) * H + h, mask=rmask, other=0.0)
                gv = tl.load(grad + ((b * V + src) * H + h)[:, None] * D + cols[None, :],
                             mask=m2, other=0.0)
                acc += a.to(tl.float32)[:, None] * gv.to(tl.float32)
        tl.store(grad_x + (b * V + rows)[:, None] * D + cols[None, :],
                 acc.to(grad_x.dtype.element_ty), mask=m2)


class TritonAggregate(torch.autograd.Function):
    """`neighbor_aggregate` by the three kernels above (same arguments as its torch Function:
    `alpha (B, V, K, H)` in `x`'s dtype, `x (B, V, D)`, `index`, `reverse (V, K)`)."""

    @staticmethod
    def forward(ctx, alpha: Tensor, x: Tensor, index: Tensor, reverse: Tensor) -> Tensor:
        alpha, x = alpha.contiguous(), x.contiguous()
        index, reverse = index.contiguous(), reverse.contiguous()
        b, v, k, h = alpha.shape
        d = x.shape[-1]
        out = x.new_empty(b, v, h, d)
        grid = (b * h, triton.cdiv(v, _BLOCK_V), triton.cdiv(d, _BLOCK_D))
        _aggregate_fwd[grid](alpha, x, index, out, v, d, K=k, H=h, BLOCK_V=_BLOCK_V,
                             BLOCK_D=_BLOCK_D)
        ctx.save_for_backward(alpha, x, index, reverse)
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        alpha, x, index, reverse = ctx.saved_tensors
        b, v, k, h = alpha.shape
        d = x.shape[-1]
        grad_out = grad_out.to(x.dtype).contiguous()
        grad_alpha = grad_x = None
        if ctx.needs_input_grad[0]:
            grad_alpha = torch.empty_like(alpha)
            _aggregate_bwd_alpha[(b * h, triton.cdiv(v, _BLOCK_V))](
                x, index, grad_out, grad_alpha, v, d, K=k, H=h, BLOCK_V=_BLOCK_V,
                BLOCK_D=_BLOCK_D)
        if ctx.needs_input_grad[1]:
            grad_x = torch.empty_like(x)
            _aggregate_bwd_x[(b, triton.cdiv(v, _BLOCK_V), triton.cdiv(d, _BLOCK_D))](
                alpha, grad_out, reverse, grad_x, v, d, K=k, H=h, BLOCK_V=_BLOCK_V,
                BLOCK_D=_BLOCK_D)
        return grad_alpha, grad_x, None, None
