"""`egophi-learn view`: predictions read beside the labels, in the sequence frame, with metrics.

A "perfect prediction" (the labels themselves, written in the camera frame as `predict` writes
them) must come back on top of the labels (vertices and forces in the sequence frame) with
F1 = IoU = 1 and MPV = 0; a perturbed one must not.
"""

from __future__ import annotations

import numpy as np
import pytest

from egophi.learn.cli import main
from egophi.learn.evaluate.view_predictions import PredictionFolder
from egophi.sim.core.fileio import save_npz
from egophi.sim.view.source import open_source


def _write_predictions(data, out, seq: str, shift: float = 0.0) -> int:
    """Write the labels of `seq` as predictions (camera frame); returns the frame count."""
    d = open_source(data).load(seq)
    for i in range(d.num_frames):
        f = d.frame(i)
        w2c = np.linalg.inv(f.cam2world)
        R, t = w2c[:3, :3], w2c[:3, 3]
        pred = {}
        for m in ("left", "right", "object"):
            mesh = f.meshes.get(m)
            V = len(getattr(d.seq, f"{m}_verts")[i]) if m != "object" else len(d.obj.verts)
            if mesh is None:
                pred[f"{m}_verts"] = np.zeros((V, 3))
                pred[f"{m}_contact"], pred[f"{m}_force"] = np.zeros(V), np.zeros((V, 3))
                pred[f"{m}_valid"] = np.asarray(False)
                continue
            verts = mesh.verts @ R.T + t + (np.array([shift, 0.0, 0.0]) if m == "object" else 0.0)
            pred["obj_verts" if m == "object" else f"{m}_verts"] = verts
            pred[f"{m}_contact"] = mesh.contact
            pred[f"{m}_force"] = mesh.force @ R.T
            if m != "object":
                pred[f"{m}_valid"] = np.asarray(True)
        save_npz(out / f"{seq}_{i:05d}.npz", **pred)
    return d.num_frames


@pytest.mark.parametrize("shift", [0.0, 0.01])
def test_predictions_land_on_the_labels(synthetic_dataset, tmp_path, shift):
    data = synthetic_dataset(num_sequences=2, num_frames=6)
    F = _write_predictions(data, tmp_path, "seq01", shift)
    src = open_source(data)
    src.predictor = PredictionFolder(tmp_path, ["seq01"])
    d = src.load("seq01")
    for i in range(F):
        f = d.frame(i)
        assert set(f.predicted) == set(f.meshes)
        for m, truth in f.meshes.items():
            p = f.predicted[m]
            np.testing.assert_allclose(p.force, truth.force, atol=1e-3)
            off = np.linalg.norm(p.verts - truth.verts, axis=1)
            np.testing.assert_allclose(off, shift if m == "object" else 0.0, atol=1e-5)
        text = "\n".join(f.text)
        assert f"MPV {1000 * shift:.1f} mm" in text, text
        for m in f.meshes:
            if f.meshes[m].contact.any():
                assert f"{m}: contact F1 1.00, IoU 1.00" in text, text


def test_cli_exports_predictions_and_rejects_bad_folders(synthetic_dataset, tmp_path, capsys):
    pytest.importorskip("rerun", reason="the 'view' extra is not installed")
    data = synthetic_dataset(num_sequences=2, num_frames=6)
    preds = tmp_path / "pred"
    _write_predictions(data, preds, "seq01")
    out = tmp_path / "p.rrd"
    rc = main(["view", "--dataset", str(data), "--predictions", str(preds), "--split", "test",
               "--export", str(out)])
    assert rc == 0 and out.is_file(), capsys.readouterr().err
    from rerun.chunk import RrdReader

    entities = {c.entity_path for c in RrdReader(str(out)).stream().to_chunks()}
    assert {"/prediction/object", "/world/object"} <= entities
    capsys.readouterr()
    empty = tmp_path / "empty"
    empty.mkdir()
    for folder, want in ((tmp_path / "none", "not found"), (empty, "no predictions")):
        rc = main(["view", "--dataset", str(data), "--predictions", str(folder)])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and want in err[0], err
