"""Shape buckets: a training batch padded to fixed shapes, with masks for what was padded.

`torch.compile` with static shapes (`dynamic=False`) compiles once per input shape, and a CUDA
graph holds for one shape. Objects differ in vertex count, edge count and neighbour-table width,
and an object's last batch of an epoch is short; `pad_batch` pads all of them to a bucket, so
every batch of the objects of one bucket has the same shapes:

- object vertices: up to the next multiple of `vertex_multiple`. A padded vertex copies the
  sample's first vertex (template and posed targets) and has zero contact / force targets and
  zero per-vertex statistics; `obj_vertex_valid` (B, VO) bool marks the real vertices.
- neighbour-table width K (max degree + 1): up to the next multiple of `NEIGHBOR_MULTIPLE`,
  written to `batch["bucket"]["neighbor_width"]`, which `EgoPHI.prepare` reads.
- object edges: up to `(K - 1) * VO` of the bucket (every deduplicated edge list fits), with
  self-edges (0, 0); `edge_valid["object"]` (E,) bool marks the real ones.
- samples: up to `batch_size` by copies of sample 0; `sample_valid` (B,) bool marks the real
  ones (no recompile at an epoch's short batches).
- the per-object float statistics (`contact_ratio`, `force_typical`) become 0-d tensors, so a
  compiled step does not guard on (and recompile for) their values.

Guarantee (tests/learn/test_buckets.py): on the real vertices of the real samples, the
network's outputs, the losses and their gradients equal those of the unpadded batch to float
rounding. Padded vertices have no edges (their self-loop only), are masked out of the
cross-attention keys, the pooled object feature, the template's centroid and radius and the
hands' nearest object vertex; the losses give them and padded samples zero weight.
"""

from __future__ import annotations

import torch
from torch import Tensor

from egophi.sim.formats.label_schema import key_of

#: The neighbour-table width is padded to a multiple of this (K of meshes is about 7 to 20).
NEIGHBOR_MULTIPLE = 8
#: Per-vertex object entries of a batch (dim 1 is the object's vertices).
OBJECT_VERTEX_KEYS = ("obj_template", "obj_verts", key_of("object", "contact"),
                      key_of("object", "force"), "object_force_mag", "object_force_dir")
#: Top-level entries shared by the batch's samples (all other tensors are per sample).
SHARED_KEYS = ("edges", "edge_valid", "stats", "contact_freq", "contact_ratio", "force_typical",
               "force_mean", "rot_init", "force_scale", "bucket")
#: Per-vertex object statistics (`stats` entries and their top-level copies), padded with 0.
_VERTEX_STATS = ("contact_freq", "force_mean")
_FLOAT_STATS = ("contact_ratio", "force_typical")


def round_up(n: int, multiple: int) -> int:
    """The smallest multiple of `multiple` that is >= n (and >= `multiple`)."""
    return max(1, -(-int(n) // multiple)) * multiple


def neighbor_width(edges: Tensor, num_vertices: int) -> int:
    """K of `learn.model.graph.build_neighbor_table(edges, num_vertices)`: 1 + the largest
    number of distinct neighbours of a vertex (edges made undirected, self-edges dropped)."""
    e = edges.long().cpu()
    both = torch.cat([e, e.flip(0)], dim=1)
    both = both[:, both[0] != both[1]]
    if not both.numel():
        return 1
    key = torch.unique(both[1] * num_vertices + both[0])
    return 1 + int(torch.bincount(key // num_vertices, minlength=num_vertices).max())


def bucket_shapes(num_vertices: int, edges: Tensor, vertex_multiple: int) -> dict[str, int]:
    """The bucket of an object: `object_verts`, `neighbor_width`, `object_edges`.

    The edge bucket `(neighbor_width - 1) * object_verts` holds any deduplicated edge list
    (listed in both directions); a longer list (duplicates) takes the next multiple of
    `object_verts` above its length.
    """
    if vertex_multiple < 1:
        raise ValueError(f"vertex_multiple must be >= 1, got {vertex_multiple}")
    verts = round_up(num_vertices, vertex_multiple)
    width = round_up(neighbor_width(edges, num_vertices), NEIGHBOR_MULTIPLE)
    n_edges = (width - 1) * verts
    if edges.shape[1] > n_edges:
        n_edges = round_up(edges.shape[1], verts)
    return {"object_verts": verts, "neighbor_width": width, "object_edges": n_edges}


def _pad_vertices(x: Tensor, size: int, fill: str) -> Tensor:
    """`x` (B, V, ...) padded along dim 1 to `size` with copies of vertex 0 or with zeros."""
    extra = size - x.shape[1]
    if extra <= 0:
        return x
    shape = (x.shape[0], extra, *x.shape[2:])
    pad = x[:, :1].expand(shape) if fill == "first" else x.new_zeros(shape)
    return torch.cat([x, pad], dim=1)


def _pad_samples(x: Tensor, size: int) -> Tensor:
    """`x` (B, ...) padded along dim 0 to `size` with copies of sample 0."""
    extra = size - x.shape[0]
    return x if extra <= 0 else torch.cat([x, x[:1].expand(extra, *x.shape[1:])])


def pad_batch(batch: dict, vertex_multiple: int = 256, batch_size: int | None = None) -> dict:
    """A copy of a batch (the `learn.data.dataset` contract) padded to its bucket (see the
    module docstring); the input is not changed.

    Args:
      batch: one object's batch, not padded before (ValueError if it holds `obj_vertex_valid`).
      vertex_multiple: object vertices are padded to a multiple of this.
      batch_size: samples are padded to this many (None: as many as the batch has).

    Returns:
      The padded batch with `obj_vertex_valid`, `sample_valid`, `edge_valid` and `bucket`.
    """
    if "obj_vertex_valid" in batch:
        raise ValueError("the batch is padded already")
    nv, b = batch["obj_template"].shape[1], batch["obj_template"].shape[0]
    if batch_size is not None and batch_size < b:
        raise ValueError(f"batch_size {batch_size} is smaller than the batch ({b})")
    edges = batch["edges"]["object"]
    shapes = bucket_shapes(nv, edges, vertex_multiple)
    size, n_edges = shapes["object_verts"], shapes["object_edges"]
    out = dict(batch)
    device = batch["obj_template"].device
    for key in OBJECT_VERTEX_KEYS:
        if key in batch:
            fill = "first" if key in ("obj_template", "obj_verts") else "zero"
            out[key] = _pad_vertices(batch[key], size, fill)
    valid = torch.zeros(b, size, dtype=torch.bool, device=device)
    valid[:, :nv] = True
    out["obj_vertex_valid"] = valid
    pad_e = edges.new_zeros(2, n_edges - edges.shape[1])
    out["edges"] = {**batch["edges"], "object": torch.cat([edges, pad_e], dim=1)}
    edge_valid = torch.zeros(n_edges, dtype=torch.bool, device=edges.device)
    edge_valid[:edges.shape[1]] = True
    out["edge_valid"] = {"object": edge_valid}
    for holder in (out, out.get("stats")):
        if holder is None:
            continue
        if holder is not out:
            holder = out["stats"] = dict(holder)
        for key in _VERTEX_STATS:
            if holder.get(key) is not None and holder[key].get("object") is not None:
                holder[key] = {**holder[key],
                               "object": _pad_vertices(holder[key]["object"][None], size,
                                                       "zero")[0]}
        for key in _FLOAT_STATS:
            if holder.get(key) is not None:
                holder[key] = {m: torch.as_tensor(v, dtype=torch.float32, device=device)
                               for m, v in holder[key].items()}
    target = b if batch_size is None else batch_size
    sample_valid = torch.zeros(target, dtype=torch.bool, device=device)
    sample_valid[:b] = True
    if target > b:
        for key, value in list(out.items()):
            if key not in SHARED_KEYS and isinstance(value, Tensor):
                out[key] = _pad_samples(value, target)
        if isinstance(out.get("meta"), list):
            out["meta"] = out["meta"] + [out["meta"][0]] * (target - b)
    out["sample_valid"] = sample_valid
    out["bucket"] = shapes
    return out
