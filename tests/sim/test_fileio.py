"""Atomic writes: all or nothing, and ordinary permissions on the result."""

import os
import stat

import numpy as np
import pytest

from egophi.sim.core.errors import InputError
from egophi.sim.core.fileio import atomic_dir, atomic_path, load_npz, save_npz


def test_atomic_path_leaves_nothing_on_error(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("boom")
    assert not target.exists() and list(tmp_path.iterdir()) == []


def test_atomic_outputs_get_umask_permissions(tmp_path):
    mask = os.umask(0o022)
    try:
        save_npz(tmp_path / "a.npz", x=np.arange(3))
        with atomic_dir(tmp_path / "d") as d:
            (d / "f").write_text("x")
    finally:
        os.umask(mask)
    assert stat.S_IMODE((tmp_path / "a.npz").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "d").stat().st_mode) == 0o755
    np.testing.assert_array_equal(load_npz(tmp_path / "a.npz")["x"], np.arange(3))


def test_atomic_dir_replaces_only_when_complete(tmp_path):
    target = tmp_path / "scene"
    with atomic_dir(target) as d:
        (d / "v1").write_text("1")
    with pytest.raises(ValueError), atomic_dir(target) as d:
        (d / "v2").write_text("2")
        raise ValueError("user error")
    assert [p.name for p in target.iterdir()] == ["v1"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]


def test_load_npz_truncated(tmp_path):
    p = tmp_path / "t.npz"
    save_npz(p, x=np.zeros(1000))
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(InputError, match="t.npz"):
        load_npz(p)
