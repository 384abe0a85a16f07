"""Eval forward and training step of a fixed-shape batch replayed from a CUDA graph.

At batch 1 the network is launch-bound: its forward is a few thousand small kernels, each
costing more to launch than to run. `GraphedForward` captures the whole eval forward once
(`torch.cuda.CUDAGraph`, after `EgoPHI.prepare` has done the host-synchronizing steps) and
replays it: one launch per call. The replay computes exactly the kernels the eager forward
runs, on copies of the inputs in static buffers.

A graph holds for one input signature: tensor shapes and dtypes, the hands' `*_valid` flags
(they pick the key masks) and the mesh edges (they pick the neighbour tables). `__call__`
raises ValueError on any other batch; `GraphedForwards` keeps one graph per signature.

`GraphedTrainStep` captures a whole training step the same way (forward, losses, backward,
gradient clip, optimizer step; "whole-network capture" of the CUDA-graphs notes of PyTorch).
It needs an optimizer built with `capturable=True` (`torch.optim.AdamW(fused=True,
capturable=True)`), and it holds for one signature, so it suits training on static shapes
(benchmarks; a dataset of one object).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from egophi.sim.formats.sequence import SIDES

_SKIP = ("edges",)  # used only by `prepare`: part of the signature, not copied per call


def _on_device(x, device):
    """`x` with every tensor (and number, inside dicts) moved to `device` as a fresh buffer."""
    if isinstance(x, Tensor):
        return x.detach().to(device, copy=True)
    if isinstance(x, dict):
        return {k: _on_device(v, device) for k, v in x.items()}
    if isinstance(x, float):
        return torch.tensor(x, dtype=torch.float32, device=device)
    return x


def _static_inputs(model, batch: dict, device):
    """(signature, the batch copied onto `device` as the capture's static inputs, the model's
    `prepare` of it, the (path, tensor) slots a replay copies new values into)."""
    static = _on_device({k: v for k, v in batch.items() if not k.startswith("_")}, device)
    slots = [(p, x) for p, x in _leaves(static) if p[0] not in _SKIP]
    return signature(batch), static, model.prepare(static), slots


def _load(captured, batch: dict, sig: tuple | None) -> None:
    """Copy `batch` into a capture's static input slots; ValueError if its signature (`sig`,
    computed if None) differs from the captured one."""
    if (signature(batch) if sig is None else sig) != captured.signature:
        raise ValueError("batch differs from the captured one (shapes, valid flags or edges)")
    src = dict(_leaves({k: v for k, v in batch.items() if not k.startswith("_")}))
    for path, dst in captured._slots:
        value = src[path]
        if isinstance(value, Tensor):
            dst.copy_(value, non_blocking=True)
        else:
            dst.fill_(float(value))


def _leaves(x, path=()):
    """(path, leaf) of every tensor / number under `x` (dicts walked in key order)."""
    if isinstance(x, dict):
        for k in sorted(x, key=str):
            yield from _leaves(x[k], path + (k,))
    elif isinstance(x, (Tensor, float)):
        yield path, x


def signature(batch: dict) -> tuple:
    """What a graph is specific to: shapes and dtypes of the inputs, the valid flags, the edges."""
    sig = []
    for path, x in _leaves({k: v for k, v in batch.items() if not k.startswith("_")}):
        if isinstance(x, Tensor):
            sig.append((path, tuple(x.shape), str(x.dtype)))
    sig += [(m, tuple(bool(v) for v in batch[f"{m}_valid"].reshape(-1))) for m in SIDES]
    sig += [(m, hash(e.cpu().numpy().tobytes())) for m, e in sorted(batch["edges"].items())]
    return tuple(sig)


def capture(device, run: Callable[[], Any], warmup: int,
            before: Callable[[], None] | None = None) -> tuple[Any, Any]:
    """Warm `run` up on a side stream, then capture one more call of it into a CUDA graph.

    `run()` is called `max(1, warmup)` times on a fresh side stream (cuBLAS handles, autotuning
    and the allocator settle there, off the capture stream), the current stream waits for
    them, and one more call runs under `torch.cuda.graph`. `before()` (if given) runs before
    every call, the captured one included, outside the capture.

    Returns:
      (the `torch.cuda.CUDAGraph`, the captured call's output: static tensors that every
      replay overwrites).
    """
    stream = torch.cuda.Stream(device)
    stream.wait_stream(torch.cuda.current_stream(device))
    with torch.cuda.stream(stream):
        for _ in range(max(1, warmup)):
            if before is not None:
                before()
            run()
    torch.cuda.current_stream(device).wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    if before is not None:
        before()
    with torch.cuda.graph(graph):
        out = run()
    return graph, out


def _clone(x):
    if isinstance(x, Tensor):
        return x.clone()
    if isinstance(x, dict):
        return {k: _clone(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_clone(v) for v in x]
    return x


class GraphedForward:
    """`model(batch)` in eval mode, captured for `batch`'s signature and replayed per call.

    Args:
      model: an `EgoPHI` on a CUDA device (put in eval mode).
      batch: an example batch (its values only set the signature and the warm-up).
      amp_dtype: autocast dtype (e.g. torch.bfloat16) or None.
      warmup: eager runs on a side stream before the capture (cuBLAS / autotuning set-up).
    """

    def __init__(self, model: torch.nn.Module, batch: dict, amp_dtype=None, warmup: int = 3):
        device = next(model.parameters()).device
        if device.type != "cuda":
            raise ValueError("CUDA graphs need a CUDA device")
        model.eval()
        self.model, self.amp_dtype, self.device = model, amp_dtype, device
        self.signature, self.static, self.prepared, self._slots = _static_inputs(model, batch,
                                                                                device)
        self.graph, self.out = capture(device, self._run, warmup)

    def _run(self) -> dict:
        amp = (torch.autocast("cuda", dtype=self.amp_dtype, cache_enabled=False)
               if self.amp_dtype is not None else contextlib.nullcontext())
        with torch.no_grad(), amp:
            return self.model(self.static, prepared=self.prepared)

    def __call__(self, batch: dict, sig: tuple | None = None) -> dict:
        """The outputs on `batch` (fresh tensors). ValueError if its signature (`sig`, computed
        if None) differs."""
        _load(self, batch, sig)
        self.graph.replay()
        return _clone(self.out)


class GraphedForwards:
    """One `GraphedForward` per batch signature (captured on first sight), at most `max_graphs`."""

    def __init__(self, model: torch.nn.Module, amp_dtype=None, max_graphs: int = 8):
        self.model, self.amp_dtype, self.max_graphs = model, amp_dtype, max_graphs
        self.graphs: dict[tuple, GraphedForward] = {}

    def __call__(self, batch: dict) -> dict:
        sig = signature(batch)
        g = self.graphs.get(sig)
        if g is None:
            if len(self.graphs) >= self.max_graphs:
                self.graphs.pop(next(iter(self.graphs)))
            g = self.graphs[sig] = GraphedForward(self.model, batch, self.amp_dtype)
        return g(batch, sig)


class GraphedTrainStep:
    """One training step of `model` on batches of `batch`'s signature, captured and replayed.

    Each call copies the batch into the static inputs and replays forward, `loss_fn`,
    backward, `clip_grad_norm_(max_norm)` (if not None) and `optimizer.step()`; it returns the
    loss (a fresh tensor). The `warmup` eager steps on a side stream before the capture are
    real optimizer steps on `batch`.

    Args:
      model: a module on a CUDA device; called as `model(batch, prepared=model.prepare(batch))`.
      optimizer: built with `capturable=True` over `model`'s parameters.
      batch: an example batch (targets included).
      loss_fn: `(outputs, batch) -> scalar loss`.
      amp_dtype: autocast dtype or None.
      max_norm: gradient-norm clip, or None.
      warmup: eager steps before the capture (at least 1: it allocates the optimizer state).

    Raises:
      ValueError: not on CUDA, or an optimizer that is not capturable.
    """

    def __init__(self, model: torch.nn.Module, optimizer: torch.optim.Optimizer, batch: dict,
                 loss_fn, amp_dtype=None, max_norm: float | None = 1.0, warmup: int = 3):
        device = next(model.parameters()).device
        if device.type != "cuda":
            raise ValueError("CUDA graphs need a CUDA device")
        if not all(g.get("capturable", False) for g in optimizer.param_groups):
            raise ValueError("the optimizer must be built with capturable=True")
        model.train()
        self.model, self.optimizer, self.loss_fn = model, optimizer, loss_fn
        self.amp_dtype, self.max_norm, self.device = amp_dtype, max_norm, device
        self.signature, self.static, self.prepared, self._slots = _static_inputs(model, batch,
                                                                                device)
        # Gradients set to None before the capture too: they are allocated in the graph's pool.
        self.graph, self.loss = capture(device, self._step, warmup,
                                        before=lambda: optimizer.zero_grad(set_to_none=True))

    def _step(self) -> Tensor:
        amp = (torch.autocast("cuda", dtype=self.amp_dtype, cache_enabled=False)
               if self.amp_dtype is not None else contextlib.nullcontext())
        with amp:
            out = self.model(self.static, prepared=self.prepared)
        loss = self.loss_fn(out, self.static)
        loss.backward()
        if self.max_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.max_norm)
        self.optimizer.step()
        return loss.detach()

    def __call__(self, batch: dict, sig: tuple | None = None) -> Tensor:
        """Train one step on `batch`; ValueError if its signature differs from the captured."""
        _load(self, batch, sig)
        self.graph.replay()
        return self.loss.clone()
