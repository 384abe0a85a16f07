#!/usr/bin/env bash
# Multi-GPU scaling of EgoPHI: labelling frames/s (MJX, frames sharded over the GPUs of one
# process, egophi.sim.label.ray) and training samples/s (DDP, one process per GPU under torchrun,
# egophi.learn.train.distributed) for 1, 2, 4, 8 GPUs. Prints one scaling table, writes JSON lines.
#
#   bash scripts/multi_gpu_bench.sh [OUTDIR]            (default: multi_gpu_bench_out)
#
# Settings (environment variables, defaults in brackets):
#   GPUS            device counts to run, capped at the GPUs present        ["1 2 4 8"]
#   LABEL_OBJECT    built-in object of the labelling scene                  [box_lid]
#   LABEL_FRAMES    frames of the synthetic labelling sequence              [32768]
#   LABEL_BATCH     frames per GPU per call (weak scaling: fixed per GPU)   [1024]
#   TRAIN_CONFIG    model preset (paper | tiny)                             [paper]
#   TRAIN_BATCH     samples per GPU per step                                [8]
#   TRAIN_OBJ_VERTS object vertices of the synthetic training batch         [1000]
#   TRAIN_STEPS / TRAIN_WARMUP  timed / untimed DDP steps                   [10 / 3]
#   BENCH_CPU=1     smoke run without GPUs: XLA host devices + gloo on CPU (numbers meaningless)
# Labelling reports steady-state frames/s (compile excluded: one untimed warm-up pass first);
# training reports global samples/s = GPUs x batch / step time, bf16 autocast,
# fixed synthetic batches on the device (no data loading: this isolates compute + all-reduce).
set -euo pipefail
out=${1:-multi_gpu_bench_out}
mkdir -p "$out"
out=$(cd "$out" && pwd)
GPUS=${GPUS:-"1 2 4 8"}
if [[ "${BENCH_CPU:-0}" == 1 ]]; then
  have=$(echo $GPUS | tr ' ' '\n' | sort -n | tail -1)
  device=cpu
  export XLA_FLAGS="--xla_force_host_platform_device_count=$have ${XLA_FLAGS:-}"
  export JAX_PLATFORMS=cpu CUDA_VISIBLE_DEVICES=""
else
  have=$(nvidia-smi -L 2>/dev/null | grep -c '^GPU' || true)
  [[ "$have" -ge 1 ]] || { echo "no GPU found (nvidia-smi -L); BENCH_CPU=1 for a CPU smoke run" >&2; exit 1; }
  device=cuda
fi
counts=()
for n in $GPUS; do [[ "$n" -le "$have" ]] && counts+=("$n"); done
echo "devices: $have ($device); running: ${counts[*]}"
: > "$out/results.jsonl"

# ---------------------------------------------------------------- labelling (one process)
cat > "$out/label_bench.py" <<'PY'
import json, os, sys, time
import numpy as np
import trimesh
import jax
from egophi.sim.objects.load import load_object
from egophi.sim.scene.build import build_scene
from egophi.sim.formats.sequence import Sequence
from egophi.sim.label.compute import compute_labels

out, counts = sys.argv[1], [int(c) for c in sys.argv[2:]]
name, F = os.environ.get("LABEL_OBJECT", "box_lid"), int(os.environ.get("LABEL_FRAMES", 32768))
B = int(os.environ.get("LABEL_BATCH", 1024))
obj, rng = load_object(name), np.random.default_rng(0)
ico = trimesh.creation.icosphere(subdivisions=3)  # 642 vertices, a hand-sized blob
bv, bf = np.asarray(ico.vertices) * (0.045, 0.02, 0.05), np.asarray(ico.faces, np.int64)
lo, hi = obj.arti_range
arti = rng.uniform(lo, lo + 0.5 * (hi - lo), F)
rot, trans = rng.normal(0, 0.5, (F, 3)), rng.normal(0, 0.2, (F, 3))
posed = obj.pose(arti, rot, trans)
pick = lambda: posed[np.arange(F), rng.integers(obj.num_verts, size=F)][:, None]  # noqa: E731
seq = Sequence(object=name, object_arti=arti, object_rot=rot, object_trans=trans,
               left_verts=bv + pick(), right_verts=bv + pick(), left_faces=bf, right_faces=bf)
t = time.perf_counter()
scene = build_scene(name, os.path.join(out, "scene"), sequence=seq.slice(0, min(F, 4096)),
                    cull=False, progress=False)
print(f"scene {time.perf_counter() - t:.1f} s, {jax.devices()}", file=sys.stderr)
for n in counts:
    devs = jax.local_devices()[:n]
    # warm-up on the whole sequence: compiles every zone size that its overflow reruns need
    compute_labels(seq, scene, devices=devs, batch=B, progress=False)
    t = time.perf_counter()
    lab = compute_labels(seq, scene, devices=devs, batch=B, progress=False)
    s = time.perf_counter() - t
    row = {"kind": "label", "gpus": n, "per_gpu_batch": lab.meta["per_device_batch"],
           "throughput": F / s, "unit": "frames/s", "seconds": s, "frames": F,
           "contacts": int(lab.left_contact.sum() + lab.right_contact.sum())}
    print(json.dumps(row), flush=True)
PY
python "$out/label_bench.py" "$out" "${counts[@]}" | grep '^{' | tee -a "$out/results.jsonl"

# ---------------------------------------------------------------- training (torchrun)
cat > "$out/train_bench.py" <<'PY'
import json, os, time
import torch
from egophi.learn.testing import synthetic_batch
from egophi.learn.model.config import loss_config, model_config
from egophi.learn.train.distributed import all_reduce_mean, ddp_setup, ddp_teardown, wrap_model
from egophi.learn.model.losses import compute_losses
from egophi.learn.train.fit import build_model

info = ddp_setup(device=os.environ["BENCH_DEVICE"])
cfg = os.environ.get("TRAIN_CONFIG", "paper")
B, V = int(os.environ.get("TRAIN_BATCH", 8)), int(os.environ.get("TRAIN_OBJ_VERTS", 1000))
steps, warmup = int(os.environ.get("TRAIN_STEPS", 10)), int(os.environ.get("TRAIN_WARMUP", 3))
dev = info.torch_device
torch.manual_seed(0)
model = wrap_model(build_model("egophi.learn.model.egophi:build_model", model_config(cfg)), info)
batch = synthetic_batch(B, object_verts=V, device=dev, seed=info.rank)
opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4)
lcfg = loss_config(cfg)

def step():
    opt.zero_grad(set_to_none=True)
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=dev.type == "cuda"):
        loss, _ = compute_losses(model(batch), batch, lcfg)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()

sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
for _ in range(warmup):
    step()
sync()
t = time.perf_counter()
for _ in range(steps):
    step()
sync()
s = all_reduce_mean((time.perf_counter() - t) / steps, info)  # mean step time over ranks
if info.is_main:
    print(json.dumps({"kind": "train", "gpus": info.world_size, "per_gpu_batch": B,
                      "throughput": info.world_size * B / s, "unit": "samples/s", "step_s": s,
                      "config": cfg, "object_verts": V}), flush=True)
ddp_teardown()
PY
for n in "${counts[@]}"; do
  BENCH_DEVICE=$device OMP_NUM_THREADS=${OMP_NUM_THREADS:-4} \
    python -m torch.distributed.run --standalone --nproc-per-node "$n" "$out/train_bench.py" \
    | grep '^{' | tee -a "$out/results.jsonl"
done

# ---------------------------------------------------------------- table
python - "$out/results.jsonl" <<'PY'
import json, sys
rows = [json.loads(line) for line in open(sys.argv[1]) if line.startswith("{")]
print(f"\n{'stage':<6} {'GPUs':>4} {'batch/GPU':>9} {'throughput':>14} {'unit':<9} "
      f"{'speedup':>7} {'efficiency':>10}")
for kind in ("label", "train"):
    mine = sorted((r for r in rows if r["kind"] == kind), key=lambda r: r["gpus"])
    if not mine:
        continue
    base = mine[0]["throughput"] / mine[0]["gpus"]
    for r in mine:
        speed = r["throughput"] / base
        print(f"{kind:<6} {r['gpus']:>4} {r['per_gpu_batch']:>9} {r['throughput']:>14.1f} "
              f"{r['unit']:<9} {speed:>7.2f} {100 * speed / r['gpus']:>9.0f}%")
PY
