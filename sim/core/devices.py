"""Which device a labeller runs on, in one line, and a warning when a GPU sits unused.

`label`, `synth`, `convert` and `bench` print `device_lines(...)`: `device: cuda:0 (NVIDIA H100 80GB HBM3)` or
`device: cpu (16 threads)`, and `warning: ...` when the machine has an NVIDIA GPU (JAX sees
one, or `nvidia-smi` lists one) that the chosen backend does not use: a CPU backend or
`--device cpu`, or a jaxlib without CUDA (the fix: the `gpu` extra). Detection never raises:
no `nvidia-smi`, a hung driver or no JAX all read as "no GPU there".
"""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass, field

INSTALL_HINT = "pip install 'egophi[gpu]' (or -e '.[gpu]')"


@dataclass(frozen=True)
class Devices:
    """What this process can label on.

    Attributes:
      jax_gpus:    names of the GPUs JAX sees (`cuda:0 (NVIDIA H100 ...)`); empty if none or
                   JAX was not asked.
      system_gpus: GPU names `nvidia-smi` lists (empty without it).
      cpu_threads: CPU threads this process may run on.
    """

    jax_gpus: list = field(default_factory=list)
    system_gpus: list = field(default_factory=list)
    cpu_threads: int = 1

    @property
    def gpu_present(self) -> bool:
        return bool(self.jax_gpus or self.system_gpus)


def _cpu_threads() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _nvidia_smi() -> list[str]:
    exe = shutil.which("nvidia-smi")
    if exe is None:
        return []
    try:
        res = subprocess.run([exe, "--query-gpu=name", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return []
    if res.returncode != 0:
        return []
    return [line.strip() for line in res.stdout.splitlines() if line.strip()]


def jax_device_name(dev) -> str:
    """`cuda:0 (NVIDIA H100 80GB HBM3)` / `cpu:0` of a `jax.Device`."""
    gpu = dev.platform in ("gpu", "cuda", "rocm")
    name = f"{'cuda' if dev.platform in ('gpu', 'cuda') else dev.platform}:{dev.id}"
    kind = getattr(dev, "device_kind", "")
    return f"{name} ({kind})" if gpu and kind else name


def _jax_gpus() -> list[str]:
    try:
        import jax

        return [jax_device_name(d) for d in jax.devices("gpu")]
    except Exception:  # no GPU backend (RuntimeError), or JAX itself unusable
        return []


def jax_sees_gpu() -> bool:
    """JAX sees a GPU (the `auto` label backend's test; never raises)."""
    return bool(_jax_gpus())


def detect(use_jax: bool = True) -> Devices:
    """The GPUs JAX sees (only with `use_jax`: importing JAX costs a second and the C backends
    never import it), those `nvidia-smi` lists, and the CPU threads."""
    return Devices(jax_gpus=_jax_gpus() if use_jax else [], system_gpus=_nvidia_smi(),
                   cpu_threads=_cpu_threads())


def device_lines(devices: Devices, uses_jax: bool, device: str = "auto", what: str = "",
                 cpu_threads: int | None = None) -> list[str]:
    """The `device:` line and, where a GPU goes unused, one `warning:` line.

    Args:
      devices: `detect()`.
      uses_jax: the backend runs on a JAX device (else on the CPU whatever the machine has).
      device: the JAX device asked for: "auto" (a GPU when JAX sees one), "gpu" or "cpu".
      what: who runs there, for the line (e.g. "--backend cpu").
      cpu_threads: threads the backend uses on the CPU (default: all of this process's).
    """
    threads = cpu_threads or devices.cpu_threads
    cpu = f"cpu ({threads} thread{'s' if threads != 1 else ''})"
    on_gpu = uses_jax and device != "cpu" and bool(devices.jax_gpus)
    if on_gpu:
        extra = len(devices.jax_gpus) - 1
        line = devices.jax_gpus[0] + (f" (+{extra} more GPUs)" if extra > 0 else "")
    else:
        line = cpu
    lines = [f"device: {line}" + (f" [{what}]" if what else "")]
    if on_gpu or not devices.gpu_present:
        return lines
    gpu = (devices.system_gpus or devices.jax_gpus)[0]
    if not uses_jax:
        lines.append(f"warning: a GPU is present ({gpu}) but {what or 'this backend'} runs on "
                     "the CPU (--backend mjx labels on the GPU)")
    elif devices.jax_gpus:
        lines.append(f"warning: a GPU is present ({gpu}) but --device cpu labels on the CPU")
    else:
        lines.append(f"warning: a GPU is present ({gpu}) but JAX sees none; install the gpu "
                     f"extra: {INSTALL_HINT}")
    return lines
