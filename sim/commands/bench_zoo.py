"""Exact candidate search against the approximate knn mode on the generated mesh zoo (CAD
slivers and fans, mixed tessellation, open, overlapping, self-intersecting, thin, concave and
scan-like meshes): missed in-zone vertices, depth and force error against the brute-force
float64 reference, contact F1, labelling and grid-build seconds, side by side in one run.
Writes a markdown table and JSON (rows are added as each object finishes; rerunning with the
same --out skips finished objects).
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    from egophi.sim.bench.zoo import MODES
    from egophi.sim.objects.zoo import zoo_names

    p.add_argument("--objects", nargs="+", default=["zoo"], metavar="NAME",
                   help=f"zoo objects, or 'zoo' for all ({', '.join(zoo_names())})")
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES,
                   help="backend/candidates pairs to compare (knn = approximate mode)")
    p.add_argument("--frames", type=int, default=8, metavar="F", help="frames per object")
    p.add_argument("--seed", type=int, default=0, help="frame generator seed")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="writes DIR/zoo.json and DIR/zoo.md (and the scenes under DIR/scenes)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from tqdm import tqdm

    from egophi.sim.bench.zoo import ZooRow, bench_object, format_table, to_json
    from egophi.sim.core.errors import InputError
    from egophi.sim.core.fileio import atomic_path, save_json
    from egophi.sim.objects.zoo import zoo_names

    names = zoo_names() if args.objects == ["zoo"] else list(args.objects)
    unknown = [n for n in names if n not in zoo_names()]
    if unknown:
        raise InputError(f"--objects: unknown zoo object(s) {', '.join(unknown)} "
                         f"(choose from {', '.join(zoo_names())})")
    if args.frames < 1:
        raise InputError(f"--frames must be >= 1, got {args.frames}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "zoo.json"
    rows = [ZooRow(**r) for r in json.loads(path.read_text())] if path.is_file() else []
    done = {r.object for r in rows}
    for name in tqdm([n for n in names if n not in done], unit="object", desc="bench-zoo",
                     disable=args.no_progress):
        rows += bench_object(name, args.frames, out / "scenes", tuple(args.modes), args.seed)
        save_json(path, to_json(rows))
        with atomic_path(out / "zoo.md") as tmp:
            tmp.write_text(format_table(rows) + "\n")
    print(format_table(rows))
    return 0
