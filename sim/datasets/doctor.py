"""Check an ARCTIC or H2O download before a long conversion and list exactly what is missing.

`check_arctic` / `check_h2o` walk the layouts the converters read (`egophi.sim.datasets.arctic`,
`egophi.sim.datasets.h2o`, whose docstrings cite the public sources of each convention) and
return a `Report`: every missing file or folder by path, and, for a sample of sequences, every
array of an unexpected shape (the converters' own readers are run on them, so the doctor and
the converter agree on what is valid). Nothing is written.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError

MISSING, BAD = "missing", "bad"


@dataclass(frozen=True)
class Problem:
    """One finding.

    Attributes:
      kind: "missing" (file or folder absent) or "bad" (present but unusable).
      path: the file or folder concerned.
      message: what is wrong.
    """

    kind: str
    path: str
    message: str

    def line(self) -> str:
        """One printable line."""
        return f"{self.kind:<8}{self.path}" + (f": {self.message}" if self.message else "")


@dataclass(frozen=True)
class Report:
    """Result of a check.

    Attributes:
      kind: "arctic" or "h2o".
      root: the data root checked.
      problems: findings, in walk order.
      counts: what was found (subjects, sequences, ...), for the summary line.
    """

    kind: str
    root: str
    problems: tuple[Problem, ...]
    counts: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """No problem found."""
        return not self.problems


class _Findings:
    def __init__(self):
        self.items: list[Problem] = []

    def missing(self, path, message: str = "") -> None:
        self.items.append(Problem(MISSING, os.fspath(path), message))

    def bad(self, path, message: str) -> None:
        self.items.append(Problem(BAD, os.fspath(path), message))

    def from_error(self, e: InputError, fallback) -> None:
        path = e.path or os.fspath(fallback)
        message = str(e).removeprefix(f"{path}: ")
        (self.missing if message.startswith("file not found") else self.bad)(path, message)


def _spread(items: list, n: int) -> list:
    """`n` items spread evenly over `items` (all of them when n >= len)."""
    if n >= len(items):
        return list(items)
    return [items[i] for i in np.linspace(0, len(items) - 1, max(n, 0)).round().astype(int)] if n > 0 else []


def _check_mano(mano_dir, found: _Findings) -> None:
    from egophi.sim.hands.mano import load_mano

    mano_dir = Path(mano_dir)
    if not mano_dir.is_dir():
        found.missing(mano_dir, "MANO model directory")
        return
    for side in ("RIGHT", "LEFT"):
        path = mano_dir / f"MANO_{side}.pkl"
        if not path.is_file():
            found.missing(path, "MANO model file (from mano.is.tue.mpg.de)")
            continue
        try:
            load_mano(path)
        except InputError as e:
            found.from_error(e, path)


# =============================================================================================
# ARCTIC
# =============================================================================================

def check_arctic(root: str | os.PathLike, mano_dir: str | os.PathLike | None = None,
                 sample: int = 3, subjects=None) -> Report:
    """Check an ARCTIC download (`arctic_data/data` or a folder above it).

    Checks: `raw_seqs/<sid>/` of every ego-protocol subject (s03 is optional), the three files of
    every sequence (`.mano.npy`, `.object.npy`, `.egocam.dist.npy`), the ego image folder
    `images/<sid>/<seq>/0/`, `meta/misc.json` (an `ioi_offset` per subject), the object
    templates (`meta/object_vtemplates/<obj>/mesh.obj`, `parts.json`), the MANO files, and the
    array shapes and first image size of `sample` sequences spread over the download.

    Args:
      root: the download.
      mano_dir: MANO folder to check too (None: skipped).
      sample: sequences whose arrays are read.
      subjects: subjects expected (default: s01..s10 without s03).

    Raises:
      InputError: `root` is not a directory.
    """
    from egophi.sim.datasets import arctic_files as ca

    base = Path(root)
    if not base.is_dir():
        raise InputError("ARCTIC root directory not found", base)
    try:
        data = ca.find_root(base)
    except InputError:
        data = base / "arctic_data" / "data" if (base / "arctic_data").is_dir() else base
    found = _Findings()
    counts = {"subjects": 0, "sequences": 0, "objects": 0, "sampled": 0}
    expected = list(subjects) if subjects else [s for s in ca.SUBJECTS if s not in ca.ABSENT_SUBJECTS]
    raw = data / "raw_seqs"
    misc = None
    misc_path = data / "meta" / "misc.json"
    if not misc_path.is_file():
        found.missing(misc_path, "ARCTIC meta (ioi_offset, image sizes)")
    else:
        try:
            misc = ca.read_misc(data)
        except InputError as e:
            found.from_error(e, misc_path)
    if not raw.is_dir():
        found.missing(raw, "ARCTIC raw sequences (download the mocap / raw_seqs archives)")
        subject_dirs = []
    else:
        subject_dirs = sorted(p for p in raw.iterdir() if p.is_dir())
        for sid in expected:
            if not (raw / sid).is_dir():
                found.missing(raw / sid, "subject folder")
    complete, objects = [], set()
    for sdir in subject_dirs:
        if subjects and sdir.name not in subjects:
            continue
        counts["subjects"] += 1
        if misc is not None and sdir.name not in misc:
            found.bad(misc_path, f"no entry for subject {sdir.name!r}")
        complete += _arctic_subject_files(data, sdir, counts, objects, found)
    for obj in sorted(objects):
        counts["objects"] += 1
        for fname in ca.TEMPLATE_FILES:
            path = data / "meta" / "object_vtemplates" / obj / fname
            if not path.is_file():
                found.missing(path, f"object template of {obj!r}")
    if mano_dir is not None:
        _check_mano(mano_dir, found)
    for sid, name in _spread(complete, sample):
        counts["sampled"] += 1
        _sample_arctic_sequence(data, sid, name, misc, found)
    return Report("arctic", str(data), tuple(found.items), counts)


def _arctic_subject_files(data: Path, sdir: Path, counts: dict, objects: set,
                          found: _Findings) -> list[tuple[str, str]]:
    """Check the raw files and image folder of every sequence of one subject.

    Returns:
      (subject, sequence) of the complete sequences; `counts` and `objects` are updated.
    """
    from egophi.sim.datasets import arctic_files as ca

    sid, complete, stems = sdir.name, [], set()
    for suffix in ca.RAW_SUFFIXES:
        stems |= {p.name[: -len(suffix)] for p in sdir.glob(f"*{suffix}")}
    for name in sorted(stems):
        counts["sequences"] += 1
        ok = True
        for suffix in ca.RAW_SUFFIXES:
            if not (sdir / f"{name}{suffix}").is_file():
                found.missing(sdir / f"{name}{suffix}")
                ok = False
        img = data / "images" / sid / name / str(ca.EGO_VIEW)
        if not img.is_dir():
            found.missing(img, "egocentric image folder")
            ok = False
        elif next(img.glob("*.jpg"), None) is None:
            found.missing(img / "%05d.jpg", "no egocentric images in the folder")
            ok = False
        objects.add(name.split("_")[0])
        if ok:
            complete.append((sid, name))
    return complete


def _sample_arctic_sequence(data: Path, sid: str, name: str, misc: dict | None,
                            found: _Findings) -> None:
    """Read one sequence's arrays and check its first image and the protocol frames' images."""
    from egophi.sim.datasets import arctic_files as ca

    try:
        rec = ca.read_recording(data, sid, name)
    except InputError as e:
        found.from_error(e, data / "raw_seqs" / sid / name)
        return
    if misc is None or sid not in misc:
        return
    img = data / "images" / sid / name / str(ca.EGO_VIEW)
    _check_first_image(img, "*.jpg", misc[sid]["image_size"], found)
    offset = misc[sid]["ioi_offset"]
    lacking = [f for f in ca.ego_frames(rec.num_frames, offset)
               if not (img / f"{f + offset:05d}.jpg").is_file()]
    if lacking:
        f = lacking[0]
        found.missing(img / f"{f + offset:05d}.jpg",
                      f"image of frame {f}" + (f" (and {len(lacking) - 1} more frames)"
                                               if len(lacking) > 1 else ""))


def _check_first_image(folder: Path, pattern: str, size, found: _Findings) -> None:
    from PIL import Image

    first = next(iter(sorted(folder.glob(pattern))), None)
    if first is None:
        return
    try:
        with Image.open(first) as im:
            if size is not None and tuple(im.size) != tuple(size):
                found.bad(first, f"image is {im.size[0]}x{im.size[1]}, expected {size[0]}x{size[1]}")
    except OSError as e:
        found.bad(first, f"unreadable image ({e})")


# =============================================================================================
# H2O
# =============================================================================================

def check_h2o(root: str | os.PathLike, mano_dir: str | os.PathLike | None = None,
              objects_dir: str | os.PathLike | None = None, sample: int = 3,
              subjects=None) -> Report:
    """Check an H2O ego download (`subject<N>_ego/<seq>/<take>/cam4/`).

    Checks: subject folders 1..4, per take `rgb/`, `cam_intrinsics.txt`, `hand_pose_mano/`,
    `obj_pose_rt/` and that every annotated frame has its pose and image files; the object
    meshes (`<name>/<name>.obj`) of the classes the takes use; the MANO files; the value counts
    of every annotation file of `sample` takes (the converter's reader).

    Args:
      root: the download.
      mano_dir: MANO folder to check too (None: skipped).
      objects_dir: object mesh folder to check too (None: skipped).
      sample: takes whose annotation files are all read.
      subjects: subject numbers expected (default: 1, 2, 3, 4).

    Raises:
      InputError: `root` is not a directory.
    """
    from egophi.sim.datasets import h2o as ch

    root = Path(root)
    if not root.is_dir():
        raise InputError("H2O root directory not found", root)
    found = _Findings()
    counts = {"subjects": 0, "takes": 0, "sampled": 0}
    present = {}
    for p in sorted(root.iterdir()):
        m = ch._SUBJECT_RE.match(p.name)
        if p.is_dir() and m:
            present.setdefault(int(m.group(1)), p)
    expected = [int(str(s).removeprefix("subject").removesuffix("_ego")) for s in subjects] \
        if subjects else [1, 2, 3, 4]
    for sid in expected:
        if sid not in present:
            found.missing(root / f"subject{sid}_ego", "subject folder")
    takes = []
    for _sid, sdir in sorted(present.items()):
        counts["subjects"] += 1
        for seq in sorted(p for p in sdir.iterdir() if p.is_dir()):
            for take in sorted(p for p in seq.iterdir() if p.is_dir()):
                counts["takes"] += 1
                cam = take / ch.EGO_CAM
                if not cam.is_dir():
                    found.missing(cam, "egocentric camera folder")
                    continue
                if _check_take_files(cam, found):
                    takes.append(cam)
    classes = set()
    for cam in takes:
        files = sorted(ch.annotation_dir(cam, ch.OBJ_DIRS).glob("*.txt"))
        for path in _spread(files, 3):
            try:
                classes.add(int(np.loadtxt(path).reshape(-1)[0]))
            except (OSError, ValueError, IndexError):
                found.bad(path, "unreadable object pose")
    if objects_dir is not None:
        objects_dir = Path(objects_dir)
        if not objects_dir.is_dir():
            found.missing(objects_dir, "H2O object mesh directory")
        else:
            for cls in sorted(c for c in classes if 0 < c < len(ch.CLASS_NAMES)):
                name = ch.CLASS_NAMES[cls]
                path = objects_dir / name / f"{name}.obj"
                if not path.is_file():
                    found.missing(path, f"object mesh of class {cls} ({name})")
    if mano_dir is not None:
        _check_mano(mano_dir, found)
    for cam in _spread(takes, sample):
        counts["sampled"] += 1
        try:
            take = ch.read_take(cam)
        except InputError as e:
            found.from_error(e, cam)
            continue
        _check_first_image(cam / "rgb", "*.png", take["size"], found)
    return Report("h2o", str(root), tuple(found.items), counts)


def _check_take_files(cam: Path, found: _Findings) -> bool:
    """Presence checks of one cam4 folder; True when it can be read."""
    from egophi.sim.datasets import h2o as ch

    ok = True
    hand_dir, obj_dir = ch.annotation_dir(cam, ch.HAND_DIRS), ch.annotation_dir(cam, ch.OBJ_DIRS)
    for folder in (cam / "rgb", hand_dir, obj_dir):
        if not folder.is_dir():
            found.missing(folder, "folder")
            ok = False
    if not (cam / "cam_intrinsics.txt").is_file():
        found.missing(cam / "cam_intrinsics.txt")
        ok = False
    if not ok:
        return False
    hands = ch.frame_indices(hand_dir, ".txt")
    if not hands:
        found.missing(hand_dir / "%06d.txt", "no hand pose files")
        return False
    for folder, suffix in ((obj_dir, ".txt"), (cam / "rgb", ".png")):
        have = set(ch.frame_indices(folder, suffix))
        lacking = [f for f in hands if f not in have]
        if lacking:
            extra = f" (and {len(lacking) - 1} more frames)" if len(lacking) > 1 else ""
            found.missing(folder / f"{lacking[0]:06d}{suffix}", f"frame {lacking[0]}{extra}")
    return True


def report_text(report: Report) -> str:
    """The report as printed by `egophi-sim doctor`."""
    lines = [p.line() for p in report.problems]
    counts = ", ".join(f"{v} {k}" for k, v in report.counts.items())
    verdict = "all good" if report.ok else f"{len(report.problems)} problem(s)"
    lines.append(f"{report.kind} download at {report.root}: {verdict} ({counts})")
    return "\n".join(lines)


def report_json(report: Report) -> str:
    """The report as JSON."""
    return json.dumps({"kind": report.kind, "root": report.root, "ok": report.ok,
                       "counts": report.counts,
                       "problems": [{"kind": p.kind, "path": p.path, "message": p.message}
                                    for p in report.problems]}, indent=2)
