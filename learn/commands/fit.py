"""`egophi-learn fit`: train EgoPHI on a dataset directory (options generated from TrainConfig).

`--ddp` trains data-parallel over the processes of a torchrun job
(`learn.train.fit.fit_ddp`): `torchrun --nproc-per-node N -m egophi.learn.cli fit --ddp ...`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

from egophi.sim.core.errors import InputError

# Option names that differ from the field names.
_RENAMED = {"early_stop": ("--early-stop", "PATIENCE"), "data": ("--data", "DATASET"),
            "out": ("--out", "RUN"), "workers": ("--workers", "N"), "max_steps": ("--max-steps", "N"),
            "epochs": ("--epochs", "N"), "batch": ("--batch", "B"), "seed": ("--seed", "S"),
            "max_seconds": ("--max-seconds", "S"), "val_every": ("--val-every", "N"), "val_stride": ("--val-stride", "K"),
            "warmup_steps": ("--warmup-steps", "N"), "threads": ("--threads", "N"),
            "bucket": ("--bucket", "N")}
_CHOICES = {"device": ["auto", "cpu", "cuda"], "schedule": ["constant", "cosine"]}
# TrainConfig's nested ModelConfig / LossConfig changes: `--set` for any field, and options of
# their own for two ModelConfig fields (help from the field docs; unset = the preset's value).
_NESTED = ("model", "loss")
_MODEL_OPTIONS = {"use_irm": ("--no-irm", None), "backbone_weights": ("--backbone-weights", "PATH")}


def add_arguments(p: argparse.ArgumentParser) -> None:
    from egophi.learn.model.config import ModelConfig, config_names
    from egophi.learn.train.run_config import TrainConfig, field_help

    docs = field_help(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        if f.name in _NESTED:
            continue
        flag, metavar = _RENAMED.get(f.name, ("--" + f.name.replace("_", "-"), None))
        help_text = docs.get(f.name, "")
        if f.type in ("bool", bool):
            p.add_argument(flag, dest=f.name, action="store_true", help=help_text)
            continue
        kind = {"int": int, "float": float}.get(str(f.type), str)
        kw = {"dest": f.name, "type": kind, "help": help_text}
        if metavar:
            kw["metavar"] = metavar
        kw["choices"] = list(config_names()) if f.name == "config" else _CHOICES.get(f.name)
        if f.default is dataclasses.MISSING:
            p.add_argument(flag, required=True, **kw)
        else:
            p.add_argument(flag, default=f.default, **kw)
    model_docs = field_help(ModelConfig)
    for name, (flag, metavar) in _MODEL_OPTIONS.items():
        help_text = f"ModelConfig.{name}: {model_docs[name]}"
        if metavar is None:  # a default-True bool: the option turns it off
            p.add_argument(flag, dest=name, action="store_const", const=False, default=None,
                           help=f"set {help_text}")
        else:
            p.add_argument(flag, dest=name, metavar=metavar, default=None, help=help_text)
    p.add_argument("--set", dest="overrides", metavar="FIELD=V[,...]", default="",
                   help="comma-separated FIELD=VALUE changes of the preset's ModelConfig / "
                        "LossConfig fields, e.g. \"contact_bce=balanced,force_prior=false\" (for "
                        "ablations); stored in config.json and "
                        "the checkpoint as TrainConfig.model / .loss")
    # A launch mode, not a property of the run: not a TrainConfig field (a DDP checkpoint can be
    # resumed by a single process and the other way round).
    p.add_argument("--ddp", action="store_true",
                   help="data-parallel training over the processes of a torchrun job, launched as "
                        "`torchrun --nproc-per-node N -m egophi.learn.cli fit --ddp ...` (one "
                        "process per GPU, NCCL; gloo on CPU); --batch is the batch of ONE process "
                        "(global batch = batch x N); only rank 0 writes files and prints")


# option -> (lowest allowed value, whether the value must be strictly above it)
_BOUNDS = {"lr": (0.0, True), "batch": (1, False), "epochs": (1, False),
           "weight_decay": (0.0, False), "grad_clip": (0.0, False), "warmup_steps": (0, False),
           "max_seconds": (0.0, False), "val_every": (0, False), "val_stride": (1, False),
           "early_stop": (0, False), "workers": (0, False), "max_steps": (0, False),
           "augment_roll": (0.0, False), "log_every": (1, False), "threads": (0, False),
           "bucket": (0, False)}


def check_args(args: argparse.Namespace) -> None:
    """Option values, checked before RUN is created (a bad value leaves nothing behind)."""
    import math

    for name, (low, strict) in _BOUNDS.items():
        value = getattr(args, name, None)
        if value is None:
            continue
        if not math.isfinite(value) or value < low or (strict and value == low):
            flag = _RENAMED.get(name, ("--" + name.replace("_", "-"),))[0]
            rule = f"> {low}" if strict else f">= {low}"
            raise InputError(f"{flag} must be {rule}, got {value}")
    train_config(args)  # --set and its conflicts


def train_config(args: argparse.Namespace):
    """The `TrainConfig` of parsed `fit` arguments."""
    from egophi.learn.train.run_config import TrainConfig, parse_overrides

    model = {name: getattr(args, name) for name in _MODEL_OPTIONS if getattr(args, name) is not None}
    model_changes, loss_changes = parse_overrides(args.overrides)
    twice = sorted(model.keys() & model_changes.keys())
    if twice:
        raise InputError(f"--set changes {twice}, which options of their own set as well")
    own = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)
           if f.name not in _NESTED}
    return TrainConfig(**own, model={**model, **model_changes}, loss=loss_changes)


def _out_of_memory_is_an_error(fit, config):
    """`fit(config)`; a CUDA out-of-memory error becomes a one-line `InputError` saying what to
    change (seen: `paper` at --batch 32 on an 80 GB H100)."""
    import torch

    try:
        return fit(config)
    except torch.OutOfMemoryError:
        raise InputError(
            f"CUDA out of memory training config {config.config!r} at --batch {config.batch}: "
            "lower --batch, or add --set activation_checkpointing=true; RUN/checkpoint.pt, if "
            "written, holds the last saved step (--resume continues from it)", config.out) from None


def run(args: argparse.Namespace) -> int:
    config = train_config(args)
    if not args.ddp:
        world = os.environ.get("WORLD_SIZE", "1").strip()
        if world not in ("", "0", "1"):  # N independent runs would overwrite one another's files
            raise InputError(f"launched as several processes (WORLD_SIZE={world}) without --ddp; "
                             "pass --ddp or run a single process")
        from egophi.learn.train.fit import fit

        result, is_main = _out_of_memory_is_an_error(fit, config), True
    else:
        from egophi.learn.train.distributed import ddp_setup, ddp_teardown
        from egophi.learn.train.fit import fit_ddp

        info = ddp_setup(device=config.device)
        try:
            result, is_main = fit_ddp(config, info), info.is_main
        finally:
            ddp_teardown()
    if is_main and config.resume and result.new_steps == 0:
        print(f"egophi-learn: warning: {config.out}: the run had already reached its limits "
              "(--epochs, --max-steps, --max-seconds or early stop); nothing trained (raise one)",
              file=sys.stderr)
    if is_main:
        stop = " (early stop)" if result.stopped_early else ""
        last = f", last loss {result.losses[-1]:.4f}" if result.losses else ""
        print(f"trained {result.step} steps / {result.epoch} epochs{stop}{last}; "
              f"checkpoint {result.checkpoint}")
    return 0
