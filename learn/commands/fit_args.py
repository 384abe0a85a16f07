"""The `--fit-pose` options shared by `predict` and `evaluate` (see `learn.evaluate.pose_fit`)."""

from __future__ import annotations

import argparse

FIT_HELP = ("refine the network's last object pose by a local test-time fit to the object mask "
            "and the predicted hand contacts (not learned; ~5 CPU-seconds per frame) and run "
            "the force stage again at the fitted pose")


def add_fit_arguments(p: argparse.ArgumentParser, needs: str) -> None:
    """Add `--fit-pose` (its help ends with `needs`) and `--fit-iterations`."""
    p.add_argument("--fit-pose", action="store_true", help=f"{FIT_HELP}; {needs}")
    p.add_argument("--fit-iterations", type=int, default=None, metavar="N",
                   help="Adam steps of --fit-pose (default: 250)")


def fit_config(args: argparse.Namespace):
    """The `FitConfig` of the parsed options; `InputError` on a bad value."""
    from egophi.learn.evaluate.pose_fit import FitConfig
    from egophi.sim.core.errors import InputError

    if args.fit_iterations is None:
        return FitConfig()
    if args.fit_iterations < 1:
        raise InputError(f"--fit-iterations must be >= 1, got {args.fit_iterations}")
    return FitConfig(iterations=args.fit_iterations)
