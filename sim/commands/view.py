"""Serve a local 3D web viewer of a dataset, a sequence, a label file or a scene, and print its
URL: hands and object posed per frame, vertices coloured by contact, force magnitude (N) or
signed distance (mm), force arrows (penalty, or equilibrium normal and tangential), the
egocentric camera with its image, a frame slider with play / pause. `--export FILE.rrd`
writes a rerun recording instead. Needs the optional extra: pip install 'egophi[view]'."""

from __future__ import annotations

import argparse

from egophi.sim.view.run import add_common_arguments, interrupted  # noqa: F401 (the CLI's Ctrl-C line)

EPILOG = ("Examples: egophi-sim view runs/demo/dataset; egophi-sim view SEQ.npz --labels "
          "LABELS.npz; egophi-sim view runs/demo/dataset --sequence box_lid_0000 --export "
          "box.rrd. The server listens on 127.0.0.1 unless --host says otherwise; Ctrl-C stops "
          "it. Layout and label law: docs/DESIGN.md.")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", metavar="PATH",
                   help="dataset directory, scene directory, sequence .npz or label .npz")
    p.add_argument("--labels", metavar="LABELS.npz",
                   help="label file of a sequence .npz (default: DATASET/labels/NAME.npz beside "
                        "DATASET/sequences/NAME.npz)")
    p.add_argument("--sequence-file", metavar="SEQ.npz",
                   help="sequence of a label file or a scene (default for a label file: "
                        "DATASET/sequences/NAME.npz beside DATASET/labels/NAME.npz)")
    add_common_arguments(p)


def run(args: argparse.Namespace) -> int:
    from egophi.sim.view.run import run_view
    from egophi.sim.view.source import open_source

    source = open_source(args.path, labels=args.labels, sequence_file=args.sequence_file)
    return run_view(args, source)
