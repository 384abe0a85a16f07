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
  stats          {"contact_freq": {m: (V,)}, "contact_ratio": {m: float}, "force_typical":
                 {m: float}, "force_mean": {m: (V,)}, "rot_init": (3,3)} (train split; also at the
                 top level)
  force_scale    {m: float}, newtons per normalized unit
  meta           list of (seq, frame); object: the object name

Reading the dataset directory is `learn.data.data_reader`, the train statistics `learn.data.data_stats`
and the object-grouped batches `learn.data.sampling`; their public names are re-exported here.
"""

from __future__ import annotations

import os

import numpy as np
import torch
from torch.utils.data import Dataset

from egophi.learn.data.augment import roll_homography, roll_matrix, roll_vectors, warp_image
from egophi.learn.data.data_reader import (  # noqa: F401  (re-exported: the data API)
    CONTACT_KEY,
    FORCE_KEY,
    MESHES,
    DatasetReader,
    load_object_template,
    load_rgb,
    mesh_edges,
    read_label_arrays,
    read_sequence_arrays,
    template_at,
)
from egophi.learn.data.data_stats import DatasetStats, compute_stats
from egophi.learn.data.sampling import ObjectBatchSampler, balanced_weights, make_loader  # noqa: F401
from egophi.sim.core.camera import project
from egophi.sim.core.camera import scale_intrinsics as rescale_intrinsics
from egophi.sim.core.errors import InputError
from egophi.sim.formats.dataset import SPLITS
from egophi.sim.formats.sequence import SIDES

INPUT_SIZE = 224
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
_NO_ROLL = np.eye(3)
MIN_DEPTH = 1e-9  # m: projected depths are clamped to this (points behind the camera land off-image)


# ---------------------------------------------------------------------------------------------
# Geometry kernels (pure numpy; rotation, projection and the intrinsics of a resized image are
# egophi.sim's). Pixel coordinates follow OpenCV: pixel (i, j) has its centre at integer
# coordinates, so a continuous image coordinate (edges of pixels) is `u + 0.5`; boxes are given in
# continuous coordinates (x1, y1 exclusive, as the reference's `extract_2d_bboxes`).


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


def image_tensor(rgb: np.ndarray, size: int = INPUT_SIZE) -> np.ndarray:
    """(H,W,3) uint8 -> (3,size,size) float32, bilinear resize and ImageNet normalization."""
    from PIL import Image

    im = Image.fromarray(rgb).resize((size, size), Image.BILINEAR)
    x = (np.asarray(im, np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1))


# ---------------------------------------------------------------------------------------------
# The dataset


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
      roll_deg: training augmentation: roll the camera about its optical axis by an angle drawn
        uniformly from [-roll_deg, roll_deg] per sample (`learn.data.augment`); 0 = none.

    Raises:
      InputError: no such split, a missing sequence or label file, frames out of range.
    """

    def __init__(self, root: str | os.PathLike, split: str, stats: DatasetStats | None = None,
                 frames: dict[str, list[int]] | None = None, cache_sequences: int = 32,
                 input_size: int = INPUT_SIZE, stride: int = 1, roll_deg: float = 0.0):
        super().__init__(root, cache_sequences)
        if stride < 1:
            raise InputError(f"frame stride must be >= 1, got {stride}")
        if not 0.0 <= roll_deg <= 180.0:
            raise InputError(f"roll augmentation must be in [0, 180] degrees, got {roll_deg}")
        self.input_size = int(input_size)
        self.roll_deg = float(roll_deg)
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
            n_lab = len(lab[FORCE_KEY["left"]])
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
            counts[i] = sum(int(lab[CONTACT_KEY[s]][f].sum()) for s in SIDES)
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
        roll = self._roll()  # camera frame -> rolled camera frame (identity without augmentation)
        to_cam = roll @ s["cam_rot"][frame]  # label vectors: world (or camera) -> rolled camera
        obj_rot, obj_trans = roll @ s["obj_rot"][frame], roll @ s["obj_trans"][frame]
        obj_verts = template @ obj_rot.T + obj_trans
        if roll is not _NO_ROLL:
            rgb = warp_image(rgb, roll_homography(s["K"], roll))
        box = self._box(seq, frame, s, obj_verts, roll)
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
            sample[f"{side}_verts"] = roll_vectors(s[f"{side}_verts"][frame], roll)
            sample[f"{side}_valid"] = bool(s[f"{side}_valid"][frame])
        for m in MESHES:
            force = roll_vectors(lab[FORCE_KEY[m]][frame], to_cam)
            targets = force_targets(force, self.stats.force_scale[m])
            sample[CONTACT_KEY[m]] = lab[CONTACT_KEY[m]][frame].astype(np.float32)
            sample[FORCE_KEY[m]], sample[f"{m}_force_mag"], sample[f"{m}_force_dir"] = targets
        return sample

    def _roll(self) -> np.ndarray:
        """The sample's camera roll (`_NO_ROLL` without augmentation); torch's RNG draws it."""
        if self.roll_deg <= 0:
            return _NO_ROLL
        theta = (2.0 * torch.rand(()).item() - 1.0) * np.deg2rad(self.roll_deg)
        return roll_matrix(theta)

    def object_mask(self, seq: str, frame: int) -> np.ndarray:
        """(S,S) bool visible-object mask at the model input size (no augmentation; empty
        when the object is hidden); `InputError` naming the file when it is missing."""
        from PIL import Image

        path = self.layout.mask(seq, frame)
        if not path.is_file():
            raise InputError("object mask not found (the pose fit needs the dataset's masks)", path)
        mask = Image.fromarray(load_rgb(path)[..., 0])
        return np.asarray(mask.resize((self.input_size,) * 2, Image.NEAREST)) > 127

    def _box(self, seq, frame, s, obj_verts, roll=None) -> np.ndarray:
        size = (self.input_size, self.input_size)
        mask_path = self.layout.mask(seq, frame)
        box = None
        if mask_path.is_file():
            mask = load_rgb(mask_path)[..., 0]
            if roll is not None and roll is not _NO_ROLL:
                K_mask = rescale_intrinsics(s["K"], s["image_size"], mask.shape[::-1])
                mask = warp_image(mask, roll_homography(K_mask, roll))
            box = box_from_mask(mask > 127)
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
        # Also at the top level, where egophi.learn.model.losses reads them.
        batch["contact_freq"], batch["contact_ratio"] = batch["stats"]["contact_freq"], batch["stats"]["contact_ratio"]
        batch["force_typical"] = batch["stats"]["force_typical"]
        batch["rot_init"], batch["force_mean"] = batch["stats"]["rot_init"], batch["stats"]["force_mean"]
        batch["force_scale"] = dict(self.stats.force_scale)
        return batch


def batch_stats(stats: DatasetStats, obj: str, num_verts: int) -> dict:
    """The batch's `stats` entry for object `obj` of `num_verts` vertices."""
    return {
        "contact_freq": {m: torch.from_numpy(np.asarray(stats.contact_freq(m, obj, num_verts), np.float32))
                         for m in MESHES},
        "contact_ratio": {m: stats.ratio(m, obj) for m in MESHES},
        "force_typical": {m: stats.typical_force(m, obj, num_verts) for m in MESHES},
        "force_mean": {m: torch.from_numpy(np.asarray(stats.force_mean(m, obj, num_verts), np.float32))
                       for m in MESHES},
        "rot_init": torch.from_numpy(np.asarray(stats.rot_mean, np.float32).reshape(3, 3)),
    }


def to_device(batch: dict, device: torch.device) -> dict:
    """Move every tensor of a (nested) batch to `device`; other values are kept."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    return batch
