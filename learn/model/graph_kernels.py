"""Triton kernels of the graph attention (`learn.model.graph`): the aggregate and the weights.

`out[b, i, h] = sum_k alpha[b, i, k, h] * x[b, index[i, k]]` and its backward, each one kernel
launch, with no `(B, V, K, D)` gather in memory and no atomics:
- forward: per (sample, head, block of vertices, block of features), a float32 sum over K of
  the gathered neighbour rows;
- `grad_alpha[b, i, k, h] = x[b, index[i, k]] . grad_out[b, i, h]`;
- `grad_x[b, j] = sum over the reverse table's slots (i, k) of j, sum_h alpha[b, i, k, h] *
  grad_out[b, i, h]` (`NeighborTable.reverse`): each vertex sums its own K slots, so the
  result is deterministic.

`TritonAttention` computes the attention weights (logits, LeakyReLU, masked softmax over K) in
one kernel, and their backward in one kernel and a reverse-table gather.

`neighbor_aggregate` and `GraphAttention.attention` pick these on CUDA when Triton imports and
the code is not being traced by `torch.compile` (inductor fuses the torch path itself);
`EGOPHI_GAT_KERNEL=torch` forces the torch path. `tests/learn/test_gat_numerics.py` checks them against the torch path on CPU under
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
_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def available(x: Tensor) -> bool:
    """Whether the Triton kernels serve `x`: CUDA, float32 / bf16 / fp16, Triton importable, not under
    `torch.compile`, and `EGOPHI_GAT_KERNEL` not `torch`."""
    return (triton is not None and x.is_cuda and x.dtype in _DTYPES
            and not torch.compiler.is_compiling()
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


if triton is not None:
    @triton.jit
    def _attention_fwd(s_src, s_dst, index, mask, alpha, V, slope, K: tl.constexpr,
                       H: tl.constexpr, KP: tl.constexpr, BLOCK_V: tl.constexpr):
        bh, pv = tl.program_id(0), tl.program_id(1)
        b, h = (bh // H).to(tl.int64), bh % H
        rows = (pv * BLOCK_V + tl.arange(0, BLOCK_V)).to(tl.int64)
        ks = tl.arange(0, KP)
        rmask = rows < V
        slots = rows[:, None] * K + ks[None, :]                       # (BLOCK_V, KP)
        in_k = rmask[:, None] & (ks < K)[None, :]
        nb = tl.load(index + slots, mask=in_k, other=0)
        real = tl.load(mask + slots, mask=in_k, other=0) != 0
        dst = tl.load(s_dst + (b * V + rows) * H + h, mask=rmask, other=0.0).to(tl.float32)
        src = tl.load(s_src + (b * V + nb) * H + h, mask=in_k, other=0.0).to(tl.float32)
        e = dst[:, None] + src
        e = tl.where(e > 0, e, e * slope)
        e = tl.where(real, e, float("-inf"))
        p = tl.exp(e - tl.max(e, axis=1)[:, None])
        p = p / tl.sum(p, axis=1)[:, None]
        tl.store(alpha + (b * V * K + slots) * H + h, p, mask=in_k)

    @triton.jit
    def _attention_bwd(s_src, s_dst, index, alpha, grad_alpha, grad_slot, grad_dst, V, slope,
                       K: tl.constexpr, H: tl.constexpr, KP: tl.constexpr,
                       BLOCK_V: tl.constexpr):
        bh, pv = tl.program_id(0), tl.program_id(1)
        b, h = (bh // H).to(tl.int64), bh % H
        rows = (pv * BLOCK_V + tl.arange(0, BLOCK_V)).to(tl.int64)
        ks = tl.arange(0, KP)
        rmask = rows < V
        slots = rows[:, None] * K + ks[None, :]
        in_k = rmask[:, None] & (ks < K)[None, :]
        nb = tl.load(index + slots, mask=in_k, other=0)
        dst = tl.load(s_dst + (b * V + rows) * H + h, mask=rmask, other=0.0).to(tl.float32)
        src = tl.load(s_src + (b * V + nb) * H + h, mask=in_k, other=0.0).to(tl.float32)
        a = tl.load(alpha + (b * V * K + slots) * H + h, mask=in_k, other=0.0)
        ga = tl.load(grad_alpha + (b * V * K + slots) * H + h, mask=in_k, other=0.0)
        ga = ga.to(tl.float32)
        ge = a * (ga - tl.sum(a * ga, axis=1)[:, None])               # softmax backward
        ge = tl.where(dst[:, None] + src > 0, ge, ge * slope)         # leaky-ReLU backward
        tl.store(grad_slot + (b * V * K + slots) * H + h, ge, mask=in_k)
        tl.store(grad_dst + (b * V + rows) * H + h, tl.sum(ge, axis=1), mask=rmask)


class TritonAttention(torch.autograd.Function):
    """GAT attention weights in one kernel: `softmax_k(leaky_relu(s_dst[i] + s_src[index[i, k]]))`
    over the real neighbours (0 on padding), float32 `(B, V, K, H)`; backward one kernel and a
    gather over the reverse table for `s_src`."""

    @staticmethod
    def forward(ctx, s_src: Tensor, s_dst: Tensor, index: Tensor, mask: Tensor, reverse: Tensor,
                slope: float) -> Tensor:
        s_src, s_dst = s_src.contiguous(), s_dst.contiguous()
        index, mask = index.contiguous(), mask.contiguous()
        b, v, h = s_src.shape
        k = index.shape[1]
        alpha = torch.empty(b, v, k, h, dtype=torch.float32, device=s_src.device)
        _attention_fwd[(b * h, triton.cdiv(v, _BLOCK_V))](
            s_src, s_dst, index, mask, alpha, v, slope, K=k, H=h, KP=triton.next_power_of_2(k),
            BLOCK_V=_BLOCK_V)
        ctx.save_for_backward(s_src, s_dst, index, reverse, alpha)
        ctx.slope = slope
        return alpha

    @staticmethod
    def backward(ctx, grad_alpha: Tensor):
        s_src, s_dst, index, reverse, alpha = ctx.saved_tensors
        b, v, k, h = alpha.shape
        grad_slot = torch.empty_like(alpha)
        grad_dst = torch.empty(b, v, h, dtype=torch.float32, device=alpha.device)
        _attention_bwd[(b * h, triton.cdiv(v, _BLOCK_V))](
            s_src, s_dst, index, alpha, grad_alpha.contiguous(), grad_slot, grad_dst, v,
            ctx.slope, K=k, H=h, KP=triton.next_power_of_2(k), BLOCK_V=_BLOCK_V)
        # s_src's gradient: each vertex sums its K reverse slots (a gather; H-wide, small).
        grad_src = grad_slot.reshape(b, v * k, h)[:, reverse].sum(2)
        return (grad_src.to(s_src.dtype), grad_dst.to(s_dst.dtype), None, None, None, None)
