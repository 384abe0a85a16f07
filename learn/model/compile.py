"""`torch.compile` of the EgoPHI network: the whole training forward as one graph, or its regions.

`compile_step` compiles a training step's forward and losses as one graph with
`fullgraph=True` (a graph break raises). Its repeated blocks (16 interaction-block runs and 12
ViT blocks in the paper config) are nested compile regions (`mark_regions`): dynamo traces
each block once and the compiler reuses the compiled block for every run of the same shapes,
so the graph is not unrolled and compiles in a fraction of the time. The network's only host-synchronizing work, the
neighbour tables and key masks of `EgoPHI.prepare`, runs before the call, so nothing
data-dependent is left inside. Shapes are static (`dynamic=False`): one graph per batch shape
(batch size, vertex counts, neighbour-table width, edge count); `fit --compile` pads its
batches to shape buckets (`learn.data.buckets.pad_batch`), so that is one graph per bucket.

`compile_regions` compiles each repeated block instead (the interaction blocks and the ViT
blocks; each region compiles once per shape and serves every instance). It compiles in
seconds where the whole graph takes minutes, but the glue between the regions stays eager.
"""

from __future__ import annotations

import types
import warnings
from collections.abc import Callable

import torch
from torch import nn

# One region function per block class, bound to each of its blocks: a region is reused across
# the calls of one function, and dynamo traces a bound method with the block as `self`.
_REGIONS: dict[type, Callable] = {}


def _region(cls: type) -> Callable:
    if cls not in _REGIONS:
        _REGIONS[cls] = torch.compiler.nested_compile_region(cls.forward)
    return _REGIONS[cls]


# Nested regions whose blocks hold custom autograd Functions fail to trace on torch 2.11
# (dynamo's subgraph dedup reads a missing `example_value`); verified on 2.14.
REGIONS_MIN_TORCH = (2, 14)


def regions_supported() -> bool:
    """Whether this torch traces the network's blocks as nested compile regions."""
    return tuple(int(p) for p in torch.__version__.split("+")[0].split(".")[:2]) >= REGIONS_MIN_TORCH


def mark_regions(model: nn.Module) -> list[nn.Module]:
    """Make the interaction blocks and the ViT blocks of an `EgoPHI` (or a DDP wrapper of one)
    nested compile regions (`torch.compiler.nested_compile_region`) in place: under
    `torch.compile` each is traced and compiled once per input shape and reused by the other
    blocks, instead of being unrolled; in eager mode the call is the block's own forward.

    Returns:
      The marked blocks (the state-dict keys do not change).
    """
    net = getattr(model, "module", model)
    blocks = [*net.pose_blocks, *net.force_blocks, *net.backbone.vit.blocks]
    for block in blocks:
        block.forward = types.MethodType(_region(type(block)), block)
    return blocks


def compile_step(model: nn.Module, loss_fn: Callable, loss_cfg, **options) -> Callable:
    """`(batch, prepared) -> loss_fn(model(batch, prepared=prepared), batch, loss_cfg)` as one
    `torch.compile` graph (`fullgraph=True`, `dynamic=False` unless given).

    Call it under the step's autocast (the graph is traced with the ambient autocast state),
    with `prepared = EgoPHI.prepare(batch)` computed outside; `backward()` on its loss runs the
    compiled backward. `model` may be a DDP wrapper of an `EgoPHI`.

    Args:
      model: the network (its parameters are graph inputs: training updates them in place);
        its blocks become nested compile regions (`mark_regions`) where `regions_supported`.
      loss_fn: `(outputs, batch, loss_cfg) -> (total, terms)` (`learn.model.losses`).
      loss_cfg: passed to `loss_fn`.
      **options: `torch.compile` options (`mode`, `backend`, ...).

    Returns:
      The compiled step function.
    """
    options.setdefault("fullgraph", True)
    options.setdefault("dynamic", False)
    if regions_supported():
        mark_regions(model)
    else:
        warnings.warn(f"torch {torch.__version__} cannot trace the blocks as nested compile "
                      f"regions (needs >= {'.'.join(map(str, REGIONS_MIN_TORCH))}): the graph "
                      "is unrolled and compiles several times slower", stacklevel=2)

    def forward_losses(batch: dict, prepared: tuple[dict, dict]):
        return loss_fn(model(batch, prepared=prepared), batch, loss_cfg)

    return torch.compile(forward_losses, **options)


def compile_regions(model: nn.Module, **options) -> list[nn.Module]:
    """`torch.compile` the interaction blocks and the backbone's transformer blocks in place,
    each with `fullgraph=True` (a graph break raises).

    The state-dict keys do not change (`nn.Module.compile` keeps the module tree), so
    checkpoints load into compiled and eager models alike.

    Args:
      model: an `egophi.learn.model.egophi.EgoPHI` (or a subclass).
      **options: `nn.Module.compile` options (`mode`, `backend`, `dynamic`, ...).

    Returns:
      The compiled modules.
    """
    options.setdefault("fullgraph", True)
    regions = [*model.pose_blocks, *model.force_blocks, *model.backbone.vit.blocks]
    for region in regions:
        region.compile(**options)
    return regions
