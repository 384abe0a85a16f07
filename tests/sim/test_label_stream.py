"""Streamed labelling (`label.compute.label_to_file`, `label.driver.drive(sink=...)`): the same file as
the dense path, in memory bounded by the batch, whatever the number of frames."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from egophi.sim.formats.label_schema import ARRAY_KEYS
from egophi.sim.formats.labels import SparseLabelWriter, read_labels, write_labels
from egophi.sim.label.compute import compute_labels, label_to_file

sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="module")
def golden_case(tmp_path_factory):
    from test_golden_labels import golden_inputs

    return golden_inputs(tmp_path_factory.mktemp("stream"))


@pytest.mark.parametrize("backend", ["reference", "cpu", pytest.param("mjx", marks=pytest.mark.slow)])
def test_streamed_file_equals_the_dense_file(golden_case, backend, tmp_path):
    seq, scene = golden_case
    kw = dict(backend=backend, batch=2, device="cpu", progress=False)
    write_labels(tmp_path / "dense.npz", compute_labels(seq, scene, **kw))
    meta = label_to_file(tmp_path / "stream.npz", seq, scene, **kw)
    a, b = read_labels(tmp_path / "dense.npz"), read_labels(tmp_path / "stream.npz")
    for key in ARRAY_KEYS:
        x, y = getattr(a, key), getattr(b, key)
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), key
    assert meta["num_frames"] == 4 and b.meta["backend"] == backend
    assert a.right_contact.any()


def test_the_writer_refuses_gaps_and_missing_frames(tmp_path):
    from egophi.sim.formats.labels import empty_outputs

    nv = {"left": 3, "right": 0}
    w = SparseLabelWriter(tmp_path / "l.npz", 4, nv, 5)
    w(0, 2, empty_outputs(2, nv, 5))
    with pytest.raises(ValueError, match="out of order"):
        w(3, 4, empty_outputs(1, nv, 5))
    with pytest.raises(ValueError, match="only 2 of 4"):
        w.close({})
    assert not (tmp_path / "l.npz").exists()


_LONG = r"""
import json, sys, tempfile
from pathlib import Path
import numpy as np, trimesh
from egophi.sim.label.compute import compute_labels, label_to_file
from egophi.sim.formats.labels import ARRAY_KEYS, read_labels
from egophi.sim.objects.load import load_object
from egophi.sim.formats.sequence import Sequence

F = int(sys.argv[1])
ico = trimesh.creation.icosphere(subdivisions=1)
obj = load_object("cube")
top = float(obj.verts[:, 2].max())
left = np.repeat((np.asarray(ico.vertices) * 0.01 + [0, 0, top - 0.005])[None], F, 0)
left += np.linspace(-0.01, 0.01, F)[:, None, None] * [1, 0, 0]
valid = np.arange(F) % 10 == 0  # a hand in one frame of ten, pressed 5 mm into the top
seq = Sequence(object="cube", object_arti=np.zeros(F), object_rot=np.zeros((F, 3)),
               object_trans=np.zeros((F, 3)), left_verts=left, right_verts=left + 0.5,
               left_faces=np.asarray(ico.faces), right_faces=np.asarray(ico.faces),
               left_valid=valid, right_valid=valid, name="long")
tmp = Path(tempfile.mkdtemp())
label_to_file(tmp / "warm.npz", seq.select(np.arange(1000)), None, backend="reference",
              progress=False)
def status_kb(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1])

before = status_kb("VmRSS")
with open("/proc/self/clear_refs", "w") as fh:  # reset the peak (VmHWM) to the current RSS
    fh.write("5")
label_to_file(tmp / "long.npz", seq, None, backend="reference", progress=False)
after = status_kb("VmHWM")
lab = read_labels(tmp / "long.npz")
probe = np.r_[0:30, F - 30:F]
ref = compute_labels(seq.select(probe), None, backend="reference", progress=False)
same = all(np.array_equal(getattr(lab, k)[probe], getattr(ref, k)) for k in ARRAY_KEYS)
dense = sum(np.asarray(getattr(lab, k)).nbytes for k in ARRAY_KEYS)
print(json.dumps({"growth_mb": (after - before) / 1024, "dense_mb": dense / 2**20,
                  "same": bool(same), "contacts": int(lab.left_contact.sum())}))
"""


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="needs Linux /proc")
def test_a_100k_frame_sequence_labels_in_bounded_memory():
    """Peak RSS growth (VmHWM, reset before the run) over a streamed 100k-frame run (reference backend, a 42-vertex hand in
    one frame of ten on the cube) stays under GROWTH_MB, a tenth of the dense labels' size; the
    file holds the labels of the dense path (first and last 30 frames checked)."""
    GROWTH_MB = 64
    proc = subprocess.run([sys.executable, "-c", _LONG, "100000"], capture_output=True,
                          text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["same"] and res["contacts"] > 10000
    assert res["dense_mb"] > 10 * GROWTH_MB, res
    assert res["growth_mb"] < GROWTH_MB, res
