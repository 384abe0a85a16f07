"""Predictions beside labels in the viewer (`egophi-learn view`): a folder of `predict` outputs
read frame by frame, with per-frame metrics.

A prediction `SEQ_FRAME.npz` (`egophi.learn.evaluate.predict`) holds camera-frame vertices and forces;
they are taken to the sequence frame with the frame's `cam2world` so that they sit beside (or
on) the labels of `egophi.sim.view`. The panel lines per frame use the definitions of
`egophi.learn.model.metrics` (the paper's thresholds: 0.3 for hands, the dynamic one for the
object): contact F1 and IoU, the force magnitude MAE inside the true contact (N), and MPV (mm)
of the predicted object pose.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from egophi.learn.model.metrics import (
    HAND_THRESHOLD,
    contact_scores,
    dynamic_threshold,
    masked_errors,
    mpv_mm,
)
from egophi.sim.core.errors import InputError
from egophi.sim.core.fileio import load_npz
from egophi.sim.formats.label_schema import key_of
from egophi.sim.view.source import MeshFrame

MESHES = ("left", "right", "object")
_NAME = re.compile(r"^(?P<seq>.+)_(?P<frame>\d{5})$")


def _to_world(cam2world: np.ndarray | None, points: np.ndarray, vectors: bool = False) -> np.ndarray:
    p = np.asarray(points, np.float64)
    if cam2world is None:
        return p.astype(np.float32)
    out = p @ cam2world[:3, :3].T + (0.0 if vectors else cam2world[:3, 3])
    return out.astype(np.float32)


def frame_metrics(pred: dict[str, MeshFrame], truth: dict[str, MeshFrame]) -> list[str]:
    """Panel lines comparing one predicted frame with its labels (meshes present in both)."""
    lines = []
    for m in MESHES:
        p, t = pred.get(m), truth.get(m)
        if p is None or t is None or t.contact is None or p.contact is None:
            continue
        thr = HAND_THRESHOLD if m != "object" else dynamic_threshold(p.contact)
        if not np.any(t.contact > 0.5):
            lines.append(f"{m}: no true contact (contact metrics undefined); predicted "
                         f"{int(np.sum(p.contact > thr))} vertices")
            continue
        _, _, f1, iou = contact_scores(p.contact, t.contact, thr)
        mag_p = np.linalg.norm(p.force, axis=-1) if p.force is not None else None
        mag_t = np.linalg.norm(t.force, axis=-1) if t.force is not None else None
        err = masked_errors(mag_p, mag_t, t.contact > 0.5) if mag_p is not None and mag_t is not None else None
        force = f", |F| MAE {err[0]:.1f} N" if err else ""
        lines.append(f"{m}: contact F1 {f1:.2f}, IoU {iou:.2f} (threshold {thr:.2f}){force}")
    if "object" in pred and "object" in truth:
        mpv = float(mpv_mm(pred["object"].verts[None], truth["object"].verts[None])[0])
        lines.append(f"object pose: MPV {mpv:.1f} mm")
    return lines


class PredictionFolder:
    """A `Predictor` (`egophi.sim.view.source`) over the `SEQ_FRAME.npz` files of a folder."""

    def __init__(self, folder: str | os.PathLike, sequences: list[str] | None = None):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError("predictions folder not found", self.folder)
        self.files: dict[tuple[str, int], Path] = {}
        for f in self.folder.glob("*.npz"):
            m = _NAME.match(f.stem)
            if m:
                self.files[(m["seq"], int(m["frame"]))] = f
        if not self.files:
            raise InputError("no predictions (SEQ_FRAME.npz of egophi-learn predict)", self.folder)
        if sequences is not None and not {s for s, _ in self.files} & set(sequences):
            raise InputError(f"no prediction for any sequence of the dataset (have "
                             f"{', '.join(sorted({s for s, _ in self.files})[:4])} ...)", self.folder)

    def sequences(self) -> set[str]:
        return {s for s, _ in self.files}

    def __call__(self, name: str, i: int, truth: dict, cam2world) -> tuple[dict, tuple]:
        path = self.files.get((name, i))
        if path is None:
            return {}, ("no prediction for this frame",)
        z = load_npz(path)
        out = {}
        for m in MESHES:
            t = truth.get(m)
            if t is None or (m != "object" and not bool(z.get(f"{m}_valid", True))):
                continue
            key = "obj_verts" if m == "object" else f"{m}_verts"
            k_contact, k_force = key_of(m, "contact"), key_of(m, "force")
            if key not in z or k_contact not in z:
                return {}, (f"prediction {path.name}: missing key {key} or {k_contact}",)
            verts = _to_world(cam2world, z[key])
            if len(verts) != len(t.verts):
                return {}, (f"prediction {path.name}: {m} has {len(verts)} vertices, the labels "
                            f"{len(t.verts)} (not shown)",)
            force = _to_world(cam2world, z[k_force], vectors=True) if k_force in z else None
            out[m] = MeshFrame(verts, t.faces, contact=np.asarray(z[k_contact], np.float32),
                               force=force)
        return out, tuple(["**prediction** (" + path.name + ")"] + frame_metrics(out, truth))
