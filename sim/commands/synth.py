"""Procedural grasp sequences with rendered egocentric images, written as a learning dataset.

Writes DATASET/sequences/<seq>.npz (world frame + per-frame world2cam, K, image_size),
labels/<seq>.npz (via the label API), images/<seq>/<frame:05d>.jpg, masks/<seq>/<frame:05d>.png
(object mask) and dataset.json (train/val/test split by sequence; "ood" = the held-out objects).
Finished sequences are skipped, so an interrupted run can simply be started again.
"""

from __future__ import annotations

import argparse

from egophi.sim.label.backends import registry

TOUCH_TYPES = ("press", "pinch", "multi", "grasp", "bimanual")  # = egophi.sim.synth.generate.TOUCH_TYPES
MOTIONS = ("static", "lift", "carry", "rotate")  # = egophi.sim.synth.motion.MOTIONS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from egophi.sim.commands.args import add_object

    add_object(parser, required=False, multiple=True,
               help_text="objects to interact with (default: every built-in object not in "
                         "--ood-objects):")
    parser.add_argument("--ood-objects", nargs="*", metavar="NAME|DIR|MESH", default=[],
                        help="held-out objects, spelled as --object (--units applies to them "
                             "too): their sequences form the 'ood' split only")
    parser.add_argument("--sequences", type=int, default=4, metavar="N",
                        help="sequences per object")
    parser.add_argument("--frames", type=int, default=32, metavar="F", help="frames per sequence")
    parser.add_argument("--out", required=True, metavar="DATASET", help="dataset directory")
    parser.add_argument("--hands", default="builtin", metavar="builtin|MANO_DIR",
                        help="hand model: the built-in hand or a directory with MANO_{RIGHT,LEFT}.pkl")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (sequences are reproducible)")
    parser.add_argument("--image-size", type=int, nargs=2, default=[224, 224], metavar=("W", "H"),
                        help="rendered image size in pixels (the native size; K refers to it)")
    parser.add_argument("--focal", type=float, default=None, metavar="PX",
                        help="focal length in pixels (default: from --hfov)")
    parser.add_argument("--hfov", type=float, default=65.0, metavar="DEG",
                        help="horizontal field of view in degrees, used without --focal")
    parser.add_argument("--touch-types", nargs="+", choices=TOUCH_TYPES, default=list(TOUCH_TYPES),
                        help="touch types drawn per sequence")
    parser.add_argument("--motions", nargs="+", choices=MOTIONS, default=list(MOTIONS),
                        help="object motions drawn per sequence: lift / carry / rotate lift the "
                             "object off the table (z = 0, gravity -z) and put it down again "
                             "while a pinch, multi-finger or full grasp holds it (peak 3 m/s^2); "
                             "static keeps it on the table (presses are always static)")
    parser.add_argument("--fps", type=float, default=30.0, metavar="HZ",
                        help="frame rate of the sequences (written as the sequence key fps)")
    parser.add_argument("--max-depth", type=float, default=0.004, metavar="M",
                        help="largest target penetration of the touching pads, metres like "
                             "every other length (drawn uniformly from [0, M])")
    parser.add_argument("--iters", type=int, default=200,
                        help="Adam iterations per keyframe pose optimization")
    parser.add_argument("--label-backend", choices=registry.choices(), default=registry.DEFAULT,
                        help="labelling backend: " + registry.help_text() + " (mjx builds a "
                             "scene per object under DATASET/.scenes, cached; the device line "
                             "says which one runs)")
    parser.add_argument("--workers", type=int, default=1,
                        help="processes generating and rendering sequences; with cpu or "
                             "reference each labels its own sequence on its one process, with "
                             "mjx the main process labels (one device)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def check_args(args: argparse.Namespace) -> None:
    """Option values, checked before the dataset folder is created."""
    from egophi.sim.core.errors import InputError

    if args.frames < 1:
        raise InputError(f"--frames must be >= 1, got {args.frames}")
    if args.sequences < 1:
        raise InputError(f"--sequences must be >= 1, got {args.sequences}")
    if min(args.image_size) < 16:
        raise InputError(f"--image-size must be at least 16 16, got {args.image_size}")
    if args.focal is not None and not args.focal > 0:
        raise InputError(f"--focal must be positive, got {args.focal}")
    if not 0 <= args.max_depth <= 0.01:
        hint = (f" (metres: {args.max_depth:g} mm is {args.max_depth / 1000:g})"
                if 0 < args.max_depth <= 10 else "")
        raise InputError(f"--max-depth must be within [0, 0.01] m, got {args.max_depth}{hint}")
    if not args.fps > 0:
        raise InputError(f"--fps must be positive, got {args.fps}")
    if args.workers < 1 or args.iters < 1:
        raise InputError("--workers and --iters must be >= 1")


def interrupted(args: argparse.Namespace) -> str:
    from pathlib import Path

    labels = Path(args.out) / "labels"
    done = len(list(labels.glob("*.npz"))) if labels.is_dir() else 0
    return (f"{done} finished sequence(s) in {args.out} are kept (a sequence's label file is "
            "written last); run the same command again to make the rest")


def run(args: argparse.Namespace) -> int:
    import logging
    import os

    for noisy in ("jax._src.xla_bridge", "OpenGL.acceleratesupport"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    from egophi.sim.synth.render import ensure_gl_backend

    ensure_gl_backend()  # before anything imports mujoco
    from egophi.sim.commands.label import print_backend_device

    asked, args.label_backend = args.label_backend, registry.resolve(args.label_backend)
    chosen = registry.get(args.label_backend)
    chosen.prepare_process()
    in_workers = chosen.in_worker and args.workers > 1
    print_backend_device(asked, args.label_backend, "--label-backend",
                         threads=min(args.workers, os.cpu_count() or 1) if in_workers else None)

    from egophi.sim.commands.args import load_objects, object_specs
    from egophi.sim.objects.load import list_builtin_objects
    from egophi.sim.synth.generate import SynthConfig
    from egophi.sim.synth.jobs import synth_dataset

    given = args.object or [n for n in list_builtin_objects() if n not in args.ood_objects]
    specs = object_specs(list(given) + list(args.ood_objects), args.units)
    objects, ood = specs[:len(given)], specs[len(given):]
    load_objects(specs, argparse.Namespace(scale_check=args.scale_check))  # fail before work
    config = SynthConfig(frames=args.frames, image_size=tuple(args.image_size), focal=args.focal,
                         hfov_deg=args.hfov, touch_types=tuple(args.touch_types),
                         max_depth=args.max_depth, iters=args.iters, fps=args.fps,
                         motions=tuple(dict.fromkeys(args.motions)))
    info = synth_dataset(args.out, objects, args.sequences, config, hands=args.hands, seed=args.seed,
                         ood_objects=ood, label_backend=args.label_backend,
                         workers=args.workers, progress=not args.no_progress)
    stats = [s for s in info.extra["sequences"].values() if s]
    if stats:
        p99 = max(s.get("p99_depth_mm", 0.0) for s in stats)
        contact = sum(s.get("contact_frames", 0.0) for s in stats) / len(stats)
        print(f"{len(stats)} sequences in {args.out}: splits "
              + ", ".join(f"{k}={len(v)}" for k, v in info.splits.items())
              + f"; worst p99 depth {p99:.2f} mm; frames with contact {100 * contact:.0f}%")
    return 0
