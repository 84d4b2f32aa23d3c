#!/usr/bin/env bash
# One full GPU call (about 9.5 minutes) for the open GPU figures, most important first. Run it
# after the 5 wheel calls of shared/device/README.md:  bash scripts/device_gpu_figures.sh
#   1. issue 6: a paper-scale iteration at 4096 envs, its time split and a torch.profiler table;
#      then the same with bf16 autocast (same card, same call);
#   2. issue 4: the modules with and without torch.compile;
#   3. issue 3: env vs physics with the embodiment pool;
#   4. the GPU tests (CPU/GPU parity, graphs, masked resets);
#   5. issue 5: a short training run and its evaluation (active vs passive).
# Each step writes its table into $OUT as soon as it ends, so a call cut short still returns what
# it measured.
set -u
. /tmp/site/env.sh
bash scripts/device_install.sh >/dev/null 2>&1
O=${OUT:-/tmp/out}; mkdir -p "$O"
export PYTHONWARNINGS=ignore
quiet() { grep -v "^Module \|^Warp \|^   " ; }
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$O/card.txt"
tt="python3 benchmarks/train_throughput.py --num-envs 4096 --iterations 1"
timeout 180 $tt --profile 2>&1 | grep -v "^Module \|^Warp " | tail -70 > "$O/train_4096.txt"
timeout 80 $tt amp=true 2>&1 | quiet | tail -7 > "$O/train_4096_amp.txt"
timeout 80 python3 benchmarks/modules_throughput.py --device cuda --num-envs 4096 --iters 5 --compile 2>&1 | quiet | tail -14 > "$O/modules_compile.txt"
timeout 70 python3 benchmarks/env_throughput.py --backend warp --device cuda --num-envs 4096 --pool-size 4096 --steps 40 --repeats 1 --no-rollout 2>&1 | quiet | tail -12 > "$O/env_pool.txt"
timeout 60 python3 -P -m pytest -m gpu --warp-device cuda -q tests/activeid/test_env_gpu.py tests/backends/test_warp_backend.py 2>&1 | quiet | tail -6 > "$O/gpu_tests.txt"
timeout -s TERM 60 python3 recipes/ppo_active_id.py backend=warp logger.log_dir=/tmp/runs logger.exp_name=gpu logger.progress_bar=false 2>&1 | quiet | tail -6 > "$O/train_run.txt"
timeout -s TERM 50 python3 recipes/evaluate.py checkpoint=/tmp/runs/gpu/checkpoint.pt out=/tmp/eval eval.num_embodiments=16 eval.baseline_iterations=2 env.num_envs=1024 collector.rollout_steps=64 2>&1 | quiet | tail -40 > "$O/eval.txt"
cp /tmp/eval/final_errors.csv "$O/" 2>/dev/null
tail -n 8 "$O"/*.txt
