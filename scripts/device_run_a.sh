#!/usr/bin/env bash
# GPU call A: warp GPU tests, env throughput (4 robots x 3 sizes), module timings, start training.
set -u
. /tmp/site/env.sh
bash scripts/device_install.sh >/dev/null
O=${OUT:-/tmp/out}; mkdir -p "$O"
export PYTHONWARNINGS=ignore
timeout 90 python3 -P -m pytest tests/backends/test_warp_backend.py -m gpu --warp-device cuda -q -x 2>&1 | grep -v "^Module " | tail -15 > "$O/gpu_tests.txt"
timeout 200 python3 benchmarks/env_throughput.py --backend warp --device cuda --num-envs 4096 8192 16384 --steps 40 --repeats 1 2>&1 | grep -v "^Module " | tail -25 > "$O/env_throughput_warp.txt"
timeout 70 python3 benchmarks/modules_throughput.py --device cuda --num-envs 4096 --iters 5 2>&1 | grep -v "^Module " | tail -20 > "$O/modules_throughput_cuda.txt"
timeout -s TERM 200 python3 recipes/ppo_active_id.py backend=warp logger.log_dir=/tmp/runs logger.exp_name=gpu4096 logger.progress_bar=false checkpoint.every=5 2>&1 | grep -v "^Module " | tail -12 > "$O/train_a.txt"
cp /tmp/runs/gpu4096/scalars/steps_per_s.csv "$O/" 2>/dev/null
cat "$O"/*.txt
