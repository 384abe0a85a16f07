"""Sequence files: the input of `egophi-sim label` (DESIGN.md, "Sequence file").

One `.npz` per sequence:

| key | shape | dtype | meaning |
|---|---|---|---|
| `object` | () | str | built-in object name or template path |
| `object_arti` | (F,) | float | articulation, rad |
| `object_rot` | (F,3) | float | object axis-angle rotation |
| `object_trans` | (F,3) | float | object translation, m |
| `left_verts`, `right_verts` | (F,V_H,3) | float | posed hand vertices, m |
| `left_faces`, `right_faces` | (T,3) | int | hand triangles |
| `left_valid`, `right_valid` | (F,) | bool | optional (default all True): hand present |
| `K` | (3,3) | float | optional intrinsics, pixels of `image_size` (given together) |
| `image_size` | (2,) | int | optional (W, H), pixels |
| `world2cam` | (F,4,4) | float | optional world -> camera (OpenCV) rigid transforms |
| `fps` | () | float | optional frame rate, Hz (needed by `egophi-sim balance`) |
| `gravity` | (3,) | float | optional gravity, m/s^2, in the inertial frame (synth: (0,0,-9.81)) |
| `seq2inertial` | (F,4,4) | float | optional sequence -> inertial frame rigid transforms (default identity; ARCTIC: camera -> world) |
| `support_plane` | (4,) | float | optional support plane (nx,ny,nz,d), n.x + d = 0, unit n pointing to the object, sequence frame |
| `object_valid` | (F,) | bool | optional (default all True): object pose reliable (the dynamics skip others) |

Hand vertices of an *invalid* frame may hold anything (zeros, NaN): every consumer must ignore
them; only valid frames must be finite. The object pose must be finite in every frame.
Unknown keys are ignored with a warning.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.core.fileio import load_npz, save_npz

SIDES = ("left", "right")
REQUIRED_KEYS = ("object", "object_arti", "object_rot", "object_trans", "left_verts",
                 "right_verts", "left_faces", "right_faces")
OPTIONAL_KEYS = ("left_valid", "right_valid", "K", "image_size", "world2cam", "fps", "gravity",
                 "seq2inertial", "support_plane", "object_valid")
PER_FRAME_KEYS = ("object_arti", "object_rot", "object_trans", "left_verts", "right_verts",
                  "left_valid", "right_valid", "world2cam", "seq2inertial", "object_valid")
_RIGID_TOL = 1e-3  # world2cam rotation orthonormality / last row tolerance


@dataclass(frozen=True, eq=False)
class Sequence:
    """One sequence of hand and object poses (arrays as in the module table).

    Attributes:
      object: built-in object name or template path.
      object_arti: (F,) float64 articulation angles, rad.
      object_rot: (F,3) float64 axis-angle object rotations.
      object_trans: (F,3) float64 object translations, m.
      left_verts: (F,V_L,3) float64 posed left-hand vertices, m.
      right_verts: (F,V_R,3) float64 posed right-hand vertices, m.
      left_faces: (T_L,3) int64 left-hand triangles.
      right_faces: (T_R,3) int64 right-hand triangles.
      left_valid: (F,) bool left hand present (None -> all True).
      right_valid: (F,) bool right hand present (None -> all True).
      K: (3,3) float64 intrinsics or None.
      image_size: (2,) int64 (W, H) or None.
      world2cam: (F,4,4) float64 or None.
      fps: frame rate, Hz, or None.
      gravity: (3,) float64 m/s^2 in the inertial frame, or None.
      seq2inertial: (F,4,4) float64 sequence -> inertial transforms, or None (identity).
      support_plane: (4,) float64 (n, d) with unit n, or None.
      object_valid: (F,) bool or None (all valid).
      name: sequence name (file stem when read).
      path: file it was read from, or None.
    """

    object: str
    object_arti: np.ndarray
    object_rot: np.ndarray
    object_trans: np.ndarray
    left_verts: np.ndarray
    right_verts: np.ndarray
    left_faces: np.ndarray
    right_faces: np.ndarray
    left_valid: np.ndarray | None = None
    right_valid: np.ndarray | None = None
    K: np.ndarray | None = None
    image_size: np.ndarray | None = None
    world2cam: np.ndarray | None = None
    fps: float | None = None
    gravity: np.ndarray | None = None
    seq2inertial: np.ndarray | None = None
    support_plane: np.ndarray | None = None
    object_valid: np.ndarray | None = None
    name: str = ""
    path: str | None = None

    def __post_init__(self):
        F = int(np.shape(self.object_arti)[0]) if np.ndim(self.object_arti) else 0
        for side in SIDES:
            if getattr(self, f"{side}_valid") is None:
                object.__setattr__(self, f"{side}_valid", np.ones(F, bool))

    @property
    def num_frames(self) -> int:
        """F."""
        return int(np.shape(self.object_arti)[0])

    def replace(self, **changes) -> Sequence:
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **changes)

    def arrays(self) -> dict[str, np.ndarray]:
        """The file keys of this sequence (optional ones only when set)."""
        out = {"object": np.asarray(str(self.object))}
        for key in REQUIRED_KEYS[1:] + OPTIONAL_KEYS:
            value = getattr(self, key)
            if value is not None:
                out[key] = np.asarray(value)
        return out

    def select(self, frames) -> Sequence:
        """The sequence restricted to some frames.

        Args:
          frames: (N,) frame indices (negative allowed) or an (F,) bool mask; N >= 1.

        Raises:
          IndexError: out-of-range index; ValueError: empty selection or a bad mask shape.
        """
        idx = np.asarray(frames)
        if idx.dtype == bool:
            if idx.shape != (self.num_frames,):
                raise ValueError(f"frame mask has shape {idx.shape}, expected ({self.num_frames},)")
            idx = np.flatnonzero(idx)
        idx = idx.astype(np.int64).reshape(-1)
        if idx.size == 0:
            raise ValueError("a sequence needs at least one frame; the selection is empty")
        if (idx < -self.num_frames).any() or (idx >= self.num_frames).any():
            raise IndexError(f"frame index out of range for {self.num_frames} frames")
        return self.replace(**{k: np.asarray(getattr(self, k))[idx] for k in PER_FRAME_KEYS
                               if getattr(self, k) is not None})

    def slice(self, start: int | None = None, stop: int | None = None, step: int | None = None) -> Sequence:
        """Frames `start:stop:step` (Python slice semantics)."""
        return self.select(np.arange(self.num_frames)[start:stop:step])


# ---------------------------------------------------------------------- validation
def _fail(path, key: str, message: str):
    raise InputError(f"key '{key}' {message}", path)


def _float_array(arrays: Mapping, key: str, shape: tuple, path) -> np.ndarray:
    """Check a float array against `shape` (ints fix a size, strings name a free size)."""
    a = np.asarray(arrays[key])
    want = "(" + ", ".join(str(s) for s in shape) + (",)" if len(shape) == 1 else ")")
    if a.ndim != len(shape) or any(isinstance(s, int) and a.shape[i] != s for i, s in enumerate(shape)):
        _fail(path, key, f"has shape {a.shape} but expected {want}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)) \
            or a.dtype == bool:
        _fail(path, key, f"has dtype {a.dtype} but expected a float array")
    return a.astype(np.float64, copy=False)


def _int_array(arrays: Mapping, key: str, shape: tuple, path) -> np.ndarray:
    a = np.asarray(arrays[key])
    want = "(" + ", ".join(str(s) for s in shape) + (",)" if len(shape) == 1 else ")")
    if a.ndim != len(shape) or any(isinstance(s, int) and a.shape[i] != s for i, s in enumerate(shape)):
        _fail(path, key, f"has shape {a.shape} but expected {want}")
    if not np.issubdtype(a.dtype, np.integer) or a.dtype == bool:
        _fail(path, key, f"has dtype {a.dtype} but expected an integer array")
    return a.astype(np.int64, copy=False)


def _check_frames(key: str, a: np.ndarray, F: int, path) -> None:
    if a.shape[0] != F:
        _fail(path, key, f"has {a.shape[0]} frames but 'object_arti' has {F}")


def validate_arrays(arrays: Mapping[str, np.ndarray], path: str | os.PathLike | None = None,
                    name: str = "") -> Sequence:
    """Check sequence arrays (file keys) and build the `Sequence`.

    Args:
      arrays: key -> array, as in the module table (unknown keys warn and are dropped).
      path: file named in error messages.
      name: sequence name.

    Returns:
      The sequence, floats as float64, indices as int64, flags as bool.

    Raises:
      InputError: one line naming the file and key: a missing key, a wrong shape or dtype,
        a frame count that differs from `object_arti`'s, no frames, non-finite object poses or
        hand vertices in a valid frame, a face index outside the hand's vertices, a camera that
        is not a rigid transform, or `K` without `image_size` (or the reverse).
    """
    for key in REQUIRED_KEYS:
        if key not in arrays:
            raise InputError(f"missing key '{key}' (a sequence needs {', '.join(REQUIRED_KEYS)})", path)
    for key in sorted(set(arrays) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS)):
        warnings.warn(f"{path or 'sequence'}: unknown key '{key}' ignored", stacklevel=3)
    obj = np.asarray(arrays["object"])
    if obj.shape != () or obj.dtype.kind not in "US":
        _fail(path, "object", f"must be a string, got shape {obj.shape} dtype {obj.dtype}")
    obj = obj.item().decode(errors="replace") if obj.dtype.kind == "S" else str(obj.item())
    if not obj:
        _fail(path, "object", "is empty (expected a built-in object name or a template path)")

    arti = _float_array(arrays, "object_arti", ("F",), path)
    F = arti.shape[0]
    if F == 0:
        _fail(path, "object_arti", "has 0 frames; a sequence needs at least one")
    out = {"object_arti": arti}
    for key in ("object_rot", "object_trans"):
        out[key] = _float_array(arrays, key, ("F", 3), path)
        _check_frames(key, out[key], F, path)
    for key in ("object_arti", "object_rot", "object_trans"):
        bad = ~np.isfinite(out[key].reshape(F, -1)).all(axis=1)
        if bad.any():
            _fail(path, key, f"is not finite in frame {int(np.flatnonzero(bad)[0])} "
                  f"({int(bad.sum())} frames)")
    for side in SIDES:
        vk, fk, ok = f"{side}_verts", f"{side}_faces", f"{side}_valid"
        verts = _float_array(arrays, vk, ("F", "V", 3), path)
        _check_frames(vk, verts, F, path)
        if verts.shape[1] == 0:
            _fail(path, vk, "has no vertices")
        faces = _int_array(arrays, fk, ("T", 3), path)
        if faces.shape[0] == 0:
            _fail(path, fk, "has no faces")
        if faces.min() < 0 or faces.max() >= verts.shape[1]:
            bad = int(faces.max() if faces.max() >= verts.shape[1] else faces.min())
            _fail(path, fk, f"has vertex index {bad} outside 0..{verts.shape[1] - 1} of '{vk}'")
        if ok in arrays:
            valid = np.asarray(arrays[ok])
            if valid.shape != (F,):
                _fail(path, ok, f"has shape {valid.shape} but expected ({F},)")
            if valid.dtype != bool:
                if not np.issubdtype(valid.dtype, np.integer) or not np.isin(valid, (0, 1)).all():
                    _fail(path, ok, f"has dtype {valid.dtype} but expected bool")
                valid = valid.astype(bool)
        else:
            valid = np.ones(F, bool)
        bad = valid & ~np.isfinite(verts).all(axis=(1, 2))
        if bad.any():
            _fail(path, vk, f"is not finite in valid frame {int(np.flatnonzero(bad)[0])} "
                  f"({int(bad.sum())} frames; mark them invalid in '{ok}' or fix them)")
        out.update({vk: verts, fk: faces, ok: valid})

    if ("K" in arrays) != ("image_size" in arrays):
        have, miss = ("K", "image_size") if "K" in arrays else ("image_size", "K")
        _fail(path, have, f"is given without '{miss}' (intrinsics are in pixels of image_size)")
    if "K" in arrays:
        K = _float_array(arrays, "K", (3, 3), path)
        if not np.isfinite(K).all() or not (K[0, 0] > 0 and K[1, 1] > 0) \
                or not np.allclose(K[2], (0, 0, 1)):
            _fail(path, "K", "must be finite intrinsics [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
        size = _int_array(arrays, "image_size", (2,), path)
        if (size <= 0).any():
            _fail(path, "image_size", f"must be positive (W, H), got {size.tolist()}")
        out.update(K=K, image_size=size)
    if "world2cam" in arrays:
        w2c = _float_array(arrays, "world2cam", ("F", 4, 4), path)
        _check_frames("world2cam", w2c, F, path)
        if not np.isfinite(w2c).all():
            _fail(path, "world2cam", "is not finite")
        _rigid("world2cam", w2c, path)
        out["world2cam"] = w2c
    out.update(_dynamics_keys(arrays, F, path))
    return Sequence(object=obj, name=name, path=None if path is None else os.fspath(path), **out)


def _rigid(key: str, a: np.ndarray, path) -> None:
    rot = a[:, :3, :3]
    err = np.abs(rot @ np.swapaxes(rot, 1, 2) - np.eye(3)).max(axis=(1, 2))
    row = np.abs(a[:, 3] - (0, 0, 0, 1)).max(axis=1)
    bad = ~np.isfinite(a).all(axis=(1, 2)) | (err > _RIGID_TOL) | (row > _RIGID_TOL)
    if bad.any():
        _fail(path, key, f"is not a rigid transform in frame {int(np.flatnonzero(bad)[0])}")


def _dynamics_keys(arrays: Mapping, F: int, path) -> dict:
    """The optional keys used by the dynamics (`egophi.sim.equilibrium.dynamics`), checked."""
    out = {}
    if "fps" in arrays:
        fps = np.asarray(arrays["fps"])
        if fps.shape != () or fps.dtype.kind not in "fiu" or not float(fps) > 0 \
                or not np.isfinite(float(fps)):
            _fail(path, "fps", f"must be a positive scalar frame rate (Hz), got {fps!r}")
        out["fps"] = float(fps)
    if "gravity" in arrays:
        g = _float_array(arrays, "gravity", (3,), path)
        if not np.isfinite(g).all():
            _fail(path, "gravity", "is not finite")
        out["gravity"] = g
    if "seq2inertial" in arrays:
        S = _float_array(arrays, "seq2inertial", ("F", 4, 4), path)
        _check_frames("seq2inertial", S, F, path)
        _rigid("seq2inertial", S, path)
        out["seq2inertial"] = S
    if "support_plane" in arrays:
        plane = _float_array(arrays, "support_plane", (4,), path)
        if not np.isfinite(plane).all() or abs(np.linalg.norm(plane[:3]) - 1) > 1e-6:
            _fail(path, "support_plane", f"must be (nx, ny, nz, d) with a unit normal, got "
                  f"{plane.tolist()}")
        out["support_plane"] = plane
    if "object_valid" in arrays:
        ov = np.asarray(arrays["object_valid"])
        if ov.shape != (F,) or not (ov.dtype == bool or np.isin(ov, (0, 1)).all()):
            _fail(path, "object_valid", f"must be ({F},) bool, got shape {ov.shape} dtype {ov.dtype}")
        out["object_valid"] = ov.astype(bool)
    return out


def validate_sequence(seq: Sequence, path: str | os.PathLike | None = None) -> Sequence:
    """Check a `Sequence` (shapes, dtypes, finiteness, face ranges, frame counts).

    Args:
      seq: the sequence.
      path: file named in error messages (default: `seq.path`).

    Returns:
      A normalized copy (float64 / int64 / bool arrays).

    Raises:
      InputError: as `validate_arrays`.
    """
    path = seq.path if path is None else path
    return dataclasses.replace(validate_arrays(seq.arrays(), path, seq.name), path=seq.path)


# ---------------------------------------------------------------------- files
def read_sequence(path: str | os.PathLike) -> Sequence:
    """Read and validate a sequence `.npz`.

    Raises:
      InputError: unreadable, truncated or corrupt file, or any `validate_arrays` problem.
    """
    arrays = load_npz(path)
    return validate_arrays(arrays, path, name=Path(path).stem)


def write_sequence(path: str | os.PathLike, seq: Sequence, compress: bool = False) -> Path:
    """Validate `seq` and write it to `path` atomically (no half-written file on failure).

    Args:
      path: output `.npz`.
      seq: the sequence.
      compress: zlib-compress the arrays (smaller, slower).

    Returns:
      The path written.

    Raises:
      InputError: if `seq` is invalid (named by `path`).
    """
    path = Path(path)
    seq = validate_arrays(seq.arrays(), path, seq.name)
    save_npz(path, compress=compress, **seq.arrays())
    return path
