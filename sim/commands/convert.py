"""Convert ARCTIC or H2O data into sequence files (`--seq-only`) or a learning dataset.

`egophi-sim convert arctic ...` reads ARCTIC's raw_seqs (MANO, object, egocentric camera),
`egophi-sim convert h2o ...` H2O's egocentric cam4 takes. Both write hands and object in the
egocentric camera frame; the default dataset mode also writes resized images (K rescaled),
object masks, labels and dataset.json. Finished sequences are skipped, so an interrupted run
resumes; run `egophi-sim doctor` first to list missing files.
"""

from __future__ import annotations

import argparse

from egophi.sim.label.backends import registry


def _common(p: argparse.ArgumentParser, default_size: tuple[int, int]) -> None:
    p.add_argument("--mano-dir", required=True, metavar="DIR",
                   help="folder with the official MANO_RIGHT.pkl and MANO_LEFT.pkl")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created; resumable)")
    p.add_argument("--mode", choices=("dataset", "sequence"), default="dataset",
                   help="dataset: learning layout (images, masks, labels, dataset.json); "
                        "sequence: only sequences/<name>.npz and objects/")
    p.add_argument("--seq-only", action="store_true", help="same as --mode sequence")
    p.add_argument("--image-size", type=int, nargs=2, default=list(default_size), metavar=("W", "H"),
                   help="size of the stored images in pixels; K is rescaled to it")
    p.add_argument("--label-backend", choices=registry.choices(), default=registry.DEFAULT,
                   help="labelling backend: " + registry.help_text() + " (mjx: one scene per "
                        "object is built under OUT/.scenes and reused; the device line says "
                        "which one runs)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from egophi.sim.cli import DOCS_HINT, add_verbose
    from egophi.sim.cli import HelpFormatter as fmt
    from egophi.sim.datasets.arctic import DEFAULT_IMAGE_SIZE as ARCTIC_SIZE
    from egophi.sim.datasets.h2o import DEFAULT_IMAGE_SIZE as H2O_SIZE

    sub = p.add_subparsers(dest="dataset", metavar="DATASET", required=True)
    a = sub.add_parser("arctic", help="ARCTIC raw_seqs + ego images", formatter_class=fmt,
                       epilog=DOCS_HINT,
                       description="ARCTIC (arctic_data/data) into the sequence / learning layout; "
                                   "egocentric protocol split: s05 = test, s03 absent, first and "
                                   "last 10 frames skipped.")
    a.add_argument("--root", required=True, metavar="ARCTIC_ROOT",
                   help="ARCTIC data root (arctic_data/data, or a folder above it)")
    _common(a, ARCTIC_SIZE)
    a.add_argument("--subjects", nargs="+", default=None, metavar="SID",
                   help="subjects to convert, e.g. s01 s05 (default: all found, s03 excluded)")
    a.add_argument("--sequences", nargs="+", default=None, metavar="NAME",
                   help="sequences to convert, e.g. box_grab_01 or s01/box_grab_01 (default: all)")
    a.add_argument("--distort-masks", action="store_true",
                   help="render masks from dist8-distorted vertices so they match the distorted "
                        "ego pixels (default: pinhole masks, consistent with K)")
    a.add_argument("--include-absent", action="store_true",
                   help="also convert s03 (absent from the ego protocol) into train")
    h = sub.add_parser("h2o", help="H2O egocentric (cam4) takes", formatter_class=fmt,
                       epilog=DOCS_HINT,
                       description="H2O (subject<N>_ego/<seq>/<take>/cam4) into the sequence / "
                                   "learning layout; subject4 = test, subject3/k2,o1,o2 = val.")
    h.add_argument("--root", required=True, metavar="H2O_ROOT",
                   help="H2O root holding subject<N>_ego/ folders")
    h.add_argument("--objects", required=True, metavar="DIR",
                   help="H2O object meshes: DIR/<name>/<name>.obj")
    _common(h, H2O_SIZE)
    h.add_argument("--subjects", nargs="+", default=None, metavar="N",
                   help="subject numbers or folder names to convert (default: all found)")
    h.add_argument("--object-units", choices=("auto", "m", "mm"), default="auto",
                   help="units of the object meshes (auto: mm when a mesh spans more than 2 units)")
    add_verbose(a)
    add_verbose(h)


def run(args: argparse.Namespace) -> int:
    seq_only = args.seq_only or args.mode == "sequence"
    if not seq_only:
        from egophi.sim.commands.label import print_backend_device
        from egophi.sim.synth.render import ensure_gl_backend

        ensure_gl_backend()  # before anything imports mujoco
        asked, args.label_backend = args.label_backend, registry.resolve(args.label_backend)
        registry.get(args.label_backend).prepare_process()
        print_backend_device(asked, args.label_backend, "--label-backend")
    common = dict(seq_only=seq_only, image_size=tuple(args.image_size),
                  label_backend=args.label_backend, progress=not args.no_progress)
    if args.dataset == "arctic":
        from egophi.sim.datasets.arctic import convert_arctic

        result = convert_arctic(args.root, args.mano_dir, args.out, subjects=args.subjects,
                                sequences=args.sequences, distort_masks=args.distort_masks,
                                include_absent=args.include_absent, **common)
    else:
        from egophi.sim.datasets.h2o import convert_h2o

        result = convert_h2o(args.root, args.mano_dir, args.objects, args.out,
                             subjects=args.subjects, object_units=args.object_units, **common)
    if seq_only:
        print(f"wrote {len(result)} sequence file(s) to {args.out}/sequences")
    else:
        sizes = ", ".join(f"{k} {len(v)}" for k, v in result.splits.items())
        frames = sum(len(v) for v in result.frames.values())
        print(f"wrote dataset {args.out} ({sizes} sequences; {frames} frames with images)")
    return 0
