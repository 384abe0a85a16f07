"""Check an ARCTIC or H2O download before a long conversion.

Prints every missing file or folder by path, and every array of an unexpected shape in a sample
of sequences, then one summary line. Exit status: 0 when all is good, 1 when problems were
found, 2 on bad arguments (e.g. a root that does not exist).
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--root", required=True, metavar="DIR",
                   help="the download: ARCTIC's arctic_data/data (or a folder above it), or the "
                        "H2O folder holding subject<N>_ego/")
    p.add_argument("--kind", required=True, choices=("arctic", "h2o"), help="which dataset")
    p.add_argument("--mano-dir", default=None, metavar="DIR",
                   help="also check MANO_RIGHT.pkl / MANO_LEFT.pkl in DIR (default: not checked)")
    p.add_argument("--objects", default=None, metavar="DIR",
                   help="H2O only: also check the object meshes DIR/<name>/<name>.obj")
    p.add_argument("--sample", type=int, default=3, metavar="N",
                   help="sequences (ARCTIC) or takes (H2O) whose arrays are read and checked")
    p.add_argument("--subjects", nargs="+", default=None, metavar="SID",
                   help="subjects expected: ARCTIC ids (default s01..s10 without s03, which the "
                        "ego protocol lacks) or H2O numbers (default 1 2 3 4)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")


def run(args: argparse.Namespace) -> int:
    from egophi.sim.core.errors import InputError
    from egophi.sim.datasets import doctor

    if args.sample < 0:
        raise InputError(f"--sample must be >= 0, got {args.sample}")
    if args.kind == "arctic":
        if args.objects is not None:
            raise InputError("--objects is for --kind h2o (ARCTIC templates live in meta/)")
        report = doctor.check_arctic(args.root, args.mano_dir, sample=args.sample,
                                     subjects=args.subjects)
    else:
        for s in args.subjects or ():
            if not str(s).removeprefix("subject").removesuffix("_ego").isdigit():
                raise InputError(f"--subjects: expected H2O subject numbers (e.g. 1 4), got {s!r}")
        report = doctor.check_h2o(args.root, args.mano_dir, args.objects, sample=args.sample,
                                  subjects=args.subjects)
    print(doctor.report_json(report) if args.json else doctor.report_text(report))
    return 0 if report.ok else 1
