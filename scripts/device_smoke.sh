#!/usr/bin/env bash
# First GPU call: tests marked gpu, one env-throughput point, module timings, a 2-iteration recipe.
set -u
. /tmp/site/env.sh
bash scripts/device_install.sh
O=${OUT:-/tmp/out}; mkdir -p "$O"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$O/gpu.txt"
timeout 180 python3 -m pytest tests/backends/test_warp_backend.py -m gpu --warp-device cuda -q -x 2>&1 | tail -30 | tee "$O/gpu_tests.txt"
timeout 150 python3 benchmarks/env_throughput.py --backend warp --device cuda --robots go2 g1 --num-envs 4096 --steps 50 --repeats 1 2>&1 | tail -30 | tee "$O/env_warp_smoke.txt"
timeout 120 python3 recipes/ppo_active_id.py backend=warp env.num_envs=1024 collector.run_iterations=2 loss.ppo_epochs=2 logger.log_dir=/tmp/runs logger.progress_bar=false 2>&1 | tail -30 | tee "$O/recipe_smoke.txt"
