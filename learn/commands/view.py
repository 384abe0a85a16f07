"""Serve the 3D web viewer of a dataset with the model's predictions beside its labels (or over
them: `--layout overlay`), with per-frame contact, force and pose metrics in the panel.
Predictions come from a folder of `egophi-learn predict --dataset` outputs (`--predictions`),
or from `--checkpoint`, predicted here first into a temporary folder (removed at exit).
`--export FILE.rrd` writes a rerun recording instead. Needs pip install 'egophi[view]'."""

from __future__ import annotations

import argparse

from egophi.sim.view.run import add_common_arguments, interrupted  # noqa: F401 (the CLI's Ctrl-C line)

EPILOG = ("Example: egophi-learn view --dataset runs/demo/dataset --predictions "
          "runs/demo/predict (or --checkpoint runs/demo/run/checkpoint.pt --split test). "
          "The server listens on 127.0.0.1 unless --host says otherwise; Ctrl-C stops it. "
          "Metrics and file formats: docs/DESIGN.md.")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", required=True, metavar="DIR", help="learning-dataset directory")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--predictions", metavar="DIR",
                     help="folder of SEQ_FRAME.npz written by egophi-learn predict --dataset")
    src.add_argument("--checkpoint", metavar="CKPT", help="checkpoint written by fit (.pt): "
                     "predict --split first (no pictures), then view")
    p.add_argument("--split", default="test",
                   help="split shown (and predicted with --checkpoint)")
    p.add_argument("--layout", default="side", choices=("side", "overlay"),
                   help="prediction beside the labels, or over them (the true object as a "
                        "wireframe)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"),
                   help="device of --checkpoint's prediction")
    add_common_arguments(p)


def run(args: argparse.Namespace) -> int:
    import tempfile

    from egophi.learn.evaluate.view_predictions import PredictionFolder
    from egophi.sim.formats.dataset import read_dataset_info
    from egophi.sim.view.run import run_view
    from egophi.sim.view.source import ViewSource, open_source

    info = read_dataset_info(args.dataset)
    names = info.sequences(args.split)
    with tempfile.TemporaryDirectory(prefix="egophi-view-") as tmp:
        folder = args.predictions
        if args.checkpoint:
            from egophi.learn.evaluate.predict import predict_split

            predict_split(args.checkpoint, args.dataset, args.split, tmp, device=args.device,
                          max_pictures=0)
            folder = tmp
        predictor = PredictionFolder(folder, names)
        full = open_source(args.dataset)
        shown = [n for n in names if n in predictor.sequences()]
        source = ViewSource(f"{args.dataset} ({args.split})", shown, full.load)
        source.predictor = predictor
        return run_view(args, source, layout=args.layout)
