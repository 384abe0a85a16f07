"""Equilibrium labels over existing label files: contact forces (normal AND tangential, N) that
balance the object's recorded motion under gravity (Newton–Euler, Coulomb friction cones).

For each sequence, the required wrench F = m (a - g), tau = I alpha + w x I w about the centre
of mass comes from the object's mass (object.json `mass`), its mesh (uniform density) and its
Savitzky–Golay-smoothed motion at the sequence's frame rate; the forces at the in-contact hand
vertices (and optional support-plane contacts) are the ones closest to the penalty forces up to
one free scale per frame that balance it inside exact friction cones (a batched JAX ADMM QP).
Frames that cannot be balanced (no contact, cone too narrow) are flagged with their residual
wrench, never dropped. Writes OUT/labels/<sequence>.npz (label schema 2: the input labels plus
*_force_eq, normal/tangent magnitudes, eq_scale, eq_residual, eq_feasible, eq_status).
See docs/EQUILIBRIUM.md for the model and its assumptions. Resumable; outputs are atomic.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from egophi.sim.commands import report_failures
from egophi.sim.commands.args import add_flags, add_object, add_sequence_io, object_specs
from egophi.sim.core.errors import InputError

log = logging.getLogger("egophi.sim.equilibrium.balance")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--labels", required=True, metavar="LABELS.npz|DIR",
                   help="a label file, a directory of them, or a dataset with labels/")
    add_sequence_io(p, "the matching sequence file(s): a file, a directory, or a dataset with "
                       "sequences/ (paired with the labels by file name)",
                    "output root; labels go to DIR/labels/<sequence>.npz (may be the dataset "
                    "itself: its label files are then extended in place)")
    add_object(p, required=False,
               help_text="the object (default: the sequence's object key, resolved through "
                         "dataset.json when there is one):")
    p.add_argument("--mu", type=float, default=0.5, help="Coulomb friction coefficient")
    p.add_argument("--fps", type=float, default=None,
                   help="frame rate in Hz (default: the sequence's fps key; synth and the "
                        "ARCTIC converter write it, ARCTIC is 30 fps)")
    p.add_argument("--gravity", type=float, nargs=3, default=None, metavar=("GX", "GY", "GZ"),
                   help="gravity in m/s^2 in the inertial frame (default: the sequence's gravity "
                        "key; synth: 0 0 -9.81, world z up)")
    p.add_argument("--sg-window", type=int, default=9, metavar="W",
                   help="Savitzky–Golay window in frames (odd; shifted inwards at the ends)")
    p.add_argument("--sg-order", type=int, default=3, metavar="K",
                   help="Savitzky–Golay polynomial degree (>= 2)")
    p.add_argument("--support-plane", type=float, nargs=4, default=None,
                   metavar=("NX", "NY", "NZ", "D"),
                   help="support plane n.x + d = 0 in the sequence frame, n towards the object "
                        "(default: the sequence's support_plane key, if any)")
    p.add_argument("--no-support", action="store_true",
                   help="ignore the sequence's support plane (hands only)")
    p.add_argument("--support-tol", type=float, default=0.0025, metavar="M",
                   help="object vertices closer than this to the support plane touch it, m")
    p.add_argument("--batch", type=int, default=4096, metavar="N", help="frames per solver call")
    p.add_argument("--max-iters", type=int, default=4000, metavar="N",
                   help="ADMM iteration cap per phase")
    p.add_argument("--device", default="auto", choices=("cpu", "gpu", "auto"),
                   help="JAX device for the solver (auto: GPU when JAX sees one)")
    add_flags(p, ("--x64", "solve in float64 (default float32; residuals are reported either "
                           "way)"),
              ("--overwrite", "recompute outputs that already hold equilibrium labels"),
              ("--no-progress", "hide the progress bars"))


def _files(spec: str, sub: str) -> dict[str, Path]:
    path = Path(spec)
    if path.is_file():
        return {path.stem: path}
    if path.is_dir():
        root = path / sub if (path / sub).is_dir() else path
        files = {f.stem: f for f in sorted(root.glob("*.npz")) if not f.name.startswith(".")}
        if not files:
            raise InputError("no .npz files in this directory", root)
        return files
    raise InputError("file not found", path)


def _dataset_root(seq_path: Path) -> Path | None:
    for root in (seq_path.parent.parent, seq_path.parent):
        if (root / "dataset.json").is_file():
            return root
    return None


def _load_object(seq, seq_path: Path, spec: str | None, cache: dict, args=None):
    from egophi.sim.commands.scale_check import check_object
    from egophi.sim.objects.load import load_object

    if spec is None:
        root = _dataset_root(seq_path)
        if root is not None:
            from egophi.sim.formats.dataset import DatasetLayout, read_dataset_info

            spec = DatasetLayout(root).resolve_object(read_dataset_info(root), seq.object)
        else:
            spec = str(seq.object)
    else:
        spec = object_specs(spec, getattr(args, "units", None))[0]
    if spec not in cache:
        cache[spec] = load_object(spec)
        if getattr(args, "scale_check", True):
            check_object(cache[spec], spec)
    return cache[spec]


def _has_equilibrium(path: Path) -> bool:
    import json

    import numpy as np

    try:
        with np.load(path) as z:
            return "equilibrium" in json.loads(str(z["meta"]))
    except (OSError, KeyError, ValueError):
        return False


def balance_one(seq_path: Path, lab_path: Path, out_path: Path, args, cache: dict) -> dict:
    """Read, balance and write one sequence; returns the status counts."""
    from egophi.sim.equilibrium.balance import BalanceConfig, balance_labels
    from egophi.sim.equilibrium.solver import SolverOptions
    from egophi.sim.formats.labels import read_labels, write_labels
    from egophi.sim.formats.sequence import read_sequence

    seq = read_sequence(seq_path)
    labels = read_labels(lab_path)
    if args.scale_check:
        from egophi.sim.commands.scale_check import check_hands

        check_hands(seq, seq_path)
    obj = _load_object(seq, seq_path, args.object, cache, args)
    config = BalanceConfig(mu=args.mu, fps=args.fps, gravity=args.gravity, window=args.sg_window,
                           order=args.sg_order,
                           support_plane=() if args.no_support else args.support_plane,
                           support_tol=args.support_tol, batch=args.batch)
    try:
        out = balance_labels(seq, labels, obj, config, SolverOptions(max_iters=args.max_iters),
                             progress=not args.no_progress)
    except InputError as e:
        if e.path is None:
            raise InputError(str(e), seq_path) from None
        raise
    write_labels(out_path, out)
    return out.meta["equilibrium"]["status_counts"]


def check_args(args: argparse.Namespace) -> None:
    """Option values, checked before --out is created."""
    if args.batch < 1:
        raise InputError(f"--batch: expected a positive integer, got {args.batch}")
    if args.max_iters < 1:
        raise InputError(f"--max-iters: expected a positive integer, got {args.max_iters}")
    if args.fps is not None and not args.fps > 0:
        raise InputError(f"--fps must be positive, got {args.fps}")
    if args.support_tol < 0:
        raise InputError(f"--support-tol must be >= 0, got {args.support_tol}")


def run(args: argparse.Namespace) -> int:
    import contextlib

    import jax

    # scoped, not global: a labeller run later in the same process stays in float32
    with jax.enable_x64(True) if args.x64 else contextlib.nullcontext():
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    import jax

    labels = _files(args.labels, "labels")
    seqs = _files(args.sequence, "sequences")
    missing = sorted(set(labels) - set(seqs))
    if missing:
        raise InputError(f"no sequence file for label file(s) {', '.join(missing[:5])}",
                         args.sequence)
    out_dir = Path(args.out) / "labels"
    todo = []
    for name in sorted(labels):
        out = out_dir / f"{name}.npz"
        if out.is_file() and not args.overwrite and (
                out.resolve() != labels[name].resolve() or _has_equilibrium(out)):
            continue
        todo.append(name)
    if len(todo) < len(labels):
        log.info("skipping %d sequence(s) already balanced in %s (use --overwrite)",
                 len(labels) - len(todo), out_dir)
    platform = None if args.device == "auto" else args.device
    try:
        device = jax.devices(platform)[0] if platform else jax.devices()[0]
    except RuntimeError:
        raise InputError(f"--device {args.device}: JAX sees no such device") from None
    from tqdm import tqdm

    failed, cache = [], {}
    with jax.default_device(device):
        for name in tqdm(todo, unit="seq", desc="sequences",
                         disable=args.no_progress or len(todo) < 2):
            try:
                counts = balance_one(seqs[name], labels[name], out_dir / f"{name}.npz", args, cache)
                log.info("%s: %s", name, ", ".join(f"{k}: {v}" for k, v in counts.items() if v))
            except InputError as e:
                if len(labels) == 1:
                    raise
                failed.append(name)
                print(f"egophi-sim: error: {e}", file=sys.stderr)
    return report_failures(failed, len(todo))
