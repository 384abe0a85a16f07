"""The labelling backends, each registered once: its name, what it needs, its executor.

Every command, converter, dataset job and the bench take their backend choices from here
(`names`, `choices`, `bench_names`, `get`, `resolve`); `compute_labels` builds the executor with
`Backend.executor`. The default, `auto`, is resolved here only (`resolve`): `mjx` where JAX sees a
GPU, else `cpu`. A new backend is one `register(Backend(...))` call below and an `Executor`
subclass (`egophi.sim.label.driver`). Importing this module loads no backend: the executors'
modules (JAX, MuJoCo) are imported when an executor is built.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from egophi.sim.core.errors import InputError

if TYPE_CHECKING:
    from egophi.sim.formats.sequence import Sequence
    from egophi.sim.label.driver import Executor
    from egophi.sim.physics.contact import ContactParams
    from egophi.sim.scene.model import Scene


@dataclass(frozen=True)
class Job:
    """What an executor is built from: one sequence and the caller's choices.

    Attributes:
      seq: the sequence; scene: its scene (None for backends without `needs_scene`).
      params: contact parameters, passed to the kernels unchanged.
      batch: frames per call (JAX backends; None: from free device memory).
      device: "cpu" | "gpu" | "auto" / None (JAX backends on one device).
      candidates: "grid" (exact) | "knn" (APPROXIMATE).
      devices: None (one device) or the local devices to shard frames over (`shards` backends).
      progress: show a progress bar.
      workers: host processes of a `forks` backend (None: every CPU this process may use; 1:
        none forked, what a dataset worker that labels its own sequence asks for).
      obj: the `ArticulatedObject` of a backend without `needs_scene` (None: the scene's,
        else `load_object(seq.object)`; a dataset passes the one its spec names).
    """

    seq: Sequence
    scene: Scene | None
    params: ContactParams
    batch: int | None = None
    device: str | None = None
    candidates: str = "grid"
    devices: Any = None
    progress: bool = True
    workers: int | None = None
    obj: Any = None


@dataclass(frozen=True)
class Backend:
    """One labelling backend.

    Attributes:
      name: what `--backend` / `--label-backend` take.
      summary: one line for `--help`.
      needs_scene: labels with a built scene (`egophi-sim build-scene`).
      uses_jax: runs on a JAX device (batch, device, the compile cache); the others run on the
        host, so a dataset worker process labels its own sequence with them (`in_worker`).
      shards: can split one sequence's frames over local devices (`--shard`).
      forks: labels on a pool of forked host processes (`Job.workers`); a dataset worker that
        labels its own sequence runs it with one (`workers=1`), never a pool inside a pool.
      candidates: the `--candidates` modes it has (the first is the default).
      make: `Job -> Executor`.
    """

    name: str
    summary: str
    needs_scene: bool
    uses_jax: bool
    shards: bool
    forks: bool
    candidates: tuple[str, ...]
    make: Callable[[Job], Executor]

    def executor(self, job: Job) -> Executor:
        self.check_candidates(job.candidates)
        return self.make(job)

    def check_candidates(self, candidates: str) -> None:
        """`InputError` naming the backends that have `candidates`, where this one has not."""
        if candidates not in self.candidates:
            have = [n for n, b in _BACKENDS.items() if candidates in b.candidates]
            raise InputError(f"--candidates {candidates} needs --backend {' or '.join(have)} "
                             f"({self.name} has {', '.join(self.candidates)})")

    @property
    def in_worker(self) -> bool:
        """A dataset job's worker process labels its own sequence with this backend (a host
        backend); a JAX backend labels in the main process (one device, one compile)."""
        return not self.uses_jax

    @property
    def host_threads(self) -> int | None:
        """CPU threads it labels on (None: every one this process may use), for the device
        line."""
        return None if self.forks else 1

    def prepare_process(self) -> None:
        """Process set-up before the first sequence: MJX imported quietly and JAX's persistent
        compile cache on (later runs of the same object and batch skip the XLA compile)."""
        if self.uses_jax:
            from egophi.sim.core import compile_cache
            from egophi.sim.core.quiet import import_mjx

            import_mjx()
            compile_cache.enable()


_BACKENDS: dict[str, Backend] = {}
AUTO = "auto"  # `mjx` where JAX sees a GPU, else `cpu` (`resolve`)
DEFAULT = AUTO


def register(backend: Backend) -> Backend:
    if backend.name in _BACKENDS:
        raise ValueError(f"backend {backend.name!r} registered twice")
    _BACKENDS[backend.name] = backend
    return backend


def names() -> tuple[str, ...]:
    """The registered backends, in registration order."""
    return tuple(_BACKENDS)


def choices() -> tuple[str, ...]:
    """What `--backend` / `--label-backend` take: `auto`, then every backend."""
    return (AUTO, *_BACKENDS)


def get(name: str) -> Backend:
    """The backend called `name` (`auto`: `resolve`d); `InputError` naming the choices for any
    other name."""
    if name == AUTO:
        name = resolve(name)
    try:
        return _BACKENDS[name]
    except KeyError:
        raise InputError(f"unknown backend {name!r} (choose from {', '.join(choices())})") from None


def resolve(name: str, device: str | None = None) -> str:
    """The backend `name` stands for: itself, or for `auto` `mjx` where JAX sees a GPU (and
    `device` is not "cpu"; "gpu" asks for it), else `cpu` (the fastest CPU path: mjx on the CPU
    is slower after its compile and compiles per object and batch, BENCHMARKS.md)."""
    if name != AUTO:
        return name
    if device == "cpu":
        return "cpu"
    if device == "gpu":
        return "mjx"
    from egophi.sim.core.devices import jax_sees_gpu

    return "mjx" if jax_sees_gpu() else "cpu"


def auto_note(name: str, resolved: str, device: str | None = None) -> str:
    """` (auto: JAX sees a GPU)` where `name` was `auto`, for the device line; else ""."""
    if name != AUTO:
        return ""
    why = f"--device {device}" if device in ("cpu", "gpu") else (
        "JAX sees a GPU" if resolved == "mjx" else "no GPU for JAX")
    return f" (auto: {why})"


def help_text() -> str:
    """`auto: ...; name: summary; ...` of every backend, for `--help`."""
    return "; ".join([f"{AUTO} (default): mjx where JAX sees a GPU, else cpu",
                      *(f"{b.name}: {b.summary}" for b in _BACKENDS.values())])


def bench_names() -> tuple[str, ...]:
    """The bench's backends: each JAX backend on GPU and on CPU (`mjx-gpu`, `mjx-cpu`), then
    the host backends."""
    jax = [f"{b.name}-{d}" for b in _BACKENDS.values() if b.uses_jax for d in ("gpu", "cpu")]
    return (*jax, *(b.name for b in _BACKENDS.values() if not b.uses_jax))


def parse_bench_name(name: str) -> tuple[Backend, str | None]:
    """`mjx-gpu` -> (the mjx backend, "gpu"); `cpu` -> (the cpu backend, None)."""
    base, _, device = name.rpartition("-") if name not in _BACKENDS else (name, "", "")
    return get(base), (device or None)


# ----------------------------------------------------------------------------- the backends

def _mjx(job: Job) -> Executor:
    if job.devices is not None:
        from egophi.sim.label.backends.sharded import ShardedExecutor

        return ShardedExecutor(job.seq, job.scene, job.params, devices=job.devices,
                               batch=job.batch, candidates=job.candidates)
    from egophi.sim.label.backends.mjx import MjxExecutor

    return MjxExecutor(job.seq, job.scene, job.params, batch=job.batch, device=job.device,
                       candidates=job.candidates)


def _object(job: Job):
    """The object of a scene-less backend: the scene's, the job's, else the sequence's."""
    obj = getattr(job.scene, "object", None) if job.scene is not None else job.obj
    if obj is None:
        from egophi.sim.objects.load import load_object

        obj = load_object(str(job.seq.object))
    return obj


def _reference(job: Job) -> Executor:
    from egophi.sim.label.backends.reference import ReferenceExecutor

    return ReferenceExecutor(job.seq, job.params, obj=_object(job), progress=job.progress)


def _cpu(job: Job) -> Executor:
    from egophi.sim.label.backends.cpu import CpuExecutor

    return CpuExecutor(job.seq, _object(job), job.params, workers=job.workers)


register(Backend("mjx", "jitted JAX labeller, float32, GPU or CPU", needs_scene=True,
                 uses_jax=True, shards=True, forks=False, candidates=("grid", "knn"), make=_mjx))
register(Backend("reference", "brute-force exact float64 distance to the full mesh (no scene)",
                 needs_scene=False, uses_jax=False, shards=False, forks=False,
                 candidates=("grid",), make=_reference))
register(Backend("cpu", "the reference's labels from the exact part grids on every CPU core, no "
                 "scene needed (the fastest CPU path, BENCHMARKS.md)", needs_scene=False,
                 uses_jax=False, shards=False, forks=True, candidates=("grid",), make=_cpu))
