#!/usr/bin/env bash
# EgoPHI training/predict throughput on one GPU: batched model vs the per-sample baseline.
# Prints one table per setting and writes JSON next to it. Usage:
#   bash scripts/bench_model_gpu.sh [OUTDIR]        (default: bench_model_out)
# Each run takes a few minutes on an H100; the baseline runs out of memory at large batches
# with the 4000-vertex object, which the table reports as OOM.
set -euo pipefail
out=${1:-bench_model_out}
mkdir -p "$out"
common=(--config paper --device cuda --dtype bf16 --object-verts 1000 4000 --steps 5 --warmup 2)
egophi-learn bench "${common[@]}" --batch 8 32 64 --out "$out/eager.json"
egophi-learn bench "${common[@]}" --batch 8 32 64 --no-baseline --checkpoint --out "$out/checkpoint.json"
egophi-learn bench "${common[@]}" --batch 8 32 64 --no-baseline --compile --out "$out/compile.json"
