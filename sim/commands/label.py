"""Per-vertex contact masks and forces for sequences (MJX / the exact cpu grids / the reference).

Writes OUT/labels/<sequence>.npz for each sequence (docs/DESIGN.md "Label file"; sparse on disk,
`egophi.sim.label.compute.read_labels` returns dense arrays). Resumable: sequences whose label file
exists are skipped unless --overwrite; files are written to a temporary name and renamed, so an
interrupted run never leaves a partial label file. With a directory of sequences, a bad sequence
is reported on one line and the others still run; the exit status is 2 if any failed.

A scene culled for other sequences (build-scene --sequence) is checked against each sequence
first; one it does not cover is re-culled for it (cached under SCENE/recull/, one line says so)
or, with --no-recull, refused.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from egophi.sim.commands import report_failures
from egophi.sim.commands.args import add_sequence_io
from egophi.sim.core.errors import InputError
from egophi.sim.label.backends import registry

log = logging.getLogger("egophi.sim.label")

EPILOG = ("The label law (f = k max(0, delta - s) n, contact iff s < tau, object reactions), the "
          "label file and the culled-scene check are described in docs/DESIGN.md (\"Label "
          "definition\", \"Label file\", \"MuJoCo realization\") in the repository; README.md "
          "links it.")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", default=None, metavar="DIR",
                   help="scene directory from `egophi-sim build-scene` (required for the mjx "
                        "backend, also where auto picks it; its k, delta and tau are used)")
    add_sequence_io(p, "a sequence file, a directory of them, or a dataset with sequences/",
                    "output root; labels go to DIR/labels/<sequence>.npz")
    p.add_argument("--backend", default=registry.DEFAULT, choices=registry.choices(),
                   help=registry.help_text() + " (the device line says which one runs)")
    p.add_argument("--candidates", default="grid", choices=("grid", "knn"),
                   help="mjx: grid = exact candidate search (every triangle that can be "
                        "closest is tested; the grid decides the zone, nothing is missed); knn = "
                        "APPROXIMATE fast mode (collision broad phase + the one-rings of the 8 "
                        "nearest object vertices; misses on CAD-like meshes and thin parts, "
                        "measured in BENCHMARKS.md)")
    p.add_argument("--batch", type=int, default=None, metavar="N",
                   help="frames per jitted call (mjx; per device with --shard); default: chosen "
                        "from free device memory (--shard: 1024 per GPU, 16 per CPU device)")
    p.add_argument("--device", default="auto", choices=("cpu", "gpu", "auto"),
                   help="device for the mjx backend (auto: GPU when JAX sees one); with "
                        "--backend auto, cpu picks the cpu backend and gpu picks mjx")
    p.add_argument("--overwrite", action="store_true",
                   help="relabel sequences whose label file already exists (default: skip them)")
    p.add_argument("--shard", default="none", metavar="auto|none|cpu|gpu|N",
                   help="mjx: split each sequence's frames over local JAX devices in one process "
                        "(auto: every GPU, else every XLA host device; none: one device)")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="label sequences in Ray tasks, one per shard of sequences; without "
                        "ADDRESS a local cluster is started, else connect (auto, ray://head:10001); "
                        "the scene and --out must be on storage every worker sees")
    p.add_argument("--ray-workers", type=int, default=None, metavar="N",
                   help="concurrent Ray tasks (CPUs of a local cluster; default: CPU count)")
    p.add_argument("--ray-gpus", type=float, default=0.0, metavar="G",
                   help="GPUs reserved per Ray task (1 on a GPU cluster)")
    p.add_argument("--no-recull", action="store_true",
                   help="refuse (exit 2) a sequence that a culled scene does not cover, instead "
                        "of re-culling the scene for it (cached under SCENE/recull/)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    from egophi.sim.commands.scale_check import add_scale_check

    add_scale_check(p)


def sequence_files(spec: str | Path) -> list[Path]:
    """The sequence files named by --sequence (a file, a directory, or a dataset root).

    Raises:
      InputError: nothing there, or a directory without .npz files.
    """
    path = Path(spec)
    if path.is_file():
        return [path]
    if path.is_dir():
        root = path / "sequences" if (path / "sequences").is_dir() else path
        files = sorted(f for f in root.glob("*.npz") if not f.name.startswith("."))
        if not files:
            raise InputError("no sequence files (*.npz) in this directory", root)
        return files
    raise InputError("file not found", path)


def _sequence_object(seq):
    """The object a sequence names (for the reference backend's scale check), or None when it
    cannot be loaded here (compute_labels then says why)."""
    from egophi.sim.objects.load import load_object

    try:
        return load_object(seq.object)
    except InputError:
        return None


def label_one(seq_path: Path, out_path: Path, scene, args) -> None:
    """Read, label and write one sequence; InputErrors name `seq_path`."""
    from egophi.sim.formats.sequence import read_sequence
    from egophi.sim.label.compute import label_to_file

    try:
        seq = read_sequence(seq_path)
        if args.scale_check:
            from egophi.sim.commands.scale_check import check_hands, warn_if_far

            check_hands(seq, seq_path)
            obj = scene.object if scene is not None else _sequence_object(seq)
            if obj is not None:
                warn_if_far(seq, obj, seq_path)
        # streamed: each finished batch goes straight into the sparse file (bounded memory)
        label_to_file(out_path, seq, scene, backend=args.backend, batch=args.batch,
                      device=args.device, progress=not args.no_progress,
                      recull=not args.no_recull, candidates=args.candidates,
                      devices=None if args.shard == "none" else args.shard,
                      meta_extra={"sequence": seq_path.stem})
    except InputError as e:
        if e.path is None:
            raise InputError(str(e), seq_path) from None
        raise


def check_args(args: argparse.Namespace) -> None:
    """Option values, checked before --out is created; `auto` is resolved here (`args.backend`
    becomes the backend that runs, `args.backend_asked` keeps what was asked)."""
    if args.batch is not None and args.batch < 1:
        raise InputError(f"--batch: expected a positive integer, got {args.batch}")
    args.backend_asked = getattr(args, "backend_asked", args.backend)
    args.backend = registry.resolve(args.backend, args.device)
    backend = registry.get(args.backend)
    backend.check_candidates(args.candidates)
    if args.shard != "none" and not backend.shards:
        sharding = " or ".join(n for n in registry.names() if registry.get(n).shards)
        raise InputError(f"--shard needs --backend {sharding} (got {args.backend})")
    if args.candidates != "grid" and args.ray is not None:
        raise InputError("--candidates knn is not available with --ray")
    if args.scene is None and backend.needs_scene:
        raise InputError(f"--scene is required for --backend {args.backend}"
                         + registry.auto_note(args.backend_asked, args.backend, args.device))
    sequence_files(args.sequence)


def interrupted(args: argparse.Namespace) -> str:
    """What an interrupted run left: the finished label files, and how to go on."""
    files = sequence_files(args.sequence)
    out_dir = Path(args.out) / "labels"
    done = sum((out_dir / f"{f.stem}.npz").is_file() for f in files)
    return (f"{done} of {len(files)} label file(s) in {out_dir} are complete (no partial file "
            "is left); run the same command again to label the rest (finished ones are "
            "skipped)")


def print_device(args: argparse.Namespace) -> None:
    """One `device:` line and, where a GPU goes unused, one warning line, both on stdout
    (stderr stays the one line of an input error)."""
    print_backend_device(getattr(args, "backend_asked", args.backend), args.backend, "--backend",
                         args.device)


def print_backend_device(asked: str, backend: str, option: str, device: str = "auto",
                         threads: int | None = None) -> None:
    """The `device:` line of a label backend (`label`, `synth`, `convert`): where `backend`
    runs, which one `auto` picked, and the warning where a GPU goes unused.

    Args:
      asked: the option's value (`auto` or a name); backend: the resolved name.
      option: the option's spelling for the line; device: the mjx device asked for.
      threads: CPU threads it runs on (default: the backend's `host_threads`).
    """
    from egophi.sim.core.devices import detect, device_lines

    chosen = registry.get(backend)
    what = f"{option} {backend}" + registry.auto_note(asked, backend, device)
    lines = device_lines(detect(use_jax=chosen.uses_jax), chosen.uses_jax, device, what=what,
                         cpu_threads=threads or chosen.host_threads)
    print("\n".join(lines))


def run(args: argparse.Namespace) -> int:
    files = sequence_files(args.sequence)
    registry.get(args.backend).prepare_process()
    out_dir = Path(args.out) / "labels"
    todo = [f for f in files if args.overwrite or not (out_dir / f"{f.stem}.npz").is_file()]
    if len(todo) < len(files):
        log.info("skipping %d sequence(s) with labels already in %s (use --overwrite)",
                 len(files) - len(todo), out_dir)
    if not todo:
        print(f"all {len(files)} label file(s) are already in {out_dir} (--overwrite relabels)")
        return 0
    print_device(args)
    if args.ray is not None:
        from egophi.sim.label.ray import label_with_ray

        results = label_with_ray(
            todo, args.scene, out_dir, backend=args.backend, num_workers=args.ray_workers,
            address=None if args.ray == "local" else args.ray, batch=args.batch,
            device=args.device, overwrite=args.overwrite, shard=args.shard,
            gpus_per_worker=args.ray_gpus, progress=not args.no_progress)
        bad = [r for r in results if r.status == "failed"]
        for r in bad:
            print(f"egophi-sim: error: {r.message}", file=sys.stderr)
        return 2 if bad else 0
    scene = None
    if args.scene is not None:
        from egophi.sim.scene.model import load_scene

        scene = load_scene(args.scene)
    if len(files) == 1:
        label_one(todo[0], out_dir / f"{todo[0].stem}.npz", scene, args)
        print(f"wrote 1 label file to {out_dir}")
        return 0
    from tqdm import tqdm

    failed = []
    for f in tqdm(todo, unit="seq", desc="sequences", disable=args.no_progress):
        try:
            label_one(f, out_dir / f"{f.stem}.npz", scene, args)
        except InputError as e:
            failed.append(f.stem)
            print(f"egophi-sim: error: {e}", file=sys.stderr)
    skipped = len(files) - len(todo)
    print(f"wrote {len(todo) - len(failed)} label file(s) to {out_dir}"
          + (f"; {skipped} already there, skipped" if skipped else "")
          + (f"; {len(failed)} failed" if failed else ""))
    return report_failures(failed, len(todo))
