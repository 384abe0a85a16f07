"""Training loop of EgoPHI (paper Sec. 4: Adam, lr 1e-4, weight decay 1e-4, grad clip 1.0).

One root config (`TrainConfig`) flows into `fit(config)` and is saved to `RUN/config.json`
before anything runs. A run directory holds:

```
RUN/config.json       the TrainConfig
RUN/checkpoint.pt     latest state (every epoch, every validation and at the end), atomically
RUN/best.pt           the state at the validation with the lowest validation loss
RUN/tb/               TensorBoard logs: every loss term (per pose iteration too), the gradient
                      norm, the learning rate and steps/s under train/; the validation loss
                      and metrics (contact P/R/F1, force MAE, MPV per iteration) under val/
```

`egophi-learn plot --run RUN` draws these curves (`learn.evaluate.plot`).

A checkpoint carries the model, optimizer, scheduler, every RNG state, the epoch and step (and
the position inside the epoch), the train statistics (force scales, contact frequencies), the
configs and the per-step loss history, so `--resume` continues exactly where the run stopped: the
batch order is a function of (seed, epoch) and the model RNG is restored, hence the losses of a
resumed run equal those of an uninterrupted one.

The same loop trains one rank of a data-parallel torchrun job: `fit(config, dist=info)` (what
`fit_ddp` below and `egophi-learn fit --ddp` call) wraps the model in DDP, shards the
batches, reduces the losses over ranks and writes files from rank 0 only.
"""


from __future__ import annotations

import dataclasses
import random
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# torch and the dataset are imported inside the functions: the CLI builds its parser from
# TrainConfig and must stay cheap to import.
from egophi.learn.train.checkpoint import (  # noqa: F401  (re-exported: the training API)
    BEST,
    CHECKPOINT,
    load_checkpoint,
    model_from_checkpoint,
    save_checkpoint,
)
from egophi.learn.train.distributed import DistInfo, barrier, ddp_setup, ddp_teardown
from egophi.learn.train.run_config import (  # noqa: F401  (re-exported: the training API)
    TrainConfig,
    build_configs,
    build_model,
    field_help,
    import_object,
    parse_overrides,
    resolve_device,
    train_config_from_dict,
)
from egophi.learn.train.train_loop import LRFactor, TrainLoop, grad_norms, log_summary  # noqa: F401
from egophi.sim.core.errors import InputError
from egophi.sim.core.fileio import save_json


@dataclass(frozen=True)
class FitResult:
    """What `fit` returns.

    Attributes:
      run_dir: the run directory.
      checkpoint: path of the latest checkpoint.
      step: optimizer steps taken in total.
      epoch: completed epochs.
      losses: (step,) train loss of every step since the start of the run (resumes included).
      val_losses: validation loss of every completed epoch (NaN where there is no val split).
      stopped_early: whether early stopping ended the run.
    """

    run_dir: Path
    checkpoint: Path
    step: int
    epoch: int
    losses: list[float]
    val_losses: list[float]
    stopped_early: bool
    new_steps: int = 0
    """Steps this call took (0: a resumed run that had already reached its limits)."""



def _check_data(config: TrainConfig) -> None:
    from egophi.sim.formats.dataset import read_dataset_info

    info = read_dataset_info(config.data)
    if not info.splits.get("train"):
        raise InputError("dataset has no (or an empty) train split", Path(config.data) / "dataset.json")
    for name in ("epochs", "batch"):
        if getattr(config, name) < 1:
            raise InputError(f"--{name} must be >= 1, got {getattr(config, name)}")
    if not 0.0 <= config.augment_roll <= 180.0:  # before anything is written to the run
        raise InputError(f"--augment-roll must be in [0, 180] degrees, got {config.augment_roll}")



def _resume_config(config: TrainConfig, ckpt: dict) -> TrainConfig:
    """The run's saved config, with the few settings a resuming command line may change."""
    # The run's own settings win over the resuming command line, except where a resume
    # legitimately extends the run (more epochs or steps) or moves it to another machine.
    keep = {k: getattr(config, k) for k in ("epochs", "max_steps", "max_seconds", "device",
                                            "workers", "threads", "resume", "compile",
                                            "bucket")}
    return dataclasses.replace(train_config_from_dict(ckpt["config"]), **keep)



def fit(config: TrainConfig, dist: DistInfo | None = None) -> FitResult:
    """Train (or resume) a run, in one process or as one rank of a data-parallel job.

    With `dist` (from `learn.train.distributed.ddp_setup`, several processes) the model is wrapped in
    DDP, each rank trains on its share of every epoch's batches (`config.batch` is the batch of
    ONE rank), the loss history and the validation loss are reduced over ranks (so they, and
    every decision taken from them, are equal on all ranks), and only rank 0 writes config.json,
    checkpoints and TensorBoard logs and shows progress. A checkpoint then also holds every
    rank's RNG state (`rng_ranks`) and the job size (`ddp`); it is otherwise an ordinary one.
    Every rank must call `fit` with the same config.

    Args:
      config: the root configuration.
      dist: this process's place in a torchrun job; None = one process on `config.device`.
        With it, the device is `dist.device` and `config.device` is not consulted.

    Returns:
      A `FitResult` (identical on every rank).

    Raises:
      InputError: bad dataset, options, or a run directory that holds a checkpoint without
        `resume` (or none with it).
    """
    import torch

    _check_data(config)
    run = Path(config.out)
    ckpt_path = run / CHECKPOINT
    if ckpt_path.exists() and not config.resume:
        raise InputError("run directory already holds a checkpoint; pass --resume or pick a new --out", run)
    if config.resume and not ckpt_path.is_file():
        raise InputError("--resume, but the run directory holds no checkpoint", run)
    if dist is None:
        dist = DistInfo(device=str(resolve_device(config.device)))
    barrier(dist)  # every rank has checked the run directory before rank 0 writes into it
    ckpt = load_checkpoint(ckpt_path) if config.resume else None
    if ckpt is not None:
        config = _resume_config(config, ckpt)
    job = {"world_size": dist.world_size, "backend": dist.backend} if dist.is_distributed else None
    if dist.is_main:
        run.mkdir(parents=True, exist_ok=True)
        save_json(run / "config.json", {**dataclasses.asdict(config), **({"ddp": job} if job else {})})
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    random.seed(config.seed)
    loop = TrainLoop(config, dist, ckpt, job)
    first_step = loop.state["step"]
    try:
        loop.train()
    finally:
        loop.writer.close()
    barrier(dist)  # the checkpoint exists for every rank once fit returns
    state = loop.state
    return FitResult(run_dir=run, checkpoint=ckpt_path, step=state["step"], epoch=state["epoch"],
                     losses=list(state["losses"]), val_losses=list(state["val_losses"]),
                     stopped_early=state["stopped_early"], new_steps=state["step"] - first_step)


def fit_ddp(config: TrainConfig, info: DistInfo | None = None) -> FitResult:
    """`fit` over the processes of a torchrun job (see the module docstring).

    A thin wrapper: the one training loop is `fit(config, dist=info)`, so a DDP
    checkpoint is an ordinary one (`predict`, `evaluate` and a single-process `--resume` read
    it). For one process this is `fit` on the device `ddp_setup` picked.

    Args:
      config: the root configuration; `batch` is the batch of one rank.
      info: from `ddp_setup`; None starts the group from the environment (with
        `config.device`) and destroys it at the end.

    Returns:
      `FitResult` (identical on every rank; `losses` are means over ranks).

    Raises:
      InputError: as `fit`, on every rank alike.
    """
    own_group = info is None
    if info is None:
        info = ddp_setup(device=config.device)
    try:
        return fit(config, dist=info)
    finally:
        if own_group:
            ddp_teardown()
