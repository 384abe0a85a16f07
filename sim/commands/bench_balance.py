"""Benchmark the equilibrium solver (`egophi-sim balance`): frames/s at a batch of random
grasp frames on one JAX device, the residual distribution, and the error against the float64
cvxpy/Clarabel reference; optionally the penalty-to-equilibrium force ratio of balanced label
files. Prints a summary and writes JSON. Runs on CPU or GPU (--device).
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--batch", type=int, default=4096, metavar="B", help="frames per solver call")
    p.add_argument("--contacts", type=int, default=64, metavar="N",
                   help="contacts per frame (padded; 1-5 patches of 4-24 vertices each)")
    p.add_argument("--repeat", type=int, default=3, help="timed calls (after compiling)")
    p.add_argument("--reference", type=int, default=32, metavar="N",
                   help="frames also solved by the cvxpy/Clarabel reference (0: skip)")
    p.add_argument("--device", default="auto", choices=("cpu", "gpu", "auto"),
                   help="JAX device (auto: GPU when JAX sees one)")
    p.add_argument("--x64", action="store_true", help="float64 (default float32)")
    p.add_argument("--max-iters", type=int, default=4000, metavar="N",
                   help="ADMM iteration cap per phase (as egophi-sim balance --max-iters)")
    p.add_argument("--labels", nargs="*", default=[], metavar="LABELS.npz|DIR",
                   help="balanced label files (or directories of them) for the force ratio")
    p.add_argument("--json", default=None, metavar="PATH", help="write the results here")
    p.add_argument("--seed", type=int, default=0, help="frame generator seed")


def run(args: argparse.Namespace) -> int:
    import contextlib

    import jax

    # scoped, not global: a labeller run later in the same process stays in float32
    with jax.enable_x64(True) if args.x64 else contextlib.nullcontext():
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    import jax

    from egophi.sim.core.errors import InputError

    if args.batch < 1 or args.contacts < 1 or args.repeat < 1 or args.reference < 0:
        raise InputError("--batch, --contacts and --repeat must be >= 1, --reference >= 0")
    try:
        device = jax.devices(None if args.device == "auto" else args.device)[0]
    except RuntimeError:
        raise InputError(f"--device {args.device}: JAX sees no such device") from None
    from egophi.sim.bench.balance import bench_solver, force_ratio

    with jax.default_device(device):
        result = bench_solver(args.batch, args.contacts, args.repeat, args.reference, args.seed,
                              max_iters=args.max_iters)
    if args.labels:
        from egophi.sim.formats.label_schema import EQ_STATUS
        from egophi.sim.formats.labels import read_labels

        files = []
        for spec in args.labels:
            path = Path(spec)
            files += sorted(path.glob("*.npz")) if path.is_dir() else [path]
        labels = [read_labels(f) for f in files]
        missing = [str(f) for f, lab in zip(files, labels) if EQ_STATUS not in lab.extra]
        if missing:
            raise InputError("no equilibrium labels (run egophi-sim balance first)", missing[0])
        result["force_ratio"] = force_ratio(labels)
    print(json.dumps(result, indent=2))
    if args.json:
        from egophi.sim.core.fileio import save_json

        save_json(args.json, result)
    return 0
