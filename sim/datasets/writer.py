"""Writing sequences of the learning layout (DESIGN.md "Learning dataset"), shared by every producer.

`egophi-sim synth` and the dataset converters (`convert_arctic`, `convert_h2o`) write their
frames and labels through this module, so their datasets are laid out alike:

- `write_frames`: `images/<seq>/<f:05d>.jpg` and `masks/<seq>/<f:05d>.png` (object mask,
  0 / 255), each folder written atomically (a crash leaves no half-written folder).
- `SceneCache`: one label scene per object, built once under `<dataset>/.scenes/<name>` and
  reused by every sequence of that object; `SceneCache.label` computes a sequence's labels
  with it (a backend without `needs_scene`, `cpu` or `reference`, builds none).
- `read_summary`: a per-sequence JSON summary written earlier, or {} (resuming runs).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np


def write_frames(layout, name: str, frames: Iterable, jpeg_quality: int = 92) -> int:
    """Write a sequence's images and object masks, each folder atomically.

    Args:
      layout: `DatasetLayout` of the dataset.
      name: sequence name.
      frames: iterable of (frame index, RGB image (H,W,3) uint8 array or PIL image,
        (H,W) bool object mask); consumed inside the atomic folders, so an error raised while
        producing a frame leaves the previous folders in place.
      jpeg_quality: JPEG quality of the images.

    Returns:
      Number of frames written.
    """
    from PIL import Image

    from egophi.sim.core.fileio import atomic_dir

    count = 0
    with atomic_dir(layout.image(name, 0).parent) as img_dir, \
            atomic_dir(layout.mask(name, 0).parent) as mask_dir:
        for f, rgb, mask in frames:
            image = rgb if isinstance(rgb, Image.Image) else Image.fromarray(rgb)
            image.save(img_dir / f"{f:05d}.jpg", quality=jpeg_quality)
            Image.fromarray(np.asarray(mask).astype(np.uint8) * 255).save(mask_dir / f"{f:05d}.png")
            count += 1
    return count


class SceneCache:
    """One label scene per object of a dataset, built on first use and reused.

    Args:
      root: dataset directory; scenes go to `<root>/.scenes/<object folder name>`.
      hands: hand spec of the scenes ("builtin" or a MANO directory).
      **build_options: further `egophi.sim.scene.build.load_or_build_scene` options (e.g. the
        converters' `cull=False, require_closed=False`).
    """

    def __init__(self, root: str | os.PathLike, hands: str, **build_options):
        self.root, self.hands, self.options = Path(root), hands, build_options
        self._scenes: dict[str, object] = {}
        self._objects: dict[str, object] = {}

    def get(self, obj_ref: str | os.PathLike):
        """The scene of an object (built-in name or template directory)."""
        key = str(obj_ref)
        if key not in self._scenes:
            from egophi.sim.scene.build import load_or_build_scene

            self._scenes[key] = load_or_build_scene(key, self.root / ".scenes" / Path(key).name,
                                                    hands=self.hands, progress=False,
                                                    **self.options)
        return self._scenes[key]

    def label(self, seq, obj_ref: str | os.PathLike, backend: str, workers: int | None = None):
        """`Labels` of a sequence with the scene of `obj_ref`, or for a backend without
        `needs_scene` with the object `obj_ref` names; `workers`: host processes of a forking
        backend (1 in a dataset worker process: no pool inside the pool; None: every CPU)."""
        from egophi.sim.label.backends import registry
        from egophi.sim.label.compute import compute_labels

        if registry.get(backend).needs_scene:
            return compute_labels(seq, self.get(obj_ref), backend=backend, progress=False)
        key = str(obj_ref)
        if key not in self._objects:  # the spec names it (a mesh file: not `seq.object`)
            from egophi.sim.objects.load import load_object

            self._objects[key] = load_object(key)
        return compute_labels(seq, None, backend=backend, progress=False, workers=workers,
                              obj=self._objects[key])


def read_summary(path: str | os.PathLike) -> dict:
    """A JSON summary written for a finished sequence, or {} when absent or unreadable."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}
