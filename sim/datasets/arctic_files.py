"""ARCTIC's files and egocentric protocol: readers with checks, and the frames the protocol uses.

The layouts and conventions are documented (with their sources in ARCTIC's code) in
`egophi.sim.datasets.arctic`, which turns what is read here into sequences and datasets.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.core.fileio import load_json
from egophi.sim.formats.sequence import SIDES

SUBJECTS = ("s01", "s02", "s03", "s04", "s05", "s06", "s07", "s08", "s09", "s10")
EVAL_SUBJECT = "s05"
ABSENT_SUBJECTS = ("s03",)
EGO_VIEW = 0
SKIP_FRAMES = 10
EGO_IMAGE_SIZE = (2800, 2000)
RAW_SUFFIXES = (".mano.npy", ".object.npy", ".egocam.dist.npy")
TEMPLATE_FILES = ("mesh.obj", "parts.json")


@dataclass(frozen=True, eq=False)
class ArcticRecording:
    """One ARCTIC `raw_seqs` sequence (world frame, ARCTIC units as read).

    Attributes:
      subject: subject id, e.g. "s01".
      name: sequence name, e.g. "box_grab_01".
      object_name: object template name (the name's prefix before "_").
      left_rot: (F,3) left MANO global rotation, axis-angle, world.
      left_pose: (F,45) left MANO joint axis-angles.
      left_trans: (F,3) left MANO translation, metres.
      left_shape: (F,10) left MANO betas.
      right_rot: (F,3) right MANO global rotation.
      right_pose: (F,45) right MANO joint axis-angles.
      right_trans: (F,3) right MANO translation, metres.
      right_shape: (F,10) right MANO betas.
      object_params: (F,7) arti (rad), rot (axis-angle), trans (mm).
      R_k_cam: (F,3,3) world → ego camera rotation.
      T_k_cam: (F,3) world → ego camera translation, metres.
      K: (3,3) ego intrinsics, pixels of the 2800×2000 ego image.
      dist8: (8,) OpenCV rational distortion (k1, k2, p1, p2, k3, k4, k5, k6).
    """

    subject: str
    name: str
    object_name: str
    left_rot: np.ndarray
    left_pose: np.ndarray
    left_trans: np.ndarray
    left_shape: np.ndarray
    right_rot: np.ndarray
    right_pose: np.ndarray
    right_trans: np.ndarray
    right_shape: np.ndarray
    object_params: np.ndarray
    R_k_cam: np.ndarray
    T_k_cam: np.ndarray
    K: np.ndarray
    dist8: np.ndarray

    @property
    def num_frames(self) -> int:
        """F."""
        return int(self.object_params.shape[0])

    @property
    def key(self) -> str:
        """Output sequence name, `<sid>_<seq>`."""
        return f"{self.subject}_{self.name}"


def ego_frames(num_frames: int, ioi_offset: int, skip: int = SKIP_FRAMES) -> list[int]:
    """Annotation frames of ARCTIC's ego protocol (image indices `skip .. F-skip-1`).

    Args:
      num_frames: F, annotation frames of the sequence.
      ioi_offset: `misc.json` image-index offset of the subject.
      skip: frames dropped at each end (ARCTIC: 10).

    Returns:
      Sorted annotation frames `i - ioi_offset` that fall in `0 .. F-1`.
    """
    return [i - ioi_offset for i in range(skip, num_frames - skip) if 0 <= i - ioi_offset < num_frames]


def protocol_split(subject: str) -> str | None:
    """ARCTIC egocentric protocol: "test" for s05, None (absent) for s03, else "train"."""
    if subject in ABSENT_SUBJECTS:
        return None
    return "test" if subject == EVAL_SUBJECT else "train"


def find_root(root: str | os.PathLike) -> Path:
    """The ARCTIC data root (`arctic_data/data`), accepting a folder above it.

    Raises:
      InputError: not a directory, or no `raw_seqs/` under it.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError("ARCTIC root directory not found", root)
    for cand in (root, root / "data", root / "arctic_data" / "data"):
        if (cand / "raw_seqs").is_dir():
            return cand
    raise InputError("not an ARCTIC data root (expected raw_seqs/ and meta/ under it, as in "
                     "arctic_data/data)", root)


def read_misc(root: Path) -> dict[str, dict]:
    """`meta/misc.json`: subject -> {"ioi_offset": int, "image_size": (W, H) of the ego view}.

    Raises:
      InputError: missing or malformed file.
    """
    path = root / "meta" / "misc.json"
    raw = load_json(path, missing="file not found (ARCTIC meta, needed for ioi_offset)")
    out = {}
    for sid, entry in raw.items():
        if not isinstance(entry, dict) or "ioi_offset" not in entry:
            raise InputError(f"subject {sid!r} has no 'ioi_offset'", path)
        size = EGO_IMAGE_SIZE
        sizes = entry.get("image_size")
        if sizes is not None:
            try:
                size = tuple(int(v) for v in np.asarray(sizes, np.int64).reshape(-1, 2)[EGO_VIEW])
            except (ValueError, IndexError, TypeError):
                raise InputError(f"subject {sid!r}: 'image_size' must be a list of [W, H] per view",
                                 path) from None
        out[sid] = {"ioi_offset": int(entry["ioi_offset"]), "image_size": size}
    return out


def _load_pickled(path: Path):
    if not path.is_file():
        raise InputError("file not found", path)
    try:
        value = np.load(path, allow_pickle=True)  # ARCTIC's format is pickled dicts: trusted data
    except Exception as e:  # noqa: BLE001 - any unreadable file is the user's to fix
        raise InputError(f"not a readable .npy file ({type(e).__name__}: {e})", path) from None
    is_pickled_dict = isinstance(value, np.ndarray) and value.dtype == object and value.shape == ()
    return value.item() if is_pickled_dict else value


def _array(value, shape: tuple, path: Path, key: str) -> np.ndarray:
    """Float array of `shape` (ints fix a size, None is free); InputError names key and file."""
    try:
        a = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise InputError(f"'{key}' is not a numeric array", path) from None
    if a.ndim != len(shape) or any(s is not None and a.shape[i] != s for i, s in enumerate(shape)):
        want = "(" + ", ".join("F" if s is None else str(s) for s in shape) + ")"
        raise InputError(f"'{key}' has shape {a.shape}, expected {want}", path)
    if not np.isfinite(a).all():
        raise InputError(f"'{key}' has non-finite values", path)
    return a


def read_recording(root: Path, subject: str, name: str) -> ArcticRecording:
    """Read and check the three `raw_seqs` files of one sequence.

    Raises:
      InputError: a missing file, a missing key, a wrong shape, a frame-count mismatch.
    """
    base = root / "raw_seqs" / subject
    mano_p, obj_p, ego_p = (base / f"{name}{s}" for s in RAW_SUFFIXES)
    mano = _load_pickled(mano_p)
    if not isinstance(mano, dict) or not all(isinstance(mano.get(s), dict) for s in SIDES):
        raise InputError("expected a dict with 'left' and 'right' MANO parameter dicts", mano_p)
    fields, F = {}, None
    for side in SIDES:
        d = mano[side]
        for key in ("rot", "pose", "trans", "shape"):
            if key not in d:
                raise InputError(f"'{side}' has no '{key}'", mano_p)
        rot = _array(d["rot"], (None, 3), mano_p, f"{side}.rot")
        F = len(rot) if F is None else F
        fields[f"{side}_rot"] = _array(d["rot"], (F, 3), mano_p, f"{side}.rot")
        fields[f"{side}_pose"] = _array(d["pose"], (F, 45), mano_p, f"{side}.pose")
        fields[f"{side}_trans"] = _array(d["trans"], (F, 3), mano_p, f"{side}.trans")
        shape = np.asarray(d["shape"])
        shape = _array(shape, (10,) if shape.ndim == 1 else (F, 10), mano_p, f"{side}.shape")
        fields[f"{side}_shape"] = np.broadcast_to(shape, (F, 10)).copy()
    if F == 0:
        raise InputError("sequence has 0 frames", mano_p)
    obj = _array(_load_pickled(obj_p), (F, 7), obj_p, "object params (arti, rot, trans)")
    ego = _load_pickled(ego_p)
    if not isinstance(ego, dict):
        raise InputError("expected a dict (R_k_cam_np, T_k_cam_np, intrinsics, dist8)", ego_p)
    for key in ("R_k_cam_np", "T_k_cam_np", "intrinsics", "dist8"):
        if key not in ego:
            raise InputError(f"missing key '{key}'", ego_p)
    R = _array(ego["R_k_cam_np"], (F, 3, 3), ego_p, "R_k_cam_np")
    T = np.asarray(ego["T_k_cam_np"])
    T = _array(T, (F, 3, 1) if T.ndim == 3 else (F, 3), ego_p, "T_k_cam_np").reshape(F, 3)
    K = _array(ego["intrinsics"], (3, 3), ego_p, "intrinsics")
    dist8 = _array(ego["dist8"], (8,), ego_p, "dist8")
    return ArcticRecording(subject=subject, name=name, object_name=name.split("_")[0],
                           object_params=obj, R_k_cam=R, T_k_cam=T, K=K, dist8=dist8, **fields)


def list_recordings(root: Path, subjects: Iterable[str] | None = None,
                    sequences: Iterable[str] | None = None) -> list[tuple[str, str]]:
    """(subject, sequence name) pairs found under `raw_seqs/`, by their `.mano.npy` files.

    Args:
      root: ARCTIC data root.
      subjects: subjects to keep (default: all found).
      sequences: names to keep, as `box_grab_01` or `s01/box_grab_01` (default: all).

    Raises:
      InputError: a requested subject or sequence that is not there; nothing found.
    """
    raw = root / "raw_seqs"
    found_subjects = sorted(p.name for p in raw.iterdir() if p.is_dir())
    if subjects:
        missing = sorted(set(subjects) - set(found_subjects))
        if missing:
            raise InputError(f"subject(s) {missing} not found (have {found_subjects})", raw)
        found_subjects = [s for s in found_subjects if s in set(subjects)]
    pairs = [(sid, p.name[: -len(RAW_SUFFIXES[0])]) for sid in found_subjects
             for p in sorted((raw / sid).glob(f"*{RAW_SUFFIXES[0]}"))]
    if sequences:
        want = set(sequences)
        kept = [(s, n) for s, n in pairs if n in want or f"{s}/{n}" in want]
        seen = {n for _, n in kept} | {f"{s}/{n}" for s, n in kept}
        missing = sorted(want - seen)
        if missing:
            raise InputError(f"sequence(s) {missing} not found", raw)
        pairs = kept
    if not pairs:
        raise InputError("no sequences (*.mano.npy) found", raw)
    return pairs
