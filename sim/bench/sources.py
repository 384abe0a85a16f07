"""Realistic frames for `bench`: a synth dataset's sequences, sequence files, the ARCTIC fixture.

Beside the seeded adversarial frames (`bench.frames.make_frames`), `bench --frames-from` labels
the frames of real sequences and `--arctic-fixture` those of the converted ARCTIC fixture
(`datasets.fixtures.arctic`: MANO-fixture hands on a two-part box, through `convert arctic`).
The sequences of one object (and one pair of hand meshes) are concatenated in order, up to
`--frames` frames; fewer distinct frames than that are repeated cyclically to `--frames`, so
that throughput is measured at the asked batch sizes (the row says how many are distinct, and
errors are measured on distinct frames only). The bench labels every frame with both hands
(as the reference it scores against): a hand absent in a frame (`*_valid` false) is moved 10 m
away there, so it gets no labels, as a labeller that honours the flag gives it.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.formats.sequence import PER_FRAME_KEYS, SIDES

AWAY_M = 10.0  # absent hands are moved this far up (m)


@dataclass(frozen=True)
class FrameSet:
    """Frames of one object that every backend labels.

    Attributes:
      source:   "bench" (adversarial frames), "synth:NAME" / "arctic:NAME" (a dataset),
                "seq:NAME" (sequence files) or "arctic-fixture".
      frames:   `bench.frames.BenchFrames`.
      distinct: distinct frames before the cyclic repeat (= frames for "bench").
      sequences: names of the sequences the frames come from.
    """

    source: str
    frames: object
    distinct: int
    sequences: list = field(default_factory=list)


def _files(path: Path) -> tuple[str, list[Path]]:
    """(source label, sequence files) of a dataset, a directory of sequences or one file."""
    from egophi.sim.formats.dataset import read_dataset_info

    if path.is_file():
        return f"seq:{path.stem}", [path]
    if not path.is_dir():
        raise InputError("no such sequence file or dataset", path)
    root = path / "sequences" if (path / "sequences").is_dir() else path
    files = sorted(f for f in root.glob("*.npz") if not f.name.startswith("."))
    if not files:
        raise InputError("no sequence files (*.npz) here", root)
    label = f"seq:{path.name}"
    if (path / "dataset.json").is_file():
        label = f"{read_dataset_info(path).source}:{path.name}"
    return label, files


def _object_spec(seq, path: Path) -> str:
    """The object a sequence names, a relative template path taken from its dataset root."""
    spec = str(seq.object)
    for base in (path.parent.parent, path.parent):
        if not Path(spec).is_absolute() and (base / spec).exists():
            return str(base / spec)
    return spec


def _present(seq):
    """Both hands in every frame: an absent hand moved AWAY_M up (module docstring)."""
    changes = {}
    for s in SIDES:
        valid = getattr(seq, f"{s}_valid")
        verts = np.asarray(getattr(seq, f"{s}_verts"), np.float64)
        if valid is not None and not np.all(valid):
            verts = verts.copy()
            gone = ~np.asarray(valid, bool)
            verts[gone] = np.nan_to_num(verts[gone]) + [0.0, 0.0, AWAY_M]
            changes[f"{s}_verts"] = verts
        changes[f"{s}_valid"] = None
    return seq.replace(**changes, object_valid=None, world2cam=None, seq2inertial=None)


def _concat(seqs):
    first = seqs[0]
    return first.replace(**{k: np.concatenate([np.asarray(getattr(s, k)) for s in seqs])
                            for k in PER_FRAME_KEYS if getattr(first, k) is not None})


def load_frame_sets(paths, num_frames: int, source: str | None = None) -> list[FrameSet]:
    """Frame sets of datasets / sequence files (module docstring), one per object and hands.

    Args:
      paths: datasets (with `sequences/`), directories of sequence files, or sequence files.
      num_frames: frames per set (concatenated in order, cut, or repeated to this many).
      source: the rows' source label (default: from the path, e.g. "synth:NAME").

    Raises:
      InputError: a missing or unreadable file, an object that does not load.
    """
    from egophi.sim.bench.frames import BenchFrames
    from egophi.sim.formats.sequence import read_sequence
    from egophi.sim.objects.load import load_object

    groups: dict[tuple, list] = {}
    for p in paths:
        label, files = _files(Path(p))
        for f in files:
            seq = read_sequence(f)
            key = (source or label, _object_spec(seq, f), np.asarray(seq.left_faces).tobytes(),
                   np.asarray(seq.right_faces).tobytes())
            groups.setdefault(key, []).append(_present(seq))
    out = []
    for (label, spec, _, _), seqs in groups.items():
        take, n = [], 0
        for s in seqs:
            if n >= num_frames:
                break
            take.append(s.slice(0, num_frames - n))
            n += take[-1].num_frames
        seq = _concat(take)
        distinct = seq.num_frames
        if distinct < num_frames:
            seq = seq.select(np.arange(num_frames) % distinct)
        obj = load_object(spec)
        out.append(FrameSet(source=label, distinct=distinct, sequences=[s.name for s in take],
                            frames=BenchFrames(object=obj, sequence=seq.replace(name=label),
                                               category={})))
    return out


def arctic_fixture_sets(num_frames: int, work_dir=None, max_distinct: int = 512) -> list[FrameSet]:
    """The ARCTIC fixture (two sequences of the fixture box, MANO-fixture hands) converted
    with `convert arctic --seq-only`, as frame sets of `num_frames` frames.

    Args:
      num_frames: frames per set.
      work_dir: where the fixture and its conversion go (default: a temporary directory).
      max_distinct: at most this many frames per fixture sequence (its ego images are
        written too; more are repeated).
    """
    from egophi.sim.datasets.arctic import convert_arctic
    from egophi.sim.datasets.arctic_files import SKIP_FRAMES
    from egophi.sim.datasets.fixtures.arctic import write_arctic_fixture
    from egophi.sim.datasets.fixtures.mano import write_mano_fixture

    if work_dir is None:
        work_dir = tempfile.mkdtemp(prefix="egophi-arctic-fixture-")
    root = Path(work_dir)
    mano = root / "mano"
    mano.mkdir(parents=True, exist_ok=True)
    for side in SIDES:
        write_mano_fixture(mano / f"MANO_{side.upper()}.pkl", side)
    per_seq = min(max_distinct, max(2 * SKIP_FRAMES + 1, -(-num_frames // 2)))  # two sequences
    data = write_arctic_fixture(root / "src", num_frames=per_seq)
    files = convert_arctic(data, mano, root / "converted", seq_only=True, progress=False)
    return load_frame_sets(files, num_frames, source="arctic-fixture")


def frame_sets(config, tmp: Path) -> list[FrameSet]:
    """The frame sets of a `BenchConfig`: the adversarial frames of each of its objects, then
    its realistic ones (`frames_from`, `arctic_fixture`; the fixture is written under `tmp`)."""
    from egophi.sim.bench.frames import make_frames, upsample_object
    from egophi.sim.objects.load import load_object

    sets = []
    for name in config.objects:
        obj = load_object(name)
        if config.object_verts:
            obj = upsample_object(obj, int(config.object_verts))
        sets.append(FrameSet("bench", make_frames(obj, config.frames, config.seed,
                                                  config.hand_verts), config.frames))
    if config.frames_from:
        sets += load_frame_sets(config.frames_from, config.frames)
    if config.arctic_fixture:
        sets += arctic_fixture_sets(config.frames, Path(tmp) / "arctic-fixture")
    return sets
