"""Seconds the first `fit --compile` training step spends compiling (RESULTS.md, issue 34).

    python scripts/learn_compile_time.py CONFIG BATCH OBJECT_VERTS HAND_VERTS

Runs `learn.model.compile.compile_step` (inductor, the default backend) on a synthetic batch,
forward, losses and backward, three times, and prints one JSON line: the first step's wall
and CPU seconds (this process and its waited children, e.g. the C++ compiler) minus the last
step's (`compile_s`, `compile_cpu_s`), and the graphs dynamo built. Set
`TORCHINDUCTOR_CACHE_DIR` to a fresh directory for a cold compile, and
`TORCHINDUCTOR_COMPILE_THREADS=1` for CPU seconds that count every compile.
"""

from __future__ import annotations

import json
import resource
import sys
import time

import torch


def cpu_seconds() -> float:
    own, children = (resource.getrusage(w) for w in (resource.RUSAGE_SELF,
                                                     resource.RUSAGE_CHILDREN))
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def main(config: str, batch_size: int, object_verts: int, hand_verts: int) -> dict:
    from torch._dynamo.utils import counters

    from egophi.learn.model.compile import compile_step
    from egophi.learn.model.config import loss_config, model_config
    from egophi.learn.model.egophi import EgoPHI
    from egophi.learn.model.losses import compute_losses
    from egophi.learn.testing import synthetic_batch

    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = EgoPHI(model_config(config)).train()
    batch = synthetic_batch(batch_size, object_verts=object_verts, hand_verts=hand_verts, seed=1)
    step = compile_step(net, compute_losses, loss_config("paper"))
    prepared = net.prepare(batch)
    wall, cpu = [], []
    for _ in range(3):
        t, c = time.perf_counter(), cpu_seconds()
        loss, _ = step(batch, prepared)
        loss.backward()
        wall.append(time.perf_counter() - t)
        cpu.append(cpu_seconds() - c)
    return {"config": config, "batch": batch_size, "object_verts": object_verts,
            "hand_verts": hand_verts, "first_s": wall[0], "steady_s": wall[-1],
            "compile_s": wall[0] - wall[-1], "compile_cpu_s": cpu[0] - cpu[-1],
            "loss": float(loss), "unique_graphs": counters["stats"]["unique_graphs"],
            "torch": torch.__version__}


if __name__ == "__main__":
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    print(json.dumps(main(sys.argv[1], *(int(a) for a in sys.argv[2:]))))
