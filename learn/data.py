"""Dataset over the learning layout (DESIGN.md, "Learning dataset") and the training batch.

A sample is one (sequence, frame) of a split. Its image is resized to 224 x 224 (the ViT input;
another side with `input_size`)
with the intrinsics rescaled to match, hands and object are brought into the camera frame, and
forces are normalized by the train split's maximum magnitude per mesh (paper, Sec. 3.3:
"we normalize the simulated forces by the maximum force magnitude observed across the dataset
for the left hand, right hand, and object"). Batches hold one object (the mesh edges of a batch
are shared), which `ObjectBatchSampler` guarantees, as the reference's `SameObjectBatchSampler`.

Batch (the model's input contract; B samples, VL/VR/VO vertices):
  image          (B,3,224,224) float32  ImageNet-normalized RGB
  K              (B,3,3)       float32  intrinsics in 224-px coordinates
  box            (B,4)         float32  object box x0, y0, x1, y1 in 224 px, enlarged by 10%
  left_verts     (B,VL,3)      float32  camera frame, m (right_verts alike)
  left_valid     (B,)          bool     (right_valid alike)
  obj_template   (B,VO,3)      float32  object frame at the frame's articulation, m
  edges          {"left","right","object"} -> (2,E) int64, both directions, shared by the batch
  obj_rot        (B,3,3), obj_trans (B,3), obj_verts (B,VO,3)   targets, camera frame
  {m}_contact    (B,V) float32; {m}_force (B,V,3) normalized; {m}_force_mag (B,V);
  {m}_force_dir  (B,V,3) unit or 0                                for m in MESHES
  stats          {"contact_freq": {m: (V,)}, "contact_ratio": {m: float}} (train split; also
                 as top-level `contact_freq` / `contact_ratio`)
  force_scale    {m: float}, newtons per normalized unit
  meta           list of (seq, frame); object: the object name
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from egophi.sim.camera import project
from egophi.sim.camera import scale_intrinsics as rescale_intrinsics
from egophi.sim.dataset import SPLITS, DatasetInfo, DatasetLayout, read_dataset_info
from egophi.sim.errors import InputError
from egophi.sim.rotation import axis_angle_to_matrix
from egophi.sim.sequence import SIDES

MESHES = ("left", "right", "object")
INPUT_SIZE = 224
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
MIN_DEPTH = 1e-9  # m: projected depths are clamped to this (points behind the camera land off-image)
_SEQUENCE_KEYS = ("object", "object_arti", "object_rot", "object_trans", "left_verts",
                  "right_verts", "left_faces", "right_faces", "left_valid", "right_valid", "K",
                  "image_size", "world2cam")
_LABEL_KEYS = ("left_force", "right_force", "left_contact", "right_contact", "object_force",
               "object_contact")


# ---------------------------------------------------------------------------------------------
# Geometry kernels (pure numpy; rotation, projection and the intrinsics of a resized image are
# egophi.sim's). Pixel coordinates follow OpenCV: pixel (i, j) has its centre at integer
# coordinates, so a continuous image coordinate (edges of pixels) is `u + 0.5`; boxes are given in
# continuous coordinates (x1, y1 exclusive, as the reference's `extract_2d_bboxes`).


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """(T,3) triangles -> (2,E) int64 unique undirected edges, each listed in both directions."""
    faces = np.asarray(faces, np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    return np.ascontiguousarray(np.concatenate([e, e[:, ::-1]]).T)


def box_from_mask(mask: np.ndarray) -> np.ndarray | None:
    """(H,W) bool mask -> (4,) box x0, y0, x1, y1 (x1, y1 exclusive), or None if empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float64)


def box_from_points(uv: np.ndarray) -> np.ndarray:
    """(N,2) pixel coordinates -> (4,) box x0, y0, x1, y1 in continuous coordinates."""
    uv = np.asarray(uv, np.float64) + 0.5
    return np.concatenate([uv.min(0), uv.max(0)])


def scale_box(box: np.ndarray, size_from, size_to) -> np.ndarray:
    """A box in an image of `size_from` (W, H) mapped to an image of `size_to`."""
    s = np.asarray(size_to, np.float64) / np.asarray(size_from, np.float64)
    return np.asarray(box, np.float64) * np.tile(s, 2)


def enlarge_box(box: np.ndarray, factor: float, size) -> np.ndarray:
    """Scale a box about its centre by `factor` and clip it to an image of `size` (W, H)."""
    box = np.asarray(box, np.float64)
    centre, half = (box[:2] + box[2:]) / 2, (box[2:] - box[:2]) / 2 * factor
    lo = np.clip(centre - half, 0, np.asarray(size, np.float64))
    hi = np.clip(centre + half, 0, np.asarray(size, np.float64))
    return np.concatenate([lo, hi])


def force_targets(force: np.ndarray, scale: float):
    """(V,3) forces in N -> normalized (V,3) force, (V,) magnitude, (V,3) unit direction (0 if none)."""
    f = np.asarray(force, np.float32) / np.float32(scale)
    mag = np.linalg.norm(f, axis=-1)
    direction = np.where(mag[:, None] > 0, f / np.maximum(mag, 1e-12)[:, None], 0.0).astype(np.float32)
    return f, mag.astype(np.float32), direction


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
    """

    force_scale: dict[str, float]
    hand_contact_freq: dict[str, np.ndarray]
    object_contact_freq: dict[str, np.ndarray]
    hand_force_mean: dict[str, np.ndarray]
    object_force_mean: dict[str, np.ndarray]
    contact_ratio: dict[str, float]
    frames: int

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
            out[f.name] = {k: np.asarray(a).tolist() for k, a in v.items()} if isinstance(v, dict) else v
        return out

    @classmethod
    def from_json(cls, raw: dict) -> DatasetStats:
        """Inverse of `to_json`."""
        arrays = ("hand_contact_freq", "object_contact_freq", "hand_force_mean", "object_force_mean")
        kw = {k: {n: np.asarray(a, np.float32) for n, a in raw[k].items()} for k in arrays}
        return cls(force_scale={k: float(v) for k, v in raw["force_scale"].items()},
                   contact_ratio={k: float(v) for k, v in raw["contact_ratio"].items()},
                   frames=int(raw["frames"]), **kw)


# ---------------------------------------------------------------------------------------------
# Readers (the sim's readers when present; the DESIGN.md keys straight from the npz otherwise)


def read_sequence_arrays(path: Path) -> dict[str, np.ndarray]:
    """The DESIGN.md sequence keys of one sequence file, as numpy arrays."""
    from egophi.sim.sequence import read_sequence

    seq = read_sequence(path)
    raw = {k: getattr(seq, k) for k in _SEQUENCE_KEYS if getattr(seq, k, None) is not None}
    missing = [k for k in _SEQUENCE_KEYS[:8] if k not in raw]
    if missing:
        raise InputError(f"sequence file lacks {missing}", path)
    return {k: np.asarray(v) for k, v in raw.items()}


def read_label_arrays(path: Path) -> dict[str, np.ndarray]:
    """The dense DESIGN.md label arrays of one label file."""
    if not path.is_file():
        raise InputError("frames have no labels (label file not found)", path)
    from egophi.sim.labels import read_labels

    lab = read_labels(path)
    raw = {k: getattr(lab, k) for k in _LABEL_KEYS if getattr(lab, k, None) is not None}
    missing = [k for k in _LABEL_KEYS if k not in raw]
    if missing:
        raise InputError(f"label file lacks {missing}", path)
    return {k: np.asarray(raw[k]) for k in _LABEL_KEYS}


def load_object_template(ref: str):
    """The object template named by `ref` (`egophi.sim.objects.load_object`)."""
    from egophi.sim.objects import load_object

    return load_object(ref)


def template_at(obj, arti: float) -> np.ndarray:
    """(V_O,3) template vertices of `obj` at articulation `arti`, object frame."""
    z = np.zeros((1, 3))
    return np.asarray(obj.pose(np.array([arti], np.float64), z, z)[0], np.float64)


def load_rgb(path: Path) -> np.ndarray:
    """(H,W,3) uint8 RGB image decoded with PIL; `InputError` if it is not an image."""
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise InputError("image not found", path)
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise InputError(f"not a readable image ({type(e).__name__})", path) from None


def image_tensor(rgb: np.ndarray, size: int = INPUT_SIZE) -> np.ndarray:
    """(H,W,3) uint8 -> (3,size,size) float32, bilinear resize and ImageNet normalization."""
    from PIL import Image

    im = Image.fromarray(rgb).resize((size, size), Image.BILINEAR)
    x = (np.asarray(im, np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1))


# ---------------------------------------------------------------------------------------------
# The dataset


class _LRU(OrderedDict):
    """A dict that keeps its `size` most recently used entries."""

    def __init__(self, size: int = 32):  # a default, so that pickling (spawned workers) works
        super().__init__()
        self.size = size

    def get_or(self, key, make):
        if key in self:
            self.move_to_end(key)
            return self[key]
        value = self[key] = make()
        while len(self) > self.size:
            self.popitem(last=False)
        return value


class DatasetReader:
    """Cached readers of one dataset directory: sequences (camera frame), labels, objects.

    Sequences and labels are kept in least-recently-used caches of `cache_sequences` entries
    (dense labels of a long ARCTIC sequence are hundreds of MB; the whole dataset is ~20 GB).

    Args:
      root: dataset directory.
      cache_sequences: sequences (and label files) held in memory per process.

    Raises:
      InputError: not a dataset directory.
    """

    def __init__(self, root: str | os.PathLike, cache_sequences: int = 32):
        self.root = Path(root)
        self.layout = DatasetLayout(self.root)
        self.info: DatasetInfo = read_dataset_info(self.root)
        self._seqs = _LRU(cache_sequences)
        self._labels = _LRU(cache_sequences)
        self._objects: dict[str, object] = {}
        self._object_edges: dict[str, np.ndarray] = {}

    def _sequence(self, seq: str) -> dict:
        def read():
            path = self.layout.sequence(seq)
            if not path.is_file():
                raise InputError("sequence file not found", path)
            return _camera_frame_sequence(read_sequence_arrays(path), self.info, path)

        return self._seqs.get_or(seq, read)

    def _label(self, seq: str) -> dict:
        return self._labels.get_or(seq, lambda: read_label_arrays(self.layout.labels(seq)))

    def object(self, name: str):
        """The loaded template of an object of this dataset."""
        if name not in self._objects:
            self._objects[name] = load_object_template(self.layout.resolve_object(self.info, name))
        return self._objects[name]

    def faces(self, seq: str) -> dict[str, np.ndarray]:
        """{"left","right","object"} -> (T,3) int64 faces of a sequence's meshes."""
        arrays = self._sequence(seq)
        return {"left": arrays["left_faces"], "right": arrays["right_faces"],
                "object": np.asarray(self.object(arrays["object_name"]).faces, np.int64)}

    def edges(self, seq: str) -> dict[str, np.ndarray]:
        """{"left","right","object"} -> (2,E) int64 edges of a sequence's meshes."""
        arrays = self._sequence(seq)
        name = arrays["object_name"]
        if name not in self._object_edges:
            self._object_edges[name] = mesh_edges(np.asarray(self.object(name).faces))
        return {"left": arrays["left_edges"], "right": arrays["right_edges"],
                "object": self._object_edges[name]}


class EgoPHIDataset(DatasetReader, Dataset):
    """Frames of one split of a dataset directory.

    Sequences and labels are read lazily and cached per process (each DataLoader worker holds
    the sequences it touched).

    Args:
      root: dataset directory.
      split: "train", "val", "test" or "ood".
      stats: train statistics; computed from this dataset's train split when None.
      frames: optional sequence -> frame indices, overriding `dataset.json`'s `frames`.
      cache_sequences: sequences (and label files) held in memory per process.
      input_size: side of the square model input, pixels (`ModelConfig.image_size`); `K` and
        `box` are in these pixels.
      stride: keep every `stride`-th selected frame of each sequence (evaluation subsampling).

    Raises:
      InputError: no such split, a missing sequence or label file, frames out of range.
    """

    def __init__(self, root: str | os.PathLike, split: str, stats: DatasetStats | None = None,
                 frames: dict[str, list[int]] | None = None, cache_sequences: int = 32,
                 input_size: int = INPUT_SIZE, stride: int = 1):
        super().__init__(root, cache_sequences)
        if stride < 1:
            raise InputError(f"frame stride must be >= 1, got {stride}")
        self.input_size = int(input_size)
        if split not in self.info.splits:
            raise InputError(f"dataset has no split {split!r} (have {sorted(self.info.splits)}; "
                             f"known splits {list(SPLITS)})", self.layout.info_path)
        self.split = split
        self.index: list[tuple[str, int]] = []
        self.object_of: list[str] = []
        frames = self.info.frames if frames is None else frames
        for seq in self.info.sequences(split):
            arrays = self._sequence(seq)
            n = len(arrays["object_arti"])
            lab = self._label(seq)
            n_lab = len(lab["left_force"])
            chosen = list(frames.get(seq, range(n)))[::stride]
            bad = [f for f in chosen if not 0 <= f < n]
            if bad:
                raise InputError(f"frames {bad[:5]} out of range (sequence has {n})", self.layout.sequence(seq))
            unlabelled = [f for f in chosen if f >= n_lab]
            if unlabelled:
                raise InputError(f"frames {unlabelled[:5]} have no labels (label file has {n_lab} frames)",
                                 self.layout.labels(seq))
            missing = next((p for f in chosen if not (p := self.layout.image(seq, f)).is_file()), None)
            if missing is not None:
                raise InputError("image not found", missing)
            self.index += [(seq, int(f)) for f in chosen]
            self.object_of += [arrays["object_name"]] * len(chosen)
        if not self.index:
            raise InputError(f"split {split!r} has no frames", self.layout.info_path)
        self.stats = stats if stats is not None else compute_stats(self.root)

    def __len__(self) -> int:
        return len(self.index)

    def frame_contact_counts(self) -> np.ndarray:
        """(N,) number of GT hand contact vertices of every frame (for balanced sampling)."""
        counts = np.zeros(len(self.index), np.int64)
        for i, (s, f) in enumerate(self.index):  # index is grouped by sequence: one read each
            lab = self._label(s)
            counts[i] = int(lab["left_contact"][f].sum() + lab["right_contact"][f].sum())
        return counts

    # --- samples ---

    def __getitem__(self, i: int) -> dict:
        seq, frame = self.index[i]
        s = self._sequence(seq)
        lab = self._label(seq)
        name = s["object_name"]
        rgb = load_rgb(self.layout.image(seq, frame))
        size = self.input_size
        K224 = rescale_intrinsics(s["K"], s["image_size"], (size, size))
        template = template_at(self.object(name), float(s["object_arti"][frame]))
        obj_rot, obj_trans = s["obj_rot"][frame], s["obj_trans"][frame]
        obj_verts = template @ obj_rot.T + obj_trans
        box = self._box(seq, frame, s, obj_verts)
        sample = {
            "image": image_tensor(rgb, size),
            "K": K224.astype(np.float32),
            "box": box.astype(np.float32),
            "obj_template": template.astype(np.float32),
            "obj_rot": obj_rot.astype(np.float32),
            "obj_trans": obj_trans.astype(np.float32),
            "obj_verts": obj_verts.astype(np.float32),
            "meta": (seq, frame),
            "object": name,
        }
        for side in SIDES:
            sample[f"{side}_verts"] = s[f"{side}_verts"][frame].astype(np.float32)
            sample[f"{side}_valid"] = bool(s[f"{side}_valid"][frame])
        for m in MESHES:
            targets = force_targets(lab[f"{m}_force"][frame], self.stats.force_scale[m])
            sample[f"{m}_contact"] = lab[f"{m}_contact"][frame].astype(np.float32)
            sample[f"{m}_force"], sample[f"{m}_force_mag"], sample[f"{m}_force_dir"] = targets
        return sample

    def _box(self, seq, frame, s, obj_verts) -> np.ndarray:
        size = (self.input_size, self.input_size)
        mask_path = self.layout.mask(seq, frame)
        box = None
        if mask_path.is_file():
            mask = load_rgb(mask_path)[..., 0] > 127
            box = box_from_mask(mask)
            if box is not None:  # mask pixels may differ from image_size (stored resized)
                return enlarge_box(scale_box(box, mask.shape[::-1], size), 1.1, size)
        box = box_from_points(project(obj_verts, s["K"], MIN_DEPTH))
        return enlarge_box(scale_box(box, s["image_size"], size), 1.1, size)

    def collate(self, samples: list[dict]) -> dict:
        """Stack samples of ONE object into a batch (see the module docstring)."""
        names = {x["object"] for x in samples}
        if len(names) != 1:
            raise ValueError(f"a batch must hold one object, got {sorted(names)}; use ObjectBatchSampler")
        name = names.pop()
        batch = {}
        for key, value in samples[0].items():
            if key in ("meta", "object"):
                continue
            if isinstance(value, bool):
                batch[key] = torch.tensor([x[key] for x in samples], dtype=torch.bool)
            else:
                batch[key] = torch.from_numpy(np.stack([x[key] for x in samples]))
        batch["meta"] = [x["meta"] for x in samples]
        batch["object"] = name
        batch["edges"] = {m: torch.from_numpy(e) for m, e in self.edges(samples[0]["meta"][0]).items()}
        batch["stats"] = batch_stats(self.stats, name, batch["obj_template"].shape[1])
        # Also at the top level, where egophi.learn.losses reads them.
        batch["contact_freq"], batch["contact_ratio"] = batch["stats"]["contact_freq"], batch["stats"]["contact_ratio"]
        batch["force_typical"] = batch["stats"]["force_typical"]
        batch["force_scale"] = dict(self.stats.force_scale)
        return batch


def batch_stats(stats: DatasetStats, obj: str, num_verts: int) -> dict:
    """The batch's `stats` entry for object `obj` of `num_verts` vertices."""
    return {
        "contact_freq": {m: torch.from_numpy(np.asarray(stats.contact_freq(m, obj, num_verts), np.float32))
                         for m in MESHES},
        "contact_ratio": {m: stats.ratio(m, obj) for m in MESHES},
        "force_typical": {m: stats.typical_force(m, obj, num_verts) for m in MESHES},
    }


def _camera_frame_sequence(raw: dict, info: DatasetInfo, path: Path) -> dict:
    """Bring a sequence's hands and object pose into the camera frame (world2cam when given)."""
    F = len(raw["object_arti"])
    K = raw.get("K", info.K)
    size = raw.get("image_size", info.image_size)
    if K is None or size is None:
        raise InputError("no intrinsics: neither the sequence nor dataset.json has K and image_size", path)
    out = {"object_name": str(raw["object"]), "object_arti": np.asarray(raw["object_arti"], np.float64),
           "K": np.asarray(K, np.float64).reshape(3, 3), "image_size": np.asarray(size, np.float64).reshape(2)}
    rot = axis_angle_to_matrix(np.asarray(raw["object_rot"], np.float64))
    trans = np.asarray(raw["object_trans"], np.float64)
    hands = {s: np.asarray(raw[f"{s}_verts"], np.float64) for s in SIDES}
    w2c = raw.get("world2cam")
    if w2c is not None:
        w2c = np.asarray(w2c, np.float64)
        if w2c.shape != (F, 4, 4):
            raise InputError(f"world2cam has shape {w2c.shape}, expected {(F, 4, 4)}", path)
        r, t = w2c[:, :3, :3], w2c[:, :3, 3]
        rot = r @ rot
        trans = np.einsum("fij,fj->fi", r, trans) + t
        hands = {s: np.einsum("fij,fvj->fvi", r, v) + t[:, None] for s, v in hands.items()}
    out["obj_rot"], out["obj_trans"] = rot, trans
    for s in SIDES:
        if len(hands[s]) != F:
            raise InputError(f"{s}_verts has {len(hands[s])} frames, expected {F}", path)
        out[f"{s}_verts"] = hands[s].astype(np.float32)  # float32 in the cache: half the memory
        valid = raw.get(f"{s}_valid")
        out[f"{s}_valid"] = np.ones(F, bool) if valid is None else np.asarray(valid, bool)
        out[f"{s}_faces"] = np.asarray(raw[f"{s}_faces"], np.int64)
        out[f"{s}_edges"] = mesh_edges(out[f"{s}_faces"])
    return out


# ---------------------------------------------------------------------------------------------
# Statistics, sampling, loaders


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
    per_seq = []
    for seq in tqdm(ds.info.sequences(split), desc="train statistics", disable=None, leave=False):
        s = ds._sequence(seq)
        lab = ds._label(seq)
        frames = np.asarray(ds.info.frames.get(seq, range(len(s["object_arti"]))), np.int64)
        per_seq.append((s["object_name"], {k: v[frames] for k, v in lab.items()}))
        ds._labels.pop(seq)  # keep only the selected frames
    if not per_seq:
        raise InputError(f"split {split!r} has no sequences", ds.layout.info_path)
    mags = {m: [np.linalg.norm(lab[f"{m}_force"], axis=-1) for _, lab in per_seq] for m in MESHES}
    scale = {m: float(max(a.max(initial=0.0) for a in mags[m])) or 1.0 for m in MESHES}
    hand_freq, hand_mean, ratio = {}, {}, {}
    for side in SIDES:
        try:
            contact = np.concatenate([lab[f"{side}_contact"] for _, lab in per_seq])
            mag = np.concatenate(mags[side])
        except ValueError:
            raise InputError(f"{side} hand vertex count differs between {split} sequences") from None
        hand_freq[side] = contact.mean(0).astype(np.float32)
        hand_mean[side] = (mag.mean(0) / scale[side]).astype(np.float32)
        ratio[side] = float(contact.mean())
    obj_freq, obj_mean = {}, {}
    for name in dict.fromkeys(n for n, _ in per_seq):
        idx = [i for i, (n, _) in enumerate(per_seq) if n == name]
        contact = np.concatenate([per_seq[i][1]["object_contact"] for i in idx])
        obj_freq[name] = contact.mean(0).astype(np.float32)
        obj_mean[name] = (np.concatenate([mags["object"][i] for i in idx]).mean(0) / scale["object"]).astype(np.float32)
        ratio[name] = float(contact.mean())
    frames = sum(len(lab["left_force"]) for _, lab in per_seq)
    return DatasetStats(scale, hand_freq, obj_freq, hand_mean, obj_mean, ratio, frames)


class ObjectBatchSampler(Sampler[list[int]]):
    """Batches of frames that share one object, reshuffled per epoch from (seed, epoch).

    Args:
      objects: (N,) object name of every dataset index.
      batch_size: frames per batch.
      shuffle: shuffle frames within each object and the order of the batches.
      seed: base seed; epoch e draws from `seed + e`, so a resumed run replays the same order.
      weights: optional (N,) sampling weights; then each epoch draws each object's frames with
        replacement in proportion to them (balanced contact sampling).
    """

    def __init__(self, objects: list[str], batch_size: int, shuffle: bool = True, seed: int = 0,
                 weights: np.ndarray | None = None):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.groups: dict[str, np.ndarray] = {}
        for name in dict.fromkeys(objects):
            self.groups[name] = np.array([i for i, n in enumerate(objects) if n == name])
        self.batch_size, self.shuffle, self.seed = batch_size, shuffle, seed
        self.weights = None if weights is None else np.asarray(weights, np.float64)
        self.epoch, self.skip = 0, 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        """Select the epoch's order; `skip` drops its first batches (resuming mid-epoch)."""
        self.epoch, self.skip = epoch, skip

    def batches(self) -> list[list[int]]:
        """All batches of the current epoch, in order."""
        gen = np.random.default_rng(self.seed + self.epoch)
        out = []
        for idx in self.groups.values():
            if self.weights is not None:
                w = self.weights[idx] / self.weights[idx].sum()
                idx = gen.choice(idx, size=len(idx), replace=True, p=w)
            elif self.shuffle:
                idx = gen.permutation(idx)
            out += [idx[i:i + self.batch_size].tolist() for i in range(0, len(idx), self.batch_size)]
        if self.shuffle:
            out = [out[i] for i in gen.permutation(len(out))]
        return out

    def __iter__(self) -> Iterator[list[int]]:
        yield from self.batches()[self.skip:]

    def __len__(self) -> int:
        return sum(math.ceil(len(g) / self.batch_size) for g in self.groups.values()) - self.skip


def balanced_weights(contact_counts: np.ndarray) -> np.ndarray:
    """Frame weights that give frames with and without hand contact equal total mass.

    Balanced contact sampling (HACO, cited in the paper Sec. 2.1) counters the class imbalance
    of mostly non-contact frames; a class that is absent gets no mass.
    """
    has = np.asarray(contact_counts) > 0
    n_pos, n_neg = int(has.sum()), int((~has).sum())
    w = np.where(has, 0.5 / max(n_pos, 1), 0.5 / max(n_neg, 1))
    return w / w.sum()


def make_loader(dataset: EgoPHIDataset, batch_size: int, *, shuffle: bool, seed: int = 0,
                workers: int = 0, device: str | torch.device = "cpu", balanced: bool = False):
    """A DataLoader of object-grouped batches and its sampler.

    Args:
      dataset: the split.
      batch_size: frames per batch.
      shuffle: reshuffle each epoch (train) or keep the dataset order (evaluation).
      seed: sampler seed.
      workers: DataLoader worker processes.
      device: the training device; CUDA pins memory.
      balanced: balanced contact sampling (see `balanced_weights`).

    Returns:
      (loader, sampler); call `sampler.set_epoch(e)` before each epoch.
    """
    from torch.utils.data import DataLoader

    weights = balanced_weights(dataset.frame_contact_counts()) if balanced else None
    sampler = ObjectBatchSampler(dataset.object_of, batch_size, shuffle=shuffle, seed=seed, weights=weights)
    # A private generator: worker seeding must not draw from the global RNG, or a resumed run
    # would see a different model RNG stream than the uninterrupted one.
    generator = torch.Generator().manual_seed(seed)
    loader = DataLoader(dataset, batch_sampler=sampler, collate_fn=dataset.collate, num_workers=workers,
                        pin_memory=torch.device(device).type == "cuda", generator=generator)
    return loader, sampler


def to_device(batch: dict, device: torch.device) -> dict:
    """Move every tensor of a (nested) batch to `device`; other values are kept."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    return batch
