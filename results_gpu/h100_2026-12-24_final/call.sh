set -u
. scripts/device_setup.sh
nvidia-smi --query-gpu=name --format=csv,noheader
echo "## profile box_lid"
timeout 50 python3 scripts/gpu_engine_profile.py --out /tmp/pB --frames 1024 --batch 1024 --repeats 2 --top 10 2>&1 | tail -14
cp /tmp/pB/profile.txt $OUT/profile_box_lid.txt 2>/dev/null
echo "## engine bench"
export FRAMES=8192 BATCHES="1024" REPEATS=1 ERR=32 T_SYNTH=3 T_BENCH=70 SYNTH_SEQS=1 SYNTH_FRAMES=2 BACKENDS="mjx-gpu reference"
timeout 80 bash scripts/gpu_engine.sh 2>&1 | grep -v "^  \|Traceback\|File \"" | tail -n 14
echo "## profile waffle_iron 7836"
timeout 45 python3 scripts/gpu_engine_profile.py --out /tmp/pW --object waffle_iron --object-verts 8000 --frames 1024 --batch 1024 --repeats 2 --top 6 2>&1 | tail -10
cp /tmp/pW/profile.txt $OUT/profile_waffle_iron.txt 2>/dev/null
echo "## host profile"
timeout 40 python3 scripts/label_host_profile.py --source bench --frames 8192 --batch 1024 --device gpu --out $OUT/host_bench 2>&1 | tail -14
