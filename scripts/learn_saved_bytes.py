"""Bytes one training forward saves for backward, by module (RESULTS.md, issue 34).

    python scripts/learn_saved_bytes.py CONFIG BATCH OBJECT_VERTS [FIELD=true ...]

One forward and the losses of a synthetic batch (778 vertices per hand) under bf16 autocast,
inside `torch.autograd.graph.saved_tensors_hooks`: every distinct storage saved for backward
(parameters left out; what selective checkpointing keeps routed through the hooks too) is
counted once, under the innermost module running when it was saved (block indices and the
two hands merged). Prints JSON: MiB per sample by module, largest first. Per sample without
the batch-independent part (autocast's weight copies): run BATCH 1 and 2 and subtract.
`FIELD=true` (or false) sets a boolean `ModelConfig` field, e.g. `selective_recompute=true`.
"""

from __future__ import annotations

import collections
import functools
import json
import re
import sys

import torch


def _key(name: str) -> str:
    name = re.sub(r"\.\d+\.", ".*.", name)
    name = re.sub(r"^(pose|force)_blocks\.\*\.", "blocks.", name)
    return re.sub(r"layers\.(left|right)", "layers.hand", name)


def main(config: str, batch_size: int, object_verts: int, changes: dict) -> dict:
    from egophi.learn.model import blocks
    from egophi.learn.model.config import loss_config, model_config
    from egophi.learn.model.egophi import EgoPHI
    from egophi.learn.model.losses import compute_losses
    from egophi.learn.testing import synthetic_batch

    blocks.checkpoint = functools.partial(blocks.checkpoint, respect_saved_tensors_hooks=True)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = EgoPHI(model_config(config, **changes)).train()
    batch = synthetic_batch(batch_size, object_verts=object_verts, hand_verts=778, seed=1)
    stack = ["(top)"]
    for name, module in net.named_modules():
        module.register_forward_pre_hook(lambda m, a, n=name: stack.append(n))
        module.register_forward_hook(lambda m, a, o: (stack.pop(), None)[1])
    seen = {p.untyped_storage().data_ptr() for p in net.parameters()}
    table: collections.Counter = collections.Counter()

    def pack(t):
        s = t.untyped_storage()
        if s.data_ptr() not in seen:  # each storage once: views share one
            seen.add(s.data_ptr())
            table[_key(stack[-1])] += s.nbytes()
        return t

    with (torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t),
          torch.autocast("cpu", dtype=torch.bfloat16)):
        compute_losses(net(batch), batch, loss_config("paper"))
    total = sum(table.values())
    return {"config": config, "changes": changes, "batch": batch_size,
            "object_verts": object_verts, "total_MiB_per_sample": total / batch_size / 2**20,
            "rows": [{"module": k, "MiB_per_sample": v / batch_size / 2**20}
                     for k, v in table.most_common()]}


if __name__ == "__main__":
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    fields = dict(a.split("=", 1) for a in sys.argv[4:])
    print(json.dumps(main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]),
                          {k: v.lower() == "true" for k, v in fields.items()}), indent=1))
