"""The learning-dataset directory layout (DESIGN.md, "Learning dataset").

```
DATASET/
  dataset.json                      splits, objects, camera defaults (DatasetInfo)
  sequences/<seq>.npz               sequence file (egophi.sim.formats.sequence)
  labels/<seq>.npz                  label file (egophi.sim.label.compute)
  images/<seq>/<frame:05d>.jpg      egocentric RGB
  masks/<seq>/<frame:05d>.png       object mask (uint8, 255 = object)
  objects/<name>/                   object templates that are not built in
```
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path

from egophi.sim.core.errors import InputError
from egophi.sim.core.fileio import load_json, save_json

SCHEMA = "egophi-dataset/1"
SPLITS = ("train", "val", "test", "ood")


@dataclass(frozen=True)
class DatasetInfo:
    """Contents of `dataset.json`.

    Attributes:
      name: dataset name.
      source: "synth", "arctic" or "h2o".
      objects: object name -> "builtin:NAME" or a template path relative to the dataset root.
      splits: split name ("train", "val", "test", "ood") -> sequence names.
      K: (3,3) default intrinsics in pixels of `image_size`, or None.
      image_size: (W, H) of the stored images, or None.
      hands: "builtin" or "mano".
      frames: optional sequence name -> frame indices to use (others are skipped).
      extra: free-form metadata (generator parameters, protocol notes, versions).
    """

    name: str
    source: str
    objects: dict[str, str]
    splits: dict[str, list[str]]
    K: list[list[float]] | None = None
    image_size: list[int] | None = None
    hands: str = "builtin"
    frames: dict[str, list[int]] = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    def sequences(self, split: str | None = None) -> list[str]:
        """Sequence names of one split, or of all splits (unique, in order)."""
        if split is not None:
            if split not in self.splits:
                raise InputError(f"no split {split!r} (have {sorted(self.splits)})")
            return list(self.splits[split])
        seen: dict[str, None] = {}
        for names in self.splits.values():
            seen.update(dict.fromkeys(names))
        return list(seen)


class DatasetLayout:
    """Paths inside a dataset directory."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    @property
    def info_path(self) -> Path:
        return self.root / "dataset.json"

    def sequence(self, seq: str) -> Path:
        return self.root / "sequences" / f"{seq}.npz"

    def labels(self, seq: str) -> Path:
        return self.root / "labels" / f"{seq}.npz"

    def image(self, seq: str, frame: int) -> Path:
        return self.root / "images" / seq / f"{frame:05d}.jpg"

    def mask(self, seq: str, frame: int) -> Path:
        return self.root / "masks" / seq / f"{frame:05d}.png"

    def object_dir(self, name: str) -> Path:
        return self.root / "objects" / name

    def resolve_object(self, info: DatasetInfo, name: str) -> str:
        """The `load_object` argument for an object of this dataset."""
        ref = info.objects.get(name, name)
        if ref.startswith("builtin:"):
            return ref.split(":", 1)[1]
        p = Path(ref)
        return str(p if p.is_absolute() else self.root / p)


def write_dataset_info(root: str | os.PathLike, info: DatasetInfo) -> Path:
    """Write `dataset.json` atomically and return its path."""
    path = DatasetLayout(root).info_path
    save_json(path, {"schema": SCHEMA, **dataclasses.asdict(info)})
    return path


def read_dataset_info(root: str | os.PathLike) -> DatasetInfo:
    """Read and check `dataset.json` of a dataset directory."""
    path = DatasetLayout(root).info_path
    if not path.is_file():
        raise InputError("not a dataset directory (no dataset.json)", Path(root))
    raw = load_json(path)
    if raw.get("schema") != SCHEMA:
        raise InputError(f"schema is {raw.get('schema')!r}, expected {SCHEMA!r}", path)
    names = {f.name for f in dataclasses.fields(DatasetInfo)}
    missing = [k for k in ("name", "source", "objects", "splits") if k not in raw]
    if missing:
        raise InputError(f"missing key(s) {missing}", path)
    info = DatasetInfo(**{k: v for k, v in raw.items() if k in names})
    for split, seqs in info.splits.items():
        if not isinstance(seqs, list) or not all(isinstance(s, str) for s in seqs):
            raise InputError(f"split {split!r} must be a list of sequence names", path)
    return info
