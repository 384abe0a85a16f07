"""`reference` labelling backend: exact float64 labels on the full, undecomposed mesh.

`physics.contact.reference_labels` of every frame: the labels that "error" is measured against.
It needs no scene (CPU, numpy float64, no JAX). `reference_frames` recomputes chosen frames with
it: the fallback of the other backends for the frames their grid cannot certify.
"""

from __future__ import annotations

import time

import numpy as np

from egophi.sim.formats.labels import empty_outputs
from egophi.sim.formats.sequence import SIDES
from egophi.sim.label.driver import Executor, drive
from egophi.sim.label.inputs import hand_inputs, object_pose_inputs
from egophi.sim.physics import contact as _contact


def reference_frames(seq, obj, params, frames, sign_rule: str = "pseudonormal",
                     progress: bool = False) -> dict:
    """Exact float64 labels of some frames of a sequence (`physics.contact.reference_labels`).

    Returns:
      dict of the label arrays (first axis: `frames`), plus `ambiguous` (len(frames),).
    """
    sub = seq.select(np.asarray(frames, np.int64))
    arti, rot, trans = object_pose_inputs(sub)
    posed = obj.pose(arti, rot, trans)
    hands, nv = {}, {}
    for s in SIDES:
        verts, faces, valid = hand_inputs(sub, s)
        nv[s] = 0 if verts is None else verts.shape[1]
        if verts is not None:
            hands[s] = (verts, faces, valid)
    res = _contact.reference_labels(hands, posed, np.asarray(obj.faces, np.int64), params,
                                    progress=progress, sign_rule=sign_rule,
                                    face_rank=obj.face_parts)
    out = empty_outputs(len(frames), nv, obj.verts.shape[0])
    for key in out:
        if key in res:
            out[key][...] = np.asarray(res[key]).astype(out[key].dtype)
    out["ambiguous"] = np.asarray(res["ambiguous"])
    return out


class ReferenceExecutor(Executor):
    """The float64 reference on the full mesh (`physics.contact.reference_labels`) as an executor:
    one dispatch of every frame (the reference shows its own bar)."""

    progress_bar = False

    def __init__(self, seq, params, obj=None, progress: bool = True):
        from egophi.sim.geometry.mesh_check import analyze_object
        from egophi.sim.objects.load import load_object

        self.seq, self.params, self.progress = seq, params, progress
        self.obj = load_object(str(seq.object)) if obj is None else obj
        self.report = analyze_object(self.obj)
        self.num_frames = int(np.asarray(seq.object_arti).reshape(-1).shape[0])
        self.batch = max(1, self.num_frames)
        self.nv, self.valid = {}, {}
        for s in SIDES:  # shapes and flags only: the vertices are read per dispatch
            verts, valid = getattr(seq, f"{s}_verts", None), getattr(seq, f"{s}_valid", None)
            self.nv[s] = 0 if verts is None else int(np.shape(verts)[1])
            self.valid[s] = (np.zeros(self.num_frames, bool) if verts is None
                             else np.ones(self.num_frames, bool) if valid is None
                             else np.asarray(valid, bool).reshape(self.num_frames))
        self.num_object_verts = int(self.obj.verts.shape[0])
        self.seconds = 0.0

    def dispatch(self, lo: int, hi: int, zone) -> dict:
        t0 = time.perf_counter()
        out = reference_frames(self.seq, self.obj, self.params, np.arange(lo, hi),
                               self.report.rule, progress=self.progress)
        self.seconds += time.perf_counter() - t0
        return out

    def meta(self) -> dict:
        return {"device": "cpu", "sign_rule": self.report.rule,
                "mesh_problems": list(self.report.problems),
                "timing": {"reference_s": round(self.seconds, 3)}}


def label_sequence_reference(seq, params, progress=True, obj=None):
    """Exact float64 labels on the full mesh (`label.driver.drive` of a `ReferenceExecutor`).

    Args:
      seq: the sequence; params: `ContactParams`; progress: tqdm bar over frames.
      obj: the `ArticulatedObject` (default: `load_object(seq.object)`).

    Returns:
      (dense label arrays dict, backend meta dict).
    """
    return drive(ReferenceExecutor(seq, params, obj, progress), progress)
