"""A whole synthetic learning dataset: sequences generated, rendered, labelled, resumable.

`synth_dataset` drives `egophi-sim synth`: it generates and renders each sequence
(`egophi.sim.synth.generate`) in worker processes (`produce_sequence`), labels it and writes it through
`egophi.sim.datasets.writer`, then `dataset.json` with the splits
(`split_sequences`: per object by sequence; held-out objects form "ood"). Finished sequences
(label file present) are skipped, so an interrupted run resumes.

Labels: with a host backend (`Backend.in_worker`: `cpu`, `reference`) each worker labels its own
sequence (`produce_labelled`) on its one process (`workers=1`: a forking backend starts no pool
inside the pool; scenes, where the backend needs one, are built once in the main process
first), so labelling runs on every worker instead of serially in the main process. With `mjx`
the main process labels (one device). Without worker processes the main process labels, a
forking backend on every CPU. Workers run JAX on the CPU with one BLAS thread each
(`_worker_init`), whatever accelerator the machine has: many processes on one GPU only contend,
and the dataset does not depend on the machine's accelerator. `auto` is resolved once, here.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egophi.sim.datasets.writer import SceneCache, read_summary, write_frames
from egophi.sim.formats.sequence import SIDES
from egophi.sim.label.backends import registry
from egophi.sim.synth.generate import HandSet, SynthConfig, generate_sequence, render_frames

SUMMARIES = ".synth_summaries.json"  # per-sequence summaries of the finished sequences


@dataclass(frozen=True)
class SynthJob:
    """One sequence of a dataset to produce.

    Attributes:
      name: sequence name (`<object>_<index:04d>`).
      object: object name or template directory.
      index: index among this object's sequences (seeds its generator).
      ood: whether the object is held out (goes to the "ood" split).
    """

    name: str
    object: str
    index: int
    ood: bool


def sequence_done(layout, name: str, frames: int) -> bool:
    """Whether a sequence is complete on disk (its label file is written last)."""
    if not (layout.labels(name).is_file() and layout.sequence(name).is_file()):
        return False
    return all(layout.image(name, f).is_file() and layout.mask(name, f).is_file()
               for f in (0, frames - 1))


def job_seed(seed: int, job: SynthJob) -> np.random.Generator:
    """The generator of one sequence: depends only on the dataset seed, object and index."""
    key = [int(b) for b in job.object.encode()]
    return np.random.default_rng([int(seed), int(job.index), *key])


_WORKER: dict = {}


def _worker_hands(hands_spec: str) -> HandSet:
    if _WORKER.get("hands_spec") != hands_spec:
        from egophi.sim.hands.load import load_hand

        _WORKER["hands"] = HandSet({side: load_hand(hands_spec, side) for side in SIDES})
        _WORKER["hands_spec"] = hands_spec
    return _WORKER["hands"]


def _worker_object(name: str):
    objs = _WORKER.setdefault("objects", {})
    if name not in objs:
        from egophi.sim.objects.load import load_object

        objs[name] = load_object(name)
    return objs[name]


def produce_sequence(root: str, job: SynthJob, config: SynthConfig, hands_spec: str,
                     seed: int) -> dict:
    """Generate, render and write one sequence (images, masks, sequence file); no labels.

    Safe to run in a worker process. Returns the sequence summary (JSON-ready).
    """
    from egophi.sim.formats.dataset import DatasetLayout
    from egophi.sim.formats.sequence import write_sequence
    from egophi.sim.synth.render import ensure_gl_backend

    ensure_gl_backend()
    layout = DatasetLayout(root)
    obj = _worker_object(job.object)
    synth = generate_sequence(job_seed(seed, job), obj, _worker_hands(hands_spec), config,
                              name=job.name)
    frames = ((f, out.rgb, out.object_mask) for f, out in render_frames(synth, obj))
    write_frames(layout, job.name, frames, config.jpeg_quality)
    write_sequence(layout.sequence(job.name), synth.sequence)
    return synth.summary()


def produce_labelled(root: str, job: SynthJob, config: SynthConfig, hands_spec: str, seed: int,
                     label_backend: str) -> tuple[dict, dict]:
    """`produce_sequence`, then its labels with a host backend on this one process, written
    last (worker-safe).

    Returns:
      (the sequence summary, its `label_stats`).
    """
    from egophi.sim.formats.dataset import DatasetLayout
    from egophi.sim.formats.labels import write_labels
    from egophi.sim.formats.sequence import read_sequence

    summary = produce_sequence(root, job, config, hands_spec, seed)
    layout = DatasetLayout(root)
    labels = SceneCache(root, hands_spec).label(read_sequence(layout.sequence(job.name)),
                                                job.object, label_backend, workers=1)
    write_labels(layout.labels(job.name), labels)
    return summary, label_stats(labels)


def _worker_init() -> None:
    """A synth worker: JAX on the CPU, one BLAS / OpenMP thread (set before JAX is imported;
    values the user set are kept)."""
    import os
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    signal.signal(signal.SIGTERM, _worker_stop)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def _worker_stop(signum, frame) -> None:
    """SIGTERM from `_stop_pool`: release this worker's semaphores (tqdm's lock; the resource
    tracker reports them as leaked otherwise), then leave at once (its unfinished sequence
    has no label file, so the next run redoes it)."""
    import multiprocessing.util
    import os

    try:
        multiprocessing.util._exit_function()
    finally:
        os._exit(0)


def _stop_pool(pool) -> None:
    """Cancel the queued jobs of a process pool and end its workers."""
    procs = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.terminate()
    for proc in procs:
        proc.join(timeout=10)
        if proc.is_alive():  # stuck in a C call that never returns to Python
            proc.kill()
            proc.join(timeout=5)


def label_stats(labels) -> dict:
    """Penetration and contact statistics of one labelled sequence (JSON-ready)."""
    depths, any_contact = [], np.zeros(labels.num_frames, bool)
    for side in SIDES:
        _, contact, dist = labels.hand(side)
        d = np.asarray(dist, np.float64)
        depths.append(-d[np.isfinite(d) & (d < 0)])
        any_contact |= np.asarray(contact).any(axis=1)
    depth = np.concatenate(depths)
    return {"p99_depth_mm": round(1e3 * float(np.percentile(depth, 99)) if depth.size else 0.0, 3),
            "max_depth_mm": round(1e3 * float(depth.max()) if depth.size else 0.0, 3),
            "contact_frames": round(float(any_contact.mean()), 4)}


def split_sequences(jobs: list[SynthJob], seed: int, val: float = 0.1, test: float = 0.1) -> dict[str, list[str]]:
    """Train/val/test split by sequence (per object, deterministic); held-out objects → "ood"."""
    splits = {"train": [], "val": [], "test": [], "ood": []}
    by_object: dict[str, list[str]] = {}
    for job in jobs:
        if job.ood:
            splits["ood"].append(job.name)
        else:
            by_object.setdefault(job.object, []).append(job.name)
    rng = np.random.default_rng(seed)
    for names in by_object.values():
        names = [names[i] for i in rng.permutation(len(names))]
        n = len(names)
        n_test = max(1, round(test * n)) if n >= 3 else 0
        n_val = max(1, round(val * n)) if n >= 5 else 0
        splits["test"] += sorted(names[:n_test])
        splits["val"] += sorted(names[n_test:n_test + n_val])
        splits["train"] += sorted(names[n_test + n_val:])
    return splits


def synth_dataset(out, objects: list[str], sequences: int, config: SynthConfig = SynthConfig(),  # noqa: B008
                  hands: str = "builtin", seed: int = 0, ood_objects: list[str] = (),
                  label_backend: str = registry.DEFAULT, workers: int = 1, progress: bool = True):
    """Generate a whole learning dataset (DESIGN.md "Learning dataset" layout).

    Finished sequences (label file present) are skipped, so an interrupted run resumes.

    Args:
      out: dataset directory.
      objects: in-distribution objects (built-in names or template directories).
      sequences: sequences per object (in-distribution and held-out alike).
      config: generator settings.
      hands: "builtin" or a MANO model directory.
      seed: dataset seed.
      ood_objects: held-out objects; their sequences form the "ood" split only.
      label_backend: `registry.choices()` (`auto`: resolved once here; dataset.json records
        the backend that ran).
      workers: processes generating and rendering sequences; with a host backend each labels
        its own sequence on its one process, with `mjx` this process labels.
      progress: tqdm progress bar.

    Returns:
      The `DatasetInfo` written to `dataset.json`.

    Raises:
      InputError: unknown object, an object both in- and out-of-distribution, bad hands.
    """
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from tqdm import tqdm

    from egophi.sim.core.errors import InputError
    from egophi.sim.formats.dataset import DatasetLayout
    from egophi.sim.formats.labels import write_labels
    from egophi.sim.formats.sequence import read_sequence
    from egophi.sim.synth.render import ensure_gl_backend

    ensure_gl_backend()
    label_backend = registry.resolve(label_backend)
    chosen = registry.get(label_backend)
    overlap = set(objects) & set(ood_objects)
    if overlap:
        raise InputError(f"object(s) {sorted(overlap)} are both in --objects and --ood-objects")
    if sequences < 1:
        raise InputError(f"--sequences must be >= 1, got {sequences}")
    layout = DatasetLayout(out)
    layout.root.mkdir(parents=True, exist_ok=True)
    refs, loaded = _dataset_objects(layout, list(objects) + list(ood_objects))
    _worker_hands(hands)  # fail early (InputError) on a bad MANO directory

    jobs = [SynthJob(f"{loaded[name].name}_{i:04d}", name, i, name in ood_objects)
            for name in list(objects) + list(ood_objects) for i in range(sequences)]
    summaries = read_summary(layout.root / SUMMARIES)
    todo = [j for j in jobs if not sequence_done(layout, j.name, config.frames)]
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), disable=not progress,
               desc="synth", unit="seq")
    scenes = SceneCache(out, hands)

    def finish(job: SynthJob, summary: dict, stats: dict | None = None) -> None:
        if stats is None:  # not labelled by its worker: label it here
            labels = scenes.label(read_sequence(layout.sequence(job.name)), job.object,
                                  label_backend)
            write_labels(layout.labels(job.name), labels)
            stats = label_stats(labels)
        summaries[job.name] = {**summary, "object": loaded[job.object].name, **stats}
        _write_summaries(layout, summaries)
        bar.set_postfix(p99_mm=summaries[job.name]["p99_depth_mm"],
                        contact=summaries[job.name]["contact_frames"])
        bar.update(1)

    root = str(layout.root)
    if workers > 1 and len(todo) > 1:
        in_worker = chosen.in_worker  # a host backend runs in each worker process itself
        if in_worker and chosen.needs_scene:
            for name in dict.fromkeys(j.object for j in todo):
                scenes.get(name)  # built once here; the workers load it
        ctx = get_context("spawn")  # JAX and GL contexts do not survive fork
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init)
        try:
            fn, extra = (produce_labelled, (label_backend,)) if in_worker else (produce_sequence, ())
            futures = [(j, pool.submit(fn, root, j, config, hands, seed, *extra)) for j in todo]
            for job, fut in futures:
                res = fut.result()  # (summary, label stats) from produce_labelled
                finish(job, *(res if in_worker else (res,)))
        except BaseException:
            # Ctrl-C or an error: stop now, not after every queued sequence (a worker's
            # unfinished sequence has no label file, so it is redone on the next run).
            _stop_pool(pool)
            raise
        pool.shutdown()
    else:
        for job in todo:
            finish(job, produce_sequence(root, job, config, hands, seed))
    bar.close()
    return _write_info(layout, jobs, refs, summaries, config, hands, seed, label_backend)


def _dataset_objects(layout, names: list[str]) -> tuple[dict[str, str], dict]:
    """(dataset.json `objects` entries, name -> loaded object). Template folders are copied
    into the dataset; a mesh file becomes a template folder there (`write_mesh_template`)."""
    import shutil

    from egophi.sim.core.errors import InputError
    from egophi.sim.objects.load import load_object
    from egophi.sim.objects.mesh_file import is_mesh_file

    refs, loaded = {}, {}
    for name in names:
        obj = load_object(name)  # InputError for unknown names
        loaded[name] = obj
        if obj.source.startswith("builtin:"):
            refs[obj.name] = obj.source
            continue
        other = next((n for n, o in loaded.items() if o.name == obj.name and n != name), None)
        if other is not None:
            raise InputError(f"two objects are named {obj.name!r} ({other} and {name}); "
                             "rename one (an object.json beside a mesh file may give 'name')")
        dest = layout.object_dir(obj.name)
        if not dest.exists():
            if is_mesh_file(name):
                write_mesh_template(obj, dest)
            else:
                shutil.copytree(name, dest)
        refs[obj.name] = str(Path("objects") / obj.name)
    return refs, loaded


def write_mesh_template(obj, dest: Path) -> None:
    """A rigid object read from a mesh file, as a template folder (mesh.obj in metres, in the
    object's vertex order, and object.json), written atomically."""
    from egophi.sim.core.fileio import atomic_dir

    with atomic_dir(dest) as tmp:
        lines = [f"# {obj.source}, metres"]
        lines += [f"v {x:.17g} {y:.17g} {z:.17g}" for x, y, z in np.asarray(obj.verts)]
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(obj.faces)]
        (tmp / "mesh.obj").write_text("\n".join(lines) + "\n")
        (tmp / "object.json").write_text(json.dumps(
            {"units": "m", "mass": float(obj.mass), "moving_part": None,
             "description": obj.description or f"rigid object from {obj.source}"}, indent=2) + "\n")


def _write_info(layout, jobs, refs, summaries, config: SynthConfig, hands: str, seed: int,
                label_backend: str):
    """Write and return the dataset's `DatasetInfo`."""
    import json

    from egophi.sim.formats.dataset import DatasetInfo, write_dataset_info

    cfg = dataclasses.asdict(config)
    info = DatasetInfo(
        name=layout.root.resolve().name, source="synth", objects=refs,
        splits=split_sequences(jobs, seed), K=config.K.tolist(),
        image_size=[int(v) for v in config.image_size],
        hands="builtin" if hands == "builtin" else "mano",
        extra={"generator": "egophi-sim synth", "seed": int(seed), "config": json.loads(json.dumps(cfg)),
               "label_backend": label_backend, "frame": "world (table z = 0) + world2cam",
               "sequences": {j.name: summaries.get(j.name, {}) for j in jobs}})
    write_dataset_info(layout.root, info)
    return info


def _write_summaries(layout, summaries: dict) -> None:
    from egophi.sim.core.fileio import save_json

    save_json(layout.root / SUMMARIES, summaries)
