set -u
. scripts/device_setup.sh
echo "## profile $(date -u +%T)"
timeout 170 python3 scripts/gpu_engine_profile.py --out /tmp/prof --frames 4096 --batch 1024 2>&1 | tail -45
echo "## bench $(date -u +%T)"
export FRAMES=8192 BATCHES="1024" REPEATS=2 ERR=64 T_SYNTH=30 T_BENCH=280 SYNTH_SEQS=2 SYNTH_FRAMES=32 BACKENDS="mjx-gpu reference"
bash scripts/gpu_engine.sh 2>&1 | grep -v "^  \|Traceback\|File \"" | tail -n 30
echo "## learn compile $(date -u +%T)"
timeout 100 python3 -m egophi.learn.cli bench --config paper --device cuda --batch 8 --object-verts 1000 --compile --no-baseline --steps 5 --predict-steps 5 --out /tmp/lc.json 2>&1 | tail -12
echo "## end $(date -u +%T)"
