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
  left-file shapedirs fixed as ARCTIC does (`egophi.sim.hands.load` decides it).
* `*.object.npy` (same function): `(F,7)` = `arti` (rad), `rot` (3, axis-angle), `trans` (3,
  **millimetres**: ARCTIC divides by 1000 before `ObjectTensors`).
* Object templates (`common/object_tensors.py`): vertices in mm; `parts.json` value 0 = "top"
  (ARCTIC's `parts_ids = parts + 1`, top = 1) rotates by `arti` about -z through the template
  origin, then the global rotation and translation (`egophi.sim.objects.load` implements it).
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
ARCTIC's files are read by `egophi.sim.datasets.arctic_files`; the machinery shared with `convert_h2o`
(images, masks, labels, resumable writing) is `egophi.sim.datasets.convert_common`.
"""


from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.datasets.arctic_files import (
    ABSENT_SUBJECTS,
    EGO_IMAGE_SIZE,
    EGO_VIEW,
    EVAL_SUBJECT,
    SKIP_FRAMES,
    ArcticRecording,
    ego_frames,
    find_root,
    list_recordings,
    protocol_split,
    read_misc,
    read_recording,
)
from egophi.sim.datasets.convert_common import (
    ConvertedSequence,
    check_options,
    converter_scenes,
    copy_template,
    finish_dataset,
    load_hands,
    mano_vertices,
    sequence_done,
    write_converted,
)
from egophi.sim.formats.sequence import SIDES
from egophi.sim.label.backends import registry

log = logging.getLogger("egophi.sim.convert")

DEFAULT_IMAGE_SIZE = (840, 600)  # ARCTIC's own ego down-scaling, EGO_IMAGE_SCALE = 0.3
ARCTIC_FPS = 30.0  # capture rate of ARCTIC's annotations and images, Hz
ARCTIC_GRAVITY = (0.0, 0.0, -9.81)  # m/s^2 in ARCTIC's world frame (assumed z-up, see above)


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
    from egophi.sim.core.rotation import axis_angle_to_matrix, matrix_to_axis_angle

    rot_cam = matrix_to_axis_angle(R @ axis_angle_to_matrix(rot))
    trans_cam = np.einsum("fij,fj->fi", R, trans) + T
    return rot_cam, trans_cam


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
    from egophi.sim.core.camera import scale_intrinsics
    from egophi.sim.formats.sequence import Sequence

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


def convert_arctic(root: str | os.PathLike, mano_dir: str | os.PathLike, out: str | os.PathLike,
                   subjects: Iterable[str] | None = None, sequences: Iterable[str] | None = None,
                   seq_only: bool = False, image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
                   label_backend: str = registry.DEFAULT, distort_masks: bool = False,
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
      label_backend: `registry.choices()` (`auto` resolved once; dataset.json records the
        backend that ran).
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

    from egophi.sim.formats.dataset import DatasetLayout
    from egophi.sim.formats.sequence import write_sequence

    label_backend = check_options(image_size, label_backend)
    root = find_root(root)
    misc = read_misc(root)
    pairs = _selected(root, misc, subjects, sequences, include_absent)
    hands = load_hands(mano_dir, use_pca=False, flat_hand_mean=False)
    layout = DatasetLayout(out)
    layout.root.mkdir(parents=True, exist_ok=True)
    scenes = converter_scenes(layout, str(mano_dir))
    objects, names = {}, []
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
        if seq_only:
            write_sequence(layout.sequence(rec.key), recording_to_sequence(
                rec, hands, f"objects/{rec.object_name}", None, misc[sid]["image_size"]))
        else:
            item = _converted(root, rec, misc[sid], hands, image_size, distort_masks)
            write_converted(layout, item, layout.object_dir(rec.object_name), image_size,
                            label_backend, scenes, progress=progress)
        bar.update(1)
    bar.close()
    if seq_only:
        return [layout.sequence(n) for n in names]
    return finish_dataset(layout, "arctic", names, objects, image_size,
                          extra=_dataset_extra(root, misc, pairs, image_size, label_backend,
                                               distort_masks))


def _selected(root: Path, misc: dict, subjects, sequences, include_absent: bool) -> list:
    """The (subject, sequence) pairs to convert; `InputError` when none or unknown to misc.json."""
    pairs = list_recordings(root, subjects, sequences)
    if not include_absent:
        pairs = [(s, n) for s, n in pairs if protocol_split(s) is not None]
        if not pairs:
            raise InputError(f"only subjects absent from the ego protocol {list(ABSENT_SUBJECTS)} "
                             "were selected", root)
    if unknown := sorted({s for s, _ in pairs} - set(misc)):
        raise InputError(f"subject(s) {unknown} not in misc.json", root / "meta" / "misc.json")
    return pairs


def _converted(root: Path, rec: ArcticRecording, misc: dict, hands: dict, image_size,
               distort_masks: bool) -> ConvertedSequence:
    """A recording with the protocol's egocentric frames and images, ready to write."""
    sid, offset = rec.subject, misc["ioi_offset"]
    image_dir = root / "images" / sid / rec.name / str(EGO_VIEW)
    images = {f: image_dir / f"{f + offset:05d}.jpg" for f in ego_frames(rec.num_frames, offset)}
    images = {f: path for f, path in images.items() if path.is_file()}
    frames = sorted(images)
    if not frames:
        raise InputError(f"no egocentric images for frames {SKIP_FRAMES}..{rec.num_frames - SKIP_FRAMES - 1} "
                         f"(image index = frame + ioi_offset {offset})", image_dir)
    return ConvertedSequence(
        name=rec.key,
        sequence=recording_to_sequence(rec, hands, f"objects/{rec.object_name}", image_size,
                                       misc["image_size"]),
        object_name=rec.object_name, frames=frames, images=images,
        source_size=misc["image_size"], dist8=rec.dist8 if distort_masks else None,
        split=protocol_split(sid) or "train",
        extra={"subject": sid, "ioi_offset": offset, "dist8": rec.dist8.tolist(),
               "missing_images": len(ego_frames(rec.num_frames, offset)) - len(frames)})


def _dataset_extra(root: Path, misc: dict, pairs: list, image_size, label_backend: str,
                   distort_masks: bool) -> dict:
    """The `extra` entry of an ARCTIC dataset's `dataset.json`."""
    return {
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
    }
