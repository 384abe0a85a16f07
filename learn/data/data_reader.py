"""Reading a dataset directory for learning: sequences in the camera frame, labels, objects.

`DatasetReader` holds cached readers of one dataset directory (DESIGN.md "Learning dataset"):
sequences brought into the camera frame (`world2cam` when given), dense labels, object
templates and mesh edges. `egophi.learn.data.dataset.EgoPHIDataset` builds samples on top of it.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.core.rotation import axis_angle_to_matrix
from egophi.sim.formats.dataset import DatasetInfo, DatasetLayout, read_dataset_info
from egophi.sim.formats.label_schema import ARRAY_KEYS, BY_KEY, key_of
from egophi.sim.formats.sequence import SIDES

MESHES = (*SIDES, "object")
# each mesh's label keys; samples, batches and predictions name these quantities the same way
CONTACT_KEY = {m: key_of(m, "contact") for m in MESHES}
FORCE_KEY = {m: key_of(m, "force") for m in MESHES}
_SEQUENCE_KEYS = ("object", "object_arti", "object_rot", "object_trans", "left_verts",
                  "right_verts", "left_faces", "right_faces", "left_valid", "right_valid", "K",
                  "image_size", "world2cam")
_LABEL_KEYS = tuple(k for k in ARRAY_KEYS if BY_KEY[k].field in ("force", "contact"))


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """(T,3) triangles -> (2,E) int64 unique undirected edges, each listed in both directions."""
    faces = np.asarray(faces, np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    return np.ascontiguousarray(np.concatenate([e, e[:, ::-1]]).T)


def read_sequence_arrays(path: Path) -> dict[str, np.ndarray]:
    """The DESIGN.md sequence keys of one sequence file, as numpy arrays."""
    from egophi.sim.formats.sequence import read_sequence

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
    from egophi.sim.formats.labels import read_labels

    lab = read_labels(path)
    raw = {k: getattr(lab, k) for k in _LABEL_KEYS if getattr(lab, k, None) is not None}
    missing = [k for k in _LABEL_KEYS if k not in raw]
    if missing:
        raise InputError(f"label file lacks {missing}", path)
    return {k: np.asarray(raw[k]) for k in _LABEL_KEYS}


def load_object_template(ref: str):
    """The object template named by `ref` (`egophi.sim.objects.load.load_object`)."""
    from egophi.sim.objects.load import load_object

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
    out["cam_rot"] = np.broadcast_to(np.eye(3), (F, 3, 3))  # label vectors (world) -> camera
    if w2c is not None:
        w2c = np.asarray(w2c, np.float64)
        if w2c.shape != (F, 4, 4):
            raise InputError(f"world2cam has shape {w2c.shape}, expected {(F, 4, 4)}", path)
        r, t = w2c[:, :3, :3], w2c[:, :3, 3]
        out["cam_rot"] = r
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
