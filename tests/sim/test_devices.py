"""The `device:` line of `label` / `bench` and its warning when a GPU goes unused (both on
stdout: stderr stays the one line of an input error): detection monkeypatched (no GPU here),
`nvidia-smi` absent, failing or hanging never raises."""

from __future__ import annotations

import subprocess

import pytest

from egophi.sim.core import devices as dv

H100 = "NVIDIA H100 80GB HBM3"


def test_lines_for_every_case():
    none = dv.Devices(cpu_threads=2)
    assert dv.device_lines(none, True) == ["device: cpu (2 threads)"]
    assert dv.device_lines(none, False, cpu_threads=1) == ["device: cpu (1 thread)"]
    seen = dv.Devices(jax_gpus=[f"cuda:0 ({H100})"], system_gpus=[H100], cpu_threads=16)
    assert dv.device_lines(seen, True) == [f"device: cuda:0 ({H100})"]
    two = dv.Devices(jax_gpus=["cuda:0 (A)", "cuda:1 (A)"], cpu_threads=4)
    assert dv.device_lines(two, True, what="mjx") == ["device: cuda:0 (A) (+1 more GPUs) [mjx]"]
    line, warn = dv.device_lines(seen, True, "cpu")
    assert line == "device: cpu (16 threads)" and "--device cpu" in warn
    line, warn = dv.device_lines(seen, False, what="--backend cpu")
    assert line.startswith("device: cpu") and "--backend cpu runs on the CPU" in warn
    unseen = dv.Devices(system_gpus=[H100], cpu_threads=8)
    line, warn = dv.device_lines(unseen, True)
    assert line == "device: cpu (8 threads)"
    assert warn.startswith("warning: a GPU is present") and "JAX sees none" in warn
    assert "egophi[gpu]" in warn


@pytest.mark.parametrize("how", ["absent", "fails", "hangs", "oserror"])
def test_nvidia_smi_never_raises(monkeypatch, how):
    monkeypatch.setattr(dv.shutil, "which", lambda name: None if how == "absent" else "/x/smi")

    def run(*a, **k):
        if how == "hangs":
            raise subprocess.TimeoutExpired("nvidia-smi", 10)
        if how == "oserror":
            raise PermissionError("denied")
        return subprocess.CompletedProcess(a, 9, "", "NVIDIA-SMI has failed")

    monkeypatch.setattr(dv.subprocess, "run", run)
    d = dv.detect(use_jax=False)
    assert d.system_gpus == [] and d.jax_gpus == [] and d.cpu_threads >= 1


def test_nvidia_smi_names(monkeypatch):
    monkeypatch.setattr(dv.shutil, "which", lambda name: "/x/smi")
    monkeypatch.setattr(dv.subprocess, "run", lambda *a, **k: subprocess.CompletedProcess(
        a, 0, f"{H100}\n{H100}\n", ""))
    assert dv.detect(use_jax=False).system_gpus == [H100, H100]


def test_label_prints_device_and_warns(monkeypatch, tmp_path, capsys):
    """`label --backend reference` where nvidia-smi lists a GPU: one device line and one
    warning; where no GPU is present, no warning; stderr empty either way."""
    from egophi.sim.bench.frames import make_frames
    from egophi.sim.cli import main
    from egophi.sim.formats.sequence import write_sequence
    from egophi.sim.objects.load import load_object

    seq = make_frames(load_object("cube"), 1, seed=0).sequence
    path = tmp_path / "s.npz"
    write_sequence(path, seq)
    monkeypatch.setattr(dv, "_nvidia_smi", lambda: [H100])
    args = ["label", "--backend", "reference", "--sequence", str(path), "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    out, err = capsys.readouterr()
    assert "device: cpu (1 thread) [--backend reference]" in out.splitlines()
    warn = [x for x in out.splitlines() if x.startswith("warning:")]
    assert len(warn) == 1 and H100 in warn[0] and "runs on the CPU" in warn[0] and not err
    monkeypatch.setattr(dv, "_nvidia_smi", lambda: [])
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    out, err = capsys.readouterr()
    assert "device: cpu (1 thread) [--backend reference]" in out and "warning" not in out + err
