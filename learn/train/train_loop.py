"""The steps of one training run: optimizer steps, validation, checkpoints, the LR schedule.

`TrainLoop` holds the data, the model, the optimizer and the bookkeeping of one `learn.train.fit.fit`
call, in one process or as one rank of a data-parallel job (`learn.train.distributed`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from pathlib import Path

import numpy as np

from egophi.learn.train.checkpoint import (
    BEST,
    CHECKPOINT,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from egophi.learn.train.distributed import (
    all_reduce_mean,
    all_reduce_sum,
    gather_objects,
    main_writer,
    sharded_loader,
    unwrap_model,
    wrap_model,
)
from egophi.learn.train.run_config import TrainConfig, build_configs, build_model, import_object
from egophi.sim.core.errors import InputError, Interrupted
from egophi.sim.formats.sequence import SIDES

log = logging.getLogger("egophi.learn.train.fit")
PROGRESS_EVERY_S = 30.0  # a progress line this often when the output is not a terminal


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


def evaluate_sums(model, loader, loss_fn, loss_cfg, device, autocast) -> tuple[float, int, dict]:
    """(sum of frame-weighted losses, frames, metric summary) of a loader.

    Sums rather than a mean, so that data-parallel ranks can add theirs before dividing (and a
    single process divides exactly as before). `model` must be the unwrapped module: a DDP
    forward may broadcast buffers, a collective that ranks with fewer validation batches would
    never join.
    """
    import torch

    from egophi.learn.data.dataset import CONTACT_KEY, MESHES, to_device
    from egophi.learn.model.metrics import MetricAccumulator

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
                acc.add(m, out[m]["contact"], out[m]["force_mag"], batch[CONTACT_KEY[m]], batch[f"{m}_force_mag"])
            acc.add_pose([p["verts"] for p in out["pose"]], batch["obj_verts"])
    model.train()
    return total, n, (acc.summary() if acc else {})


def grad_norms(model) -> dict[str, float]:
    """Global L2 gradient norm and the norms of the top-level parameter groups (backbone,
    pose_blocks, force_blocks, pose_head = pose_decoder + head_rot + head_trans, heads =
    everything else)."""
    import torch

    sums: dict[str, float] = {}
    for name, p in model.named_parameters():
        if p.grad is None:
            continue
        top = name.split(".")[0]
        group = (top if top in ("backbone", "pose_blocks", "force_blocks")
                 else "pose_head" if top in ("pose_decoder", "head_rot", "head_trans") else "heads")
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


class TrainLoop:
    """The state and steps of one `fit` (data, model, optimizer, writer, bookkeeping)."""

    def __init__(self, config: TrainConfig, dist, ckpt: dict | None, job: dict | None):
        import torch

        from egophi.learn.data.dataset import DatasetStats, EgoPHIDataset, compute_stats

        self.config, self.dist, self.job = config, dist, job
        self.run = Path(config.out)
        self.device = dist.torch_device
        self.model_cfg, self.loss_cfg = build_configs(config)
        self.loss_fn = import_object(config.loss_fn)
        self.stats = DatasetStats.from_json(ckpt["stats"]) if ckpt else compute_stats(config.data)
        size = self.model_cfg.image_size
        train_ds = EgoPHIDataset(config.data, "train", self.stats, input_size=size,
                                 roll_deg=config.augment_roll)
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
        self.hand_edges = {side: first[side] for side in SIDES}
        net = build_model(config.model_builder, self.model_cfg)
        if ckpt is not None:
            net.load_state_dict(ckpt["model"])  # before wrapping: DDP broadcasts rank 0's weights
        if config.compile:
            from egophi.learn.model.egophi import EgoPHI

            if not isinstance(net, EgoPHI):
                raise InputError(f"--compile needs an EgoPHI network; {config.model_builder!r} "
                                 f"built a {type(net).__name__}")
        self.model = wrap_model(net, dist)
        self.compiled_step = None
        if config.compile:
            from egophi.learn.model.compile import compile_step

            self.compiled_step = compile_step(self.model, self.loss_fn, self.loss_cfg)
        # Fused on CUDA: one kernel per step for all parameters (fp32 master weights; bf16 is
        # autocast's, not the weights').
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=config.lr,
                                           weight_decay=config.weight_decay,
                                           fused=True if self.device.type == "cuda" else None)
        self.per_epoch = len(self.sampler.batches())
        self.total_steps = config.max_steps or self.per_epoch * config.epochs
        self.lr_factor = LRFactor(config.schedule, self.total_steps, config.warmup_steps,
                                  config.max_seconds)
        # A lambda, not the LRFactor: LambdaLR saves and restores a callable object's attributes,
        # so a resume with more epochs, steps or seconds would keep the checkpoint's horizon and
        # a cosine run would go on at learning rate 0 (it did, H200, 2026-12-24).
        factor = self.lr_factor
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda step: factor(step))
        self.state = {"epoch": 0, "step": 0, "batch_in_epoch": 0, "losses": [], "val_losses": [],
                      "best_val": math.inf, "bad_epochs": 0, "stopped_early": False,
                      "elapsed_s": 0.0}
        if ckpt is not None:
            self.optimizer.load_state_dict(ckpt["optimizer"])
            self.scheduler.load_state_dict(ckpt["scheduler"])
            self.state.update(ckpt["state"])
            ranks = ckpt.get("rng_ranks")
            # A job of another size (or a single-process checkpoint) continues rank 0's stream.
            set_rng_state(ranks[dist.rank] if ranks and len(ranks) == dist.world_size else ckpt["rng"])
        self.lr_factor.elapsed = self.state["elapsed_s"]
        if ckpt is not None:  # the next step's rate on this command's horizon (same steps: same rate)
            for group, base in zip(self.optimizer.param_groups, self.scheduler.base_lrs):
                group["lr"] = base * factor(self.scheduler.last_epoch)
        self.writer = main_writer(self.run / "tb", dist, purge_step=self.state["step"] or None)

    def autocast(self):
        import torch

        return torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.device.type == "cuda")

    def checkpoint(self, path: Path) -> None:
        rng_ranks = gather_objects(rng_state(), self.dist)  # a collective: every rank calls it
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
        if path.name == CHECKPOINT:
            self.saved_step = self.state["step"]

    def validate(self) -> float:
        """Validation loss (NaN without a val split), logged with the metrics; keeps best.pt."""
        state, step = self.state, self.state["step"]
        if self.val_loader is None:
            return math.nan
        total, n, summary = evaluate_sums(unwrap_model(self.model), self.val_loader, self.loss_fn,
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

        from egophi.learn.data.buckets import pad_batch
        from egophi.learn.data.dataset import to_device

        config, state = self.config, self.state
        batch = to_device(batch, self.device)
        with self.autocast():
            if self.compiled_step is not None:  # the tables outside: no break in the graph
                if config.bucket:  # one graph per shape bucket (learn.data.buckets)
                    batch = pad_batch(batch, config.bucket, config.batch)
                loss, terms = self.compiled_step(batch, unwrap_model(self.model).prepare(batch))
            else:
                loss, terms = self.loss_fn(self.model(batch), batch, self.loss_cfg)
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
        """`_train`; Ctrl-C becomes `Interrupted` saying which step RUN/checkpoint.pt holds."""
        if not hasattr(self, "saved_step"):
            self.saved_step = self.state["step"] if (self.run / CHECKPOINT).is_file() else None
        try:
            self._train()
        except KeyboardInterrupt:
            step, saved = self.state["step"], self.saved_step
            held = (f"{self.run / CHECKPOINT} holds step {saved}" if saved is not None
                    else "no checkpoint was written yet")
            how = ("resume with the same command and --resume" if saved is not None
                   else "run the same command again")
            raise Interrupted(f"fit stopped after step {step}; {held}; {how}") from None

    def _train(self) -> None:
        from tqdm import tqdm

        config, state = self.config, self.state
        self.model.train()
        bar = tqdm(total=self.total_steps, initial=min(state["step"], self.total_steps),
                   desc="fit", unit="step", disable=None if self.dist.is_main else True,
                   dynamic_ncols=True)
        last_elapsed, last_step = state["elapsed_s"], state["step"]
        start = time.perf_counter() - state["elapsed_s"]
        next_line = time.perf_counter()  # the first step's line comes at once

        def out_of_time() -> bool:  # the same answer on every rank
            state["elapsed_s"] = self.lr_factor.elapsed = time.perf_counter() - start
            return bool(config.max_seconds) and all_reduce_mean(
                float(state["elapsed_s"] >= config.max_seconds), self.dist) > 0

        done = (state["stopped_early"] or bool(config.max_steps and state["step"] >= config.max_steps)
                or bool(config.max_seconds and state["elapsed_s"] >= config.max_seconds))
        while not done and state["epoch"] < config.epochs:
            epoch = state["epoch"]
            self.sampler.set_epoch(epoch, skip=state["batch_in_epoch"])
            self.loader.generator.manual_seed(config.seed * 100_003 + epoch)
            bar.set_description(f"fit, epoch {epoch + 1}/{config.epochs}")
            for batch in self.loader:
                loss = self.step(batch)
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
                if bar.disable and self.dist.is_main and time.perf_counter() >= next_line:
                    next_line = time.perf_counter() + PROGRESS_EVERY_S
                    log.info("fit: step %d/%d, epoch %d/%d, loss %.4f, %.0f s", state["step"],
                             self.total_steps, epoch + 1, config.epochs, loss,
                             time.perf_counter() - start)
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

