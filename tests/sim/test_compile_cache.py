"""The persistent JAX compilation cache of label / synth / convert."""

import os
import subprocess
import sys

from egophi.sim.core import compile_cache

PROGRAM = """
import sys
from egophi.sim.core import compile_cache
import jax, jax.numpy as jnp
print(compile_cache.enable(sys.argv[1]))
f = jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T + jnp.tanh(x).sum())
print(float(f(jnp.ones((64, 64))).sum()))
"""


def _run(cache, env):
    out = subprocess.run([sys.executable, "-c", PROGRAM, str(cache)], env=env, check=True,
                         capture_output=True, text=True).stdout.split()
    return out, sorted(p.name for p in cache.rglob("*") if p.is_file())


def test_second_process_reuses_the_compiled_program(tmp_path):
    env = {**os.environ, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PLATFORMS": "cpu"}
    cache = tmp_path / "jax"
    first, files = _run(cache, env)
    assert first[0] == str(cache) and files  # the program was written
    second, files_again = _run(cache, env)
    assert second == first and files_again == files  # read back, nothing new compiled


def test_off_switch_and_default_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("EGOPHI_JAX_CACHE", "0")
    assert compile_cache.enable() is None
    monkeypatch.setenv("EGOPHI_CACHE", str(tmp_path))
    assert compile_cache.default_dir() == tmp_path / "jax"


def test_unwritable_cache_dir_warns_and_runs_without(tmp_path, caplog):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with caplog.at_level("WARNING"):
        assert compile_cache.enable(blocker / "jax") is None
    assert "cache off" in caplog.text and str(blocker) in caplog.text
