"""`egophi-learn fit`: train EgoPHI on a dataset directory (options generated from TrainConfig)."""

from __future__ import annotations

import argparse
import dataclasses

# Option names that differ from the field names, and options that negate a default-True field.
_RENAMED = {"early_stop": ("--early-stop", "PATIENCE"), "data": ("--data", "DATASET"),
            "out": ("--out", "RUN"), "backbone_weights": ("--backbone-weights", "PATH"),
            "workers": ("--workers", "N"), "max_steps": ("--max-steps", "N"), "epochs": ("--epochs", "N"),
            "batch": ("--batch", "B"), "seed": ("--seed", "S")}
_NEGATED = {"irm": "--no-irm"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    from egophi.learn.config import config_names
    from egophi.learn.train import TrainConfig, field_help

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


def run(args: argparse.Namespace) -> int:
    from egophi.learn.train import TrainConfig, fit

    config = TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)})
    result = fit(config)
    stop = " (early stop)" if result.stopped_early else ""
    last = f", last loss {result.losses[-1]:.4f}" if result.losses else ""
    print(f"trained {result.step} steps / {result.epoch} epochs{stop}{last}; checkpoint {result.checkpoint}")
    return 0
