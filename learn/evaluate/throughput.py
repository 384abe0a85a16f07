"""Throughput of one model on one batch: timed training steps and predict calls, profiles.

The measuring kernels of `egophi-learn bench` (`learn.commands.bench`): `time_training`
(forward, losses, backward, clip, AdamW; eager, compiled or replayed from a CUDA graph),
`time_predict` (batch-size latency of the eval forward, eager or graphed), `profile_step` (the
top kernels of one step under `torch.profiler`) and the accelerator's peak FLOP/s for MFU.
"""

from __future__ import annotations

import time

_PEAK_BF16_TFLOPS = (("H100 PCIe", 756.0), ("H100", 989.4), ("H200", 989.4), ("GH200", 989.4),
                     ("A100", 312.0), ("L40S", 362.0), ("L4", 121.0), ("A10", 125.0))


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _autocast(device, dtype):
    import contextlib

    import torch

    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


def make_optimizer(model, device, capturable: bool = False):
    """AdamW as `fit` builds it; fused (one kernel per step) on CUDA, `capturable` for graphs."""
    import torch

    fused = device.type == "cuda"
    return torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4, fused=fused or None,
                             capturable=capturable and fused)


def time_training(model, batch: dict, steps: int, warmup: int, dtype, loss_cfg,
                  cuda_graph: bool = False, forward_losses=None, profile_top: int = 0) -> dict:
    """Seconds per full training step (forward, losses, backward, clip, fused AdamW step).

    `first_step_s` is the first warm-up step (compilation happens there); `cuda_graph` replays
    the step from a `learn.model.cuda_graph.GraphedTrainStep` (`capture_s`: its warm-up and capture).
    `forward_losses(batch, prepared) -> (total, terms)` replaces the eager forward and losses
    (`learn.model.compile.compile_step`). `profile_top > 0` profiles one more step
    (`profile_step`).
    """
    import torch

    from egophi.learn.model.losses import compute_losses

    device = batch["image"].device
    optimizer = make_optimizer(model, device, capturable=cuda_graph)
    model.train()
    result: dict = {}

    def loss_fn(out, b):
        return compute_losses(out, b, loss_cfg)[0]

    if forward_losses is None:
        def forward_losses(b, prepared):
            return loss_fn(model(b, prepared=prepared), b), None

    if cuda_graph:
        from egophi.learn.model.cuda_graph import GraphedTrainStep

        # The graph's memory pool is taken during the capture: count it in the peak.
        torch.cuda.reset_peak_memory_stats(device)
        start = time.perf_counter()
        step = GraphedTrainStep(model, optimizer, batch, loss_fn, dtype, max_norm=1.0,
                                warmup=max(warmup, 1))
        step.__call__(batch)
        _sync(device)
        result["capture_s"] = time.perf_counter() - start
        sig = step.signature

        def run_step():
            return step(batch, sig)
    else:
        prepared = model.prepare(batch)  # host-side set-up once: no graph breaks under compile

        def run_step():
            optimizer.zero_grad(set_to_none=True)
            with _autocast(device, dtype):
                total = forward_losses(batch, prepared)[0]
            total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            return total

        for i in range(warmup):
            start = time.perf_counter()
            run_step()
            _sync(device)
            if i == 0:
                result["first_step_s"] = time.perf_counter() - start
    _sync(device)
    if device.type == "cuda" and not cuda_graph:
        torch.cuda.reset_peak_memory_stats(device)
    start = time.perf_counter()
    for _ in range(steps):
        loss = run_step()
    _sync(device)
    seconds = (time.perf_counter() - start) / max(steps, 1)
    result.update({"step_s": seconds, "samples_per_s": batch["image"].shape[0] / seconds,
                   "loss": float(loss.detach())})
    if "first_step_s" in result:
        result["compile_s"] = max(result["first_step_s"] - seconds, 0.0)
    if device.type == "cuda":
        result["peak_mem_gib"] = torch.cuda.max_memory_allocated(device) / 2 ** 30
    if profile_top > 0:
        result["profile"] = profile_step(run_step, device, profile_top)
    return result


def profile_step(run_step, device, top: int = 15) -> dict:
    """One call of `run_step` under `torch.profiler`: the `top` kernels by device time (on CPU:
    the operators by self CPU time), their launches, the total, and which SDPA operators ran
    with which shapes (the fused-attention check of RESULTS.md)."""
    from collections import Counter

    import torch

    acts = [torch.profiler.ProfilerActivity.CPU]
    if device.type == "cuda":
        acts.append(torch.profiler.ProfilerActivity.CUDA)
    with torch.profiler.profile(activities=acts, record_shapes=True) as prof:
        run_step()
        _sync(device)
    if device.type == "cuda":
        events = [e for e in prof.key_averages()
                  if e.device_type == torch.autograd.DeviceType.CUDA]
        time_of = lambda e: e.device_time_total  # noqa: E731
    else:
        events = list(prof.key_averages())
        time_of = lambda e: e.self_cpu_time_total  # noqa: E731
    events.sort(key=time_of, reverse=True)
    total = sum(time_of(e) for e in events)
    sdpa: Counter = Counter()
    for e in prof.key_averages(group_by_input_shape=True):
        if "scaled_dot_product" in e.key:
            sdpa[f"{e.key} q,k,v={[s for s in e.input_shapes if s][:3]}"] += e.count
    return {"unit": "device" if device.type == "cuda" else "self CPU",
            "total_ms": total / 1e3, "launches": sum(e.count for e in events),
            "sdpa_ops": dict(sdpa),
            "top": [{"name": e.key[:160], "count": e.count, "ms": time_of(e) / 1e3,
                     "share": time_of(e) / max(total, 1)} for e in events[:top]]}


def time_predict(model, batch: dict, steps: int, dtype, cuda_graph: bool = False) -> dict:
    """Milliseconds per eval-mode forward at the batch's size (`cuda_graph`: replayed from a
    `learn.model.cuda_graph.GraphedForward`, capture not counted; its max deviation from eager)."""
    import torch

    device = batch["image"].device
    model.eval()
    row = {}
    if cuda_graph:
        from egophi.learn.model.cuda_graph import GraphedForward

        start = time.perf_counter()
        call = GraphedForward(model, batch, dtype)
        row["capture_s"] = time.perf_counter() - start
        with torch.no_grad(), _autocast(device, dtype):
            eager = model(batch)["object"]["force"]
        row["max_dev_from_eager"] = float((call(batch)["object"]["force"] - eager).abs().max())
    else:
        # A compiled forward (one graph, no break) gets the host-side set-up done beforehand.
        prepared = model.prepare(batch) if hasattr(model, "_orig_mod") else None

        def call(b):
            with torch.no_grad(), _autocast(device, dtype):
                return model(b, prepared=prepared)
    call(batch)
    _sync(device)
    start = time.perf_counter()
    for _ in range(steps):
        call(batch)
    _sync(device)
    row["latency_ms"] = (time.perf_counter() - start) / max(steps, 1) * 1e3
    return row


def peak_flops(device, override_tflops: float | None) -> float | None:
    """Peak dense FLOP/s of the device (None if unknown)."""
    import torch

    if override_tflops is not None:
        return override_tflops * 1e12
    if device.type != "cuda":
        return None
    name = torch.cuda.get_device_name(device)
    for key, tflops in _PEAK_BF16_TFLOPS:
        if key in name:
            return tflops * 1e12
    return None
