"""`egophi-learn fit`: train EgoPHI on a dataset directory (options generated from TrainConfig).

`--ddp` trains data-parallel over the processes of a torchrun job
(`learn.train.fit_ddp`): `torchrun --nproc-per-node N -m egophi.learn.cli fit --ddp ...`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os

from egophi.sim.errors import InputError

# Option names that differ from the field names, and options that negate a default-True field.
_RENAMED = {"early_stop": ("--early-stop", "PATIENCE"), "data": ("--data", "DATASET"),
            "out": ("--out", "RUN"), "backbone_weights": ("--backbone-weights", "PATH"),
            "workers": ("--workers", "N"), "max_steps": ("--max-steps", "N"), "epochs": ("--epochs", "N"),
            "batch": ("--batch", "B"), "seed": ("--seed", "S"),
            "max_seconds": ("--max-seconds", "S"), "val_every": ("--val-every", "N"), "val_stride": ("--val-stride", "K"),
            "warmup_steps": ("--warmup-steps", "N"), "threads": ("--threads", "N"), "overrides": ("--set", "FIELD=V[,...]")}
_NEGATED = {"irm": "--no-irm"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    from egophi.learn.config import config_names
    from egophi.learn.run_config import TrainConfig, field_help

    docs = field_help(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        flag, metavar = _RENAMED.get(f.name, ("--" + f.name.replace("_", "-"), None))
        required = f.default is dataclasses.MISSING
        help_text = docs.get(f.name, "")
        if f.name in _NEGATED:
            p.add_argument(_NEGATED[f.name], dest=f.name, action="store_false",
                           help=f"turn off: {help_text}")
            continue
        if f.type in ("bool", bool):
            p.add_argument(flag, dest=f.name, action="store_true", help=help_text)
            continue
        kind = {"int": int, "float": float}.get(str(f.type), str)
        kw = {"dest": f.name, "type": kind, "help": help_text}
        if metavar:
            kw["metavar"] = metavar
        if f.name == "config":
            kw["choices"] = list(config_names())
        elif f.name == "device":
            kw["choices"] = ["auto", "cpu", "cuda"]
        elif f.name == "schedule":
            kw["choices"] = ["constant", "cosine"]
        if required:
            p.add_argument(flag, required=True, **kw)
        else:
            p.add_argument(flag, default=f.default, **kw)
    # A launch mode, not a property of the run: not a TrainConfig field (a DDP checkpoint can be
    # resumed by a single process and the other way round).
    p.add_argument("--ddp", action="store_true",
                   help="data-parallel training over the processes of a torchrun job, launched as "
                        "`torchrun --nproc-per-node N -m egophi.learn.cli fit --ddp ...` (one "
                        "process per GPU, NCCL; gloo on CPU); --batch is the batch of ONE process "
                        "(global batch = batch x N); only rank 0 writes files and prints")


def run(args: argparse.Namespace) -> int:
    from egophi.learn.run_config import TrainConfig

    config = TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)})
    if not args.ddp:
        world = os.environ.get("WORLD_SIZE", "1").strip()
        if world not in ("", "0", "1"):  # N independent runs would overwrite one another's files
            raise InputError(f"launched as several processes (WORLD_SIZE={world}) without --ddp; "
                             "pass --ddp or run a single process")
        from egophi.learn.train import fit

        result, is_main = fit(config), True
    else:
        from egophi.learn.distributed import ddp_setup, ddp_teardown
        from egophi.learn.train import fit_ddp

        info = ddp_setup(device=config.device)
        try:
            result, is_main = fit_ddp(config, info), info.is_main
        finally:
            ddp_teardown()
    if is_main:
        stop = " (early stop)" if result.stopped_early else ""
        last = f", last loss {result.losses[-1]:.4f}" if result.losses else ""
        print(f"trained {result.step} steps / {result.epoch} epochs{stop}{last}; "
              f"checkpoint {result.checkpoint}")
    return 0
