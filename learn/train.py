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

`egophi-learn plot --run RUN` draws these curves (`learn.plot`).

A checkpoint carries the model, optimizer, scheduler, every RNG state, the epoch and step (and
the position inside the epoch), the train statistics (force scales, contact frequencies), the
configs and the per-step loss history, so `--resume` continues exactly where the run stopped: the
batch order is a function of (seed, epoch) and the model RNG is restored, hence the losses of a
resumed run equal those of an uninterrupted one.

The same loop trains one rank of a data-parallel torchrun job: `fit(config, dist=info)` (what
`learn.distributed.fit_ddp` and `egophi-learn fit --ddp` call) wraps the model in DDP, shards the
batches, reduces the losses over ranks and writes files from rank 0 only.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import math
import random
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

# torch and the dataset are imported inside the functions: the CLI builds its parser from
# TrainConfig and must stay cheap to import.
from egophi.sim.errors import InputError
from egophi.sim.fileio import atomic_path, save_json

if TYPE_CHECKING:
    from egophi.learn.distributed import DistInfo

CHECKPOINT = "checkpoint.pt"
BEST = "best.pt"


@dataclass(frozen=True)
class TrainConfig:
    """Root configuration of a training run (one field per CLI option of `egophi-learn fit`)."""

    data: str
    """Dataset directory in the learning layout (dataset.json with a "train" split)."""

    out: str
    """Run directory: config.json, checkpoint.pt, best.pt and tb/ are written there."""

    config: str = "tiny"
    """Named model/loss preset of egophi.learn.config ("tiny" or "paper")."""

    epochs: int = 10
    """Number of passes over the train split."""

    batch: int = 8
    """Frames per batch (a batch holds one object); under --ddp the batch of one process."""

    lr: float = 1e-4
    """AdamW learning rate."""

    weight_decay: float = 1e-4
    """AdamW weight decay (decoupled)."""

    grad_clip: float = 1.0
    """Maximum global gradient norm; 0 disables clipping."""

    schedule: str = "constant"
    """Learning-rate schedule over the run: "constant" or "cosine" (to 0 at the end). The run's
    progress is steps / (max_steps or epochs x batches), or elapsed / max_seconds if larger."""

    warmup_steps: int = 0
    """Linear learning-rate warmup from lr / warmup_steps over this many first steps."""

    max_seconds: float = 0.0
    """Stop (and checkpoint, resumable) after this many seconds of training wall time (summed
    over resumes); 0 = no limit."""

    val_every: int = 0
    """Validate (and keep best.pt) every this many steps as well as after each epoch; 0 = after
    each epoch only."""

    val_stride: int = 1
    """Validate on every this-many-th frame of each val sequence (cheaper validation)."""

    seed: int = 0
    """Seed of the model initialization, the batch order and every RNG."""

    device: str = "auto"
    """"auto" (CUDA when present), "cpu" or "cuda"; CUDA trains under bf16 autocast."""

    resume: bool = False
    """Continue from RUN/checkpoint.pt (same losses as an uninterrupted run)."""

    early_stop: int = 0
    """Stop after this many epochs without a lower validation loss; 0 = never."""

    workers: int = 0
    """DataLoader worker processes."""

    max_steps: int = 0
    """Stop (and checkpoint) after this many optimizer steps in total; 0 = no limit."""

    backbone_weights: str | None = None
    """Local backbone weights file (.pth/.safetensors/.npz); None = random init."""

    irm: bool = True
    """Iterative refinement module; False = the paper's "w/o IRM" ablation."""

    balanced_sampling: bool = False
    """Balanced contact sampling: frames with and without hand contact drawn equally often."""

    log_every: int = 10
    """Write train losses to TensorBoard every this many steps."""

    threads: int = 0
    """CPU threads of torch (torch.set_num_threads); 0 = torch's default. On a shared CPU, 1
    thread per run is several times faster than oversubscribed default threads."""

    overrides: str = ""
    """Comma-separated FIELD=VALUE changes of the preset's ModelConfig / LossConfig fields, e.g.
    "contact_bce=balanced,force_prior=false" (for ablations); stored in the checkpoint."""

    model_builder: str = "egophi.learn.model.egophi:build_model"
    """Import path `module:function` of the model builder, called with the ModelConfig."""

    loss_fn: str = "egophi.learn.losses:compute_losses"
    """Import path of `compute_losses(out, batch, loss_cfg) -> (total, terms)`."""


def field_help(cls) -> dict[str, str]:
    """Field name -> its attribute docstring (the string literal under the field) of a dataclass."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    out = {}
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            out[node.target.id] = " ".join(str(nxt.value.value).split())
    return out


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


def import_object(path: str):
    """`module:name` -> the named object."""
    module, _, name = path.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise InputError(f"cannot import {path!r} ({e})") from None


def resolve_device(name: str):
    """"auto" | "cpu" | "cuda" -> a torch device; `InputError` for CUDA without a GPU."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device cuda, but no CUDA device is available")
    if name not in ("cpu",) and not name.startswith("cuda"):
        raise InputError(f"unknown device {name!r} (auto, cpu or cuda)")
    return torch.device(name)


def parse_overrides(text: str) -> tuple[dict, dict]:
    """`"a=1,b=x"` -> (ModelConfig changes, LossConfig changes), values typed like the fields.

    Raises:
      InputError: an unknown field or a value of the wrong type.
    """
    from egophi.learn.config import LossConfig, ModelConfig

    out: tuple[dict, dict] = ({}, {})
    fields = [{f.name: f for f in dataclasses.fields(cls)} for cls in (ModelConfig, LossConfig)]
    for item in filter(None, (x.strip() for x in text.split(","))):
        name, eq, raw = item.partition("=")
        name = name.strip()
        which = next((i for i, known in enumerate(fields) if name in known), None)
        if which is None or not eq:
            raise InputError(f"--overrides: {item!r} is not FIELD=VALUE of a ModelConfig or "
                             "LossConfig field")
        out[which][name] = _typed(raw.strip(), fields[which][name].default, name)
    return out


def _typed(raw: str, default, name: str):
    if raw.lower() in ("none", "null"):
        return None
    try:
        if isinstance(default, bool):
            if raw.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return raw.lower() in ("true", "1")
        if isinstance(default, int):
            return int(raw)
        if isinstance(default, float):
            return float(raw)
    except ValueError:
        raise InputError(f"--overrides: {name}={raw!r} is not a {type(default).__name__}") from None
    return raw


def build_configs(config: TrainConfig):
    """(ModelConfig, LossConfig) of a run: the named preset with the run's overrides."""
    from egophi.learn.config import loss_config, model_config

    model_changes, loss_changes = parse_overrides(config.overrides)
    try:
        changes = {"use_irm": config.irm, **model_changes}
        if config.backbone_weights is not None:
            changes["backbone_weights"] = config.backbone_weights
        return model_config(config.config, **changes), loss_config(config.config, **loss_changes)
    except ValueError as e:
        raise InputError(str(e)) from None


def build_model(builder: str, model_cfg):
    """The model of a run from its builder path and ModelConfig."""
    return import_object(builder)(model_cfg)


def _rng_state() -> dict:
    import torch

    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    import torch

    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class LRFactor:
    """Learning-rate factor of a step: linear warmup, then the schedule over the run's progress.

    Progress is `step / total`, or `elapsed / max_seconds` when that is larger (a run bounded by
    wall time decays over its time budget); `elapsed` is set by the training loop.
    """

    def __init__(self, schedule: str, total: int, warmup: int = 0, max_seconds: float = 0.0):
        if schedule not in ("constant", "cosine"):
            raise InputError(f"unknown schedule {schedule!r} (constant or cosine)")
        self.schedule, self.total, self.warmup = schedule, max(total, 1), max(warmup, 0)
        self.max_seconds, self.elapsed = max_seconds, 0.0

    def __call__(self, step: int) -> float:
        warm = min(1.0, (step + 1) / self.warmup) if self.warmup else 1.0
        if self.schedule == "constant":
            return warm
        progress = min(step, self.total) / self.total
        if self.max_seconds > 0:
            progress = max(progress, min(1.0, self.elapsed / self.max_seconds))
        return warm * 0.5 * (1.0 + math.cos(math.pi * progress))


def save_checkpoint(path: Path, state: dict) -> None:
    """Write a checkpoint atomically (a crash never leaves a truncated file)."""
    import torch

    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """Read a checkpoint; `InputError` if it is missing or not one of ours."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError("checkpoint not found", path)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # pickle/zip errors of a foreign or damaged file
        raise InputError(f"not a readable checkpoint ({type(e).__name__})", path) from None
    if not isinstance(ckpt, dict) or "model" not in ckpt or "stats" not in ckpt:
        raise InputError("not an egophi-learn checkpoint (no model/stats)", path)
    return ckpt


def model_from_checkpoint(ckpt: dict, device):
    """(model in eval mode, DatasetStats, ModelConfig) of a checkpoint."""
    from egophi.learn.config import ModelConfig
    from egophi.learn.data import DatasetStats

    model_cfg = ModelConfig(**ckpt["model_config"])
    # Backbone weights are in the state dict; do not require the original file.
    if getattr(model_cfg, "backbone_weights", None) is not None:
        model_cfg = dataclasses.replace(model_cfg, backbone_weights=None)
    model = build_model(ckpt["config"]["model_builder"], model_cfg).to(device)
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, DatasetStats.from_json(ckpt["stats"]), model_cfg


def _check_data(config: TrainConfig) -> None:
    from egophi.sim.dataset import read_dataset_info

    info = read_dataset_info(config.data)
    if not info.splits.get("train"):
        raise InputError("dataset has no (or an empty) train split", Path(config.data) / "dataset.json")
    for name in ("epochs", "batch"):
        if getattr(config, name) < 1:
            raise InputError(f"--{name} must be >= 1, got {getattr(config, name)}")


def _evaluate_sums(model, loader, loss_fn, loss_cfg, device, autocast) -> tuple[float, int, dict]:
    """(sum of frame-weighted losses, frames, metric summary) of a loader.

    Sums rather than a mean, so that data-parallel ranks can add theirs before dividing (and a
    single process divides exactly as before). `model` must be the unwrapped module: a DDP
    forward may broadcast buffers, a collective that ranks with fewer validation batches would
    never join.
    """
    import torch

    from egophi.learn.data import MESHES, to_device
    from egophi.learn.metrics import MetricAccumulator

    model.eval()
    total, n = 0.0, 0
    acc = None
    with torch.no_grad():
        for batch in loader:
            batch = to_device(batch, device)
            with autocast():
                out = model(batch)
                loss, _ = loss_fn(out, batch, loss_cfg)
            b = len(batch["meta"])
            total += float(loss) * b
            n += b
            acc = acc or MetricAccumulator(batch["force_scale"])
            for m in MESHES:
                acc.add(m, out[m]["contact"], out[m]["force_mag"], batch[f"{m}_contact"], batch[f"{m}_force_mag"])
            acc.add_pose([p["verts"] for p in out["pose"]], batch["obj_verts"])
    model.train()
    return total, n, (acc.summary() if acc else {})


def _resume_config(config: TrainConfig, ckpt: dict) -> TrainConfig:
    """The run's saved config, with the few settings a resuming command line may change."""
    # The run's own settings win over the resuming command line, except where a resume
    # legitimately extends the run (more epochs or steps) or moves it to another machine.
    keep = {k: getattr(config, k) for k in ("epochs", "max_steps", "max_seconds", "device",
                                            "workers", "threads", "resume")}
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    saved = {k: v for k, v in ckpt["config"].items() if k in known}
    return dataclasses.replace(TrainConfig(**saved), **keep)


def grad_norms(model) -> dict[str, float]:
    """Global L2 gradient norm and the norms of the top-level parameter groups (backbone,
    pose_blocks, force_blocks, heads = everything else)."""
    import torch

    sums: dict[str, float] = {}
    for name, p in model.named_parameters():
        if p.grad is None:
            continue
        top = name.split(".")[0]
        group = top if top in ("backbone", "pose_blocks", "force_blocks") else "heads"
        sums[group] = sums.get(group, 0.0) + float(torch.linalg.vector_norm(p.grad.float()) ** 2)
    out = {f"grad_norm/{k}": math.sqrt(v) for k, v in sums.items()}
    out["grad_norm/total"] = math.sqrt(sum(sums.values()))
    return out


def log_summary(writer, prefix: str, summary: dict, step: int) -> None:
    """Write a `MetricAccumulator.summary()` as scalars `PREFIX/{group}_{kind}_{metric}` and
    `PREFIX/mpv_mm_it{i}`."""
    for key, value in summary.items():
        if key == "mpv_mm":
            for i, x in enumerate(value):
                writer.add_scalar(f"{prefix}/mpv_mm_it{i}", x, step)
            continue
        for metric, x in value.items():
            if metric != "frames" and x is not None:
                writer.add_scalar(f"{prefix}/{key}_{metric}", x, step)


def fit(config: TrainConfig, dist: DistInfo | None = None) -> FitResult:
    """Train (or resume) a run, in one process or as one rank of a data-parallel job.

    With `dist` (from `learn.distributed.ddp_setup`, several processes) the model is wrapped in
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

    from egophi.learn.distributed import DistInfo, barrier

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
    loop = _Loop(config, dist, ckpt, job)
    try:
        loop.train()
    finally:
        loop.writer.close()
    barrier(dist)  # the checkpoint exists for every rank once fit returns
    state = loop.state
    return FitResult(run_dir=run, checkpoint=ckpt_path, step=state["step"], epoch=state["epoch"],
                     losses=list(state["losses"]), val_losses=list(state["val_losses"]),
                     stopped_early=state["stopped_early"])


class _Loop:
    """The state and steps of one `fit` (data, model, optimizer, writer, bookkeeping)."""

    def __init__(self, config: TrainConfig, dist, ckpt: dict | None, job: dict | None):
        import torch

        from egophi.learn.data import DatasetStats, EgoPHIDataset, compute_stats
        from egophi.learn.distributed import main_writer, sharded_loader, wrap_model

        self.config, self.dist, self.job = config, dist, job
        self.run = Path(config.out)
        self.device = dist.torch_device
        self.model_cfg, self.loss_cfg = build_configs(config)
        self.loss_fn = import_object(config.loss_fn)
        self.stats = DatasetStats.from_json(ckpt["stats"]) if ckpt else compute_stats(config.data)
        size = self.model_cfg.image_size
        train_ds = EgoPHIDataset(config.data, "train", self.stats, input_size=size)
        # "repeat" pads the epoch so every rank takes the same number of steps (DDP's backward
        # is a collective); validation has no per-batch collective, so its batches are split
        # exactly.
        self.loader, self.sampler = sharded_loader(
            train_ds, config.batch, dist, shuffle=True, seed=config.seed, workers=config.workers,
            balanced=config.balanced_sampling, pad="repeat")
        self.val_loader = None
        if train_ds.info.splits.get("val"):
            val_ds = EgoPHIDataset(config.data, "val", self.stats, input_size=size,
                                   stride=config.val_stride)
            self.val_loader, _ = sharded_loader(val_ds, config.batch, dist, shuffle=False,
                                                workers=config.workers, pad="none")
        first = train_ds.edges(train_ds.index[0][0])
        self.hand_edges = {side: first[side] for side in ("left", "right")}
        net = build_model(config.model_builder, self.model_cfg)
        if ckpt is not None:
            net.load_state_dict(ckpt["model"])  # before wrapping: DDP broadcasts rank 0's weights
        self.model = wrap_model(net, dist)
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=config.lr,
                                           weight_decay=config.weight_decay)
        self.per_epoch = len(self.sampler.batches())
        self.total_steps = config.max_steps or self.per_epoch * config.epochs
        self.lr_factor = LRFactor(config.schedule, self.total_steps, config.warmup_steps,
                                  config.max_seconds)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, self.lr_factor)
        self.state = {"epoch": 0, "step": 0, "batch_in_epoch": 0, "losses": [], "val_losses": [],
                      "best_val": math.inf, "bad_epochs": 0, "stopped_early": False,
                      "elapsed_s": 0.0}
        if ckpt is not None:
            self.optimizer.load_state_dict(ckpt["optimizer"])
            self.scheduler.load_state_dict(ckpt["scheduler"])
            self.state.update(ckpt["state"])
            ranks = ckpt.get("rng_ranks")
            # A job of another size (or a single-process checkpoint) continues rank 0's stream.
            _set_rng_state(ranks[dist.rank] if ranks and len(ranks) == dist.world_size else ckpt["rng"])
        self.lr_factor.elapsed = self.state["elapsed_s"]
        self.writer = main_writer(self.run / "tb", dist, purge_step=self.state["step"] or None)

    def autocast(self):
        import torch

        return torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.device.type == "cuda")

    def checkpoint(self, path: Path) -> None:
        from egophi.learn.distributed import gather_objects, unwrap_model

        rng_ranks = gather_objects(_rng_state(), self.dist)  # a collective: every rank calls it
        if not self.dist.is_main:
            return
        snap = {"model": unwrap_model(self.model).state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "rng": rng_ranks[0], "state": dict(self.state),
                "stats": self.stats.to_json(), "force_scale": dict(self.stats.force_scale),
                "config": dataclasses.asdict(self.config),
                "model_config": dataclasses.asdict(self.model_cfg),
                "loss_config": dataclasses.asdict(self.loss_cfg), "hand_edges": self.hand_edges}
        if self.job:
            snap.update(rng_ranks=rng_ranks, ddp=self.job)
        save_checkpoint(path, snap)

    def validate(self) -> float:
        """Validation loss (NaN without a val split), logged with the metrics; keeps best.pt."""
        from egophi.learn.distributed import all_reduce_sum, unwrap_model

        state, step = self.state, self.state["step"]
        if self.val_loader is None:
            return math.nan
        total, n, summary = _evaluate_sums(unwrap_model(self.model), self.val_loader, self.loss_fn,
                                           self.loss_cfg, self.device, self.autocast)
        total, n = all_reduce_sum([total, n], self.dist)
        val = float(total / n) if n else math.nan
        self.writer.add_scalar("val/loss", val, step)
        if not self.dist.is_distributed:  # metrics of rank 0's share alone would mislead
            log_summary(self.writer, "val", summary, step)
        self.writer.flush()
        if val < state["best_val"]:
            state["best_val"] = val
            self.checkpoint(self.run / BEST)
        return val

    def step(self, batch: dict) -> float:
        """One optimizer step; returns the (rank-reduced) loss."""
        import torch

        from egophi.learn.data import to_device
        from egophi.learn.distributed import all_reduce_mean

        config, state = self.config, self.state
        batch = to_device(batch, self.device)
        with self.autocast():
            out = self.model(batch)
            loss, terms = self.loss_fn(out, batch, self.loss_cfg)
        mean_loss = all_reduce_mean(float(loss.detach()), self.dist)
        if not math.isfinite(mean_loss):  # the reduced value: every rank stops alike
            raise FloatingPointError(f"non-finite loss {mean_loss} at step {state['step']}")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()  # DDP averages the gradients over ranks here
        log = (state["step"] + 1) % config.log_every == 0
        norms = grad_norms(self.model) if log else {}
        if config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), config.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        state["step"] += 1
        state["batch_in_epoch"] += 1
        state["losses"].append(mean_loss)
        if log:
            w, step = self.writer, state["step"]
            w.add_scalar("train/loss", mean_loss, step)
            for name, value in terms.items():  # rank 0's share of the terms under DDP
                w.add_scalar(f"train/{name}", float(value), step)
            for name, value in norms.items():
                w.add_scalar(f"train/{name}", value, step)
            w.add_scalar("train/lr", self.scheduler.get_last_lr()[0], step)
        return mean_loss

    def train(self) -> None:
        import time

        from tqdm import tqdm

        from egophi.learn.distributed import all_reduce_mean

        config, state = self.config, self.state
        self.model.train()
        bar = tqdm(total=self.total_steps, initial=min(state["step"], self.total_steps),
                   desc="fit", unit="step", disable=None if self.dist.is_main else True,
                   dynamic_ncols=True)
        last_elapsed, last_step = state["elapsed_s"], state["step"]
        start = time.perf_counter() - state["elapsed_s"]

        def out_of_time() -> bool:  # the same answer on every rank
            state["elapsed_s"] = self.lr_factor.elapsed = time.perf_counter() - start
            return bool(config.max_seconds) and all_reduce_mean(
                float(state["elapsed_s"] >= config.max_seconds), self.dist) > 0

        done = state["stopped_early"] or bool(config.max_steps and state["step"] >= config.max_steps)
        while not done and state["epoch"] < config.epochs:
            epoch = state["epoch"]
            self.sampler.set_epoch(epoch, skip=state["batch_in_epoch"])
            self.loader.generator.manual_seed(config.seed * 100_003 + epoch)
            bar.set_description(f"fit, epoch {epoch + 1}/{config.epochs}")
            for batch in self.loader:
                loss = self.step(batch)
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
                stop_time = out_of_time()
                if state["step"] % config.log_every == 0:
                    rate = (state["step"] - last_step) / max(state["elapsed_s"] - last_elapsed, 1e-9)
                    self.writer.add_scalar("train/steps_per_s", rate, state["step"])
                    last_elapsed, last_step = state["elapsed_s"], state["step"]
                if config.val_every and state["step"] % config.val_every == 0:
                    self.validate()
                    self.checkpoint(self.run / CHECKPOINT)
                if stop_time or (config.max_steps and state["step"] >= config.max_steps):
                    done = True
                    break
            if done and state["batch_in_epoch"] < self.per_epoch:
                # Stopped mid-epoch: validate the final weights (for best.pt and the curves)
                # unless that step was just validated; the checkpoint below resumes inside it.
                if config.val_every and state["step"] % config.val_every:
                    self.validate()
                break
            done = self.end_epoch() or done
        bar.close()
        self.checkpoint(self.run / CHECKPOINT)

    def end_epoch(self) -> bool:
        """Validation, best.pt, early stopping and the checkpoint after an epoch; True = stop."""
        state = self.state
        state["epoch"] += 1
        state["batch_in_epoch"] = 0
        val = self.validate()
        state["val_losses"].append(val)
        if self.val_loader is None:  # no val split: the epoch's mean train loss decides
            val = float(np.mean(state["losses"][-self.per_epoch:]))
            if val < state["best_val"]:
                state["best_val"] = val
                self.checkpoint(self.run / BEST)
        stop = False
        if val <= state["best_val"]:
            state["bad_epochs"] = 0
        else:
            state["bad_epochs"] += 1
            if self.config.early_stop and state["bad_epochs"] >= self.config.early_stop:
                state["stopped_early"] = stop = True
        self.checkpoint(self.run / CHECKPOINT)
        return stop
