"""Data-parallel training of EgoPHI with torch DistributedDataParallel (DDP).

Launch one process per device with torchrun, which sets `RANK`, `WORLD_SIZE`, `LOCAL_RANK`,
`MASTER_ADDR` and `MASTER_PORT`:

    torchrun --nproc-per-node N -m egophi.learn.cli fit --ddp --data DATA --out RUN ...

`ddp_setup` reads those variables and starts the process group (NCCL on CUDA, gloo on CPU);
`wrap_model` wraps the model in DDP (gradients are averaged over ranks in backward);
`shard_batches` gives each rank every `world`-th batch of our object-grouped batch sampler
(`learn.data.dataset.ObjectBatchSampler`), padded so that every rank runs the same number of steps (as
`torch.utils.data.DistributedSampler`, but over whole batches, which keeps one object a batch).
Every rank computes the same batch order from (seed, epoch), so no order is communicated.

`learn.train.fit.fit_ddp(config)` runs `fit(config, dist=ddp_setup())`, the one training loop, over
several processes: `--batch` is the batch of ONE rank (global batch = batch x world), only rank 0
writes config.json, checkpoints and TensorBoard logs, the logged loss is the mean over ranks,
validation is split over ranks and reduced, and a checkpoint holds every rank's RNG state so
`--resume` continues each rank's stream. With a loss that is a mean over frames (the fixture's
`simple_losses`), one DDP step equals one single-process step on the concatenated global batch;
with batch-level loss terms (`losses.compute_losses`: VCB, contact regularization) it equals
averaging the per-rank losses.
"""

from __future__ import annotations

import datetime
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from egophi.sim.core.errors import InputError

if TYPE_CHECKING:  # torch is imported inside the functions: the CLI must stay cheap to import
    import torch

TORCHRUN_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")


# ---------------------------------------------------------------------------------------------
# Process group
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DistInfo:
    """Where this process sits in a data-parallel job.

    Attributes:
      rank:             int  global rank, 0 .. world_size - 1.
      world_size:       int  number of processes.
      local_rank:       int  rank on this host (selects the GPU).
      local_world_size: int  processes on this host.
      backend:          str  "nccl", "gloo", or "none" (one process, no process group).
      device:           str  torch device of this rank: "cpu" or "cuda:<local_rank>".
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1
    backend: str = "none"
    device: str = "cpu"

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that writes files and logs."""
        return self.rank == 0

    @property
    def is_distributed(self) -> bool:
        """More than one process (a process group is running)."""
        return self.world_size > 1

    @property
    def torch_device(self) -> torch.device:
        import torch

        return torch.device(self.device)


def _env_int(environ: Mapping[str, str], name: str, default: int | None = None) -> int:
    raw = environ.get(name)
    if raw is None:
        if default is None:
            raise InputError(f"environment variable {name} is not set (launch with torchrun)")
        return default
    try:
        return int(raw)
    except ValueError:
        raise InputError(f"environment variable {name}={raw!r} is not an integer") from None


def env_dist_info(environ: Mapping[str, str] | None = None) -> tuple[int, int, int, int]:
    """(rank, world_size, local_rank, local_world_size) from torchrun's environment.

    Without `WORLD_SIZE` the process is a single one: (0, 1, 0, 1).

    Raises:
      InputError: non-integer or inconsistent values, or a missing `MASTER_ADDR`/`MASTER_PORT`
        in a multi-process job.
    """
    env = os.environ if environ is None else environ
    world = _env_int(env, "WORLD_SIZE", 1)
    if world < 1:
        raise InputError(f"environment variable WORLD_SIZE={world}: expected >= 1")
    if world == 1:
        return 0, 1, _env_int(env, "LOCAL_RANK", 0), 1
    rank = _env_int(env, "RANK")
    local = _env_int(env, "LOCAL_RANK", rank)
    local_world = _env_int(env, "LOCAL_WORLD_SIZE", world)
    if not 0 <= rank < world:
        raise InputError(f"environment variable RANK={rank}: expected 0 <= RANK < {world}")
    if not 0 <= local < local_world:
        raise InputError(f"environment variable LOCAL_RANK={local}: expected 0 <= LOCAL_RANK < "
                         f"{local_world}")
    for name in ("MASTER_ADDR", "MASTER_PORT"):
        if not env.get(name):
            raise InputError(f"environment variable {name} is not set (launch with torchrun)")
    return rank, world, local, local_world


def ddp_setup(backend: str = "auto", device: str = "auto", timeout_s: float = 1800.0,
              environ: Mapping[str, str] | None = None) -> DistInfo:
    """Start the process group of a torchrun job (or describe a single process).

    Args:
      backend: "auto" (NCCL on CUDA, gloo on CPU), "nccl" or "gloo".
      device: "auto" (CUDA when present), "cpu" or "cuda"; each rank takes GPU `LOCAL_RANK`.
      timeout_s: collective timeout, seconds (default 30 min: validation on rank 0 of a large
        split must not trip it).
      environ: environment to read (default `os.environ`).

    Returns:
      `DistInfo`; for a single process `backend == "none"` and no group is started. If a group
      is already running (a second call), it is reused.

    Raises:
      InputError: bad torchrun variables, CUDA asked for but absent, fewer GPUs than local
        ranks, or an unknown backend.
    """
    import torch
    import torch.distributed as dist

    rank, world, local, local_world = env_dist_info(environ)
    device = (device or "auto").lower()
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise InputError("--device cuda, but no CUDA device is available")
        if local >= torch.cuda.device_count():
            raise InputError(f"LOCAL_RANK={local}, but this host has {torch.cuda.device_count()} "
                             f"GPU(s): use --nproc-per-node <= the GPU count")
        torch.cuda.set_device(local)
        device = f"cuda:{local}"
    elif device != "cpu":
        raise InputError(f"unknown device {device!r} (auto, cpu or cuda)")
    if world == 1:
        return DistInfo(0, 1, local, 1, "none", device)
    backend = (backend or "auto").lower()
    if backend == "auto":
        backend = "nccl" if device.startswith("cuda") else "gloo"
    if backend not in ("nccl", "gloo"):
        raise InputError(f"unknown distributed backend {backend!r} (auto, nccl or gloo)")
    if backend == "nccl" and not device.startswith("cuda"):
        raise InputError("the nccl backend needs CUDA devices; use gloo on CPU")
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, init_method="env://", rank=rank, world_size=world,
                                timeout=datetime.timedelta(seconds=timeout_s))
    return DistInfo(rank, world, local, local_world, dist.get_backend(), device)


def ddp_teardown() -> None:
    """Destroy the process group if one is running."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def wrap_model(model: torch.nn.Module, info: DistInfo, find_unused_parameters: bool = False,
               **ddp_kwargs) -> torch.nn.Module:
    """Move `model` to the rank's device and wrap it in DDP (unchanged for one process).

    DDP broadcasts rank 0's parameters and buffers at construction, so every rank starts equal.

    Args:
      model: the network.
      info: from `ddp_setup`.
      find_unused_parameters: DDP's flag (needed only when some parameters get no gradient in a
        step; every EgoPHI parameter does, with and without IRM).
      **ddp_kwargs: other `DistributedDataParallel` arguments.
    """
    from torch.nn.parallel import DistributedDataParallel

    model = model.to(info.torch_device)
    if not info.is_distributed:
        return model
    ids = [info.torch_device.index] if info.device.startswith("cuda") else None
    return DistributedDataParallel(model, device_ids=ids, output_device=ids[0] if ids else None,
                                   find_unused_parameters=find_unused_parameters, **ddp_kwargs)


def unwrap_model(model: torch.nn.Module) -> torch.nn.Module:
    """The module inside a DDP wrapper (its state dict has no `module.` prefix)."""
    return getattr(model, "module", model)


# ---------------------------------------------------------------------------------------------
# Batches
# ---------------------------------------------------------------------------------------------

PAD_MODES = ("repeat", "drop", "none")


def shard_batch_list(batches: list[list[int]], rank: int, world_size: int,
                     pad: str = "repeat") -> list[list[int]]:
    """Batches `rank`, `rank + world`, ... of a batch list (pure).

    Args:
      batches: the epoch's batches, identical on every rank.
      rank, world_size: this rank and the number of ranks.
      pad: "repeat" (append batches from the start until the count divides by the world size,
        as `DistributedSampler(drop_last=False)`), "drop" (drop the last, incomplete round), or
        "none" (ranks may get different counts: only for loops without collectives per batch).

    Raises:
      ValueError: bad rank/world or pad mode.
    """
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"need 0 <= rank < world_size, got rank {rank}, world {world_size}")
    if pad not in PAD_MODES:
        raise ValueError(f"pad must be one of {PAD_MODES}, got {pad!r}")
    batches = list(batches)
    rem = len(batches) % world_size
    if rem and pad == "repeat" and batches:
        need = world_size - rem
        batches += [batches[i % len(batches)] for i in range(need)]
    elif rem and pad == "drop":
        batches = batches[:len(batches) - rem]
    return batches[rank::world_size]


class ShardedBatchSampler:
    """One rank's share of a batch sampler's batches (a DataLoader `batch_sampler`).

    The wrapped sampler must produce the same batches on every rank for an epoch (ours draws
    them from (seed, epoch)); `batches()` (or iteration) gives the full epoch list.

    Args:
      batch_sampler: e.g. `learn.data.dataset.ObjectBatchSampler`.
      rank, world_size: this rank and the number of ranks.
      pad: see `shard_batch_list`.
    """

    def __init__(self, batch_sampler, rank: int, world_size: int, pad: str = "repeat"):
        shard_batch_list([], rank, world_size, pad)  # validates the arguments
        self.batch_sampler, self.rank, self.world_size, self.pad = batch_sampler, rank, world_size, pad
        self.epoch, self.skip = 0, 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        """Select the epoch; `skip` drops this rank's first batches (resuming mid-epoch)."""
        self.epoch, self.skip = epoch, skip
        if hasattr(self.batch_sampler, "set_epoch"):
            try:
                self.batch_sampler.set_epoch(epoch, 0)
            except TypeError:  # torch samplers take only the epoch
                self.batch_sampler.set_epoch(epoch)

    def _all(self) -> list[list[int]]:
        if hasattr(self.batch_sampler, "batches"):
            return [list(b) for b in self.batch_sampler.batches()]
        return [list(b) for b in self.batch_sampler]

    def batches(self) -> list[list[int]]:
        """This rank's batches of the current epoch (before `skip`)."""
        return shard_batch_list(self._all(), self.rank, self.world_size, self.pad)

    def __iter__(self) -> Iterator[list[int]]:
        yield from self.batches()[self.skip:]

    def __len__(self) -> int:
        return max(0, len(self.batches()) - self.skip)


def shard_batches(batch_sampler, rank: int, world_size: int, pad: str = "repeat") -> ShardedBatchSampler:
    """`ShardedBatchSampler(batch_sampler, rank, world_size, pad)`."""
    return ShardedBatchSampler(batch_sampler, rank, world_size, pad)


def sharded_loader(dataset, batch_size: int, info: DistInfo, *, shuffle: bool, seed: int = 0,
                   workers: int = 0, balanced: bool = False, pad: str = "repeat"):
    """`learn.data.dataset.make_loader` with this rank's share of the object-grouped batches.

    Returns:
      (loader, sharded sampler); call `sampler.set_epoch(e, skip)` before each epoch.
    """
    import torch
    from torch.utils.data import DataLoader

    from egophi.learn.data.dataset import make_loader

    _, base = make_loader(dataset, batch_size, shuffle=shuffle, seed=seed, workers=0,
                          balanced=balanced)
    sampler = shard_batches(base, info.rank, info.world_size, pad)
    generator = torch.Generator().manual_seed(seed)
    loader = DataLoader(dataset, batch_sampler=sampler, collate_fn=dataset.collate,
                        num_workers=workers, pin_memory=info.device.startswith("cuda"),
                        generator=generator)
    return loader, sampler


# ---------------------------------------------------------------------------------------------
# Collectives (no-ops for one process)
# ---------------------------------------------------------------------------------------------

def all_reduce_sum(values, info: DistInfo) -> np.ndarray:
    """Element-wise sum of a float vector over ranks (float64 on the host)."""
    values = np.atleast_1d(np.asarray(values, np.float64))
    if not info.is_distributed:
        return values
    import torch
    import torch.distributed as dist

    t = torch.from_numpy(values.copy()).to(info.torch_device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t.cpu().numpy()


def all_reduce_mean(value: float, info: DistInfo) -> float:
    """Mean of a scalar over ranks (NaN anywhere gives NaN everywhere)."""
    return float(all_reduce_sum([value], info)[0] / info.world_size)


def gather_objects(obj: Any, info: DistInfo) -> list:
    """Every rank's `obj`, in rank order, on every rank (picklable objects)."""
    if not info.is_distributed:
        return [obj]
    import torch.distributed as dist

    out = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def barrier(info: DistInfo) -> None:
    """Wait for every rank."""
    if info.is_distributed:
        import torch.distributed as dist

        dist.barrier()


def save_on_main(path: str | os.PathLike, state: dict, info: DistInfo) -> bool:
    """Write a checkpoint atomically from rank 0 only; returns whether this rank wrote it."""
    from egophi.learn.train.checkpoint import save_checkpoint

    if not info.is_main:
        return False
    save_checkpoint(Path(path), state)
    return True


class _NullWriter:
    """SummaryWriter stand-in for ranks that do not log."""

    def add_scalar(self, *args, **kwargs) -> None:
        pass

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


def main_writer(log_dir: str | os.PathLike, info: DistInfo, purge_step: int | None = None):
    """A TensorBoard `SummaryWriter` on rank 0, a no-op writer on the other ranks."""
    if not info.is_main:
        return _NullWriter()
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(log_dir), purge_step=purge_step)
