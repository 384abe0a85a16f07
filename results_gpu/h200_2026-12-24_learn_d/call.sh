#!/usr/bin/env bash
# final device call: engine after profile (+ TRI_CHUNK sweep), peers bench, learner after/before, engine before
. scripts/device_setup.sh
t0=$(date +%s); el() { echo "== t=$(( $(date +%s) - t0 )) s: $*"; }
mkdir -p /tmp/pp_base/egophi; for d in sim learn assets; do ln -sfn "$PWD/.dev/base/$d" /tmp/pp_base/egophi/$d; done
nvidia-smi -L | tee $OUT/nvidia_smi.txt
el engine after
timeout 100 python3 scripts/gpu_engine_profile.py --out $OUT/engine_after_b1024 --frames 4096 --batch 1024 --sweep-tri-chunk 256 512 2>&1 | grep -v -i warning | head -24
rm -rf $OUT/engine_after_b1024/trace
el peers bench
timeout 130 python3 -m egophi.sim.cli bench --no-progress --objects box_lid --arctic-fixture --frames 8192 --error-frames 64 --hand-verts 778 --batches 1024 --repeats 1 --axes none --backends mjx-gpu cpu reference --peers jax-brute --out $OUT/peers 2>&1 | grep -v -i warning | tail -22
el learn after
timeout 110 python3 -m egophi.learn.cli bench --config paper --device cuda --batch 8 32 --object-verts 1000 4000 --steps 4 --warmup 2 --predict-steps 10 --cuda-graph --out $OUT/learn_after.json 2>&1 | grep -v -i warning | tail -16
el learn before
PYTHONPATH=/tmp/pp_base:/tmp/site timeout 60 python3 -m egophi.learn.cli bench --config paper --device cuda --batch 8 --object-verts 1000 --steps 4 --warmup 2 --predict-steps 10 --cuda-graph --no-baseline --out $OUT/learn_before.json 2>&1 | grep -v -i warning | tail -8
el engine before
PYTHONPATH=/tmp/pp_base:/tmp/site timeout 50 python3 scripts/gpu_engine_profile.py --out $OUT/engine_before_b1024 --frames 4096 --batch 1024 2>&1 | grep -v -i warning | head -8
rm -rf $OUT/engine_before_b1024/trace
el done
