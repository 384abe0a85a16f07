"""Speed against error of every labelling backend and setting, on the same synthetic frames.

Every backend (mjx on GPU when JAX sees one, mjx on CPU, cpu, and the exact float64 reference
that errors are measured against) and the peers asked for (C MuJoCo, Open3D, libigl, brute-force
JAX) label the same seeded contact-rich frames in one process, over a one-at-a-time grid of the
settings that trade speed for accuracy. Writes
bench.json, table.txt and speed_vs_error.png into --out and prints the table.
"""

from __future__ import annotations

import argparse

from egophi.sim.label.backends.registry import bench_names

PEERS = ("mujoco", "open3d", "libigl", "jax-brute")  # bench.peers.PEERS (no import at parse)
MOVED = {"mujoco": "--peers mujoco"}  # former --backends names and where they went

DEFAULT_BACKENDS = bench_names()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true",
                        help="small grid (refinement on/off), one object, 96 frames, one timed repeat, "
                             "batch 32 (CI; about 1.5 CPU-minutes on a 2-core CPU)")
    from egophi.sim.commands.args import add_object

    add_object(parser, required=False, multiple=True,
               help_text="objects (default: box_lid scissors; --quick: box_lid):")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames per object (default 512; --quick: 96)")
    parser.add_argument("--out", default="bench_out",
                        help="output directory for bench.json, table.txt, speed_vs_error.png")
    parser.add_argument("--backends", nargs="+", default=list(DEFAULT_BACKENDS),
                        metavar="BACKEND",
                        help=f"backends to run: {' '.join(DEFAULT_BACKENDS)} (a GPU one is "
                             "skipped with a note when JAX sees no GPU; C MuJoCo is a peer: "
                             "--peers mujoco)")
    parser.add_argument("--peers", nargs="*", default=None, choices=PEERS, metavar="PEER",
                        help="also run the labellers a user would write on the same frames: "
                             "mujoco (C MuJoCo's broad phase on the scene + the exact grids, "
                             "float64, one thread), open3d (RaycastingScene, Embree) and libigl "
                             "(signed_distance, AABB) on the CPU (optional extra 'peers': pip "
                             "install 'egophi[peers]'), and jax-brute (every point against "
                             "every triangle, jitted, on the GPU when JAX sees one); no names: "
                             "every installed one")
    parser.add_argument("--repeats", type=int, default=None,
                        help="timed runs per mjx point after the compile run; the median is "
                             "reported (default 3; --quick: 1)")
    parser.add_argument("--batches", type=int, nargs="+", default=None, metavar="B",
                        help="mjx batch sizes in frames, the first is the default setting "
                             "(default: 1024 256 4096 on GPU, 64 on CPU; --quick: 32)")
    parser.add_argument("--hand-verts", type=int, default=None,
                        help="vertices per hand: 634 (built-in, default) or more, e.g. 778 "
                             "(MANO-sized, by splitting the longest edges)")
    parser.add_argument("--object-verts", type=int, default=None,
                        help="midpoint-subdivide each object to about this many vertices "
                             "(e.g. 8000; default: as built in)")
    parser.add_argument("--axes", default=None, metavar="LIST",
                        help="grid axes to vary, comma separated (e.g. refine,cull), from: "
                             "refine, cull, num_near_verts, max_pairs, max_hull_verts, "
                             "coacd_threshold, dtype (default: all; --quick: refine; "
                             "'none' for the defaults only)")
    parser.add_argument("--breakdown", action="store_true",
                        help="also time the stages of the default mjx setting (put_model, "
                             "compile, kinematics+collision, refinement, reduction, transfer, "
                             "writing) and device memory per 1000 frames of batch")
    parser.add_argument("--error-frames", type=int, default=None,
                        help="the host backends and peers label only the first N frames and errors "
                             "are measured there, while mjx labels all --frames (for batch "
                             "sizes beyond what the reference can label in time; default: all)")
    parser.add_argument("--frames-from", nargs="+", default=None, metavar="DATASET|SEQ.npz",
                        help="also label realistic frames: every sequence of a dataset (e.g. "
                             "from `egophi-sim synth`), a directory of sequence files, or the "
                             "given files; per object, concatenated up to --frames frames "
                             "(fewer are repeated cyclically to --frames; the row says how many "
                             "are distinct). Without --object, only these (and "
                             "--arctic-fixture) are labelled")
    parser.add_argument("--arctic-fixture", action="store_true",
                        help="also label the converted ARCTIC fixture (the tests' tiny ARCTIC "
                             "download: MANO-fixture hands on a two-part box, through `convert "
                             "arctic --seq-only`), generated in a temporary directory")
    parser.add_argument("--seed", type=int, default=0, help="frame generator seed")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--compile-cache", metavar="DIR", default=None,
                        help="use JAX's persistent compilation cache in DIR, so that a second "
                             "run reports the warm start-up that label/synth/convert get from "
                             "their cache (default: off; the compile column is a cold compile)")


def check_args(args) -> None:
    """--backends: known names; a former backend says in one line where it went."""
    from egophi.sim.core.errors import InputError

    for name in args.backends:
        if name in MOVED:
            raise InputError(f"--backends: {name} is no longer a label backend; run it as a "
                             f"peer: {MOVED[name]}")
        if name not in DEFAULT_BACKENDS:
            raise InputError(f"--backends: unknown {name!r} (choose from "
                             f"{', '.join(DEFAULT_BACKENDS)})")


def run(args) -> int:
    from egophi.sim import bench
    from egophi.sim.core.errors import InputError
    from egophi.sim.core.quiet import import_mjx

    import_mjx()  # its "Failed to import warp" prints go to the debug log
    if args.compile_cache:
        from egophi.sim.core import compile_cache

        compile_cache.enable(args.compile_cache)

    quick = bool(args.quick)
    axes = None
    if args.axes is not None:
        pool = {**bench.FULL_AXES}
        names = [] if args.axes == "none" else [a.strip() for a in args.axes.split(",") if a]
        bad = [a for a in names if a not in pool]
        if bad:
            raise InputError(f"--axes: unknown {bad} (choose from {', '.join(pool)})")
        axes = {a: pool[a] for a in names}
    from egophi.sim.commands.args import load_objects, object_specs

    realistic = bool(args.frames_from or args.arctic_fixture)
    default = [] if realistic else (["box_lid"] if quick else ["box_lid", "scissors"])
    objects = object_specs(args.object or default, args.units)
    load_objects(objects, argparse.Namespace(scale_check=args.scale_check))  # before any work
    batches = args.batches
    if batches is None:
        batches = [32] if quick else ([1024, 256, 4096] if _has_gpu() else [64])
    config = bench.BenchConfig(
        objects=tuple(objects),
        frames=int(args.frames or (96 if quick else 512)),
        backends=tuple(dict.fromkeys(args.backends)), batches=tuple(int(b) for b in batches),
        repeats=int(args.repeats or (1 if quick else 3)), hand_verts=args.hand_verts,
        object_verts=args.object_verts, quick=quick,
        error_frames=args.error_frames, seed=int(args.seed), axes=axes,
        peers=() if args.peers is None else _peers(args.peers),
        frames_from=tuple(args.frames_from or ()), arctic_fixture=bool(args.arctic_fixture))
    if config.frames < 1:
        raise InputError(f"--frames must be >= 1, got {config.frames}")
    _print_device(config)
    from egophi.sim.bench import report as bench_report

    def partial(points):  # a killed run still leaves the points measured so far
        bench_report.write_report(points, args.out, config, {"partial": True}, plot=False)

    points = bench.run_bench(config, progress=not args.no_progress, on_point=partial)
    extra = {}
    if args.breakdown:
        extra["breakdown"] = bench_report.breakdown_all(config, progress=not args.no_progress)
    extra["summary"] = bench_report.summary(points, extra.get("breakdown"))
    bench_report.write_report(points, args.out, config, extra)
    print(bench_report.format_table(points))
    if extra.get("breakdown"):
        print(bench_report.format_breakdown(extra["breakdown"]))
    if extra["summary"]:
        print(bench_report.format_summary(extra["summary"]))
    print(f"wrote {args.out}/bench.json, table.txt, speed_vs_error.png")
    return 0


def _print_device(config) -> None:
    """`device:` of the labellers: mjx-gpu and jax-brute on the GPU JAX sees, the rest on the
    CPU; one warning where a GPU is present but JAX sees none (both on stdout: stderr stays the
    one line of an input error)."""
    from egophi.sim.core.devices import detect, device_lines

    devices = detect()
    names = [*config.backends, *config.peers]
    gpu_side = [b for b in names if b in ("mjx-gpu", "jax-brute")] if devices.jax_gpus else []
    cpu_side = [b for b in names if b not in gpu_side and b != "mjx-gpu"]  # no GPU: skipped
    parts = []
    if gpu_side:
        parts.append(device_lines(devices, True, what=" ".join(gpu_side))[0])
    if cpu_side:
        parts.append(device_lines(devices, False, what=" ".join(cpu_side))[0])
    print("device: " + "; ".join(x.removeprefix("device: ") for x in parts))
    if "mjx-gpu" in names or "jax-brute" in names:
        for line in device_lines(devices, True)[1:]:  # a GPU JAX does not see
            print(line)


def _peers(names: list[str]) -> tuple[str, ...]:
    """The named peers, or with no names every installed one (one line naming the others)."""
    if names:
        return tuple(dict.fromkeys(names))
    from egophi.sim.bench.peers import installed

    have = installed()
    missing = [p for p in PEERS if p not in have]
    if missing:  # stdout: stderr stays the one line of an input error
        print(f"note: peers {', '.join(missing)} not installed (pip install 'egophi[peers]'); "
              f"running {', '.join(have)}")
    return have


def _has_gpu() -> bool:
    import jax

    try:
        return bool(jax.devices("gpu"))
    except RuntimeError:
        return False
