"""Bad input and faults at the command line (docs/DESIGN.md "Bad input and faults"): outputs
never destroy what they did not write, implausible scales are refused, Ctrl-C is clean."""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from egophi.learn import cli as learn_cli
from egophi.sim import cli as sim_cli
from egophi.sim.core.errors import InputError
from egophi.sim.core.outputs import LEDGER, MARKER, claim

DATA = Path(__file__).parent / "data"
SEQ = DATA / "box_lid_0000.npz"


def _parsers():
    return (("egophi-sim", sim_cli.build_parser(), sim_cli.OUTPUTS),
            ("egophi-learn", learn_cli.parser(), learn_cli.OUTPUTS))


def _subcommands(parser, prefix=()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*prefix, name), sub
                yield from _subcommands(sub, (*prefix, name))


OUTPUT_FLAGS = ("--out", "--json", "--export", "--profile")  # every option that writes a path


def _output_options(sub):
    return [a for a in sub._actions if a.nargs != 0
            and any(s in OUTPUT_FLAGS for s in a.option_strings)]


def test_options_that_say_they_write_are_output_flags():
    """An option whose help says it writes somewhere is one of `OUTPUT_FLAGS` (so the tests
    below check it), unless it only names what others write (`--fps`, `--peers`, `--log-every`)."""
    quiet = {"--fps", "--peers", "--log-every"}
    for prog, parser, _ in _parsers():
        for path, sub in _subcommands(parser):
            for a in sub._actions:
                if a.nargs != 0 and a.option_strings and "write" in (a.help or "").lower():
                    assert set(a.option_strings) & (set(OUTPUT_FLAGS) | quiet), \
                        f"{prog} {' '.join(path)} {a.option_strings}: an undeclared output?"


def _dummy_argv(sub) -> list[str]:
    """Values for the required options, positionals and required either-or groups (anything
    parses: the output check comes first)."""
    def value(a):
        return str(a.choices[0] if a.choices else ("1" if a.type in (int, float) else "x"))

    argv, pos = [], []
    chosen = [g._group_actions[0] for g in sub._mutually_exclusive_groups if g.required]
    for a in sub._actions:
        if a.dest == "command" or isinstance(a, argparse._SubParsersAction):
            continue
        if not a.option_strings:
            if a.nargs not in ("?", "*"):
                pos.append(value(a))
            continue
        if not (a.required or a in chosen):
            continue
        n = a.nargs if isinstance(a.nargs, int) else 1
        argv += [a.option_strings[0], *([value(a)] * n)]
    return pos + argv


def _cases():
    for prog, parser, outputs in _parsers():
        for path, sub in _subcommands(parser):
            if _output_options(sub) and not any(isinstance(a, argparse._SubParsersAction)
                                                for a in sub._actions):
                yield prog, parser, outputs, path, sub


CASES = list(_cases())


def test_every_output_option_is_declared():
    """A new command with an output option (`OUTPUT_FLAGS`) cannot skip the ownership check."""
    assert len(CASES) >= 15
    for prog, _, outputs, path, sub in CASES:
        declared = {o.dest for o in outputs.get(path[0], ())}
        for action in _output_options(sub):
            assert action.dest in declared, f"{prog} {' '.join(path)}: {action.dest} undeclared"


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c[0]} {' '.join(c[3])}")
def test_every_command_refuses_what_it_did_not_write(case, tmp_path):
    prog, parser, outputs, path, sub = case
    for o in outputs[path[0]]:
        flag = "--" + o.dest.replace("_", "-")
        # 1. something that is not ours where the output goes: refused, left as it was
        foreign = tmp_path / "foreign"
        if o.shape == "dir":
            foreign.mkdir()
            (foreign / "important.txt").write_text("keep me")
        else:
            foreign.write_text("keep me")
        # 2. the other shape (a file where a directory is expected, or the reverse)
        other = tmp_path / "other"
        if o.shape == "dir":
            other.write_text("keep me")
        else:
            other.mkdir()
        for target in (foreign, other):
            args = parser.parse_args([*path, *_dummy_argv(sub), flag, str(target)])
            with pytest.raises(InputError, match="nothing was written") as e:
                claim(args, args._outputs, args._command)
            assert str(target) in str(e.value) and "\n" not in str(e.value)
        assert sorted(p.name for p in tmp_path.rglob("*")) == sorted(
            ["foreign", "other"] + (["important.txt"] if o.shape == "dir" else []))
        if o.shape == "dir":
            assert (foreign / "important.txt").read_text() == "keep me"
        else:
            assert foreign.read_text() == "keep me"
        # 3. a fresh path is accepted, and the check itself writes nothing
        fresh = tmp_path / "fresh" / ("d" if o.shape == "dir" else "f.out")
        args = parser.parse_args([*path, *_dummy_argv(sub), flag, str(fresh)])
        claim(args, args._outputs, args._command)
        assert not fresh.parent.exists()
        for p in (foreign, other, tmp_path / "fresh"):
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()


def _sim(capsys, *argv):
    rc = sim_cli.main(list(map(str, argv)))
    out, err = capsys.readouterr()
    return rc, out, err


def test_build_scene_never_deletes_user_files(tmp_path, capsys, monkeypatch):
    d = tmp_path / "d"
    d.mkdir()
    (d / "important.txt").write_text("keep me")
    f = tmp_path / "FILE"
    f.write_text("keep me")
    for out in (d, f):
        rc, _, err = _sim(capsys, "build-scene", "--object", "cube", "--out", out)
        assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    monkeypatch.chdir(d)
    rc, _, err = _sim(capsys, "build-scene", "--object", "cube", "--out", ".")
    assert rc == 2 and "not empty" in err
    assert (d / "important.txt").read_text() == "keep me" and f.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["FILE", "d", "important.txt"]


def test_build_scene_replaces_its_own_scene(tmp_path, capsys):
    out = tmp_path / "scene"
    for _ in range(2):
        rc, _, err = _sim(capsys, "build-scene", "--object", "cube", "--out", out,
                          "--no-progress")
        assert rc == 0, err
    assert (out / MARKER).is_file() and (out / "scene.xml").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]  # no .old / .tmp left


def test_file_outputs_are_replaced_only_when_ours(tmp_path, capsys):
    out = tmp_path / "info.json"
    for _ in range(2):
        rc, _, err = _sim(capsys, "info", "--object", "cube", "--out", out)
        assert rc == 0, err
    assert (tmp_path / LEDGER).is_file()
    (tmp_path / "notes.json").write_text("{}")
    rc, _, err = _sim(capsys, "info", "--object", "cube", "--out", tmp_path / "notes.json")
    assert rc == 2 and "not written by this command" in err
    assert (tmp_path / "notes.json").read_text() == "{}"


def test_label_out_existing_file_is_refused_before_work(tmp_path, capsys, monkeypatch):
    import egophi.sim.commands.label as label

    def no_work(*args, **kwargs):
        raise AssertionError("labelled before the output was checked")

    monkeypatch.setattr(label, "label_one", no_work)
    f = tmp_path / "FILE"
    f.write_text("keep me")
    rc, _, err = _sim(capsys, "label", "--backend", "reference", "--sequence", SEQ, "--out", f)
    assert rc == 2 and "this is a file" in err and f.read_text() == "keep me"


def _mesh(path: Path, scale: float) -> Path:
    import trimesh

    m = trimesh.creation.torus(major_radius=0.05, minor_radius=0.015)
    m.apply_scale(scale)
    m.export(path)
    return path


def test_mesh_in_mm_without_units_is_refused(tmp_path, capsys):
    mesh = _mesh(tmp_path / "torus.stl", 1000.0)
    rc, _, err = _sim(capsys, "info", "--object", mesh)
    assert rc == 2 and "probably in mm" in err and "--units mm" in err
    assert err.count("no mass given") == 1  # the note once, not twice
    assert err.strip().splitlines()[-1].startswith("egophi-sim: error:")
    rc, out, err = _sim(capsys, "info", "--object", mesh, "--units", "mm")
    assert rc == 0 and "torus" in out
    rc, out, err = _sim(capsys, "info", "--object", mesh, "--no-scale-check")
    assert rc == 0


def test_units_on_a_builtin_is_an_error(capsys):
    rc, _, err = _sim(capsys, "info", "--object", "cube", "--units", "mm")
    assert rc == 2 and "applies to mesh files" in err


def test_sequence_in_mm_is_refused(tmp_path, capsys):
    from egophi.sim.core.fileio import load_npz, save_npz

    arrays = load_npz(SEQ)
    for k in ("left_verts", "right_verts", "object_trans"):
        arrays[k] = arrays[k] * 1000.0
    seq = tmp_path / "mm.npz"
    save_npz(seq, **arrays)
    rc, _, err = _sim(capsys, "label", "--backend", "reference", "--sequence", seq,
                      "--out", tmp_path / "out")
    assert rc == 2 and "probably in mm" in err and "--no-scale-check" in err
    assert not (tmp_path / "out" / "labels" / "mm.npz").exists()


def test_far_hands_warn_in_label(tmp_path, capsys):
    from egophi.sim.core.fileio import load_npz, save_npz

    arrays = load_npz(SEQ)
    arrays["object_trans"] = arrays["object_trans"] + np.array([0.0, 0.0, 3.0])
    seq = tmp_path / "far.npz"
    save_npz(seq, **arrays)
    rc, out, err = _sim(capsys, "label", "--backend", "reference", "--sequence", seq,
                        "--out", tmp_path / "out", "--no-progress")
    assert rc == 0 and "wrote 1 label file" in out
    warnings = [line for line in err.splitlines() if "every label will be zero" in line]
    assert len(warnings) == 1 and "far.npz" in warnings[0]


def test_far_hands_warn(caplog):
    from egophi.sim.commands.scale_check import warn_if_far
    from egophi.sim.formats.sequence import read_sequence
    from egophi.sim.objects.load import load_object

    seq = read_sequence(SEQ)
    obj = load_object("box_lid")
    assert not warn_if_far(seq, obj, SEQ)
    far = seq.replace(object_trans=seq.object_trans + np.array([0.0, 0.0, 3.0]))
    with caplog.at_level("WARNING"):
        assert warn_if_far(far, obj, SEQ)
    assert "every label will be zero" in caplog.text


def test_mesh_file_becomes_a_dataset_template(tmp_path):
    from egophi.sim.formats.dataset import DatasetLayout
    from egophi.sim.objects.load import load_object
    from egophi.sim.synth.jobs import _dataset_objects

    mesh = _mesh(tmp_path / "torus.stl", 1000.0)
    layout = DatasetLayout(tmp_path / "ds")
    refs, loaded = _dataset_objects(layout, [f"{mesh}#units=mm"])
    assert refs == {"torus": "objects/torus"}
    back = load_object(layout.root / "objects" / "torus")
    np.testing.assert_array_equal(back.faces, loaded[f"{mesh}#units=mm"].faces)
    np.testing.assert_allclose(back.verts, loaded[f"{mesh}#units=mm"].verts, rtol=0, atol=0)


def test_synth_max_depth_is_in_metres(tmp_path, capsys):
    rc, _, err = _sim(capsys, "synth", "--max-depth", "4", "--out", tmp_path / "ds")
    assert rc == 2 and "0.004" in err and not (tmp_path / "ds").exists()


def test_ctrl_c_on_label_is_one_line_and_130(tmp_path):
    seqs = tmp_path / "seqs"
    seqs.mkdir()
    for i in range(200):
        os.link(SEQ, seqs / f"s{i:03d}.npz")
    out = tmp_path / "out"
    # As the console script runs it; an atexit hook shows whether the interpreter's teardown
    # ran (where XLA's and MuJoCo's C++ objects died under their running threads: exit -11 in
    # 2 of 10 tries of the old exit path, Ctrl-C during a cold mjx compile; 134 in the issue).
    script = ("import atexit, sys; atexit.register(lambda: print('TEARDOWN', file=sys.stderr)); "
              "from egophi.sim.cli import main; sys.exit(main())")
    cmd = [sys.executable, "-c", script, "label", "--backend", "reference",
           "--sequence", str(seqs), "--out", str(out), "--no-progress"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not any((out / "labels").glob("s*.npz")) and time.time() < deadline \
            and p.poll() is None:
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "interrupted:" in lines[0] and "of 200 label file(s)" in lines[0]
    assert "pure virtual" not in err and "Traceback" not in err and "TEARDOWN" not in err
    assert not [f for f in (out / "labels").iterdir() if f.name.startswith(".")]


def test_ctrl_c_inside_a_gc_callback_is_not_lost():
    """Python drops an exception raised in a gc callback ("Exception ignored in ..."): a Ctrl-C
    landing in JAX's `_xla_gc_callback` was lost and the command ran on. The handler of the
    console scripts delivers it again once the callback has returned."""
    import gc

    old = signal.getsignal(signal.SIGINT)
    sim_cli.install_sigint_handler()
    fired = []

    def callback(phase, info):  # the main thread's collection only: Python runs the handler
        # there, so one from another thread's collection would land anywhere
        if phase == "start" and not fired and threading.current_thread() is threading.main_thread():
            fired.append(phase)
            signal.raise_signal(signal.SIGINT)
            for _ in range(10_000):  # the Python-level handler runs here, inside the callback
                pass

    gc.callbacks.append(callback)
    try:
        with pytest.raises(KeyboardInterrupt):
            gc.collect()
            gc.callbacks.remove(callback)
            time.sleep(5)  # the interrupt, delivered again, lands here
    finally:
        if callback in gc.callbacks:
            gc.callbacks.remove(callback)
        signal.signal(signal.SIGINT, old)
    assert fired


def test_ctrl_c_inside_a_weakref_callback_is_not_lost():
    """The same for a Ctrl-C that lands while a `WeakKeyDictionary` removes a dead entry (a
    weakref callback: Python drops its exceptions too; seen in the full test run)."""
    import weakref

    class Key:
        pass

    old = signal.getsignal(signal.SIGINT)
    sim_cli.install_sigint_handler()
    table = weakref.WeakKeyDictionary()
    key = Key()
    table[key] = 1
    frames = []
    real = table._remove  # the removal callback of the dictionary's weak references

    def remove(ref):  # a weakref callback frame of the standard library's weakref module
        frames.append(ref)
        signal.raise_signal(signal.SIGINT)
        return real(ref)

    remove.__code__ = remove.__code__.replace(co_filename=weakref.__file__)
    table._remove = remove
    for ref in list(table.data):  # the dictionary's refs call `_remove` through a closure
        table.data.pop(ref)
    table.data[weakref.ref(key, remove)] = 1
    try:
        with pytest.raises(KeyboardInterrupt):
            del key  # the callback runs here, raises the signal, and the handler defers it
            time.sleep(5)  # the interrupt, delivered again, lands here
    finally:
        signal.signal(signal.SIGINT, old)
    assert frames


def test_no_mass_note_once_across_reloads(tmp_path, caplog, monkeypatch):
    from egophi.sim.objects.load import load_object

    monkeypatch.chdir(tmp_path)
    _mesh(tmp_path / "ring.stl", 1.0)
    with caplog.at_level("INFO"):
        obj = load_object("ring.stl")
        load_object(obj.source)  # the reload of a scene or a worker: the resolved path
    assert caplog.text.count("no mass given") == 1


@pytest.mark.slow
def test_readme_mesh_to_labels(tmp_path, capsys):
    """The README's three commands from a user's STL (in mm) to labels (~40 s on 2 cores)."""
    mesh = _mesh(tmp_path / "mug.stl", 1000.0)
    scene, data, labels = tmp_path / "mug_scene", tmp_path / "mug_data", tmp_path / "mug_labels"
    for argv in (("build-scene", "--object", mesh, "--units", "mm", "--out", scene),
                 ("synth", "--object", mesh, "--units", "mm", "--sequences", "3", "--frames",
                  "4", "--iters", "20", "--label-backend", "cpu", "--out", data),
                 ("label", "--scene", scene, "--sequence", data, "--backend", "cpu",
                  "--out", labels)):
        rc, out, err = _sim(capsys, *argv, "--no-progress")
        assert rc == 0, err
    assert "wrote 3 label file(s)" in out
    assert sorted(p.name for p in (labels / "labels").iterdir()) == [
        "mug_0000.npz", "mug_0001.npz", "mug_0002.npz"]


@pytest.mark.slow
def test_ctrl_c_on_synth_with_workers_stops_at_once(tmp_path):
    """A terminal's Ctrl-C reaches the whole process group: the workers ignore it, the main
    process stops them (it used to wait for every queued sequence: 26 s here) and says so."""
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "egophi.sim.cli", "synth", "--object", "cube", "--sequences",
           "6", "--frames", "4", "--iters", "50", "--label-backend", "cpu", "--workers", "2",
           "--out", str(out), "--no-progress"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    deadline = time.time() + 120
    while not list((out / "images").glob("*/*.jpg")) and time.time() < deadline \
            and p.poll() is None:
        time.sleep(0.2)
    os.killpg(p.pid, signal.SIGINT)
    t0 = time.time()
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert time.time() - t0 < 20  # 6 queued sequences took far longer before
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "finished sequence(s)" in lines[0], err
    for _ in range(50):  # the workers and multiprocessing's resource tracker end too
        left = subprocess.run(["pgrep", "-g", str(p.pid)], capture_output=True, text=True).stdout
        if not left.strip():
            break
        time.sleep(0.2)
    assert not left.strip()


def test_ctrl_c_elsewhere_says_what_is_left(capsys, monkeypatch):
    import egophi.sim.commands.info as info

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(info, "run", interrupted)
    rc, _, err = _sim(capsys, "info")
    assert rc == 130 and err.count("\n") == 1
    assert "interrupted: files already written are complete" in err


def test_label_prints_what_it_wrote(tmp_path, capsys):
    out = tmp_path / "out"
    rc, stdout, err = _sim(capsys, "label", "--backend", "reference", "--sequence", SEQ,
                           "--out", out, "--no-progress")
    assert rc == 0, err
    assert f"wrote 1 label file to {out / 'labels'}" in stdout
    seqs = tmp_path / "seqs"
    seqs.mkdir()
    for name in ("a", "b"):
        os.link(SEQ, seqs / f"{name}.npz")
    os.link(out / "labels" / "box_lid_0000.npz", out / "labels" / "a.npz")
    rc, stdout, err = _sim(capsys, "label", "--backend", "reference", "--sequence", seqs,
                           "--out", out, "--no-progress")
    assert rc == 0 and "wrote 1 label file(s)" in stdout and "1 already there, skipped" in stdout


def test_atomic_dir_refuses_a_file_and_takes_dot(tmp_path, monkeypatch):
    from egophi.sim.core.fileio import atomic_dir

    f = tmp_path / "FILE"
    f.write_text("keep me")
    with pytest.raises(InputError, match="this is a file"):
        with atomic_dir(f):
            pass
    assert f.read_text() == "keep me"
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    with atomic_dir(".") as tmp:
        (tmp / "x").write_text("new")
    assert (work / "x").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FILE", "work"]  # no ..tmp-*
