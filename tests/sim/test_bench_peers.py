"""`bench --peers`: the Open3D, libigl and brute-force JAX labellers agree with the reference; a
missing extra is one line naming it. The Open3D / libigl tests skip cleanly where the extra
`peers` is not installed; jax-brute always runs (on the CPU here)."""

from __future__ import annotations

import sys

import pytest

from egophi.sim.bench.core import run_reference
from egophi.sim.bench.frames import make_frames
from egophi.sim.bench.metrics import label_errors
from egophi.sim.bench.peers import PEERS, peer_labels, require
from egophi.sim.core.errors import InputError
from egophi.sim.objects.load import load_object
from egophi.sim.physics.contact import ContactParams

MODULES = {"mujoco": "mujoco", "open3d": "open3d", "libigl": "igl", "jax-brute": "jax"}
CPU_PEERS = [p for p in PEERS if p not in ("jax-brute", "mujoco")]  # mujoco: test_bench


@pytest.mark.parametrize("peer", CPU_PEERS)
def test_peer_matches_reference(peer):
    pytest.importorskip(MODULES[peer])
    params = ContactParams()
    frames = make_frames(load_object("box_lid"), 3, seed=4, hand_verts=778)
    ref = run_reference(frames, params)
    err = label_errors(peer_labels(peer, frames, params), ref, params.delta, params.tau,
                       params.spring_constant)
    assert err.hand_f1 == 1.0
    assert err.depth_max_mm <= (1e-5 if peer == "open3d" else 1e-9)  # Open3D: float32
    assert err.object_f1 >= 0.99  # Open3D's ray-parity sign of the hands differs at grazing rays


def test_the_mujoco_peer_labels_on_a_scene():
    frames = make_frames(load_object("cube"), 1, seed=0)
    with pytest.raises(InputError, match="labels on a scene"):
        peer_labels("mujoco", frames, ContactParams())


def test_missing_peer_is_one_line(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "igl", None)  # `import igl` now raises ImportError
    from egophi.sim.core import devices

    monkeypatch.setattr(devices, "_nvidia_smi", lambda: ["a GPU JAX does not see"])
    with pytest.raises(InputError, match="optional extra 'peers'"):
        require("libigl")
    from egophi.sim.cli import main

    rc = main(["bench", "--backends", "reference", "--peers", "libigl", "--frames", "1",
               "--axes", "none", "--no-progress", "--out", "unused"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "peers" in err[0]


def test_jax_brute_matches_reference():
    """Every label of the brute-force kernel (float32) within float32 noise of the reference,
    on box_lid's bench frames in chunks of two frames (the last one padded)."""
    import numpy as np

    from egophi.sim.bench.brute import brute_labels

    params = ContactParams()
    frames = make_frames(load_object("box_lid"), 3, seed=4)
    ref = run_reference(frames, params)
    run = brute_labels(frames, params, batch=2, memory_budget=1 << 40)
    assert run.chunk == 2 and run.device.platform == "cpu"
    err = label_errors(run.labels, ref, params.delta, params.tau, params.spring_constant)
    assert err.hand_f1 == 1.0 and err.object_f1 == 1.0 and err.num_contact > 0
    assert err.depth_max_mm <= 1e-4 and err.force_rel_p99 <= 1e-4
    f = run.labels["object_force"]
    assert np.abs(f - ref["object_force"]).max() <= 1e-3 * np.abs(ref["object_force"]).max()


def test_jax_brute_chunk_fits_the_budget():
    """The chunk shrinks to what XLA's memory analysis says fits (one recompile), down to one
    frame; a chunk that fits is compiled once."""
    import numpy as np

    from egophi.sim.bench.brute import _compiled_chunk

    class Fn:  # stands in for the jitted labeller: 100 bytes per frame
        def __init__(self):
            self.sizes = []

        def lower(self, *args):
            n = len(args[0])
            self.sizes.append(n)
            mem = type("M", (), dict(temp_size_in_bytes=100 * n, output_size_in_bytes=0,
                                     argument_size_in_bytes=0))
            return type("L", (), dict(compile=lambda s: type(
                "C", (), dict(memory_analysis=lambda s: mem))()))()

    host = (np.zeros((5, 2, 3)),)
    for budget, sizes in ((1000, [8]), (250, [8, 2]), (1, [8, 1])):
        fn = Fn()
        assert _compiled_chunk(fn, host, None, 8, budget)[1] == sizes[-1]
        assert fn.sizes == sizes


def test_jax_brute_in_bench(tmp_path, monkeypatch, capsys):
    """`bench --peers jax-brute`: a row with its device and errors against the reference; the
    device line, and the warning where nvidia-smi lists a GPU that JAX does not see."""
    import json

    from egophi.sim.cli import main
    from egophi.sim.core import devices

    monkeypatch.setattr(devices, "_nvidia_smi", lambda: ["NVIDIA H100 80GB HBM3"])

    rc = main(["bench", "--object", "cube", "--backends", "reference", "--peers", "jax-brute",
               "--frames", "2",
               "--batches", "2", "--repeats", "1", "--axes", "none", "--no-progress",
               "--out", str(tmp_path / "b")])
    assert rc == 0
    out, err = capsys.readouterr()
    assert [x for x in out.splitlines() if x.startswith("device:")][0].startswith(
        "device: cpu (") and "[reference jax-brute]" in out
    warn = [x for x in out.splitlines() if x.startswith("warning:")]
    assert len(warn) == 1 and "JAX sees none" in warn[0] and "warning" not in err
    doc = json.loads((tmp_path / "b" / "bench.json").read_text())
    row = next(p for p in doc["points"] if p["setting"]["backend"] == "jax-brute")
    assert row["frames_per_s"] > 0 and row["note"].startswith("device=cpu")
    assert row["errors"]["hand_f1"] == 1.0 and row["errors"]["depth_max_mm"] <= 1e-4


def test_peers_without_names_run_the_installed_ones(monkeypatch, capsys):
    """`--peers` with no names: every peer whose module imports (jax-brute always), one note
    naming the others."""
    from egophi.sim.bench import peers
    from egophi.sim.commands.bench import PEERS as CLI_PEERS
    from egophi.sim.commands.bench import _peers

    assert CLI_PEERS == PEERS  # the parser's light copy
    monkeypatch.setitem(sys.modules, "open3d", None)
    assert "jax-brute" in peers.installed() and "open3d" not in peers.installed()
    assert "open3d" not in _peers([]) and "jax-brute" in _peers([])
    assert "open3d" in capsys.readouterr().out
    assert _peers(["libigl", "libigl"]) == ("libigl",)
