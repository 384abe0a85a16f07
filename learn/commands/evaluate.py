"""`egophi-learn evaluate`: the paper's Table 2 metrics on a split, beside the constant and
proximity baselines and the proximity oracle under the ground-truth pose."""

from __future__ import annotations

import argparse

from egophi.learn.commands.fit_args import add_fit_arguments, fit_config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", metavar="CKPT", default=None,
                   help="checkpoint written by fit (default: none, baselines only under the GT pose)")
    p.add_argument("--data", required=True, metavar="DATASET", help="dataset directory")
    p.add_argument("--split", default="test", help="split to evaluate, e.g. test or ood (default: test)")
    p.add_argument("--out", metavar="JSON", default=None, help="also write the results as JSON")
    p.add_argument("--batch", type=int, default=8, help="frames per batch (default: 8)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"], help="device (default: auto)")
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers (default: 0)")
    p.add_argument("--stride", type=int, default=1, metavar="K",
                   help="score every K-th frame of each sequence (default: 1, every frame)")
    p.add_argument("--no-proximity", dest="proximity", action="store_false",
                   help="skip the geometric proximity baseline and the oracle (CPU, per frame)")
    p.add_argument("--no-oracle", dest="oracle", action="store_false",
                   help="skip the oracle row: the proximity rule under the ground-truth object pose "
                        "(shown with a checkpoint; bounds what geometry alone gives and separates "
                        "pose errors from contact errors)")
    add_fit_arguments(p, "shown as the row EgoPHI+fit; needs the dataset's masks")


def check_args(args: argparse.Namespace) -> None:
    """Option values, checked before anything is read or written."""
    from egophi.sim.core.errors import InputError

    for flag, value, low in (("--batch", args.batch, 1), ("--workers", args.workers, 0),
                             ("--stride", args.stride, 1)):
        if value < low:
            raise InputError(f"{flag} must be >= {low}, got {value}")
    if args.fit_pose and args.checkpoint is None:
        raise InputError("--fit-pose refines a model's pose: give --checkpoint")
    fit_config(args)


def run(args: argparse.Namespace) -> int:
    from egophi.learn.evaluate.evaluation import evaluate_split
    from egophi.learn.model.metrics import format_table
    from egophi.sim.core.errors import InputError
    from egophi.sim.core.fileio import save_json

    if args.fit_pose and args.checkpoint is None:
        raise InputError("--fit-pose refines a model's pose: give --checkpoint")
    fit_cfg = fit_config(args)
    result = evaluate_split(args.data, args.split, args.checkpoint, batch_size=args.batch,
                            device=args.device, workers=args.workers, proximity=args.proximity,
                            oracle=args.oracle, stride=args.stride, fit_pose=args.fit_pose,
                            fit_config=fit_cfg)
    print(format_table(result["results"], title=f"{args.data} [{args.split}], {result['frames']} frames"))
    sec = result["seconds"]
    print(f"time: {sec['total']:.1f} s (setup {sec['setup']:.1f}, model {sec['model']:.1f}, "
          f"baselines {sec['baselines']:.1f})")
    if args.out:
        save_json(args.out, result)
    return 0
