"""Profile one EgoPHI training step on CUDA: top kernels, SDPA backends, launches, compile time.

Uses only the learner's public API (`EgoPHI`, `prepare`, `compute_losses`, `synthetic_batch`),
so the same script profiles any tree on PYTHONPATH (the before/after of RESULTS.md).

  python scripts/learn_profile.py --batch 8 --object-verts 1000 --out prof.json [--compile]
  python scripts/learn_profile.py ... --masked   # one hand invalid: the key-mask path
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter

import torch

from egophi.learn.model.config import loss_config, model_config
from egophi.learn.model.egophi import EgoPHI
from egophi.learn.model.losses import compute_losses
from egophi.learn.testing import synthetic_batch

SDPA_OPS = ("aten::_scaled_dot_product_flash_attention",
            "aten::_scaled_dot_product_efficient_attention",
            "aten::_scaled_dot_product_cudnn_attention",
            "aten::_scaled_dot_product_attention_math",
            "aten::_scaled_dot_product_flash_attention_for_cpu",
            "aten::_flash_attention_forward", "aten::_efficient_attention_forward")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="paper")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--object-verts", type=int, default=1000)
    p.add_argument("--masked", action="store_true", help="left hand invalid in half the batch")
    p.add_argument("--compile", action="store_true", help="torch.compile the model first")
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--out", required=True)
    args = p.parse_args()

    device = torch.device("cuda")
    torch.manual_seed(0)
    model = EgoPHI(model_config(args.config)).to(device).train()
    batch = synthetic_batch(args.batch, args.object_verts, 778, device, 0)
    if args.masked:
        batch["left_valid"][: max(1, args.batch // 2)] = False
    loss_cfg = loss_config("paper")
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    run = torch.compile(model) if args.compile else model
    prepared = model.prepare(batch)

    def step():
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            out = run(batch, prepared=prepared)
        total, _ = compute_losses(out, batch, loss_cfg)
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    t0 = time.perf_counter()
    step()
    torch.cuda.synchronize()
    first_s = time.perf_counter() - t0
    for _ in range(2):
        step()
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(3):
        step()
    torch.cuda.synchronize()
    step_s = (time.perf_counter() - t0) / 3

    acts = [torch.profiler.ProfilerActivity.CPU, torch.profiler.ProfilerActivity.CUDA]
    with torch.profiler.profile(activities=acts, record_shapes=True) as prof:
        step()
        torch.cuda.synchronize()
    events = prof.key_averages()
    kernels = [e for e in events if e.device_type == torch.autograd.DeviceType.CUDA]
    kernels.sort(key=lambda e: e.device_time_total, reverse=True)
    gpu_total = sum(e.device_time_total for e in kernels)
    launches = sum(e.count for e in kernels)
    sdpa = Counter()
    for e in prof.key_averages(group_by_input_shape=True):
        if e.key in SDPA_OPS or "scaled_dot_product" in e.key:
            shapes = [s for s in e.input_shapes if s][:3]
            sdpa[f"{e.key} q,k,v={shapes}"] += e.count
    result = {"args": vars(args), "device_name": torch.cuda.get_device_name(),
              "torch": torch.__version__, "first_step_s": first_s, "step_s": step_s,
              "samples_per_s": args.batch / step_s,
              "gpu_kernel_ms": gpu_total / 1e3, "kernel_launches": launches,
              "peak_gib": torch.cuda.max_memory_allocated() / 2 ** 30,
              "sdpa_ops": dict(sdpa),
              "top_kernels": [{"name": e.key[:160], "count": e.count,
                               "ms": e.device_time_total / 1e3,
                               "share": e.device_time_total / max(gpu_total, 1)}
                              for e in kernels[: args.top]]}
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"{args.out}: {result['samples_per_s']:.1f} samples/s, first step {first_s:.1f} s, "
          f"GPU kernels {result['gpu_kernel_ms']:.1f} ms / step {1e3 * step_s:.1f} ms, "
          f"{launches} launches, peak {result['peak_gib']:.1f} GiB")
    for k, v in sdpa.items():
        print(f"  SDPA {v}x {k}")
    for r in result["top_kernels"][:12]:
        print(f"  {100 * r['share']:5.1f}% {r['ms']:8.2f} ms x{r['count']:<5} {r['name'][:100]}")


if __name__ == "__main__":
    main()
