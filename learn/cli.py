"""`egophi-learn`: train, predict and evaluate the EgoPHI network."""

from __future__ import annotations

import sys

from egophi.sim.cli import build_parser, run_cli
from egophi.sim.core.outputs import Output

# name -> (module under egophi.learn.commands, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "fit": ("fit", "train EgoPHI on a dataset directory"),
    "predict": ("predict", "per-vertex contact, force and object pose from an image"),
    "evaluate": ("evaluate", "paper Table-2 metrics on a split, beside two baselines"),
    "plot": ("plot", "PNG of a run's training curves (losses, validation metrics)"),
    "bench": ("bench", "training/predict throughput and MFU against a per-sample baseline"),
    "view": ("view", "3D web viewer of predictions beside labels, with per-frame metrics"),
}

# name -> the outputs it writes (egophi.sim.core.outputs; see egophi.sim.cli.OUTPUTS)
OUTPUTS: dict[str, tuple[Output, ...]] = {
    "fit": (Output("out", "dir", "run"),),
    "predict": (Output("out", "dir", "predictions"),),
    "evaluate": (Output("out", "file", "evaluation-json"),),
    "plot": (Output("out", "file", "picture"),),
    "bench": (Output("out", "file", "bench-json"), Output("profile", "file", "bench-profile")),
    "view": (Output("export", "file", "recording"),),
}


def parser():
    """The `egophi-learn` argument parser."""
    return build_parser(COMMANDS, prog="egophi-learn", package="egophi.learn.commands",
                        description=__doc__.splitlines()[0], outputs=OUTPUTS)


def main(argv: list[str] | None = None) -> int:
    return run_cli(parser(), argv, "egophi-learn", hard_exit=argv is None)


if __name__ == "__main__":
    sys.exit(main())
