# ruff: noqa: F722  (jaxtyping shape strings such as "B V 3" are not forward references)
"""Batched graph attention (GAT, Velickovic et al. 2018) over mesh edges shared by a batch.

The reference code (eth-siplab/EgoPHI) runs PyG `GATConv(d, d, heads=H, concat=False)` on the
B·N nodes of the flattened batch, which materializes per-edge messages `(B·E, H, d)` and the
per-edge attention in autograd. Here the edge set is one neighbour table `(V, K)` shared by the
whole batch (batches are grouped by object), attention logits live on `(B, V, K, H)` scalars,
and the weighted neighbour sum runs in a custom autograd function that keeps only the
attention weights and the node features for backward (`neighbor_aggregate`). Every backward
through a neighbour gather is a dense gather over the table's reverse (`NeighborTable.reverse`)
and a sum over K: deterministic, no scatter-add, no atomics.

Parametrization (equivalent to `GATConv` with `concat=False`): PyG computes per head
`W_h x`, logits `a_src_h . W_h x_j + a_dst_h . W_h x_i` and averages the heads. Because the
message is linear, `mean_h sum_j alpha_ijh W_h x_j = W' [sum_j alpha_ij1 x_j, ..., alpha_ijH x_j]`,
so we aggregate the d-dim inputs per head and apply one `(H·d -> d)` projection afterwards; the
logit vectors `W_h^T a_h` are free parameters `score_src`, `score_dst` of shape `(d -> H)`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float, Int
from torch import Tensor, nn

from egophi.learn.model import graph_kernels
from egophi.learn.model.graph_kernels import TritonAggregate, TritonAttention


@dataclass(frozen=True)
class NeighborTable:
    """Padded neighbour lists of a mesh graph with self-loops (undirected, deduplicated).

    Fields:
      index:      (V, K) int64   neighbour j of vertex i; column 0 is i itself; padding = i
      mask:       (V, K) bool    True on real neighbours (self-loop included)
      num_edges:  int            directed edges counted with self-loops (= mask.sum())
      reverse:    (V, K) int64   the flat slots `i * K + k` with `index[i, k] == j`, row j,
                                 ascending (padding slots included)
      position:   (V, K) int64   the inverse permutation: slot `i * K + k` is entry
                                 `position[i, k]` of `reverse.flatten()`

    Every vertex j fills exactly K slots of `index`: its deg(j) neighbours list it, and its own
    row holds it in column 0 and in its K - 1 - deg(j) padding columns. So the reverse table
    is dense, a permutation of the V·K slots: the backward of a neighbour gather is a gather
    over it and a sum over K (`_reverse_sum`), with no scatter.
    """

    index: Int[Tensor, "V K"]
    mask: Bool[Tensor, "V K"]
    num_edges: int
    reverse: Int[Tensor, "V K"]
    position: Int[Tensor, "V K"]

    @property
    def num_vertices(self) -> int:
        """V."""
        return self.index.shape[0]

    def edge_list(self) -> tuple[Int[Tensor, " E"], Int[Tensor, " E"]]:
        """The same graph as flat `(source, target)` index arrays, self-loops included."""
        target = torch.arange(self.num_vertices, device=self.index.device)
        target = target[:, None].expand_as(self.index)
        return self.index[self.mask], target[self.mask]


@torch.compiler.disable
def build_neighbor_table(edges: Int[Tensor, "2 E"], num_vertices: int,
                         min_width: int = 1) -> NeighborTable:
    """Neighbour table of a mesh graph given as an edge index.

    Edges are made undirected (both directions), duplicates and self-edges removed, and every
    vertex gets a self-loop in column 0 (as `add_self_loops` in the reference).

    Args:
      edges: `(2, E)` integer vertex pairs in `[0, num_vertices)`.
      num_vertices: V.
      min_width: the smallest K (extra columns are padding; shape buckets widen the table so
        meshes of different degrees share one shape).

    Returns:
      The `NeighborTable` on the device of `edges`.

    Raises:
      ValueError: wrong shape or dtype, or indices out of range.
    """
    if edges.ndim != 2 or edges.shape[0] != 2:
        raise ValueError(f"edges must have shape (2, E), got {tuple(edges.shape)}")
    if edges.dtype.is_floating_point or edges.dtype == torch.bool:
        raise ValueError(f"edges must be integers, got {edges.dtype}")
    edges = edges.long()
    if edges.numel() and (int(edges.min()) < 0 or int(edges.max()) >= num_vertices):
        raise ValueError(f"edge indices must lie in [0, {num_vertices}), got "
                         f"[{int(edges.min())}, {int(edges.max())}]")
    both = torch.cat([edges, edges.flip(0)], dim=1)
    both = both[:, both[0] != both[1]]
    # Sorting by target then source puts each vertex's neighbours in one contiguous row.
    key = torch.unique(both[1] * num_vertices + both[0])
    target, source = key // num_vertices, key % num_vertices
    degree = torch.bincount(target, minlength=num_vertices)
    width = max(1 + (int(degree.max()) if key.numel() else 0), int(min_width))
    row_start = torch.cumsum(degree, 0) - degree
    column = 1 + torch.arange(key.numel(), device=edges.device) - row_start[target]
    self_index = torch.arange(num_vertices, device=edges.device)
    index = self_index[:, None].repeat(1, width)
    mask = torch.zeros(num_vertices, width, dtype=torch.bool, device=edges.device)
    mask[:, 0] = True
    index[target, column] = source
    mask[target, column] = True
    # Stable: each row of the reverse table lists its slots in ascending order.
    flat = index.flatten()
    if not bool((torch.bincount(flat, minlength=num_vertices) == width).all()):
        raise AssertionError("neighbour table is not symmetric")  # unreachable by construction
    reverse = torch.argsort(flat, stable=True)
    position = torch.empty_like(reverse)
    position[reverse] = torch.arange(reverse.numel(), device=edges.device)
    return NeighborTable(index=index, mask=mask, num_edges=int(key.numel()) + num_vertices,
                         reverse=reverse.reshape(num_vertices, width),
                         position=position.reshape(num_vertices, width))


_CHUNK_BYTES = 1 << 28  # transient neighbour gather per chunk: 256 MiB


def _row_chunks(alpha: Tensor, x: Tensor) -> int:
    """Vertices per chunk so that one `(B, chunk, K, D)` gather stays within `_CHUNK_BYTES`."""
    b, _, k, _ = alpha.shape
    per_row = b * k * x.shape[-1] * x.element_size()
    return max(1, _CHUNK_BYTES // max(per_row, 1))


def _gather_rows(values: Tensor, index: Tensor) -> Tensor:
    """`values[:, index]`: `(B, V, C)` by a `(V, K)` table -> `(B, V, K, C)`."""
    return values[:, index]


def _reverse_sum(per_slot: Tensor, reverse: Tensor) -> Tensor:
    """`out[b, j] = sum of per_slot[b, i, k]` over the slots `(i, k)` whose neighbour is j.

    A dense gather over the reverse table and a sum over its K columns: deterministic, no
    scatter, no atomics; the sum runs in float32 and is returned in `per_slot`'s dtype.
    """
    b, v, k, c = per_slot.shape
    flat = per_slot.reshape(b, v * k, c)
    out = per_slot.new_empty(b, v, c)
    step = max(1, _CHUNK_BYTES // max(b * k * c * per_slot.element_size(), 1))
    for lo in range(0, v, step):
        rows = slice(lo, lo + step)
        out[:, rows] = _gather_rows(flat, reverse[rows]).sum(2, dtype=torch.float32)
    return out


class _NeighborGather(torch.autograd.Function):
    """`values[:, index]` whose backward is `_reverse_sum` (autograd's own is a scatter-add)."""

    @staticmethod
    def forward(ctx, values: Tensor, index: Tensor, reverse: Tensor) -> Tensor:
        ctx.save_for_backward(reverse)
        return _gather_rows(values, index)

    @staticmethod
    def backward(ctx, grad: Tensor):
        (reverse,) = ctx.saved_tensors
        return _reverse_sum(grad, reverse), None, None


def neighbor_gather(values: Float[Tensor, "B V C"], graph: NeighborTable
                    ) -> Float[Tensor, "B V K C"]:
    """Every vertex's neighbour values, `values[:, graph.index]`, with a gather backward."""
    return _NeighborGather.apply(values, graph.index, graph.reverse)


class _NeighborAggregate(torch.autograd.Function):
    """`out[b, i, h] = sum_k alpha[b, i, k, h] * x[b, index[i, k]]`, saving no gathers.

    Each chunk of vertices gathers its neighbours' features once, `(B, c, K, D)`, and reduces
    them with one batched matmul `(H, K) @ (K, D)` per vertex: a single pass over the gather
    instead of K read-modify-write passes over the `(B, V, H, D)` output. Backward re-gathers
    (nothing per edge is kept alive between forward and backward); the feature gradient is the
    per-slot message `alpha @ grad`, written in the reverse table's order (`position`: a
    permutation, so no two writes meet) and summed over each vertex's K contiguous slots in
    float32: deterministic, no scatter-add.
    """

    @staticmethod
    def forward(ctx, alpha: Tensor, x: Tensor, index: Tensor, position: Tensor) -> Tensor:
        b, v, _, h = alpha.shape
        out = x.new_empty(b, v, h, x.shape[-1])
        step = _row_chunks(alpha, x)
        for lo in range(0, v, step):
            rows = slice(lo, lo + step)
            gathered = _gather_rows(x, index[rows])                      # (B, c, K, D)
            out[:, rows] = alpha[:, rows].transpose(-1, -2) @ gathered   # (B, c, H, D)
        ctx.save_for_backward(alpha, x, index, position)
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        alpha, x, index, position = ctx.saved_tensors
        b, v, k, _ = alpha.shape
        d = x.shape[-1]
        need_alpha, need_x = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_alpha = torch.empty_like(alpha) if need_alpha else None
        msg = x.new_empty(b, v * k, d) if need_x else None  # slots in reverse-table order
        grad_out = grad_out.to(x.dtype)
        step = _row_chunks(alpha, x)
        for lo in range(0, v, step):
            rows = slice(lo, lo + step)
            g = grad_out[:, rows]                                        # (B, c, H, D)
            if need_alpha:
                gathered = _gather_rows(x, index[rows])                  # (B, c, K, D)
                grad_alpha[:, rows] = gathered @ g.transpose(-1, -2)     # (B, c, K, H)
            if need_x:
                msg[:, position[rows].reshape(-1)] = (alpha[:, rows] @ g).reshape(b, -1, d)
        grad_x = (msg.view(b, v, k, d).sum(2, dtype=torch.float32).to(x.dtype)
                  if need_x else None)
        return grad_alpha, grad_x, None, None


def neighbor_aggregate(alpha: Float[Tensor, "B V K H"], x: Float[Tensor, "B V D"],
                       graph: NeighborTable) -> Float[Tensor, "B V H D"]:
    """Per-head weighted sum of neighbour features, memory-light in autograd (on CUDA by the
    Triton kernels of `learn.model.graph_kernels`, elsewhere by the torch path below).

    Args:
      alpha: `(B, V, K, H)` weights of neighbour `index[i, k]` for vertex i and head h
        (0 on padding).
      x: `(B, V, D)` node features (cast to `alpha`'s dtype is the caller's job).
      graph: the neighbour table.

    Returns:
      `(B, V, H, D)`.
    """
    if graph_kernels.available(x):
        return TritonAggregate.apply(alpha.to(x.dtype), x, graph.index, graph.reverse)
    return _NeighborAggregate.apply(alpha.to(x.dtype), x, graph.index, graph.position)


class GraphAttention(nn.Module):
    """One multi-head GAT layer over a `NeighborTable`, heads averaged (PyG `concat=False`).

    Args:
      dim: feature width d (input and output).
      num_heads: H.
      negative_slope: LeakyReLU slope of the attention logits.
    """

    def __init__(self, dim: int, num_heads: int, negative_slope: float = 0.2):
        super().__init__()
        self.num_heads = num_heads
        self.negative_slope = negative_slope
        self.score_src = nn.Linear(dim, num_heads, bias=False)
        self.score_dst = nn.Linear(dim, num_heads, bias=False)
        # Folds PyG's per-head W_h and the head mean into one projection of the H aggregates.
        self.proj = nn.Linear(num_heads * dim, dim)

    def attention(self, x: Float[Tensor, "B V D"], graph: NeighborTable
                  ) -> Float[Tensor, "B V K H"]:
        """Attention weights over each vertex's neighbours (softmax over K, 0 on padding)."""
        s_src = self.score_src(x)  # (B, V, H)
        s_dst = self.score_dst(x)
        if graph_kernels.available(x):  # one kernel (float32 inside), same result to rounding
            return TritonAttention.apply(s_src, s_dst, graph.index, graph.mask, graph.reverse,
                                         self.negative_slope)
        logits = F.leaky_relu(s_dst[:, :, None, :] + neighbor_gather(s_src, graph),
                              self.negative_slope)
        if logits.dtype in (torch.float16, torch.bfloat16):
            logits = logits.float()  # softmax over few neighbours: keep float32 under autocast
        logits = logits.masked_fill(~graph.mask[None, :, :, None], float("-inf"))
        return torch.softmax(logits, dim=2)

    def forward(self, x: Float[Tensor, "B V D"], graph: NeighborTable) -> Float[Tensor, "B V D"]:
        """GAT update of all vertices of all samples at once.

        Args:
          x: `(B, V, D)` vertex features.
          graph: neighbour table of the V vertices (shared by the batch).

        Returns:
          `(B, V, D)` aggregated features (no residual; the block adds it).
        """
        alpha = self.attention(x, graph)
        device = x.device.type
        if torch.is_autocast_enabled(device):
            # LayerNorm hands float32 to us under autocast; aggregate in the autocast dtype
            # like a matmul would, halving the (B, V, H, D) aggregate.
            x = x.to(torch.get_autocast_dtype(device))
        agg = neighbor_aggregate(alpha, x, graph)  # (B, V, H, D)
        return self.proj(agg.flatten(2))

    def flops(self, num_vertices: int, num_edges: int) -> int:
        """Forward multiply-add FLOPs (2 per MAC) for one sample."""
        h, d = self.num_heads, self.proj.out_features
        scores = 2 * 2 * num_vertices * d * h
        aggregate = 2 * num_edges * h * d
        project = 2 * num_vertices * h * d * d
        return scores + aggregate + project
