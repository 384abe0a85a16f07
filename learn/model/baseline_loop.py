"""Straightforward per-sample implementation of the EgoPHI interaction blocks (bench baseline).

Same architecture and parameter layout as `EgoPHI` (load one's `state_dict` into the other),
written the way the reference code computes it: each sample of the batch in turn, GAT as
per-edge messages (`x_j` gathered for every edge and head, scatter softmax, scatter-add, as PyG
`GATConv` does), and cross-attention with an explicitly materialized attention matrix (as
`nn.MultiheadAttention` without fused kernels). `bench` measures the batched model against it;
the tests check that both give the same outputs.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from egophi.learn.model.blocks import (
    MESHES,
    CrossAttention,
    InteractionBlock,
    context_meshes,
)
from egophi.learn.model.config import ModelConfig
from egophi.learn.model.egophi import EgoPHI
from egophi.learn.model.graph import GraphAttention, NeighborTable


def gat_edges(layer: GraphAttention, x: Tensor, source: Tensor, target: Tensor) -> Tensor:
    """One GAT layer on one sample by per-edge messages.

    Args:
      layer: the parameters.
      x: `(V, D)` features.
      source, target: `(E,)` edges (self-loops included), messages flow source -> target.

    Returns:
      `(V, D)`.
    """
    v, d = x.shape
    h = layer.num_heads
    logits = F.leaky_relu(layer.score_src(x)[source] + layer.score_dst(x)[target],
                          layer.negative_slope).float()                       # (E, H)
    peak = torch.full((v, h), float("-inf"), device=x.device)
    peak = peak.scatter_reduce(0, target[:, None].expand(-1, h), logits, "amax")
    weight = torch.exp(logits - peak[target])
    total = torch.zeros(v, h, device=x.device).index_add_(0, target, weight)
    alpha = (weight / total[target]).to(x.dtype)                              # (E, H)
    messages = alpha[:, :, None] * x[source][:, None, :]                      # (E, H, D)
    agg = torch.zeros(v, h, d, device=x.device, dtype=messages.dtype)
    agg = agg.index_add_(0, target, messages)
    return layer.proj(agg.reshape(v, h * d))


def cross_attention_explicit(layer: CrossAttention, x: Tensor, context: Tensor,
                             key_mask: Tensor | None) -> Tensor:
    """Cross-attention of one sample with the full `(H, Lq, Lk)` weight matrix in memory.

    Args:
      layer: the parameters.
      x: `(1, Lq, D)`; context: `(1, Lk, D)`; key_mask: `(1, Lk)` or None.

    Returns:
      `(1, Lq, D)`.
    """
    q, k, v = layer.project(x, context)
    scores = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])                # (1, H, Lq, Lk)
    if key_mask is not None:
        keep = F.pad(key_mask, (1, 0), value=True)[:, None, None, :]
        scores = scores.masked_fill(~keep, float("-inf"))
    o = torch.softmax(scores.float(), dim=-1).to(v.dtype) @ v
    b, h, lq, dh = o.shape
    return layer.out(o.transpose(1, 2).reshape(b, lq, h * dh))


def block_one_sample(block: InteractionBlock, feats: dict[str, Tensor],
                     edges: dict[str, tuple[Tensor, Tensor]],
                     key_masks: dict[str, Tensor | None]) -> dict[str, Tensor]:
    """`InteractionBlock.forward` for one sample (features `(1, V, D)`), naive kernels."""
    g = {}
    for m in MESHES:
        layer = block.layers[m]
        upd = gat_edges(layer.gat, feats[m][0], *edges[m])[None]
        g[m] = layer.norm_gat(feats[m] + upd)
    out = {}
    for m in MESHES:
        layer = block.layers[m]
        context = torch.cat([g[o] for o in context_meshes(m)], dim=1)
        a = layer.norm_cross(g[m] + cross_attention_explicit(layer.cross, g[m], context,
                                                             key_masks[m]))
        out[m] = layer.norm_ffn(a + layer.ffn(a))
    return out


class BaselineEgoPHI(EgoPHI):
    """`EgoPHI` whose interaction blocks loop over the samples with per-edge kernels."""

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)

    def run_blocks(self, blocks: nn.ModuleList, feats: dict[str, Tensor],
                   graphs: dict[str, NeighborTable], key_masks: dict[str, Tensor | None]
                   ) -> dict[str, Tensor]:
        edges = {m: graphs[m].edge_list() for m in MESHES}
        batch = feats["object"].shape[0]
        outputs = []
        for b in range(batch):
            sample = {m: feats[m][b:b + 1] for m in MESHES}
            masks = {m: None if key_masks[m] is None else key_masks[m][b:b + 1]
                     for m in MESHES}
            for block in blocks:
                sample = block_one_sample(block, sample, edges, masks)
            outputs.append(sample)
        return {m: torch.cat([o[m] for o in outputs], dim=0) for m in MESHES}
