"""`egophi-learn plot`: a PNG of a run's training curves (losses, validation metrics)."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, metavar="RUN", help="run directory written by fit (reads RUN/tb)")
    p.add_argument("--out", metavar="PNG", default=None, help="output picture (default: RUN/curves.png)")


def run(args: argparse.Namespace) -> int:
    from egophi.learn.evaluate.plot import plot_run

    print(f"wrote {plot_run(args.run, args.out)}")
    return 0
