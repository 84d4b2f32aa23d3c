#!/usr/bin/env bash
# One GPU call (at most ~9 minutes) for the open GPU measurements, most important first. Run it
# after the 5 wheel calls of shared/device/README.md:  bash scripts/device_gpu_figures.sh
#   1. issue 6: a paper-scale iteration at 4096 envs, its time split and a torch.profiler table;
#   2. issue 4: the modules with and without torch.compile;
#   3. issue 6: the iteration with bf16 autocast, then also with the rollout policy as a CUDA graph;
#   4. issue 3: env vs physics with the embodiment pool;
#   5. the GPU tests (CPU/GPU parity, graphs, masked resets).
# Each step writes its table into $OUT as soon as it ends, so a call cut short still returns what
# it measured (a shorter call limit just drops the last items). Then, in the next call,
# scripts/device_train_eval.sh (issue 5).
. scripts/device_prelude.sh
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$O/card.txt"
tt="python3 benchmarks/train_throughput.py --num-envs 4096 --iterations 1"
timeout 200 $tt --profile 2>&1 | grep -v "^Module \|^Warp " | tail -70 > "$O/train_4096.txt"
timeout 70 python3 benchmarks/modules_throughput.py --device cuda --num-envs 4096 --iters 5 --compile 2>&1 | quiet | tail -14 > "$O/modules_compile.txt"
timeout 70 $tt amp=true 2>&1 | quiet | tail -7 > "$O/train_4096_amp.txt"
timeout 70 $tt amp=true cudagraph_policy=true 2>&1 | quiet | tail -7 > "$O/train_4096_amp_graph.txt"
timeout 60 python3 benchmarks/env_throughput.py --backend warp --device cuda --num-envs 4096 --pool-size 4096 --steps 40 --repeats 1 --no-rollout 2>&1 | quiet | tail -12 > "$O/env_pool.txt"
timeout 60 python3 -P -m pytest -m gpu --warp-device cuda -q tests/activeid/test_env_gpu.py tests/backends/test_warp_backend.py 2>&1 | quiet | tail -6 > "$O/gpu_tests.txt"
tail -n 8 "$O"/*.txt
