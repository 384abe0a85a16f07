"""The options and the run of `egophi-sim view` / `egophi-learn view` (shared by both commands)."""

from __future__ import annotations

import argparse
import logging
import sys
import time

log = logging.getLogger(__name__)


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    """Options both view commands take (cheap: no heavy imports)."""
    p.add_argument("--sequence", metavar="NAME",
                   help="sequence of a dataset shown first (default: the first one)")
    p.add_argument("--frame", type=int, default=0, metavar="I", help="frame shown first")
    p.add_argument("--color", default="contact", choices=("contact", "force", "distance"),
                   help="vertex colours shown first: contact mask, force magnitude (N) or signed "
                        "distance (mm)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address the viewer listens on; the default serves this machine only, "
                        "0.0.0.0 every network it is on")
    p.add_argument("--port", type=int, default=8080, help="port of the viewer")
    p.add_argument("--export", metavar="FILE.rrd",
                   help="instead of serving, write a rerun recording of the sequence (every frame; "
                        "opens with `rerun FILE.rrd`, no egophi needed) and exit")
    p.add_argument("--forces", default="penalty", choices=("penalty", "equilibrium"),
                   help="forces drawn first (arrows, and the force colours): the penalty labels, "
                        "or the equilibrium labels of `egophi-sim balance` (label schema 2)")
    p.add_argument("--arrow-scale", type=float, metavar="MM_PER_N",
                   help="arrow length in mm per newton (default: the largest force of the "
                        "sequence is drawn 30 mm long)")


def interrupted(args: argparse.Namespace) -> str:
    """The Ctrl-C line of `view`: the server writes nothing; an export is renamed into place
    only once complete."""
    if getattr(args, "export", None):
        return (f"no recording at {args.export} unless it was complete (written to a temporary "
                "name, then renamed); run the same command again")
    return "the viewer stopped (it writes nothing)"


def run_view(args: argparse.Namespace, source, layout: str = "side") -> int:
    """Serve `source` until Ctrl-C (KeyboardInterrupt reaches the CLI: exit 130), or export."""
    from egophi.sim.core.errors import InputError

    t0 = time.perf_counter()
    if args.export:
        from egophi.sim.view.export import export_rrd

        if not str(args.export).endswith(".rrd"):
            raise InputError("--export writes a rerun recording: give a FILE.rrd", args.export)
        data = source.load(args.sequence or source.names[0])
        path = export_rrd(data, args.export, color=args.color, forces=args.forces,
                          mm_per_newton=args.arrow_scale)
        print(f"wrote {path} ({data.num_frames} frame(s) of {data.name}; open with: rerun {path})")
        return 0
    from egophi.sim.view.app import Viewer

    viewer = Viewer(source, host=args.host, port=args.port, sequence=args.sequence,
                    frame=args.frame, color=args.color, layout=layout, forces=args.forces,
                    arrow_scale=args.arrow_scale)
    url = viewer.start()
    print(f"viewer: {url}  ({len(source.names)} sequence(s); first frame ready in "
          f"{time.perf_counter() - t0:.2f} s; Ctrl-C stops)", flush=True)
    try:
        viewer.serve()
    except KeyboardInterrupt:
        sys.stdout.flush()
        raise
    return 0
