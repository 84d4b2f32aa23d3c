#!/usr/bin/env bash
# One full GPU call for the open GPU figures (issues 3-6). Run after the 5 wheel calls of
# shared/device/README.md, as: bash scripts/device_next_session.sh
# Every step writes its table into $OUT as soon as it ends, so a call cut short still returns what
# it measured. Budget: about 9 minutes.
set -u
. /tmp/site/env.sh
bash scripts/device_install.sh >/dev/null 2>&1
O=${OUT:-/tmp/out}; mkdir -p "$O"
export PYTHONWARNINGS=ignore
clean() { grep -v "^Module " | grep -v "^Warp\|^   " ; }
timeout 120 python3 -P -m pytest -m gpu --warp-device cuda -q tests/activeid/test_env_gpu.py tests/backends/test_warp_backend.py 2>&1 | clean | tail -8 > "$O/gpu_tests.txt"
# 1. Env vs physics with and without the embodiment pool (issue 3 target: env >= 0.9 x raw).
timeout 150 python3 benchmarks/env_throughput.py --backend warp --device cuda --num-envs 4096 16384 --pool-size 0 4096 --steps 40 --repeats 1 2>&1 | clean | tail -30 > "$O/env_throughput_pool.txt"
# 2. Modules with and without torch.compile (issue 4 table).
timeout 100 python3 benchmarks/modules_throughput.py --device cuda --num-envs 4096 --iters 5 --compile 2>&1 | clean | tail -16 > "$O/modules_compile.txt"
# 3. End-to-end split (issue 6).
timeout 200 python3 benchmarks/train_throughput.py --num-envs 4096 8192 16384 --iterations 1 2>&1 | clean | tail -12 > "$O/train_throughput.txt"
# 4. A short training run + evaluation (issue 5 figures).
timeout -s TERM 120 python3 recipes/ppo_active_id.py backend=warp logger.log_dir=/tmp/runs logger.exp_name=gpu logger.progress_bar=false 2>&1 | clean | tail -6 > "$O/train.txt"
timeout -s TERM 120 python3 recipes/evaluate.py checkpoint=/tmp/runs/gpu/checkpoint.pt out=/tmp/eval eval.num_embodiments=16 eval.baseline_iterations=3 env.num_envs=1024 collector.rollout_steps=64 2>&1 | clean | tail -48 > "$O/eval.txt"
cp /tmp/eval/final_errors.csv /tmp/eval/identification_errors.png "$O/" 2>/dev/null
cat "$O"/*.txt
