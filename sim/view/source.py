"""What the viewer shows, read lazily: a dataset, a sequence (+ labels), a label file or a scene.

`open_source(path, ...)` resolves the path into a `ViewSource`: a list of sequence names and
`load(name) -> SequenceData`, which reads ONE sequence (its `.npz` files, and its object once)
when it is first asked for; `SequenceData.frame(i)` poses one frame on demand. So a large
dataset costs one `dataset.json` read before the first frame, whatever its size.

All geometry is in the sequence's frame (the frame of its vertices and label forces); the
camera is `cam2world = world2cam⁻¹` (identity for sequences given in the camera frame).
"""

from __future__ import annotations

import functools
import logging
import os
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.formats.label_schema import EQ_STATUS, EQ_WRENCH, key_of
from egophi.sim.formats.sequence import SIDES

log = logging.getLogger(__name__)

DEFAULT_FPS = 30.0
DEFAULT_DELTA = 0.02  # m, the label law's zone (used for the distance colours without labels)


@dataclass(frozen=True)
class MeshFrame:
    """One mesh of one frame (sequence frame, metres, newtons).

    Attributes:
      verts: (V,3) float32 posed vertices.
      faces: (T,3) int32 triangles.
      contact: (V,) float32 contact (0/1 labels or probabilities), or None.
      force: (V,3) float32 penalty force (labels) or predicted force, or None.
      dist: (V,) float32 signed distance (+inf out of the zone), or None.
      force_eq: (V,3) float32 equilibrium force (label schema 2), or None.
      normal: (V,3) unit direction of the penalty force (zero where none), for the normal /
        tangential split of `force_eq`; or None.
    """

    verts: np.ndarray
    faces: np.ndarray
    contact: np.ndarray | None = None
    force: np.ndarray | None = None
    dist: np.ndarray | None = None
    force_eq: np.ndarray | None = None
    normal: np.ndarray | None = None


@dataclass(frozen=True)
class Frame:
    """Everything drawn for one frame.

    Attributes:
      index: frame index in the sequence.
      meshes: "left" / "right" / "object" -> `MeshFrame` (absent hands are left out).
      predicted: the same for a prediction of this frame (`egophi-learn view`), or {}.
      cam2world: (4,4) camera (OpenCV) -> sequence frame, or None without a camera.
      K: (3,3) intrinsics in pixels of `image_size`, or None.
      image_size: (W, H), or None.
      image_path: the egocentric image of the frame, or None.
      text: lines for the panel (label law, equilibrium status, prediction metrics).
    """

    index: int
    meshes: dict[str, MeshFrame]
    predicted: dict[str, MeshFrame] = field(default_factory=dict)
    cam2world: np.ndarray | None = None
    K: np.ndarray | None = None
    image_size: tuple[int, int] | None = None
    image_path: Path | None = None
    text: tuple[str, ...] = ()


# A prediction provider: (sequence name, frame index, the frame's label meshes, cam2world or
# None) -> (predicted meshes in the sequence frame, panel lines); ({}, lines) where there is
# no prediction for the frame.
Predictor = Callable[[str, int, dict, "np.ndarray | None"], tuple[dict, tuple]]


class SequenceData:
    """One sequence, its labels (or None) and its object, posed frame by frame."""

    def __init__(self, name: str, seq, labels, obj, *, image_fn=None, K=None, image_size=None,
                 label_path: Path | None = None, predictor: Predictor | None = None):
        self.name, self.seq, self.labels, self.obj = name, seq, labels, obj
        self.image_fn = image_fn
        self.K = None if K is None else np.asarray(K, np.float64)
        self.image_size = None if image_size is None else tuple(int(x) for x in image_size)
        self.predictor = predictor
        if labels is not None:
            check_labels_match(seq, labels, obj, label_path)

    @property
    def num_frames(self) -> int:
        return self.seq.num_frames

    @property
    def fps(self) -> float:
        return float(self.seq.fps) if self.seq.fps else DEFAULT_FPS

    @property
    def delta(self) -> float:
        meta = (self.labels.meta or {}) if self.labels is not None else {}
        return float(meta.get("delta", DEFAULT_DELTA))

    @property
    def has_equilibrium(self) -> bool:
        return self.labels is not None and key_of("left", "force", True) in self.labels.extra

    @functools.cached_property
    def max_force(self) -> float:
        """Largest penalty (or equilibrium) force magnitude of any vertex in the sequence, N."""
        if self.labels is None:
            return 0.0
        arrays = [self.labels.object_force] + [self.labels.hand(s)[0] for s in SIDES]
        arrays += [self.labels.extra[k] for k in self.labels.extra if k.endswith("_force_eq")]
        return float(max(np.linalg.norm(a, axis=-1).max(initial=0.0) for a in arrays))

    def frame(self, i: int) -> Frame:
        """Frame `i`, posed (a few ms: the object is posed, the rest is indexing)."""
        if not 0 <= i < self.num_frames:
            raise IndexError(f"frame {i} out of range (sequence has {self.num_frames} frames)")
        seq, lab = self.seq, self.labels
        meshes = {}
        for side in SIDES:
            if not getattr(seq, f"{side}_valid")[i]:
                continue
            kw = {}
            if lab is not None:
                force, contact, dist = (a[i] for a in lab.hand(side))
                eq = lab.extra.get(key_of(side, "force", True))
                from egophi.sim.view.colors import unit_directions

                kw = dict(contact=contact.astype(np.float32), force=force, dist=dist,
                          force_eq=None if eq is None else eq[i], normal=unit_directions(force))
            meshes[side] = MeshFrame(np.asarray(getattr(seq, f"{side}_verts")[i], np.float32),
                                     np.asarray(getattr(seq, f"{side}_faces"), np.int32), **kw)
        posed = self.obj.pose(seq.object_arti[i:i + 1], seq.object_rot[i:i + 1],
                              seq.object_trans[i:i + 1])[0]
        kw = {}
        if lab is not None:
            sup = lab.extra.get(key_of("object", "force", True))
            kw = dict(contact=lab.object_contact[i].astype(np.float32), force=lab.object_force[i],
                      force_eq=None if sup is None else sup[i])
        meshes["object"] = MeshFrame(posed.astype(np.float32), np.asarray(self.obj.faces, np.int32),
                                     **kw)
        cam2world = None
        if seq.world2cam is not None:
            cam2world = np.linalg.inv(np.asarray(seq.world2cam[i], np.float64))
        elif self.K is not None:
            cam2world = np.eye(4)
        image = self.image_fn(i) if self.image_fn is not None else None
        text = list(self._label_text(i))
        predicted = {}
        if self.predictor is not None:
            predicted, lines = self.predictor(self.name, i, meshes, cam2world)
            text += list(lines)
        return Frame(i, meshes, predicted, cam2world, self.K, self.image_size,
                     image if image is not None and Path(image).is_file() else None, tuple(text))

    def _label_text(self, i: int):
        lab = self.labels
        if lab is None:
            yield "no labels: geometry only"
            return
        meta = lab.meta or {}
        counts = ", ".join(f"{n} {int(c[i].sum())}" for n, c in
                           (("left", lab.left_contact), ("right", lab.right_contact),
                            ("object", lab.object_contact)))
        yield f"in contact: {counts}"
        hand_sum = sum(lab.hand(s)[0][i].sum(0) for s in SIDES)
        yield (f"|Σ hand force| {np.linalg.norm(hand_sum):.1f} N, "
               f"|Σ object force| {np.linalg.norm(lab.object_force[i].sum(0)):.1f} N")
        yield (f"labels: {meta.get('backend', '?')}, k {meta.get('k', float('nan')):g} N/m, "
               f"δ {1000 * meta.get('delta', float('nan')):g} mm, "
               f"τ {1000 * meta.get('tau', float('nan')):g} mm")
        if self.has_equilibrium:
            k_status, k_wrench = EQ_STATUS, EQ_WRENCH
            status = int(lab.extra[k_status][i]) if k_status in lab.extra else -1
            word = {0: "balanced", 1: "no contact", 2: "cannot balance", 3: "no motion estimate",
                    4: "not converged"}.get(status, f"status {status}")
            req = (float(np.linalg.norm(lab.extra[k_wrench][i][:3])) if k_wrench in lab.extra
                   else float("nan"))
            yield f"equilibrium: {word}, required |F| {req:.2f} N"


def check_labels_match(seq, labels, obj, label_path=None) -> None:
    """A label file that does not belong to its sequence is an error naming the label file."""
    where = label_path or "labels"
    if labels.num_frames != seq.num_frames:
        raise InputError(f"{labels.num_frames} frames, but the sequence "
                         f"{seq.name or seq.path or ''} has {seq.num_frames}", where)
    for side in SIDES:
        nv = getattr(seq, f"{side}_verts").shape[1]
        nl = labels.hand(side)[1].shape[1]
        if nv != nl:
            raise InputError(f"{side} hand has {nl} vertices, but the sequence's has {nv}", where)
    labelled = (labels.meta or {}).get("object")
    if labelled is not None and str(labelled) != str(seq.object):
        log.warning("%s: labelled for object %r, the sequence names %r (shapes agree; showing "
                    "them together)", where, labelled, str(seq.object))
    if labels.object_contact.shape[1] != len(obj.verts):
        raise InputError(f"object has {labels.object_contact.shape[1]} vertices, but "
                         f"{seq.object!r} has {len(obj.verts)}", where)


class ViewSource:
    """Sequences by name, each read on first use (the two most recent stay in memory)."""

    def __init__(self, title: str, names: list[str], loader: Callable[[str], SequenceData],
                 keep: int = 2):
        if not names:
            raise InputError("nothing to view (no sequences)", title)
        self.title, self.names, self._loader, self._keep = title, list(names), loader, keep
        self._cache: OrderedDict[str, SequenceData] = OrderedDict()
        self.predictor: Predictor | None = None

    def load(self, name: str) -> SequenceData:
        if name not in self.names:
            raise InputError(f"no sequence {name!r} (have {', '.join(self.names[:8])}"
                             f"{', ...' if len(self.names) > 8 else ''})", self.title)
        if name in self._cache:
            self._cache.move_to_end(name)
            return self._cache[name]
        data = self._loader(name)
        data.predictor = self.predictor
        self._cache[name] = data
        while len(self._cache) > self._keep:
            self._cache.popitem(last=False)
        return data


# ---------------------------------------------------------------------------------------------
# Resolving a path
# ---------------------------------------------------------------------------------------------

def _npz_kind(path: Path) -> str:
    """"sequence" or "labels", from the keys of an .npz (read without loading the arrays)."""
    if not path.is_file():
        raise InputError("file not found", path)
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
    except Exception as e:
        raise InputError(f"not a readable .npz file ({type(e).__name__}: {e})", path) from None
    if "object_arti" in keys:
        return "sequence"
    if "layout" in keys or key_of("object", "contact") in keys:
        return "labels"
    raise InputError("neither a sequence file (no object_arti) nor a label file", path)


def _dataset_root_of(path: Path, folder: str) -> Path | None:
    """DATASET when `path` is DATASET/<folder>/<name>.npz of a dataset (or a label output)."""
    if path.parent.name == folder:
        return path.parent.parent
    return None


def _images_of(root: Path | None, name: str):
    if root is None or not (root / "images" / name).is_dir():
        return None
    from egophi.sim.formats.dataset import DatasetLayout

    layout = DatasetLayout(root)
    return lambda i: layout.image(name, i)


def _file_source(seq_path: Path, label_path: Path | None) -> ViewSource:
    from egophi.sim.formats.labels import read_labels
    from egophi.sim.formats.sequence import read_sequence
    from egophi.sim.objects.load import load_object

    root = _dataset_root_of(seq_path, "sequences")
    if label_path is None and root is not None and (root / "labels" / seq_path.name).is_file():
        label_path = root / "labels" / seq_path.name
        log.info("labels: %s", label_path)
    name = seq_path.stem

    def load(_name: str) -> SequenceData:
        seq = read_sequence(seq_path)
        labels = read_labels(label_path) if label_path is not None else None
        info = None
        if root is not None and (root / "dataset.json").is_file():
            from egophi.sim.formats.dataset import DatasetLayout, read_dataset_info

            info = read_dataset_info(root)
            obj = load_object(DatasetLayout(root).resolve_object(info, seq.object))
        else:
            obj = load_object(seq.object)
        K = seq.K if seq.K is not None else (info.K if info is not None else None)
        size = seq.image_size if seq.image_size is not None else (info.image_size if info else None)
        return SequenceData(name, seq, labels, obj, image_fn=_images_of(root, name), K=K,
                            image_size=size, label_path=label_path)

    return ViewSource(str(seq_path), [name], load)


def _dataset_source(root: Path) -> ViewSource:
    from egophi.sim.formats.dataset import DatasetLayout, read_dataset_info
    from egophi.sim.formats.labels import read_labels
    from egophi.sim.formats.sequence import read_sequence
    from egophi.sim.objects.load import load_object

    info = read_dataset_info(root)
    layout = DatasetLayout(root)
    objects: dict[str, object] = {}

    def load(name: str) -> SequenceData:
        seq = read_sequence(layout.sequence(name))
        lp = layout.labels(name)
        labels = read_labels(lp) if lp.is_file() else None
        if labels is None:
            log.warning("%s: no label file; showing geometry only", lp)
        if seq.object not in objects:
            objects[seq.object] = load_object(layout.resolve_object(info, seq.object))
        return SequenceData(name, seq, labels, objects[seq.object], image_fn=_images_of(root, name),
                            K=seq.K if seq.K is not None else info.K,
                            image_size=seq.image_size if seq.image_size is not None else info.image_size,
                            label_path=lp)

    return ViewSource(str(root), info.sequences(), load)


def _scene_source(root: Path, sequence: Path | None, labels: Path | None) -> ViewSource:
    """A scene directory: its object at rest (or moving along `sequence`, if given)."""
    from egophi.sim.core.fileio import load_json
    from egophi.sim.formats.sequence import Sequence
    from egophi.sim.objects.load import load_object

    if sequence is not None:
        return _file_source(sequence, labels)
    manifest = load_json(root / "manifest.json")
    source = manifest.get("object_source") or manifest.get("object_name")
    if not source:
        raise InputError("manifest.json names no object", root / "manifest.json")
    name = str(manifest.get("object_name") or Path(str(source)).name)

    def load(_name: str) -> SequenceData:
        obj = load_object(source)
        none = np.zeros((1, 0, 3))
        seq = Sequence(object=str(source), object_arti=np.zeros(1), object_rot=np.zeros((1, 3)),
                       object_trans=np.zeros((1, 3)), left_verts=none, right_verts=none,
                       left_faces=np.zeros((0, 3), np.int64), right_faces=np.zeros((0, 3), np.int64),
                       left_valid=np.zeros(1, bool), right_valid=np.zeros(1, bool), name=name)
        return SequenceData(name, seq, None, obj)

    return ViewSource(str(root), [name], load)


def open_source(path: str | os.PathLike, *, labels: str | os.PathLike | None = None,
                sequence_file: str | os.PathLike | None = None) -> ViewSource:
    """Resolve what `egophi-sim view PATH` shows.

    Args:
      path: a dataset directory (dataset.json), a scene directory (manifest.json), a sequence
        `.npz` or a label `.npz`.
      labels: the label file of a sequence (default: DATASET/labels/NAME.npz beside
        DATASET/sequences/NAME.npz).
      sequence_file: the sequence file of a label file or a scene (default for a label file:
        DATASET/sequences/NAME.npz beside DATASET/labels/NAME.npz).

    Raises:
      InputError: missing or unreadable files, or labels that do not match their sequence.
    """
    p = Path(path)
    lp = Path(labels) if labels is not None else None
    sp = Path(sequence_file) if sequence_file is not None else None
    for extra in (lp, sp):
        if extra is not None and not extra.is_file():
            raise InputError("file not found", extra)
    if p.is_dir():
        if (p / "dataset.json").is_file():
            if lp is not None or sp is not None:
                raise InputError("--labels / --sequence-file are for a single sequence; a dataset "
                                 "names its own (use --sequence NAME to pick one)", p)
            return _dataset_source(p)
        if (p / "manifest.json").is_file():
            return _scene_source(p, sp, lp)
        raise InputError("not a dataset (dataset.json) or scene (manifest.json) directory", p)
    kind = _npz_kind(p)
    if kind == "sequence":
        if lp is not None:
            _npz_kind(lp)
        return _file_source(p, lp)
    if sp is None:
        root = _dataset_root_of(p, "labels")
        if root is None or not (root / "sequences" / p.name).is_file():
            raise InputError("a label file needs its sequence: pass --sequence-file SEQ.npz", p)
        sp = root / "sequences" / p.name
    if _npz_kind(sp) != "sequence":
        raise InputError("not a sequence file", sp)
    return _file_source(sp, p)
