# ruff: noqa: F722  (jaxtyping shape strings such as "B V 3" are not forward references)
"""Graph-based Interaction Block (paper Sec. 3.5.2; reference code `InteractionBlock`).

Per mesh m in (left, right, object):

    g_m = LN(h_m + GAT_m(h_m))                              intra-mesh, over mesh edges
    a_m = LN(g_m + CrossAttn_m(g_m, [g_o for o != m]))       mesh m attends to the other two
    out_m = LN(a_m + FFN_m(a_m))

Cross-attention uses `torch.nn.functional.scaled_dot_product_attention` on its fused (flash or
memory-efficient) kernels: no attention matrix is materialized. Each context starts with a
learned "null" token so that a mesh whose context is entirely masked (both hands invalid, for
the object) still has a well-defined softmax. Invalid hands are excluded without an `attn_mask`
(a boolean or float mask sends SDPA to kernels that materialize a `(B, H, Lq, Lk)` bias): the
head dimension gets one extra channel, 1 in every query and `MASK_SCORE / scale` in every
invalid key (0 in valid ones), so an invalid key's score drops by `-MASK_SCORE` and its softmax
weight is exactly 0 in float32 (`exp(-1e4)` underflows) for any scores of realistic size.

Also here: the per-vertex input embedding and output heads around the blocks
(`VertexEmbedding`, `VertexHeads`).
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor, nn
from torch.utils.checkpoint import (
    CheckpointPolicy,
    checkpoint,
    create_selective_checkpoint_contexts,
)

from egophi.learn.model.graph import GraphAttention, NeighborTable

MESHES: tuple[str, ...] = ("left", "right", "object")

#: Score offset of a masked key (after the softmax scale): its weight is exp(-1e4) = 0.
MASK_SCORE = -1.0e4
#: Extra head channels of the masked path (the bias channel, padded to a multiple of 8).
_MASK_CHANNELS = 8


def masked_attention(q: Float[Tensor, "B H Lq Dh"], k: Float[Tensor, "B H Lk Dh"],
                     v: Float[Tensor, "B H Lk Dh"], key_valid: Bool[Tensor, "B Lk"]
                     ) -> Float[Tensor, "B H Lq Dh"]:
    """Softmax attention over the valid keys only, with no `attn_mask` (fused kernels).

    Equal to `scaled_dot_product_attention(q, k, v, attn_mask=key_valid[:, None, None])` as
    long as every row has a valid key and scores stay far above `MASK_SCORE`; see the module
    docstring. Costs `_MASK_CHANNELS` more head channels.
    """
    b, h, lq, dh = q.shape
    lk = k.shape[2]
    scale = dh ** -0.5
    bias = torch.where(key_valid, 0.0, MASK_SCORE / scale).to(k.dtype)        # (B, Lk)
    pad = _MASK_CHANNELS - 1
    q = torch.cat([q, q.new_ones(b, h, lq, 1), q.new_zeros(b, h, lq, pad)], dim=-1)
    k = torch.cat([k, bias[:, None, :, None].expand(b, h, lk, 1), k.new_zeros(b, h, lk, pad)],
                  dim=-1)
    v = F.pad(v, (0, _MASK_CHANNELS))
    return F.scaled_dot_product_attention(q, k, v, scale=scale)[..., :dh]


_aten = torch.ops.aten
#: Ops whose outputs `recompute_cheap` keeps: the Linear layers' matmuls. Not `bmm`: the GAT
#: aggregate's per-vertex `(H, K) @ (K, d)` products are the cheap, wide part it recomputes.
_KEEP = frozenset({_aten.mm.default, _aten.addmm.default})


def _keep_matmuls(ctx, op, *args, **kwargs) -> CheckpointPolicy:
    return CheckpointPolicy.MUST_SAVE if op in _KEEP else CheckpointPolicy.PREFER_RECOMPUTE


def recompute_cheap(fn, *args):
    """`fn(*args)`, saving for backward only the region's inputs and its matmul outputs; the
    rest (activations, gathers, the GAT aggregate) is recomputed in backward from them
    (selective activation checkpointing, `torch.utils.checkpoint`). Plain `fn(*args)` when no
    gradient is recorded."""
    if not torch.is_grad_enabled():
        return fn(*args)
    return checkpoint(fn, *args, use_reentrant=False,
                      context_fn=functools.partial(create_selective_checkpoint_contexts,
                                                   _keep_matmuls))


def context_meshes(mesh: str) -> tuple[str, ...]:
    """The meshes that `mesh` attends to, in the order their features are concatenated."""
    return tuple(m for m in MESHES if m != mesh)


class CrossAttention(nn.Module):
    """Multi-head attention of queries to a context with a learned null key/value.

    Args:
      dim: d (divisible by `num_heads`).
      num_heads: H.

    Raises:
      ValueError: `dim` not divisible by `num_heads`.
    """

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"d_model {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)
        self.null = nn.Parameter(torch.randn(1, 1, dim) * 0.02)

    def project(self, x: Float[Tensor, "B Lq D"], context: Float[Tensor, "B Lk D"]
                ) -> tuple[Tensor, Tensor, Tensor]:
        """Queries `(B, H, Lq, Dh)` and keys / values `(B, H, 1 + Lk, Dh)` (null token first)."""
        b, lq, d = x.shape
        h = self.num_heads
        context = torch.cat([self.null.expand(b, 1, d).to(context.dtype), context], dim=1)
        q = self.q(x).view(b, lq, h, d // h).transpose(1, 2)
        k, v = self.kv(context).view(b, -1, 2, h, d // h).permute(2, 0, 3, 1, 4)
        return q, k, v

    def forward(self, x: Float[Tensor, "B Lq D"], context: Float[Tensor, "B Lk D"],
                key_mask: Bool[Tensor, "B Lk"] | None = None) -> Float[Tensor, "B Lq D"]:
        """Attend `x` to `context`.

        Args:
          x: `(B, Lq, D)` queries.
          context: `(B, Lk, D)` keys/values.
          key_mask: `(B, Lk)` True = attend; None = all keys valid.

        Returns:
          `(B, Lq, D)`.
        """
        q, k, v = self.project(x, context)
        if key_mask is None:
            o = F.scaled_dot_product_attention(q, k, v)
        else:
            o = masked_attention(q, k, v, F.pad(key_mask, (1, 0), value=True))
        b, h, lq, dh = o.shape
        return self.out(o.transpose(1, 2).reshape(b, lq, h * dh))

    def flops(self, num_queries: int, num_keys: int) -> int:
        """Forward FLOPs for one sample."""
        d = self.q.in_features
        lk = num_keys + 1
        return 2 * num_queries * d * d * 2 + 2 * lk * d * 2 * d + 2 * 2 * num_queries * lk * d


class MeshLayers(nn.Module):
    """The GAT, cross-attention and FFN sub-layers (with their norms) of one mesh in a block."""

    def __init__(self, dim: int, num_heads: int, ffn_ratio: int = 4,
                 negative_slope: float = 0.2):
        super().__init__()
        self.gat = GraphAttention(dim, num_heads, negative_slope)
        self.norm_gat = nn.LayerNorm(dim)
        self.cross = CrossAttention(dim, num_heads)
        self.norm_cross = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_ratio * dim), nn.GELU(),
                                 nn.Linear(ffn_ratio * dim, dim))
        self.norm_ffn = nn.LayerNorm(dim)

    def ffn_flops(self, num_vertices: int) -> int:
        """Forward FLOPs of the FFN for one sample."""
        return 2 * 2 * num_vertices * self.ffn[0].in_features * self.ffn[0].out_features


class InteractionBlock(nn.Module):
    """One interaction block over the three meshes (separate weights per mesh).

    Args:
      dim: d.
      num_heads: H.
      ffn_ratio: FFN hidden width / d.
      negative_slope: GAT LeakyReLU slope.
      recompute: `ModelConfig.selective_recompute` (`recompute_cheap` around the GAT and the FFN).
    """

    def __init__(self, dim: int, num_heads: int, ffn_ratio: int = 4,
                 negative_slope: float = 0.2, recompute: bool = False):
        super().__init__()
        self.recompute = recompute
        self.layers = nn.ModuleDict(
            {m: MeshLayers(dim, num_heads, ffn_ratio, negative_slope) for m in MESHES})

    def forward(self, feats: dict[str, Float[Tensor, "B V D"]],
                graphs: dict[str, NeighborTable],
                key_masks: dict[str, Bool[Tensor, "B Lk"] | None]
                ) -> dict[str, Float[Tensor, "B V D"]]:
        """Run the block on all samples at once.

        Args:
          feats: mesh -> `(B, V_m, D)` vertex features.
          graphs: mesh -> neighbour table (shared by the batch).
          key_masks: mesh -> `(B, sum of the context meshes' V)` validity of the keys that
            mesh attends to (concatenated in `context_meshes` order), or None if all valid.

        Returns:
          mesh -> `(B, V_m, D)` updated features.
        """
        run = recompute_cheap if self.recompute else (lambda fn, *args: fn(*args))
        g = {m: self.layers[m].norm_gat(feats[m] + run(self.layers[m].gat, feats[m], graphs[m]))
             for m in MESHES}
        out = {}
        for m in MESHES:
            layer = self.layers[m]
            context = torch.cat([g[o] for o in context_meshes(m)], dim=1)
            a = layer.norm_cross(g[m] + layer.cross(g[m], context, key_masks[m]))
            out[m] = layer.norm_ffn(a + run(layer.ffn, a))
        return out

    def flops(self, num_vertices: dict[str, int], num_edges: dict[str, int]) -> dict[str, int]:
        """Forward FLOPs for one sample, split into `gat`, `cross_attention`, `ffn`."""
        total = {"gat": 0, "cross_attention": 0, "ffn": 0}
        for m in MESHES:
            layer = self.layers[m]
            keys = sum(num_vertices[o] for o in context_meshes(m))
            total["gat"] += layer.gat.flops(num_vertices[m], num_edges[m])
            total["cross_attention"] += layer.cross.flops(num_vertices[m], keys)
            total["ffn"] += layer.ffn_flops(num_vertices[m])
        return total


class VertexEmbedding(nn.Module):
    """Visual feature + k geometric 3-vectors -> one d-dim vertex embedding (Linear, GELU)."""

    def __init__(self, visual_dim: int, num_geometry: int, dim: int):
        super().__init__()
        self.visual = nn.Linear(visual_dim, dim)
        self.geometry = nn.ModuleList(nn.Linear(3, dim) for _ in range(num_geometry))
        self.fuse = nn.Linear((1 + num_geometry) * dim, dim)

    def forward(self, visual: Float[Tensor, "B V C"], *geometry: Float[Tensor, "B V 3"]
                ) -> Float[Tensor, "B V D"]:
        parts = [self.visual(visual)] + [lin(g.to(visual.dtype))
                                         for lin, g in zip(self.geometry, geometry, strict=True)]
        return F.gelu(self.fuse(torch.cat(parts, dim=-1)))

    def flops(self, num_vertices: int) -> int:
        """Forward FLOPs for one sample."""
        d = self.fuse.out_features
        return 2 * num_vertices * d * (self.visual.in_features + 3 * len(self.geometry)
                                       + self.fuse.in_features)


def _mlp(dim_in: int, dim_hidden: int, dim_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim_in, dim_hidden), nn.GELU(), nn.Linear(dim_hidden, dim_out))


class VertexHeads(nn.Module):
    """Per-vertex contact logit, magnitude logit and direction (three MLPs d -> d/2 -> k)."""

    def __init__(self, dim: int):
        super().__init__()
        self.contact = _mlp(dim, dim // 2, 1)
        self.magnitude = _mlp(dim, dim // 2, 1)
        self.direction = _mlp(dim, dim // 2, 3)

    def forward(self, h: Float[Tensor, "B V D"], prior_logit: Tensor | None = None,
                typical: Tensor | None = None) -> dict[str, Tensor]:
        """Output dict of one mesh (float32): see `EgoPHI.forward`.

        Args:
          h: vertex features.
          prior_logit: optional (V,) log-odds added to the contact logits.
          typical: optional typical magnitude (scalar or (V,)); then `mag = typical * exp(head)`
            (clamped to [-10, 5] in the exponent), else `sigmoid(head)`.
        """
        logit = self.contact(h)[..., 0].float()
        if prior_logit is not None:
            logit = logit + prior_logit.float()
        contact = torch.sigmoid(logit)
        raw_mag = self.magnitude(h)[..., 0].float()
        if typical is None:
            mag = torch.sigmoid(raw_mag)
        else:
            mag = typical.float() * torch.exp(raw_mag.clamp(-10.0, 5.0))
        raw = self.direction(h).float()
        direction = raw / raw.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        force = (contact * mag)[..., None] * direction
        return {"contact_logit": logit, "contact": contact, "force_mag": mag,
                "force_dir": direction, "force": force}

    def flops(self, num_vertices: int) -> int:
        """Forward FLOPs for one sample."""
        d = self.contact[0].in_features
        return 2 * num_vertices * (3 * d * (d // 2) + (d // 2) * (1 + 1 + 3))
