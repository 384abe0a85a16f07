"""GPU check of `egophi-learn fit`: bf16 training speed and resume fidelity on CUDA.

Writes the synthetic fixture dataset to a temporary directory, then

1. trains `--steps` steps uninterrupted (CUDA, bf16 autocast) and times the steady state;
2. trains the same run in two halves (`--max-steps`, then `--resume`) and compares the
   per-step losses with the uninterrupted run (bit-identical on CPU; on CUDA, atomics in
   scatter/index kernels may leave last-bit differences, reported as the max abs difference);
3. prints a short table.

Run (on a machine with a GPU):  python scripts/fit_gpu_check.py --config tiny --steps 40
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="tiny", help="model preset (default: tiny)")
    p.add_argument("--steps", type=int, default=40, help="optimizer steps per run (default: 40)")
    p.add_argument("--batch", type=int, default=4, help="frames per batch (default: 4)")
    p.add_argument("--device", default="cuda", help="device (default: cuda)")
    args = p.parse_args()

    from egophi.learn.testing import write_synthetic_dataset
    from egophi.learn.train.fit import TrainConfig, fit

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        write_synthetic_dataset(data, num_sequences=6, num_frames=16)
        base = dict(data=str(data), config=args.config, epochs=10_000, batch=args.batch, lr=1e-3,
                    device=args.device)
        t0 = time.perf_counter()
        full = fit(TrainConfig(out=f"{tmp}/full", max_steps=args.steps, **base))
        wall = time.perf_counter() - t0
        half = args.steps // 2
        fit(TrainConfig(out=f"{tmp}/part", max_steps=half, **base))
        part = fit(TrainConfig(out=f"{tmp}/part", max_steps=args.steps, resume=True, **base))
    diff = max(abs(a - b) for a, b in zip(full.losses, part.losses))
    print(f"{'device':<8} {'config':<7} {'steps':>5} {'batch':>5} {'s/step (incl. startup)':>22} "
          f"{'first loss':>10} {'last loss':>10} {'resume max |dloss|':>18}")
    print(f"{args.device:<8} {args.config:<7} {full.step:>5} {args.batch:>5} {wall / full.step:>22.3f} "
          f"{full.losses[0]:>10.4f} {full.losses[-1]:>10.4f} {diff:>18.2e}")


if __name__ == "__main__":
    main()
