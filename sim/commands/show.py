"""Picture of one dataset frame: the image with projected contact vertices beside 3D views of the
hands and the object coloured by contact and by force magnitude (colour bar in newtons)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, metavar="DIR", help="learning-dataset directory")
    parser.add_argument("--sequence", required=True, metavar="SEQ", help="sequence name")
    parser.add_argument("--frame", type=int, default=0, metavar="I", help="frame index")
    parser.add_argument("--out", required=True, metavar="PNG",
                        help="output PNG (1500×560 pixels)")
    parser.add_argument("--forces", default="auto", choices=("auto", "penalty", "equilibrium"),
                        help="which forces to draw: the penalty labels, or the equilibrium labels "
                             "of `egophi-sim balance` with their tangential components as arrows "
                             "(auto: equilibrium when the label file has them)")


def run(args: argparse.Namespace) -> int:
    from egophi.sim.datasets.show import show_dataset_frame

    path = show_dataset_frame(args.dataset, args.sequence, args.frame, args.out,
                              forces=args.forces)
    print(f"wrote {path}")
    return 0
