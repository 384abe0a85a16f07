"""Regional `torch.compile` of the EgoPHI network: each repeated block one graph, no breaks.

Every pose iteration and every block of a stack runs the same code on the same shapes, so each
region compiles once per input shape and is reused by the other instances (their parameters are
graph inputs under `torch.compile`'s default `inline_inbuilt_nn_modules`), instead of one graph
of the whole unrolled forward (16 block runs: 3 IRM iterations x 4 pose blocks + 4 force
blocks). The glue between the regions (sampling, pose composition, heads) stays eager.
"""

from __future__ import annotations

from torch import nn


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
