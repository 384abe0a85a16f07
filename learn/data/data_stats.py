"""Train-split statistics of a dataset: force scales and contact frequencies per mesh.

They normalize every split alike (paper Sec. 3.3: forces divided by the maximum magnitude per
mesh) and feed the contact prior and the class-balanced losses; checkpoints store them.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field

import numpy as np

from egophi.learn.data.data_reader import CONTACT_KEY, FORCE_KEY, MESHES, DatasetReader
from egophi.sim.core.errors import InputError
from egophi.sim.formats.sequence import SIDES


@dataclass(frozen=True)
class DatasetStats:
    """Train-split statistics, stored in the checkpoint so every split is normalized alike.

    Attributes:
      force_scale: mesh ("left", "right", "object") -> maximum force magnitude, N.
      hand_contact_freq: "left"/"right" -> (V,) per-vertex contact frequency.
      object_contact_freq: object name -> (V_O,) per-vertex contact frequency.
      hand_force_mean: "left"/"right" -> (V,) mean normalized force magnitude per vertex.
      object_force_mean: object name -> (V_O,) mean normalized force magnitude per vertex.
      contact_ratio: "left"/"right"/object name -> fraction of vertex-frames in contact.
      frames: number of train frames the statistics come from.
      rot_mean: (3, 3) chordal mean of the camera-frame object rotations of all train frames
        (the start of the pose refinement with `ModelConfig.rot_prior`; identity in
        statistics that predate it).
    """

    force_scale: dict[str, float]
    hand_contact_freq: dict[str, np.ndarray]
    object_contact_freq: dict[str, np.ndarray]
    hand_force_mean: dict[str, np.ndarray]
    object_force_mean: dict[str, np.ndarray]
    contact_ratio: dict[str, float]
    frames: int
    rot_mean: np.ndarray = field(default_factory=lambda: np.eye(3, dtype=np.float32))

    def contact_freq(self, mesh: str, obj: str, num_verts: int | None = None) -> np.ndarray:
        """(V,) contact frequency of a mesh; `obj` names the object for mesh "object".

        An object unseen in training (test/OOD objects) gets the mean contact ratio of the
        train objects on each of its `num_verts` vertices.
        """
        return self._per_mesh(self.hand_contact_freq, self.object_contact_freq, mesh, obj, num_verts)

    def force_mean(self, mesh: str, obj: str, num_verts: int | None = None) -> np.ndarray:
        """(V,) mean normalized force magnitude of a mesh (see `contact_freq`)."""
        return self._per_mesh(self.hand_force_mean, self.object_force_mean, mesh, obj, num_verts)

    def typical_force(self, mesh: str, obj: str, num_verts: int | None = None) -> float:
        """Mean normalized force magnitude per contact vertex-frame of a mesh:
        `sum_v force_mean / sum_v contact_freq` (the scale of `ModelConfig.force_prior`)."""
        freq = float(np.sum(self.contact_freq(mesh, obj, num_verts)))
        mean = float(np.sum(self.force_mean(mesh, obj, num_verts)))
        return mean / freq if freq > 0 and mean > 0 else 1e-2

    def ratio(self, mesh: str, obj: str) -> float:
        """Fraction of vertex-frames in contact of a mesh (object: of that object, or the mean
        over the train objects for an unseen one)."""
        if mesh != "object":
            return float(self.contact_ratio[mesh])
        if obj in self.object_contact_freq:
            return float(self.contact_ratio[obj])
        return float(np.mean([self.contact_ratio[o] for o in self.object_contact_freq]))

    def _per_mesh(self, hands, objects, mesh, obj, num_verts):
        if mesh != "object":
            return hands[mesh]
        if obj in objects and (num_verts is None or len(objects[obj]) == num_verts):
            return objects[obj]
        if num_verts is None:
            raise ValueError(f"object {obj!r} is not in the train statistics; pass num_verts")
        mean = float(np.mean([a.mean() for a in objects.values()]))
        return np.full(num_verts, mean, np.float32)

    def to_json(self) -> dict:
        """A JSON-able dict (arrays as lists) for checkpoints."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, dict):
                v = {k: np.asarray(a).tolist() for k, a in v.items()}
            out[f.name] = v.tolist() if isinstance(v, np.ndarray) else v
        return out

    @classmethod
    def from_json(cls, raw: dict) -> DatasetStats:
        """Inverse of `to_json`."""
        arrays = ("hand_contact_freq", "object_contact_freq", "hand_force_mean", "object_force_mean")
        kw = {k: {n: np.asarray(a, np.float32) for n, a in raw[k].items()} for k in arrays}
        return cls(force_scale={k: float(v) for k, v in raw["force_scale"].items()},
                   contact_ratio={k: float(v) for k, v in raw["contact_ratio"].items()},
                   frames=int(raw["frames"]),
                   rot_mean=np.asarray(raw.get("rot_mean", np.eye(3)), np.float32).reshape(3, 3),
                   **kw)


def chordal_mean(rotations: np.ndarray) -> np.ndarray:
    """(N,3,3) rotations -> (3,3) their chordal L2 mean (the rotation nearest to their sum)."""
    u, _, vt = np.linalg.svd(np.asarray(rotations, np.float64).sum(axis=0))
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return (u @ np.diag([1.0, 1.0, d]) @ vt).astype(np.float32)


def compute_stats(root: str | os.PathLike, split: str = "train") -> DatasetStats:
    """Force scales and contact statistics of a split (the train split by default).

    Args:
      root: dataset directory.
      split: the split to measure.

    Returns:
      The statistics; a mesh that never receives force gets scale 1 N (avoids 0/0).
    """
    from tqdm import tqdm

    ds = DatasetReader(root)
    per_seq, rot_sum = [], np.zeros((3, 3))
    for seq in tqdm(ds.info.sequences(split), desc="train statistics", disable=None, leave=False):
        s = ds._sequence(seq)
        lab = ds._label(seq)
        frames = np.asarray(ds.info.frames.get(seq, range(len(s["object_arti"]))), np.int64)
        per_seq.append((s["object_name"], {k: v[frames] for k, v in lab.items()}))
        rot_sum += s["obj_rot"][frames].sum(axis=0)
        ds._labels.pop(seq)  # keep only the selected frames
    if not per_seq:
        raise InputError(f"split {split!r} has no sequences", ds.layout.info_path)
    mags = {m: [np.linalg.norm(lab[FORCE_KEY[m]], axis=-1) for _, lab in per_seq] for m in MESHES}
    scale = {m: float(max(a.max(initial=0.0) for a in mags[m])) or 1.0 for m in MESHES}
    hand_freq, hand_mean, ratio = {}, {}, {}
    for side in SIDES:
        try:
            contact = np.concatenate([lab[CONTACT_KEY[side]] for _, lab in per_seq])
            mag = np.concatenate(mags[side])
        except ValueError:
            raise InputError(f"{side} hand vertex count differs between {split} sequences") from None
        hand_freq[side] = contact.mean(0).astype(np.float32)
        hand_mean[side] = (mag.mean(0) / scale[side]).astype(np.float32)
        ratio[side] = float(contact.mean())
    obj_freq, obj_mean = {}, {}
    for name in dict.fromkeys(n for n, _ in per_seq):
        idx = [i for i, (n, _) in enumerate(per_seq) if n == name]
        contact = np.concatenate([per_seq[i][1][CONTACT_KEY["object"]] for i in idx])
        obj_freq[name] = contact.mean(0).astype(np.float32)
        obj_mean[name] = (np.concatenate([mags["object"][i] for i in idx]).mean(0) / scale["object"]).astype(np.float32)
        ratio[name] = float(contact.mean())
    frames = sum(len(lab[FORCE_KEY["left"]]) for _, lab in per_seq)
    return DatasetStats(scale, hand_freq, obj_freq, hand_mean, obj_mean, ratio, frames,
                        chordal_mean(rot_sum[None]))
