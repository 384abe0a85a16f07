"""The backend registry: one entry per backend, the single source of every backend choice."""

from __future__ import annotations

import pytest

from egophi.sim.core.errors import InputError
from egophi.sim.label.backends import registry


def test_names_and_lookup():
    assert registry.DEFAULT in registry.names()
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
        registry.parse_bench_name("mujoco-gpu-x")


def test_register_refuses_a_second_entry_of_a_name():
    with pytest.raises(ValueError, match="registered twice"):
        registry.register(registry.get(registry.DEFAULT))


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
        assert tuple(action.choices) == registry.names()
        assert action.default == registry.DEFAULT
