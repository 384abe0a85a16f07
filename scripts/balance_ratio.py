#!/usr/bin/env python
"""Penalty vs equilibrium force totals on synth sequences and on the ARCTIC fixture.

Builds (or reuses) a small synth dataset of the paper's validation objects (cube, cylinder; all
touch types and motions, exact reference labels) and the converted ARCTIC look-alike fixture
(`egophi.sim.datasets.fixtures`), balances both with `egophi-sim balance`, and prints per object the
median per-frame penalty total, equilibrium total, required |F| and their ratios, beside the
paper's SOFA-vs-FTIR table (cylinder 1.02 vs 1.21 N, cube 1.61 vs 1.67 N). CPU only.

    python scripts/balance_ratio.py --work /tmp/balance_ratio --json results_cpu/balance_ratio.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

PAPER = {"cylinder": {"sofa_N": 1.02, "ftir_N": 1.21}, "cube": {"sofa_N": 1.61, "ftir_N": 1.67}}


def _synth(work: Path, sequences: int, frames: int) -> Path:
    from egophi.sim.cli import main

    out = work / "synth"
    assert main(["synth", "--objects", "cube", "cylinder", "--sequences", str(sequences),
                 "--frames", str(frames), "--out", str(out), "--label-backend", "reference",
                 "--iters", "120", "--seed", "3", "--no-progress"]) == 0
    return out


def _arctic(work: Path) -> Path:
    from egophi.sim.datasets.arctic import convert_arctic
    from egophi.sim.datasets.fixtures.arctic import write_arctic_fixture
    from egophi.sim.datasets.fixtures.mano import write_mano_fixture

    root, mano, out = work / "arctic_raw", work / "mano", work / "arctic"
    if not (out / "dataset.json").is_file():
        write_arctic_fixture(root)
        mano.mkdir(parents=True, exist_ok=True)
        for side in ("right", "left"):
            write_mano_fixture(mano / f"MANO_{side.upper()}.pkl", side)
        convert_arctic(root, mano, out, image_size=(56, 40), label_backend="reference",
                       progress=False)
    return out


def _balance(dataset: Path) -> None:
    from egophi.sim.cli import main

    assert main(["balance", "--labels", str(dataset), "--sequence", str(dataset), "--out",
                 str(dataset), "--no-progress", "--device", "cpu", "--x64"]) == 0


def _ratios(dataset: Path) -> dict:
    from egophi.sim.bench.balance import force_ratio
    from egophi.sim.formats.labels import read_labels

    by_object: dict[str, list] = {}
    for f in sorted((dataset / "labels").glob("*.npz")):
        lab = read_labels(f)
        by_object.setdefault(str(lab.meta.get("object", f.stem)).split("/")[-1], []).append(lab)
    return {obj: force_ratio(labs) for obj, labs in by_object.items()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", default="/tmp/egophi_balance_ratio", help="working directory")
    p.add_argument("--sequences", type=int, default=3, help="synth sequences per object")
    p.add_argument("--frames", type=int, default=32, help="frames per synth sequence")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args()
    work = Path(args.work)
    result = {"paper_sofa_vs_ftir": PAPER}
    for name, make in (("synth", lambda: _synth(work, args.sequences, args.frames)),
                       ("arctic_fixture", lambda: _arctic(work))):
        dataset = make()
        _balance(dataset)
        result[name] = _ratios(dataset)
    print(json.dumps(result, indent=2))
    if args.json:
        from egophi.sim.core.fileio import save_json

        save_json(args.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
