"""`bench --peers`: the Open3D and libigl labellers agree with the reference; a missing extra is
one line naming it. The peer tests skip cleanly where the extra `peers` is not installed."""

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

MODULES = {"open3d": "open3d", "libigl": "igl"}


@pytest.mark.parametrize("peer", PEERS)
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


def test_missing_peer_is_one_line(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "igl", None)  # `import igl` now raises ImportError
    with pytest.raises(InputError, match="optional extra 'peers'"):
        require("libigl")
    from egophi.sim.cli import main

    rc = main(["bench", "--backends", "reference", "--peers", "libigl", "--frames", "1",
               "--axes", "none", "--no-progress", "--out", "unused"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "peers" in err[0]
