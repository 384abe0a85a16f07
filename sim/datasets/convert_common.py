"""Machinery shared by the dataset converters (`convert_arctic`, `convert_h2o`).

A converter reads a dataset's files into `ConvertedSequence`s (a camera-frame `Sequence`, the
frames to keep and their source images); `write_converted` writes one of them in the learning
layout (resized images, object masks, sequence file, summary, labels last, through
`egophi.sim.datasets.writer`), `sequence_done` tells a finished one (resuming runs), and
`finish_dataset` writes `dataset.json` from the summaries.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.datasets.writer import SceneCache
from egophi.sim.datasets.writer import read_summary as _read_json
from egophi.sim.formats.sequence import SIDES
from egophi.sim.label.backends import registry

if TYPE_CHECKING:
    from egophi.sim.formats.sequence import Sequence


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


def check_options(image_size, label_backend: str) -> str:
    """Reject bad converter options before any work starts; the label backend that runs
    (`auto` resolved: `registry.resolve`)."""
    if image_size is not None and (len(image_size) != 2 or min(int(v) for v in image_size) < 1):
        raise InputError(f"--image-size must be two positive integers W H, got {list(image_size)}")
    if label_backend not in registry.choices():
        raise InputError(f"unknown label backend {label_backend!r} (choose from "
                         f"{', '.join(registry.choices())})")
    return registry.resolve(label_backend)


def load_hands(mano_dir: str | os.PathLike, **options) -> dict:
    """side -> MANO `HandModel` from a folder holding MANO_LEFT.pkl and MANO_RIGHT.pkl."""
    from egophi.sim.hands.load import load_hand

    if not Path(mano_dir).is_dir():
        raise InputError("MANO model directory not found", mano_dir)
    return {side: load_hand(mano_dir, side=side, **options) for side in SIDES}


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


def copy_template(src: Path, dest: Path, files: dict[str, Path] | None = None,
                  extra: dict[str, str] | None = None) -> None:
    """Copy an object template into the dataset (atomically; an existing copy is kept).

    Args:
      src: template folder (used for error messages).
      dest: `objects/<name>` of the dataset.
      files: destination name -> source file (default: `mesh.obj` and `parts.json` of `src`).
      extra: destination name -> text to write beside them (e.g. object.json).

    Raises:
      InputError: a missing source file.
    """
    from egophi.sim.core.fileio import atomic_dir

    if (dest / "mesh.obj").is_file():
        return
    files = files or {n: src / n for n in ("mesh.obj", "parts.json")}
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


def converter_scenes(layout, hands_spec: str) -> SceneCache:
    """The scenes of a conversion: one per object under `.scenes/`, reused by every sequence.

    Dataset meshes need not be closed (`egophi.sim.objects.load`); one scene serves all sequences,
    so no per-sequence culling.
    """
    return SceneCache(layout.root, hands_spec, cull=False, require_closed=False)


def write_images_and_masks(layout, item: ConvertedSequence, obj, image_size: tuple[int, int],
                           jpeg_quality: int = 92, progress: bool = False) -> None:
    """Resized JPEG copies and object masks of `item.frames`, each folder written atomically.

    Raises:
      InputError: a missing or unreadable source image, or one of an unexpected size.
    """
    from tqdm import tqdm

    from egophi.sim.datasets.silhouette import distort_points
    from egophi.sim.datasets.writer import write_frames

    seq = item.sequence
    posed = obj.pose(*(np.asarray(getattr(seq, k))[np.asarray(item.frames, np.int64)]
                       for k in ("object_arti", "object_rot", "object_trans")))
    if item.dist8 is not None:
        posed = distort_points(posed, item.dist8)
    frames = tqdm(item.frames, desc=item.name, leave=False, disable=not progress, unit="frame")
    write_frames(layout, item.name, _resized_frames(item, obj, posed, frames, image_size),
                 jpeg_quality)


def _resized_frames(item: ConvertedSequence, obj, posed, frames, image_size):
    """(frame, resized RGB image, rasterized object mask) of every frame."""
    from PIL import Image

    from egophi.sim.datasets.silhouette import rasterize_silhouette

    W, H = (int(v) for v in image_size)
    for i, f in enumerate(frames):
        src = item.images[f]
        try:
            with Image.open(src) as im:
                if im.size != tuple(item.source_size):
                    raise InputError(f"image is {im.size[0]}x{im.size[1]}, expected "
                                     f"{item.source_size[0]}x{item.source_size[1]}", src)
                im = im.convert("RGB").resize((W, H), Image.BILINEAR)
        except OSError as e:
            raise InputError(f"unreadable image ({e})", src) from None
        yield f, im, rasterize_silhouette(posed[i], obj.faces, item.sequence.K, (W, H))


def write_converted(layout, item: ConvertedSequence, obj_dir: Path, image_size, label_backend: str,
                    scenes: SceneCache, progress: bool = False) -> dict:
    """Write one sequence of the learning layout: images, masks, sequence, meta, labels (last).

    `scenes` holds one scene per object (`converter_scenes`).

    Returns:
      The per-sequence summary (JSON-ready).
    """
    from egophi.sim.core.fileio import save_json
    from egophi.sim.formats.labels import write_labels
    from egophi.sim.formats.sequence import write_sequence
    from egophi.sim.objects.load import load_object

    obj = load_object(str(obj_dir))
    if item.frames:
        write_images_and_masks(layout, item, obj, image_size, progress=progress)
    write_sequence(layout.sequence(item.name), item.sequence)
    labelled = item.sequence.replace(object=str(obj_dir.resolve()))
    labels = scenes.label(labelled, obj_dir, label_backend)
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
    return _read_json(layout.root / ".convert" / f"{name}.json")


def finish_dataset(layout, source: str, names: list[str], objects: dict[str, str],
                   image_size, extra: dict):
    """Write `dataset.json` from the summaries of the finished sequences.

    Returns:
      The `DatasetInfo`.
    """
    from egophi.sim.formats.dataset import DatasetInfo, write_dataset_info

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
