"""Mean +- std over seeds of the evaluate JSONs of scripts/cpu_small.sh, as Markdown tables.

    python3 scripts/summarize_runs.py OUT_DIR

Reads OUT_DIR/eval_{run}_{split}.json (runs irm_s*, noirm_s*, abl_*; with their `EgoPHI+fit`
rows when evaluated with --fit-pose) and
OUT_DIR/eval_baselines_{split}.json (constant, and proximity under the ground-truth pose =
the oracle).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np

METRICS = (("hand contact F1", "hand_contact", "f1"), ("hand force MAE N", "hand_force", "mae_n"),
           ("object contact F1", "object_contact", "f1"), ("object force MAE N", "object_force", "mae_n"),
           ("hand contact P", "hand_contact", "precision"), ("hand contact R", "hand_contact", "recall"))


def cell(values: list[float], spec: str = ".3f") -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    if len(values) == 1:
        return format(values[0], spec)
    return f"{format(np.mean(values), spec)} ± {format(np.std(values, ddof=1), spec)}"


def main(out: Path) -> None:
    for split in ("test", "ood"):
        runs: dict[str, list[dict]] = {}
        for path in sorted(out.glob(f"eval_*_{split}.json")):
            name = path.name[len("eval_"):-len(f"_{split}.json")]
            if name == "baselines":
                continue
            group = re.sub(r"_s\d+$", "", name)
            runs.setdefault(group, []).append(json.loads(path.read_text())["results"])
        base = out / f"eval_baselines_{split}.json"
        rows: dict[str, list[dict]] = {}
        for group, results in runs.items():
            rows[f"EgoPHI {group} (n={len(results)})"] = [r["EgoPHI"] for r in results]
            fitted = [r["EgoPHI+fit"] for r in results if "EgoPHI+fit" in r]
            if fitted:  # evaluate --fit-pose
                rows[f"EgoPHI {group} + pose fit (n={len(fitted)})"] = fitted
            if group == "irm":
                rows["proximity, predicted pose (irm)"] = [r["proximity"] for r in results if "proximity" in r]
                rows["constant"] = [results[0]["constant"]]
        if base.is_file():
            b = json.loads(base.read_text())["results"]
            rows["oracle: proximity, GT pose"] = [b["proximity"]] if "proximity" in b else []
            rows.setdefault("constant", [b["constant"]])
        frames = next((json.loads(p.read_text())["frames"] for p in out.glob(f"eval_*_{split}.json")), 0)
        print(f"\n### {split} ({frames} frames)\n")
        print("| row | " + " | ".join(m[0] for m in METRICS)
              + " | MPV mm per iteration | MPV-S mm per iteration |")
        print("|---" * (len(METRICS) + 3) + "|")
        for name, results in rows.items():
            cells = [cell([r[g][k] for r in results]) for _, g, k in METRICS]
            for key in ("mpv_mm", "mpv_sym_mm"):
                mpv = [r[key] for r in results if r.get(key)]
                cells.append(", ".join(cell(list(col), ".1f") for col in zip(*mpv)) if mpv else "-")
            print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
