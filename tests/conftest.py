"""Shared test configuration: markers for slow and GPU tests, CPU-only JAX by default."""

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# No persistent JAX cache in ~ from the CLI tests (tests/sim/test_compile_cache.py tests it).
os.environ.setdefault("EGOPHI_JAX_CACHE", "0")

# Import torch's compiler stack (and with it Triton's LLVM) before any test renders with
# MuJoCo through Mesa's EGL: loading Triton after Mesa's llvmpipe segfaults in one process.
import torch._dynamo  # noqa: E402,F401


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run slow tests")


def _has_gpu() -> bool:
    try:
        import jax

        return any(d.platform == "gpu" for d in jax.devices())
    except Exception:
        return False


def pytest_collection_modifyitems(config, items):
    run_slow = config.getoption("--runslow") or os.environ.get("EGOPHI_SLOW") == "1"
    gpu = None
    for item in items:
        if "slow" in item.keywords and not run_slow:
            item.add_marker(pytest.mark.skip(reason="slow: run with --runslow or EGOPHI_SLOW=1"))
        if "gpu" in item.keywords:
            if gpu is None:
                gpu = _has_gpu()
            if not gpu:
                item.add_marker(pytest.mark.skip(reason="needs a GPU"))


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory):
    """Factory of synthetic learning datasets (`egophi.learn.testing.write_synthetic_dataset`).

    `synthetic_dataset(num_sequences=4, num_frames=6, masks=True)` -> the dataset directory,
    written on first use and shared by the whole session: tests must not change it (copy it).
    """
    from egophi.learn.testing import write_synthetic_dataset

    made = {}

    def make(num_sequences: int = 4, num_frames: int = 6, masks: bool = True):
        key = (num_sequences, num_frames, masks)
        if key not in made:
            path = tmp_path_factory.mktemp("synthetic") / "data"
            write_synthetic_dataset(path, num_sequences=num_sequences, num_frames=num_frames,
                                    masks=masks)
            made[key] = path
        return made[key]

    return make


@pytest.fixture(scope="module")
def one_torch_thread():
    """Torch on one thread for a module: tiny ops on a shared 2-core machine run ~20x slower
    with two oversubscribed threads."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
