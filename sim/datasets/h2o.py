"""H2O egocentric takes → sequence files in the ego camera frame, and the learning layout.

Conventions relied on, with the public source that defines each:

* Folders (github.com/taeinkwon/h2odataset `README.md`, and `h2oplayer.py` of
  github.com/taeinkwon/h2oplayer for the lower-case names of the ego download):
  `ROOT/subject<N>_ego/<seq>/<take>/cam4/` (also `subject<N>/...` of the full download), cam4 =
  the head-mounted camera, holding `rgb/%06d.png` (1280×720), `cam_intrinsics.txt`,
  `hand_pose_mano/%06d.txt`, `obj_pose_rt/%06d.txt` (the README's `hand_pose_MANO/`,
  `obj_pose_RT/` are accepted too).
* `cam_intrinsics.txt` (README): `fx fy cx cy width height` (4 values are accepted too; the
  size then comes from the first image). No distortion model is given: pinhole.
* `hand_pose_mano/%06d.txt` (README; indices as read by `h2oplayer.py` `load_meshes`): 124
  values, left hand then right, each `valid (1), trans (3, metres), pose (48 = global 3 + 45
  joint axis-angles), shape (10)`. They are in the cam4 frame (the player multiplies by
  `cam_pose` to reach the world). Hands are manopth `ManoLayer(use_pca=False,
  flat_hand_mean=True)`; manopth returns millimetres and the player adds `trans` after `/1000`,
  i.e. smplx-style `transl` in metres. manopth uses the left MANO file as shipped, so the left
  shapedirs are *not* fixed (`fix_left_shapedirs=False`).
* `obj_pose_rt/%06d.txt` (README, `h2oplayer.py`): `class id` + 16 values, the row-major 4×4
  object → cam4 transform (rotation + translation in metres, the same frame as the hands).
  Class ids (`h2oplayer.py` `class_names`, the mesh folder names): 1 book, 2 espresso,
  3 lotion, 4 lotion_spray, 5 milk, 6 ovomaltine, 7 pringles, 8 starbucks; 0 = no object.
* Object meshes: `OBJECTS/<name>/<name>.obj`, rigid; the player applies the pose to the mesh
  as loaded, so the mesh units are the pose's (metres). `object_units="auto"` checks that and
  takes millimetres when the mesh is larger than 2 units.
* Splits (README, pose task): train = subjects 1, 2 and subject3/{h1,h2,k1}; val =
  subject3/{k2,o1,o2}; test = subject 4 (the EgoPHI paper evaluates on `subject4_ego`).

A take holds one object: the most frequent non-zero class id. Frames showing another (or no)
object keep the nearest valid pose in the sequence file and are left out of `frames`.
"""

from __future__ import annotations

import json
import logging
import os
import re
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.datasets import convert_common as cc
from egophi.sim.formats.sequence import SIDES
from egophi.sim.label.backends import registry

log = logging.getLogger("egophi.sim.convert")

CLASS_NAMES = ("background", "book", "espresso", "lotion", "lotion_spray", "milk", "ovomaltine",
               "pringles", "starbucks")
EGO_CAM = "cam4"
HAND_VALUES = 124
HAND_BLOCK = 62  # valid, trans (3), pose (48), shape (10)
OBJ_VALUES = 17
DEFAULT_IMAGE_SIZE = (640, 360)
H2O_IMAGE_SIZE = (1280, 720)
VAL_SEQUENCES = {(3, "k2"), (3, "o1"), (3, "o2")}
TEST_SUBJECTS = {4}
_SUBJECT_RE = re.compile(r"^subject(\d+)(_ego)?$")
# Lower case in the ego download (h2oplayer.py), capitalized in the README's full layout.
HAND_DIRS = ("hand_pose_mano", "hand_pose_MANO")
OBJ_DIRS = ("obj_pose_rt", "obj_pose_RT")


def annotation_dir(cam_dir: Path, names: tuple[str, ...]) -> Path:
    """The first of `names` that exists under `cam_dir` (else the first, for messages)."""
    return next((cam_dir / n for n in names if (cam_dir / n).is_dir()), cam_dir / names[0])


def h2o_split(subject: int, seq: str) -> str:
    """H2O pose-task split of a take: "test" (subject 4), "val" (subject3/k2,o1,o2), "train"."""
    if subject in TEST_SUBJECTS:
        return "test"
    return "val" if (subject, seq) in VAL_SEQUENCES else "train"


# =============================================================================================
# Pure kernels
# =============================================================================================

def parse_hand_values(values: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """Split (F,124) `hand_pose_mano` rows into per-hand fields.

    Returns:
      side -> {"valid" (F,) bool, "trans" (F,3), "rot" (F,3), "pose" (F,45), "shape" (F,10)}.
    """
    out = {}
    for k, side in enumerate(SIDES):
        b = values[:, k * HAND_BLOCK:(k + 1) * HAND_BLOCK]
        out[side] = {"valid": b[:, 0] != 0, "trans": b[:, 1:4], "rot": b[:, 4:7],
                     "pose": b[:, 7:52], "shape": b[:, 52:62]}
    return out


def object_track(class_ids: np.ndarray, poses: np.ndarray, present: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """The take's object and a finite pose for every frame.

    Args:
      class_ids: (F,) class id per frame (0 = none).
      poses: (F,4,4) object → camera transforms (anything where not present).
      present: (F,) bool, a pose file exists.

    Returns:
      (class id, valid (F,) bool, filled poses (F,4,4)): frames of another object or none copy
      the nearest valid frame's pose.

    Raises:
      ValueError: no frame shows an object.
    """
    ids = np.where(present, class_ids, 0).astype(np.int64)
    if not (ids > 0).any():
        raise ValueError("no frame shows an object (every class id is 0)")
    cls = int(np.bincount(ids[ids > 0]).argmax())
    valid = ids == cls
    idx = np.flatnonzero(valid)
    nearest = idx[np.abs(np.arange(len(ids))[:, None] - idx[None]).argmin(axis=1)]
    return cls, valid, poses[nearest]


def mesh_units(verts: np.ndarray) -> str:
    """"mm" when a mesh is larger than 2 units across (H2O objects are 5–30 cm), else "m"."""
    extent = float(np.max(verts.max(axis=0) - verts.min(axis=0))) if len(verts) else 0.0
    return "mm" if extent > 2.0 else "m"


# =============================================================================================
# Readers
# =============================================================================================

def _read_values(path: Path, counts: tuple[int, ...], what: str) -> np.ndarray:
    try:
        values = np.loadtxt(path, dtype=np.float64).reshape(-1)
    except (OSError, ValueError) as e:
        raise InputError(f"unreadable numbers ({e})", path) from None
    if values.size not in counts:
        raise InputError(f"has {values.size} values, expected {' or '.join(map(str, counts))} ({what})", path)
    if not np.isfinite(values).all():
        raise InputError("has non-finite values", path)
    return values


def read_intrinsics(cam_dir: Path) -> tuple[np.ndarray, tuple[int, int] | None]:
    """K (3,3) and (W, H) (None when the file has only fx fy cx cy) of `cam_intrinsics.txt`."""
    v = _read_values(cam_dir / "cam_intrinsics.txt", (4, 6), "fx fy cx cy [width height]")
    K = np.array([[v[0], 0.0, v[2]], [0.0, v[1], v[3]], [0.0, 0.0, 1.0]])
    return K, (int(v[4]), int(v[5])) if v.size == 6 else None


def frame_indices(folder: Path, suffix: str) -> list[int]:
    """Sorted frame numbers of the `%06d<suffix>` files in `folder`."""
    if not folder.is_dir():
        return []
    return sorted(int(p.stem) for p in folder.glob(f"*{suffix}") if p.stem.isdigit())


def find_takes(root: Path, subjects=None) -> list[tuple[int, str, str, Path]]:
    """(subject, seq, take, cam4 folder) of every take under `root`.

    Args:
      root: H2O root holding `subject<N>_ego/` (or `subject<N>/`) folders.
      subjects: subject numbers or folder names to keep (default: all).

    Raises:
      InputError: not a directory, no subject folders, an unknown requested subject.
    """
    if not root.is_dir():
        raise InputError("H2O root directory not found", root)
    found = {}
    for p in sorted(root.iterdir()):
        m = _SUBJECT_RE.match(p.name)
        if p.is_dir() and m:
            found.setdefault(int(m.group(1)), p)
    if not found:
        raise InputError("no subject<N>_ego/ folders (not an H2O root)", root)
    if subjects:
        want = {int(_SUBJECT_RE.match(str(s)).group(1)) if _SUBJECT_RE.match(str(s)) else int(s)
                for s in subjects}
        missing = sorted(want - set(found))
        if missing:
            raise InputError(f"subject(s) {missing} not found (have {sorted(found)})", root)
        found = {k: v for k, v in found.items() if k in want}
    takes = []
    for sid, sdir in sorted(found.items()):
        for seq in sorted(p for p in sdir.iterdir() if p.is_dir()):
            for take in sorted(p for p in seq.iterdir() if p.is_dir()):
                if (take / EGO_CAM).is_dir():
                    takes.append((sid, seq.name, take.name, take / EGO_CAM))
    if not takes:
        raise InputError(f"no takes with a {EGO_CAM}/ folder", root)
    return takes


def read_take(cam_dir: Path) -> dict:
    """Read the annotations of one take.

    Returns:
      {"frames" (F,) int file numbers, "hands" (parse_hand_values), "class_ids" (F,),
       "poses" (F,4,4), "present" (F,) bool, "K" (3,3), "size" (W,H) or None}.

    Raises:
      InputError: missing folders or files, wrong value counts, non-rigid object poses.
    """
    hand_dir, obj_dir = annotation_dir(cam_dir, HAND_DIRS), annotation_dir(cam_dir, OBJ_DIRS)
    frames = frame_indices(hand_dir, ".txt")
    if not frames:
        raise InputError("no hand_pose_mano/%06d.txt files", hand_dir)
    if not obj_dir.is_dir():
        raise InputError("folder not found", obj_dir)
    K, size = read_intrinsics(cam_dir)
    hands = np.stack([_read_values(hand_dir / f"{f:06d}.txt", (HAND_VALUES,),
                                   "per hand: valid, trans 3, pose 48, shape 10; left then right")
                      for f in frames])
    F = len(frames)
    poses = np.tile(np.eye(4), (F, 1, 1))
    ids = np.zeros(F, np.int64)
    present = np.zeros(F, bool)
    for i, f in enumerate(frames):
        path = obj_dir / f"{f:06d}.txt"
        if not path.is_file():
            continue
        v = _read_values(path, (OBJ_VALUES,), "class id + row-major 4x4 object-to-camera")
        M = v[1:].reshape(4, 4)
        if np.abs(M[:3, :3] @ M[:3, :3].T - np.eye(3)).max() > 1e-3 or np.abs(M[3] - (0, 0, 0, 1)).max() > 1e-6:
            raise InputError("object pose is not a rigid 4x4 transform", path)
        if not 0 <= int(v[0]) < len(CLASS_NAMES):
            raise InputError(f"unknown object class id {int(v[0])} (known 0..{len(CLASS_NAMES) - 1})", path)
        poses[i], ids[i], present[i] = M, int(v[0]), True
    return {"frames": np.asarray(frames, np.int64), "hands": parse_hand_values(hands),
            "class_ids": ids, "poses": poses, "present": present, "K": K, "size": size}


def take_to_sequence(take: dict, hands: dict, object_ref: str, image_size, source_size):
    """Build the camera-frame `Sequence` of a take (H2O annotations are already in cam4).

    Returns:
      (Sequence, class id, object_valid (F,) bool).
    """
    from egophi.sim.core.camera import scale_intrinsics
    from egophi.sim.core.rotation import matrix_to_axis_angle
    from egophi.sim.formats.sequence import Sequence

    try:
        cls, obj_valid, poses = object_track(take["class_ids"], take["poses"], take["present"])
    except ValueError as e:
        raise InputError(str(e)) from None
    F = len(take["frames"])
    verts, valid = {}, {}
    for side in SIDES:
        h = take["hands"][side]
        verts[side] = cc.mano_vertices(hands[side], h["rot"], h["pose"], h["shape"], h["trans"])
        valid[side] = h["valid"]
    size = tuple(int(v) for v in (image_size or source_size))
    K = scale_intrinsics(take["K"], source_size, size) if size != tuple(source_size) else take["K"]
    seq = Sequence(object=object_ref, object_arti=np.zeros(F), object_rot=matrix_to_axis_angle(poses[:, :3, :3]),
                   object_trans=poses[:, :3, 3].copy(), left_verts=verts["left"], right_verts=verts["right"],
                   left_faces=hands["left"].faces, right_faces=hands["right"].faces,
                   left_valid=valid["left"], right_valid=valid["right"], K=np.asarray(K, np.float64),
                   image_size=np.asarray(size, np.int64), world2cam=np.tile(np.eye(4), (F, 1, 1)))
    return seq, cls, obj_valid


def _template_files(objects_dir: Path, name: str, units: str) -> tuple[Path, dict[str, str]]:
    from egophi.sim.objects.mesh_file import read_obj

    src = objects_dir / name / f"{name}.obj"
    if not src.is_file():
        raise InputError(f"object mesh for class {name!r} not found", src)
    if units == "auto":
        units = mesh_units(read_obj(src)[0])
    meta = {"units": units, "moving_part": None, "description": f"H2O {name} (rigid)"}
    return src, {"object.json": json.dumps(meta, indent=2) + "\n"}


# =============================================================================================
# Driver
# =============================================================================================

def convert_h2o(root: str | os.PathLike, mano_dir: str | os.PathLike, objects_dir: str | os.PathLike,
                out: str | os.PathLike, subjects=None, seq_only: bool = False,
                image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
                label_backend: str = registry.DEFAULT,
                object_units: str = "auto", progress: bool = True):
    """Convert H2O egocentric takes into sequence files or a learning dataset.

    Finished takes are skipped (resumable); every file is written atomically.

    Args:
      root: H2O root with `subject<N>_ego/<seq>/<take>/cam4/`.
      mano_dir: folder with MANO_RIGHT.pkl and MANO_LEFT.pkl.
      objects_dir: folder with `<name>/<name>.obj` object meshes.
      out: output folder.
      subjects: subject numbers (or folder names) to convert (default: all).
      seq_only: write only `sequences/<subjectN>_<seq>_<take>.npz` (+ `objects/`).
      image_size: (W, H) of the stored images; K is rescaled to it.
      label_backend: `registry.choices()` (`auto` resolved once; dataset.json records the
        backend that ran).
      object_units: "auto", "m" or "mm" for the object meshes.
      progress: tqdm progress bars.

    Returns:
      `DatasetInfo` (learning layout) or the list of sequence files written (`seq_only`).

    Raises:
      InputError: a bad root, option, MANO folder, mesh or annotation file (named).
    """
    from tqdm import tqdm

    from egophi.sim.formats.dataset import DatasetLayout
    from egophi.sim.formats.sequence import write_sequence

    label_backend = cc.check_options(image_size, label_backend)
    if object_units not in ("auto", "m", "mm"):
        raise InputError(f"--object-units must be auto, m or mm, got {object_units!r}")
    root, objects_dir = Path(root), Path(objects_dir)
    if not objects_dir.is_dir():
        raise InputError("H2O object mesh directory not found", objects_dir)
    takes = find_takes(root, subjects)
    hands = cc.load_hands(mano_dir, use_pca=False, flat_hand_mean=True, fix_left_shapedirs=False)
    layout = DatasetLayout(out)
    layout.root.mkdir(parents=True, exist_ok=True)
    names = [f"subject{s}_{q}_{t}" for s, q, t, _ in takes]
    objects, scenes = {}, cc.converter_scenes(layout, str(mano_dir))
    todo = [(n, tk) for n, tk in zip(names, takes) if not cc.sequence_done(layout, n, seq_only)]
    bar = tqdm(total=len(takes), initial=len(takes) - len(todo), desc="h2o", unit="seq",
               disable=not progress)
    for name, (sid, seq_name, take_name, cam_dir) in todo:
        take = read_take(cam_dir)
        source_size = _source_size(take, cam_dir / "rgb")
        obj_name = _take_object(take, cam_dir)
        src, extra_files = _template_files(objects_dir, obj_name, object_units)
        cc.copy_template(src.parent, layout.object_dir(obj_name), files={"mesh.obj": src},
                         extra=extra_files)
        objects[obj_name] = f"objects/{obj_name}"
        seq, _, obj_valid = take_to_sequence(take, hands, f"objects/{obj_name}",
                                             None if seq_only else image_size, source_size)
        seq = seq.replace(name=name)
        if seq_only:
            write_sequence(layout.sequence(name), seq)
        else:
            item = _converted(name, take, seq, obj_name, obj_valid, cam_dir / "rgb", source_size,
                              sid, seq_name, take_name)
            cc.write_converted(layout, item, layout.object_dir(obj_name), image_size,
                               label_backend, scenes, progress=progress)
        bar.update(1)
    bar.close()
    if seq_only:
        return [layout.sequence(n) for n in names]
    for name in names:  # objects of takes finished by an earlier run
        done = cc.sequence_done(layout, name, seq_only)
        if done and (obj := cc.read_summary(layout, name).get("object")):
            objects[obj] = f"objects/{obj}"
    return cc.finish_dataset(layout, "h2o", names, objects, image_size,
                             extra=_dataset_extra(root, image_size, label_backend))


def _take_object(take: dict, cam_dir: Path) -> str:
    """The object class of a take (the one `object_track` follows)."""
    cls = object_track(take["class_ids"], take["poses"], take["present"])[0] \
        if (take["class_ids"] > 0).any() else None
    if cls is None:
        raise InputError("no frame shows an object (every class id is 0)", cam_dir / "obj_pose_rt")
    return CLASS_NAMES[cls]


def _source_size(take: dict, rgb: Path) -> tuple[int, int]:
    """(W, H) of a take's images: cam_intrinsics.txt's, else the first image's."""
    if take["size"] is not None:
        return take["size"]
    first = next(iter(sorted(rgb.glob("*.png"))), None)
    if first is None:
        raise InputError("no rgb/%06d.png images (and no size in cam_intrinsics.txt)", rgb)
    from PIL import Image

    with Image.open(first) as im:
        return im.size


def _converted(name, take, seq, obj_name, obj_valid, rgb: Path, source_size, sid, seq_name,
               take_name) -> cc.ConvertedSequence:
    """A take's frames with both an image and the object, ready to write."""
    frames, images = [], {}
    for i, f in enumerate(take["frames"]):
        path = rgb / f"{int(f):06d}.png"
        if obj_valid[i] and path.is_file():
            frames.append(i)
            images[i] = path
    if not frames:
        raise InputError("no frame has both an rgb/%06d.png image and the take's object", rgb)
    return cc.ConvertedSequence(
        name=name, sequence=seq, object_name=obj_name, frames=frames, images=images,
        source_size=tuple(source_size), dist8=None, split=h2o_split(sid, seq_name),
        extra={"subject": f"subject{sid}", "source_size": list(source_size), "take": f"{seq_name}/{take_name}",
               "file_numbers": [int(f) for f in take["frames"]],
               "object_valid_frames": int(obj_valid.sum()),
               "left_valid_frames": int(seq.left_valid.sum()),
               "right_valid_frames": int(seq.right_valid.sum())})


def _dataset_extra(root: Path, image_size, label_backend: str) -> dict:
    """The `extra` entry of an H2O dataset's `dataset.json`."""
    return {
        "converter": "egophi-sim convert h2o", "root": str(root.resolve()), "label_backend": label_backend,
        "frame": "egocentric camera cam4 (OpenCV); world2cam = identity",
        "protocol": {"test": "subject4", "val": sorted(f"subject{s}/{q}" for s, q in VAL_SEQUENCES),
                     "frames": "frames with an image and the take's object"},
        "distortion": {"model": "none given by H2O", "projection": "pinhole K"},
        "hands": {"model": "MANO", "use_pca": False, "flat_hand_mean": True,
                  "left_shapedirs_fixed": False},
        "masks": "full silhouette of the posed object mesh (numpy rasterizer; hands do not occlude)",
        "images": {"source_size": "per take: cam_intrinsics.txt width height (H2O: 1280x720)", "size": [int(v) for v in image_size],
                   "format": "JPEG, bilinear resize"},
    }
