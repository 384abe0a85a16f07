"""Labelling at scale: frames sharded over the local devices, sequences sharded over Ray workers.

Two independent ways to spread the `mjx` labeller (`egophi.sim.label.backends.mjx`) over hardware:

* **Frames over local devices, one process** (`compute_labels(..., devices=...)`, the
  `label.backends.sharded.ShardedExecutor`): frames split over a 1-D device mesh, the scene replicated.
* **Sequences over Ray workers** (`label_with_ray`). Sequences are grouped into shards
  (balanced by file size); one Ray task labels one shard with any backend and writes each
  label file atomically (`formats.labels.write_labels` -> `core.fileio.atomic_path`). A label file that
  already exists is skipped, both before submitting and inside the task, so an interrupted run
  resumes where it stopped and never leaves a half-written file. Each worker process keeps its
  loaded scene, so `put_model` and the compile are paid once per worker, not per sequence.

Nothing here is needed for one-device, one-process labelling; `egophi-sim label` wires these in
with `--shard auto|none`, `--ray [ADDRESS]` and `--ray-workers N`.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Sequence as SequenceOf
from dataclasses import dataclass
from pathlib import Path

from egophi.sim.core.errors import InputError

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------
# Ray: one task per shard of sequences
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SequenceResult:
    """Outcome of one sequence in a (Ray) labelling job.

    Attributes:
      sequence: str    file stem of the sequence (= label file stem).
      status:   str    "labelled", "skipped" (label file present) or "failed".
      frames:   int    frames labelled (0 unless labelled).
      seconds:  float  wall time of reading, labelling and writing it.
      message:  str    the error of a failed sequence, else "".
      worker:   str    host:pid of the process that handled it.
    """

    sequence: str
    status: str
    frames: int = 0
    seconds: float = 0.0
    message: str = ""
    worker: str = ""


def shard_sequences(paths: SequenceOf[str | os.PathLike], num_shards: int) -> list[list[Path]]:
    """Split sequence files into at most `num_shards` non-empty shards of similar total size.

    File size stands in for frame count (sequence files are uncompressed arrays); greedy
    largest-first onto the lightest shard, deterministic for the same files. Within a shard the
    input order is kept.

    Raises:
      ValueError: num_shards < 1.
    """
    if num_shards < 1:
        raise ValueError(f"num_shards must be >= 1, got {num_shards}")
    paths = [Path(p) for p in paths]
    if not paths:
        return []
    sizes = [p.stat().st_size if p.is_file() else 0 for p in paths]
    n = min(num_shards, len(paths))
    load = [0] * n
    members: list[list[int]] = [[] for _ in range(n)]
    for i in sorted(range(len(paths)), key=lambda i: (-sizes[i], i)):
        j = min(range(n), key=lambda j: (load[j], j))
        load[j] += sizes[i]
        members[j].append(i)
    return [[paths[i] for i in sorted(m)] for m in members if m]


_WORKER_SCENES: dict = {}


def _worker_scene(scene_dir):
    """The scene of `scene_dir`, loaded once per process (keeps the device copy and compile)."""
    if scene_dir is None:
        return None
    key = os.path.abspath(os.fspath(scene_dir))
    if key not in _WORKER_SCENES:
        from egophi.sim.scene.model import load_scene

        _WORKER_SCENES[key] = load_scene(scene_dir)
    return _WORKER_SCENES[key]


def label_shard(sequence_paths: SequenceOf[str | os.PathLike], scene_dir, out_dir,
                backend: str = "mjx", batch: int | None = None, device: str = "auto",
                overwrite: bool = False, shard: str = "none",
                progress: bool = False) -> list[SequenceResult]:
    """Label a shard of sequences one after the other; the body of one Ray task.

    Each label file `out_dir/<stem>.npz` is written atomically; one that exists is skipped
    unless `overwrite`. A bad sequence (`InputError`) is reported as "failed" and the shard goes
    on; any other exception is a bug and propagates.

    Args:
      sequence_paths: sequence files of this shard.
      scene_dir: scene directory (None for the backends without `needs_scene`).
      out_dir: label directory (created).
      backend: a name of `registry.names()`; a forking one (`cpu`) runs in this task's one
        process (Ray gives a task one CPU).
      batch: frames per jitted call (`mjx`).
      device: "cpu", "gpu" or "auto" (`mjx`).
      overwrite: relabel sequences whose label file exists.
      shard: "none", or `resolve_devices` devices to split frames over (`mjx` only).
      progress: per-sequence tqdm bars.

    Returns:
      One `SequenceResult` per sequence, in order.
    """
    from egophi.sim.formats.labels import write_labels
    from egophi.sim.formats.sequence import read_sequence
    from egophi.sim.label.compute import compute_labels

    out_dir = Path(out_dir)
    worker = f"{socket.gethostname()}:{os.getpid()}"
    results = []
    scene = None
    for p in map(Path, sequence_paths):
        t0 = time.perf_counter()
        target = out_dir / f"{p.stem}.npz"
        if target.is_file() and not overwrite:
            results.append(SequenceResult(p.stem, "skipped", worker=worker))
            continue
        try:
            if scene is None and scene_dir is not None:
                scene = _worker_scene(scene_dir)
            seq = read_sequence(p)
            labels = compute_labels(seq, scene, backend=backend, batch=batch, device=device,
                                    progress=progress, devices=None if shard == "none" else shard,
                                    workers=1)
            labels.meta["sequence"] = p.stem
            labels.meta["worker"] = worker
            write_labels(target, labels)
        except InputError as e:
            msg = str(e) if e.path is not None else f"{p}: {e}"
            results.append(SequenceResult(p.stem, "failed", seconds=time.perf_counter() - t0,
                                          message=msg, worker=worker))
            continue
        results.append(SequenceResult(p.stem, "labelled", frames=labels.num_frames,
                                      seconds=time.perf_counter() - t0, worker=worker))
    return results


def _start_ray(ray, address, num_workers):
    """ray.init for a local cluster of `num_workers` CPUs, or a connection to `address`."""
    kw = {"include_dashboard": False, "log_to_driver": False,
          "configure_logging": True, "logging_level": logging.WARNING}
    if address is None:
        kw["num_cpus"] = num_workers
    else:
        kw["address"] = address
    try:
        ray.init(**kw)
    except ConnectionError as e:
        raise InputError(f"--ray: cannot connect to the Ray cluster at {address!r} ({e})") from None


def label_with_ray(sequence_paths: SequenceOf[str | os.PathLike], scene_dir, out_dir,
                   backend: str = "mjx", num_workers: int | None = None,
                   address: str | None = None, *, batch: int | None = None, device: str = "auto",
                   overwrite: bool = False, shard: str = "none", num_shards: int | None = None,
                   gpus_per_worker: float = 0.0, progress: bool = True) -> list[SequenceResult]:
    """Label sequences with one Ray task per shard of sequences (resumable, atomic writes).

    Args:
      sequence_paths: sequence files.
      scene_dir: scene directory for the backends with `needs_scene` (else None); every
        worker must see it (a shared filesystem on a multi-node cluster), as `out_dir`.
      out_dir: label directory; labels go to `out_dir/<stem>.npz`.
      backend: a name of `registry.names()` (resolved from `auto` by the caller).
      num_workers: concurrent tasks (CPUs of a local cluster); None: os.cpu_count().
      address: a Ray cluster address ("auto", "ray://host:10001", ...); None starts a local one
        (or uses the one this process already started).
      batch, device, shard: passed to `label_shard`.
      overwrite: relabel sequences whose label file exists.
      num_shards: number of tasks; None: min(sequences, 4 x workers) (small shards balance
        load; a worker process keeps its scene and compiled labeller across tasks).
      gpus_per_worker: GPUs Ray reserves per task (1 on a GPU cluster: one JAX process per GPU).
      progress: tqdm bar over sequences.

    Returns:
      One `SequenceResult` per input sequence, in input order.

    Raises:
      InputError: Ray missing or unreachable, bad worker/shard counts.
    """
    from tqdm import tqdm

    paths = [Path(p) for p in sequence_paths]
    workers = int(num_workers or os.cpu_count() or 1)
    if workers < 1:
        raise InputError(f"--ray-workers: expected a positive integer, got {num_workers}")
    if num_shards is not None and num_shards < 1:
        raise InputError(f"num_shards: expected a positive integer, got {num_shards}")
    out_dir = Path(out_dir)
    done = {p.stem: SequenceResult(p.stem, "skipped") for p in paths
            if not overwrite and (out_dir / f"{p.stem}.npz").is_file()}
    todo = [p for p in paths if p.stem not in done]
    if not todo:
        return [done[p.stem] for p in paths]
    try:
        import ray
    except ImportError:
        raise InputError("--ray: Ray is not installed (pip install 'ray[default]')") from None
    started = not ray.is_initialized()
    if started:
        _start_ray(ray, address, workers)
    try:
        task = ray.remote(num_cpus=1, num_gpus=gpus_per_worker, max_retries=0)(label_shard)
        shards = shard_sequences(todo, num_shards or min(len(todo), 4 * workers))
        refs = {task.remote([str(p) for p in s], None if scene_dir is None else str(scene_dir),
                            str(out_dir), backend, batch, device, overwrite, shard): s
                for s in shards}
        results: dict[str, SequenceResult] = dict(done)
        bar = tqdm(total=len(todo), unit="seq", desc=f"label {backend} (ray)", disable=not progress)
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                try:
                    got = ray.get(ref)
                except Exception as e:  # a bug or a lost worker: fail the shard, keep the rest
                    got = [SequenceResult(p.stem, "failed", message=f"{type(e).__name__}: {e}")
                           for p in refs[ref]]
                for r in got:
                    results[r.sequence] = r
                bar.update(len(got))
        bar.close()
    finally:
        if started:
            ray.shutdown()
    return [results[p.stem] for p in paths]


def summarize(results: SequenceOf[SequenceResult]) -> dict:
    """Counts of labelled / skipped / failed sequences, frames and frames/s of a job."""
    lab = [r for r in results if r.status == "labelled"]
    seconds = sum(r.seconds for r in lab)
    return {"labelled": len(lab), "skipped": sum(r.status == "skipped" for r in results),
            "failed": sum(r.status == "failed" for r in results),
            "frames": sum(r.frames for r in lab),
            "worker_seconds": round(seconds, 3),
            "workers": len({r.worker for r in lab})}
