"""The backend registry: one entry per backend, the single source of every backend choice."""

from __future__ import annotations

import pytest

from egophi.sim.core.errors import InputError
from egophi.sim.label.backends import registry


def test_names_and_lookup():
    assert registry.DEFAULT == registry.AUTO and registry.choices() == (registry.AUTO,
                                                                         *registry.names())
    assert len(set(registry.names())) == len(registry.names())
    for name in registry.names():
        b = registry.get(name)
        assert b.name == name and b.summary and callable(b.make)
        assert f"{name}: {b.summary}" in registry.help_text()
    with pytest.raises(InputError, match="unknown backend 'nope'.*choose from"):
        registry.get("nope")


def test_bench_names_split_jax_backends_by_device():
    names = registry.bench_names()
    for name in registry.names():
        b = registry.get(name)
        want = [f"{name}-gpu", f"{name}-cpu"] if b.uses_jax else [name]
        assert all(w in names for w in want)
    for name in names:
        backend, device = registry.parse_bench_name(name)
        assert device in (None, "gpu", "cpu") and (device is None) != backend.uses_jax
    with pytest.raises(InputError):
        registry.parse_bench_name("mjx-gpu-x")
    with pytest.raises(InputError):
        registry.parse_bench_name("mujoco")  # a bench peer now (`bench --peers mujoco`)


def test_register_refuses_a_second_entry_of_a_name():
    with pytest.raises(ValueError, match="registered twice"):
        registry.register(registry.get("cpu"))


@pytest.mark.parametrize("gpu, device, want", [(True, None, "mjx"), (True, "auto", "mjx"),
                                               (False, None, "cpu"), (True, "cpu", "cpu"),
                                               (False, "gpu", "mjx")])
def test_auto_is_mjx_where_jax_sees_a_gpu_else_cpu(monkeypatch, gpu, device, want):
    from egophi.sim.core import devices

    monkeypatch.setattr(devices, "jax_sees_gpu", lambda: gpu)
    assert registry.resolve(registry.AUTO, device) == want
    assert registry.get(registry.AUTO).name == registry.resolve(registry.AUTO)
    for name in registry.names():  # a named backend is itself, whatever the machine
        assert registry.resolve(name, device) == name


def test_host_backends_label_in_a_worker_on_one_process():
    """A dataset worker labels its own sequence with a host backend; a forking one is run there
    with `workers=1` (no pool inside the pool), and says so in its meta."""
    import numpy as np

    from egophi.sim.bench.frames import make_frames
    from egophi.sim.label.compute import compute_labels
    from egophi.sim.objects.load import load_object

    for name in registry.names():
        b = registry.get(name)
        assert b.in_worker == (not b.uses_jax)
        assert b.host_threads == (None if b.forks else 1)
        assert b.candidates[0] == "grid"
    forking = [n for n in registry.names() if registry.get(n).forks]
    assert forking == ["cpu"]
    seq = make_frames(load_object("cube"), 20, seed=0).sequence
    one = compute_labels(seq, None, backend="cpu", progress=False, workers=1)
    two = compute_labels(seq, None, backend="cpu", progress=False, workers=2)
    assert one.meta["workers"] == 1 and two.meta["workers"] == 2
    for key in ("left_dist", "left_force", "object_contact"):
        np.testing.assert_array_equal(getattr(one, key), getattr(two, key))


def test_candidates_a_backend_lacks_are_one_line():
    with pytest.raises(InputError, match="--candidates knn needs --backend mjx"):
        registry.get("cpu").check_candidates("knn")
    registry.get("mjx").check_candidates("knn")


def test_commands_offer_exactly_the_registry(capsys):
    from egophi.sim.cli import build_parser

    parser = build_parser()
    for argv, dest in ((["label"], "backend"), (["synth"], "label_backend"),
                       (["convert", "arctic"], "label_backend")):
        sub = parser
        for word in argv:
            sub = next(a for a in sub._actions if a.dest in ("command", "dataset")
                       ).choices[word]
        action = next(a for a in sub._actions if a.dest == dest)
        assert tuple(action.choices) == registry.choices()
        assert action.default == registry.DEFAULT
