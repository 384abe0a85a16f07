"""ARCTIC `raw_seqs` → sequence files in the egocentric camera frame, and the learning layout.

Conventions relied on, each from the ARCTIC code that defines it (github.com/zc-alexfan/arctic):

* Folders (`docs/data/data_doc.md`): ROOT = `arctic_data/data` holding
  `raw_seqs/<sid>/<seq>.{mano,object,egocam.dist}.npy`, `meta/misc.json`,
  `meta/object_vtemplates/<object>/{mesh.obj,parts.json}` and
  `images/<sid>/<seq>/<view>/<index:05d>.jpg` (view 0 = egocentric).
* `*.mano.npy` (`src/arctic/preprocess_dataset.py`, `construct_loader`): a pickled dict with
  `left` / `right`, each `rot (F,3)`, `pose (F,45)`, `trans (F,3)` (metres), `shape (10,)`
  (repeated over frames by ARCTIC; `(F,10)` is accepted too), `fitting_err (F,)`. The hands are
  smplx `MANO(use_pca=False, flat_hand_mean=False)` (`common/body_models.py`, `build_mano_aa`),
  left-file shapedirs fixed as ARCTIC does (`egophi.sim.hands` decides it).
* `*.object.npy` (same function): `(F,7)` = `arti` (rad), `rot` (3, axis-angle), `trans` (3,
  **millimetres**: ARCTIC divides by 1000 before `ObjectTensors`).
* Object templates (`common/object_tensors.py`): vertices in mm; `parts.json` value 0 = "top"
  (ARCTIC's `parts_ids = parts + 1`, top = 1) rotates by `arti` about -z through the template
  origin, then the global rotation and translation (`egophi.sim.objects` implements it).
* `*.egocam.dist.npy` (`construct_loader`): `R_k_cam_np (F,3,3)`, `T_k_cam_np (F,3,1)`,
  `intrinsics (3,3)`, `dist8 (8,)`; world → ego camera is `x_cam = R x + T` (`world2ego`, applied
  by `common/transforms.py` `transform_points_batch`). The ego view is 2800×2000
  (`src/arctic/processing.py`, `forward_define_bbox`; also `misc.json` `image_size[0]`).
* Distortion (`common/transforms.py` `distort_pts3d_all`): OpenCV's rational model with
  `dist8 = (k1, k2, p1, p2, k3, k4, k5, k6)`; the ego images are distorted, while ARCTIC's own
  egocentric training projects with the pinhole `K_ego`. We do the same: `K` is pinhole and the
  distortion is *ignored for projection* (recorded in `dataset.json`); `distort_masks=True`
  renders the masks from distorted vertices (ARCTIC's vertex displacement) to match the pixels.
* Image ↔ annotation sync (`src/datasets/arctic_dataset.py`, `scripts_data/crop_images.py`):
  annotation frame `f` shows in image `f + misc[sid]["ioi_offset"]`.
* Frames used (`src/arctic/split.py`, `glob_fnames`): image indices `10 .. F-11` ("ignore first
  10 and last 10 frames as images may be entirely black"), i.e. annotation frames
  `i - ioi_offset` for those `i`, kept when `0 <= f < F` and the image exists.
* Egocentric protocol (ARCTIC p2, as in the EgoPHI paper, Sec. 5): `s05` is the evaluation
  subject; `s03` (hidden test ground truth) is absent; every other subject trains.

Output (DESIGN.md "Sequence file" / "Learning dataset"): hands and object in the ego camera
frame (`world2cam` = identity), `K` for the stored image size, object key
`objects/<name>` (the copied template, relative to the dataset root). For the dynamics
(`egophi-sim balance`): `fps` = 30 (ARCTIC's capture rate), `seq2inertial` = the inverse of
`world2ego` per frame (the head camera moves, so the camera frame is not inertial) and
`gravity` = `ARCTIC_GRAVITY` in ARCTIC's world (motion-capture) frame. ASSUMPTION, not read from
ARCTIC's code: that frame is taken to be z-up; pass `egophi-sim balance --gravity` to override.
The converter machinery shared with `convert_h2o` (images, masks, labels, resumable writing)
lives here too.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from egophi.sim.errors import InputError
from egophi.sim.fileio import load_json
from egophi.sim.sequence import SIDES

if TYPE_CHECKING:
    from egophi.sim.sequence import Sequence

log = logging.getLogger("egophi.sim.convert")

SUBJECTS = ("s01", "s02", "s03", "s04", "s05", "s06", "s07", "s08", "s09", "s10")
EVAL_SUBJECT = "s05"
ABSENT_SUBJECTS = ("s03",)
EGO_VIEW = 0
SKIP_FRAMES = 10
EGO_IMAGE_SIZE = (2800, 2000)
DEFAULT_IMAGE_SIZE = (840, 600)  # ARCTIC's own ego down-scaling, EGO_IMAGE_SCALE = 0.3
RAW_SUFFIXES = (".mano.npy", ".object.npy", ".egocam.dist.npy")
TEMPLATE_FILES = ("mesh.obj", "parts.json")
ARCTIC_FPS = 30.0  # capture rate of ARCTIC's annotations and images, Hz
ARCTIC_GRAVITY = (0.0, 0.0, -9.81)  # m/s^2 in ARCTIC's world frame (assumed z-up, see above)
LABEL_BACKENDS = ("mjx", "mujoco", "reference")


# =============================================================================================
# Containers
# =============================================================================================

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


@dataclass(frozen=True, eq=False)
class ConvertedSequence:
    """A converted sequence before it is written (shared by the ARCTIC and H2O converters).

    Attributes:
      name: output sequence name.
      sequence: the `Sequence`, camera frame, `K` in pixels of the *output* image size.
      object_name: object template name (key of `dataset.json` `objects`).
      frames: (N,) annotation frames to use (images and masks are written for these).
      images: frame -> source image path, for every frame in `frames`.
      source_size: (W, H) of the source images.
      dist8: (8,) distortion applied to the mask vertices, or None (pinhole masks).
      split: "train", "val" or "test".
      extra: JSON-ready per-sequence metadata for `dataset.json`.
    """

    name: str
    sequence: Sequence
    object_name: str
    frames: list[int]
    images: dict[int, Path]
    source_size: tuple[int, int]
    dist8: np.ndarray | None
    split: str
    extra: dict = field(default_factory=dict)


# =============================================================================================
# Pure kernels (numpy, no I/O)
# =============================================================================================

def transform_points(R: np.ndarray, T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Per-frame rigid transform `R x + T`.

    Args:
      R: (F,3,3) rotations.
      T: (F,3) translations.
      points: (F,N,3) points.

    Returns:
      (F,N,3) transformed points.
    """
    return np.einsum("fij,fnj->fni", R, points) + T[:, None, :]


def object_pose_to_camera(rot: np.ndarray, trans: np.ndarray, R: np.ndarray,
                          T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Object pose `v = R(rot) A v0 + trans` in world → the same pose in the camera frame.

    `R_c (R(rot) A v0 + trans) + T_c = (R_c R(rot)) A v0 + (R_c trans + T_c)`.

    Args:
      rot: (F,3) axis-angle, world.
      trans: (F,3) metres, world.
      R: (F,3,3) world → camera rotations.
      T: (F,3) world → camera translations.

    Returns:
      rot_cam (F,3) axis-angle, trans_cam (F,3) metres.
    """
    from egophi.sim.rotation import axis_angle_to_matrix, matrix_to_axis_angle

    rot_cam = matrix_to_axis_angle(R @ axis_angle_to_matrix(rot))
    trans_cam = np.einsum("fij,fj->fi", R, trans) + T
    return rot_cam, trans_cam


def distort_points(points_cam: np.ndarray, dist8: np.ndarray) -> np.ndarray:
    """Move camera-frame points so that a pinhole projection lands on the distorted pixel.

    OpenCV's rational model (ARCTIC `distort_pts3d_all`): with `x = X/Z`, `y = Y/Z`, `r² = x²+y²`,
    `x' = x (1 + k1 r² + k2 r⁴ + k3 r⁶)/(1 + k4 r² + k5 r⁴ + k6 r⁶) + 2 p1 x y + p2 (r² + 2x²)`
    (y likewise), returned as `(x' Z, y' Z, Z)`.

    Args:
      points_cam: (..., 3) camera-frame points, Z > 0.
      dist8: (8,) (k1, k2, p1, p2, k3, k4, k5, k6).

    Returns:
      (..., 3) displaced points.
    """
    k1, k2, p1, p2, k3, k4, k5, k6 = np.asarray(dist8, np.float64).reshape(8)
    z = points_cam[..., 2]
    x, y = points_cam[..., 0] / z, points_cam[..., 1] / z
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3) / (1 + k4 * r2 + k5 * r2 ** 2 + k6 * r2 ** 3)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd * z, yd * z, z], axis=-1)


def rasterize_silhouette(points_cam: np.ndarray, faces: np.ndarray, K: np.ndarray,
                         image_size: tuple[int, int], near: float = 1e-3,
                         budget: int = 4_000_000) -> np.ndarray:
    """Binary silhouette of a triangle mesh seen by a pinhole camera (no shading, no depth).

    A pixel is set when its centre (integer coordinates, OpenCV) lies inside or on the edge of
    a projected triangle. Triangles with a vertex closer than `near` are skipped (the object is
    in front of an egocentric camera; no clipping is attempted). Triangles are bucketed by
    bounding-box size so each bucket is tested on a padded pixel grid at numpy speed.

    Args:
      points_cam: (V,3) camera-frame vertices, metres.
      faces: (T,3) triangles.
      K: (3,3) intrinsics in pixels of `image_size`.
      image_size: (W, H).
      near: smallest vertex depth drawn, metres.
      budget: most pixel tests per numpy batch (memory bound).

    Returns:
      (H, W) bool mask.
    """
    W, H = int(image_size[0]), int(image_size[1])
    mask = np.zeros((H, W), bool)
    points_cam, faces = np.asarray(points_cam, np.float64), np.asarray(faces, np.int64)
    z = points_cam[:, 2]
    faces = faces[(z[faces] > near).all(axis=1)]
    if len(faces) == 0:
        return mask
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = points_cam[:, :2] / z[:, None] @ np.asarray(K)[:2, :2].T + np.asarray(K)[:2, 2]
    tri = uv[faces]  # (T,3,2)
    lo = np.maximum(np.ceil(tri.min(axis=1)).astype(np.int64), 0)
    hi = np.minimum(np.floor(tri.max(axis=1)).astype(np.int64), [W - 1, H - 1])
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    keep = (hi >= lo).all(axis=1) & (np.abs(area) > 1e-12) & np.isfinite(area)
    tri, lo, hi, area = tri[keep], lo[keep], hi[keep], area[keep]
    if len(tri) == 0:
        return mask
    size = (hi - lo + 1).max(axis=1)
    cap = 1 << np.ceil(np.log2(size)).astype(np.int64)  # bucket: next power of two
    for c_ in np.unique(cap):
        idx = np.flatnonzero(cap == c_)
        step = max(1, budget // int(c_ * c_))
        offs = np.arange(int(c_))
        for s in range(0, len(idx), step):
            j = idx[s:s + step]
            xs = lo[j, 0, None] + offs  # (n,c)
            ys = lo[j, 1, None] + offs
            px, py = xs[:, None, :].astype(np.float64), ys[:, :, None].astype(np.float64)  # (n,1,c), (n,c,1)
            inside = np.ones((len(j), int(c_), int(c_)), bool)
            sign, t = np.sign(area[j]), tri[j]
            for k in range(3):  # edge function A y - B x + C >= 0, oriented by the area's sign
                p0, p1 = t[:, k], t[:, (k + 1) % 3]
                A, B = (p1[:, 0] - p0[:, 0]) * sign, (p1[:, 1] - p0[:, 1]) * sign
                C = B * p0[:, 0] - A * p0[:, 1]
                inside &= (A[:, None, None] * py + C[:, None, None]) >= B[:, None, None] * px
            inside &= (xs <= hi[j, 0, None])[:, None, :] & (ys <= hi[j, 1, None])[:, :, None]
            n_, r, q = np.nonzero(inside)
            mask[ys[n_, r], xs[n_, q]] = True
    return mask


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


def mano_vertices(model, rot: np.ndarray, pose: np.ndarray, shape: np.ndarray,
                  trans: np.ndarray, chunk: int = 512) -> np.ndarray:
    """Posed MANO vertices of every frame (float64, metres), in chunks of frames.

    Args:
      model: `HandModel` (axis-angle pose, `hand_pose_dim` = 45).
      rot: (F,3); pose: (F,45); shape: (F,10); trans: (F,3).

    Returns:
      (F,V,3) vertices.
    """
    out = []
    for s in range(0, len(rot), chunk):
        sl = slice(s, s + chunk)
        out.append(model.forward(rot[sl], pose[sl], shape[sl], trans[sl]).vertices)
    return np.concatenate(out, axis=0)


def recording_to_sequence(rec: ArcticRecording, hands: dict, object_ref: str,
                          image_size: tuple[int, int] | None = None,
                          source_size: tuple[int, int] = EGO_IMAGE_SIZE):
    """Pose the hands and bring hands and object into the ego camera frame.

    Args:
      rec: the recording.
      hands: side -> `HandModel` (ARCTIC: `use_pca=False`, `flat_hand_mean=False`).
      object_ref: the sequence's `object` key.
      image_size: (W, H) the intrinsics are given for (rescaled from `source_size`), or None
        for `source_size`.
      source_size: (W, H) of the ego images `rec.K` belongs to (ARCTIC: 2800×2000).

    Returns:
      `Sequence` in the camera frame, `world2cam` = identity.
    """
    from egophi.sim.camera import scale_intrinsics
    from egophi.sim.sequence import Sequence

    R, T, F = rec.R_k_cam, rec.T_k_cam, rec.num_frames
    verts = {side: transform_points(R, T, mano_vertices(
        hands[side], *(getattr(rec, f"{side}_{k}") for k in ("rot", "pose", "shape", "trans"))))
        for side in SIDES}
    arti = rec.object_params[:, 0]
    rot_cam, trans_cam = object_pose_to_camera(rec.object_params[:, 1:4],
                                               rec.object_params[:, 4:7] * 1e-3, R, T)
    source_size = tuple(int(v) for v in source_size)
    size = source_size if image_size is None else tuple(int(v) for v in image_size)
    K = scale_intrinsics(rec.K, source_size, size) if size != source_size else rec.K
    world2ego = np.tile(np.eye(4), (F, 1, 1))
    world2ego[:, :3, :3], world2ego[:, :3, 3] = R, np.asarray(T).reshape(F, 3)
    return Sequence(object=object_ref, object_arti=arti, object_rot=rot_cam,
                    object_trans=trans_cam, left_verts=verts["left"], right_verts=verts["right"],
                    left_faces=hands["left"].faces, right_faces=hands["right"].faces,
                    K=np.asarray(K, np.float64), image_size=np.asarray(size, np.int64),
                    world2cam=np.tile(np.eye(4), (F, 1, 1)), fps=ARCTIC_FPS,
                    gravity=np.asarray(ARCTIC_GRAVITY), seq2inertial=np.linalg.inv(world2ego),
                    name=rec.key)


# =============================================================================================
# Readers
# =============================================================================================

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


# =============================================================================================
# Writing (shared by the converters)
# =============================================================================================

def copy_template(src: Path, dest: Path, files: dict[str, Path] | None = None,
                  extra: dict[str, str] | None = None) -> None:
    """Copy an object template into the dataset (atomically; an existing copy is kept).

    Args:
      src: template folder (used for error messages).
      dest: `objects/<name>` of the dataset.
      files: destination name -> source file (default: ARCTIC's mesh.obj and parts.json).
      extra: destination name -> text to write beside them (e.g. object.json).

    Raises:
      InputError: a missing source file.
    """
    from egophi.sim.fileio import atomic_dir

    if (dest / "mesh.obj").is_file():
        return
    files = files or {n: src / n for n in TEMPLATE_FILES}
    for path in files.values():
        if not path.is_file():
            raise InputError("object template file not found", path)
    with atomic_dir(dest) as tmp:
        for name, path in files.items():
            shutil.copyfile(path, tmp / name)
        for name, text in (extra or {}).items():
            (tmp / name).write_text(text)


def sequence_done(layout, name: str, seq_only: bool) -> bool:
    """Whether a sequence is complete on disk (its label file, or sequence file, is written last)."""
    if seq_only:
        return layout.sequence(name).is_file()
    return (layout.labels(name).is_file() and layout.sequence(name).is_file()
            and (layout.root / ".convert" / f"{name}.json").is_file())


def _scene_for(layout, obj_dir: Path, hands_spec: str, cache: dict):
    """One scene per object, built once under `.scenes/` and reused by every sequence."""
    key = str(obj_dir)
    if key not in cache:
        from egophi.sim.scene import load_or_build_scene

        # ARCTIC meshes need not be closed (egophi.sim.objects); one scene serves all
        # sequences, so no per-sequence culling.
        scene = load_or_build_scene(str(obj_dir), layout.root / ".scenes" / obj_dir.name,
                                    hands=hands_spec, cull=False, require_closed=False,
                                    progress=False)
        cache[key] = scene
    return cache[key]


def write_images_and_masks(layout, item: ConvertedSequence, obj, image_size: tuple[int, int],
                           jpeg_quality: int = 92, progress: bool = False) -> None:
    """Resized JPEG copies and object masks of `item.frames`, each folder written atomically.

    Raises:
      InputError: a missing or unreadable source image, or one of an unexpected size.
    """
    from PIL import Image
    from tqdm import tqdm

    from egophi.sim.fileio import atomic_dir

    seq = item.sequence
    W, H = (int(v) for v in image_size)
    posed = obj.pose(*(np.asarray(getattr(seq, k))[np.asarray(item.frames, np.int64)]
                       for k in ("object_arti", "object_rot", "object_trans")))
    if item.dist8 is not None:
        posed = distort_points(posed, item.dist8)
    with atomic_dir(layout.image(item.name, 0).parent) as img_dir, \
            atomic_dir(layout.mask(item.name, 0).parent) as mask_dir:
        for i, f in enumerate(tqdm(item.frames, desc=item.name, leave=False, disable=not progress,
                                   unit="frame")):
            src = item.images[f]
            try:
                with Image.open(src) as im:
                    if im.size != tuple(item.source_size):
                        raise InputError(f"image is {im.size[0]}x{im.size[1]}, expected "
                                         f"{item.source_size[0]}x{item.source_size[1]}", src)
                    im = im.convert("RGB").resize((W, H), Image.BILINEAR)
            except OSError as e:
                raise InputError(f"unreadable image ({e})", src) from None
            im.save(img_dir / f"{f:05d}.jpg", quality=jpeg_quality)
            mask = rasterize_silhouette(posed[i], obj.faces, seq.K, (W, H))
            Image.fromarray(mask.astype(np.uint8) * 255).save(mask_dir / f"{f:05d}.png")


def write_converted(layout, item: ConvertedSequence, obj_dir: Path, image_size, label_backend: str,
                    hands_spec: str, scenes: dict, progress: bool = False) -> dict:
    """Write one sequence of the learning layout: images, masks, sequence, meta, labels (last).

    Returns:
      The per-sequence summary (JSON-ready).
    """
    from egophi.sim.fileio import save_json
    from egophi.sim.labels import compute_labels, write_labels
    from egophi.sim.objects import load_object
    from egophi.sim.sequence import write_sequence

    obj = load_object(str(obj_dir))
    if item.frames:
        write_images_and_masks(layout, item, obj, image_size, progress=progress)
    write_sequence(layout.sequence(item.name), item.sequence)
    labelled = item.sequence.replace(object=str(obj_dir.resolve()))
    scene = None if label_backend == "reference" else _scene_for(layout, obj_dir, hands_spec, scenes)
    labels = compute_labels(labelled, scene, backend=label_backend, progress=False)
    contact = np.any([np.asarray(labels.hand(side)[1]).any(axis=1) for side in SIDES], axis=0)
    summary = {"object": item.object_name, "split": item.split, "frames": list(map(int, item.frames)),
               "num_frames": int(item.sequence.num_frames),
               "contact_frames": round(float(contact.mean()), 4), **item.extra}
    save_json(layout.root / ".convert" / f"{item.name}.json", summary)
    labels.meta["sequence"] = item.name
    write_labels(layout.labels(item.name), labels)
    return summary


def read_summary(layout, name: str) -> dict:
    """The summary `write_converted` left for a finished sequence ({} when absent)."""
    path = layout.root / ".convert" / f"{name}.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def finish_dataset(layout, source: str, names: list[str], objects: dict[str, str],
                   image_size, extra: dict):
    """Write `dataset.json` from the summaries of the finished sequences.

    Returns:
      The `DatasetInfo`.
    """
    from egophi.sim.dataset import DatasetInfo, write_dataset_info

    summaries = {n: read_summary(layout, n) for n in names}
    splits: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for n, s in summaries.items():
        splits.setdefault(s.get("split", "train"), []).append(n)
    info = DatasetInfo(name=layout.root.resolve().name, source=source, objects=objects,
                       splits={k: sorted(v) for k, v in splits.items()}, K=None,
                       image_size=[int(v) for v in image_size], hands="mano",
                       frames={n: s.get("frames", []) for n, s in summaries.items()},
                       extra={**extra, "sequences": summaries})
    write_dataset_info(layout.root, info)
    return info


def check_options(image_size, label_backend: str) -> None:
    """Reject bad converter options before any work starts."""
    if image_size is not None and (len(image_size) != 2 or min(int(v) for v in image_size) < 1):
        raise InputError(f"--image-size must be two positive integers W H, got {list(image_size)}")
    if label_backend not in LABEL_BACKENDS:
        raise InputError(f"unknown label backend {label_backend!r} (choose from {', '.join(LABEL_BACKENDS)})")


def load_hands(mano_dir: str | os.PathLike, **options) -> dict:
    """side -> MANO `HandModel` from a folder holding MANO_LEFT.pkl and MANO_RIGHT.pkl."""
    from egophi.sim.hands import load_hand

    if not Path(mano_dir).is_dir():
        raise InputError("MANO model directory not found", mano_dir)
    return {side: load_hand(mano_dir, side=side, **options) for side in SIDES}


# =============================================================================================
# ARCTIC driver
# =============================================================================================

def convert_arctic(root: str | os.PathLike, mano_dir: str | os.PathLike, out: str | os.PathLike,
                   subjects: Iterable[str] | None = None, sequences: Iterable[str] | None = None,
                   seq_only: bool = False, image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
                   label_backend: str = "mjx", distort_masks: bool = False,
                   include_absent: bool = False, progress: bool = True):
    """Convert ARCTIC sequences into sequence files or a learning dataset.

    Finished sequences are skipped, so an interrupted run resumes; every file is written
    atomically.

    Args:
      root: ARCTIC data root (`arctic_data/data` or a folder above it).
      mano_dir: folder with MANO_RIGHT.pkl and MANO_LEFT.pkl.
      out: output folder.
      subjects: subjects to convert (default: all found; s03 is skipped unless
        `include_absent`).
      sequences: sequence names (`box_grab_01` or `s01/box_grab_01`) to convert.
      seq_only: write only `sequences/<sid>_<seq>.npz` (+ `objects/`), K for the source
        images (misc.json `image_size[0]`, 2800×2000).
      image_size: (W, H) of the stored images; K is rescaled to it.
      label_backend: "mjx", "mujoco" or "reference".
      distort_masks: render masks from distorted vertices (match the distorted pixels).
      include_absent: also convert subjects absent from the ego protocol (to "train").
      progress: tqdm progress bars.

    Returns:
      `DatasetInfo` (learning layout) or the list of sequence files written (`seq_only`).

    Raises:
      InputError: a bad root, options, MANO folder or input file (named), before or while
        converting; finished sequences stay valid.
    """
    from tqdm import tqdm

    from egophi.sim.dataset import DatasetLayout

    check_options(image_size, label_backend)
    root = find_root(root)
    misc = read_misc(root)
    pairs = list_recordings(root, subjects, sequences)
    if not include_absent:
        pairs = [(s, n) for s, n in pairs if protocol_split(s) is not None]
        if not pairs:
            raise InputError(f"only subjects absent from the ego protocol {list(ABSENT_SUBJECTS)} "
                             "were selected", root)
    if unknown := sorted({s for s, _ in pairs} - set(misc)):
        raise InputError(f"subject(s) {unknown} not in misc.json", root / "meta" / "misc.json")
    hands = load_hands(mano_dir, use_pca=False, flat_hand_mean=False)
    layout = DatasetLayout(out)
    layout.root.mkdir(parents=True, exist_ok=True)
    objects, scenes, names = {}, {}, []  # scenes: one per object, reused
    todo = [(s, n) for s, n in pairs if not sequence_done(layout, f"{s}_{n}", seq_only)]
    bar = tqdm(total=len(pairs), initial=len(pairs) - len(todo), desc="arctic", unit="seq",
               disable=not progress)
    for sid, name in pairs:
        obj_name = name.split("_")[0]
        copy_template(root / "meta" / "object_vtemplates" / obj_name, layout.object_dir(obj_name))
        objects[obj_name] = f"objects/{obj_name}"
        names.append(f"{sid}_{name}")
    for sid, name in todo:
        rec = read_recording(root, sid, name)
        obj_dir = layout.object_dir(rec.object_name)
        ref = f"objects/{rec.object_name}"
        if seq_only:
            from egophi.sim.sequence import write_sequence

            write_sequence(layout.sequence(rec.key),
                           recording_to_sequence(rec, hands, ref, None, misc[sid]["image_size"]))
            bar.update(1)
            continue
        offset = misc[sid]["ioi_offset"]
        image_dir = root / "images" / sid / name / str(EGO_VIEW)
        images = {f: image_dir / f"{f + offset:05d}.jpg" for f in ego_frames(rec.num_frames, offset)}
        images = {f: path for f, path in images.items() if path.is_file()}
        frames = sorted(images)
        if not frames:
            raise InputError(f"no egocentric images for frames {SKIP_FRAMES}..{rec.num_frames - SKIP_FRAMES - 1} "
                             f"(image index = frame + ioi_offset {offset})", image_dir)
        item = ConvertedSequence(
            name=rec.key,
            sequence=recording_to_sequence(rec, hands, ref, image_size, misc[sid]["image_size"]),
            object_name=rec.object_name, frames=frames, images=images,
            source_size=misc[sid]["image_size"], dist8=rec.dist8 if distort_masks else None,
            split=protocol_split(sid) or "train",
            extra={"subject": sid, "ioi_offset": offset, "dist8": rec.dist8.tolist(),
                   "missing_images": len(ego_frames(rec.num_frames, offset)) - len(frames)})
        write_converted(layout, item, obj_dir, image_size, label_backend, str(mano_dir), scenes,
                        progress=progress)
        bar.update(1)
    bar.close()
    if seq_only:
        return [layout.sequence(n) for n in names]
    return finish_dataset(layout, "arctic", names, objects, image_size, extra={
        "converter": "egophi-sim convert arctic", "root": str(root), "label_backend": label_backend,
        "frame": "egocentric camera (OpenCV); world2cam = identity",
        "protocol": {"eval_subject": EVAL_SUBJECT, "absent_subjects": list(ABSENT_SUBJECTS),
                     "skip_frames": SKIP_FRAMES, "image_index": "frame + ioi_offset",
                     "val": "empty: ARCTIC's ego protocol evaluates on s05 only"},
        "distortion": {"model": "OpenCV rational dist8 = (k1, k2, p1, p2, k3, k4, k5, k6)",
                       "images": "ARCTIC's distorted ego frames, resized (not undistorted)",
                       "projection": "pinhole K; distortion ignored, as in ARCTIC's ego training",
                       "masks": "distorted vertices (match the pixels)" if distort_masks
                       else "pinhole projection (consistent with K)"},
        "hands": {"model": "MANO", "use_pca": False, "flat_hand_mean": False},
        "masks": "full silhouette of the posed object mesh (numpy rasterizer; hands do not occlude)",
        "images": {"source_size": {s: list(misc[s]["image_size"]) for s in sorted({s for s, _ in pairs})},
                   "size": [int(v) for v in image_size], "format": "JPEG, bilinear resize"},
    })
