#!/usr/bin/env bash
# One GPU call (at most ~9 minutes) for the open GPU measurements. Run it after the 5 wheel calls
# of shared/device/README.md:  bash scripts/device_gpu_figures.sh [ITEM ...]
# Items (all of them, in this order, when none is named):
#   split    issue 6: a paper-scale iteration at 4096 envs, its time split, then a torch.profiler
#            table of one such iteration (the table comes back even if the profile is cut short);
#   base     issue 6: the split of a paper-scale iteration at 4096 envs, without the profile;
#   update   issue 6: one minibatch step of the update, variant against variant (update_throughput.py;
#            $VARIANTS, if set, names them: VARIANTS='"" "amp=true"');
#   fast     issue 6: the iteration with the fast update (bf16, CUDA-graph update step on the triton
#            GRU, CUDA-graph rollout policy and pool resets) at $FAST_ENVS envs (default 4096 8192 16384; minibatches
#            of 256 envs), with the split and peak memory;
#   memory   issue 6: the split and peak memory at 8192 and 16384 envs (minibatches of 256 envs);
#   modules  issue 4: the modules with and without torch.compile;
#   amp      issue 6: the iteration with bf16 autocast, then also with the rollout policy as a CUDA graph;
#   envgraph issue 3: go2 and g1 at 4096 worlds, pool resets eager against CUDA-graph replays;
#   env      issue 3: env vs physics with the embodiment pool, 4096 / 8192 / 16384 worlds per robot;
#   tests    the GPU tests (CPU/GPU parity, graphs, masked resets).
# Each item writes its table into $OUT as soon as it ends, so a call cut short still returns what
# it measured. Then, in the next call, scripts/device_train_eval.sh (issue 5).
. scripts/device_prelude.sh
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$O/card.txt"
tt="python3 benchmarks/train_throughput.py --num-envs 4096 --iterations 1"
FAST="amp=true update_cudagraph=true identifier.recurrent_backend=triton cudagraph_policy=true env.graph_resets=true"
for item in "${@:-split base update fast envgraph modules amp env memory tests}"; do
  for it in $item; do
    case "$it" in
      split) timeout 330 $tt --profile 2>&1 | quiet | tail -70 > "$O/train_4096.txt" ;;
      base) timeout 150 $tt 2>&1 | quiet | tail -7 > "$O/train_4096_base.txt" ;;
      update) eval "timeout 450 python3 benchmarks/update_throughput.py ${VARIANTS:+--variants $VARIANTS}" 2>&1 | quiet | tail -40 > "$O/update_4096.txt" ;;
      fast) timeout ${FAST_TIMEOUT:-450} $tt --num-envs ${FAST_ENVS:-4096 8192 16384} --minibatch-envs 256 $FAST 2>&1 | quiet | tail -10 > "$O/train_fast.txt" ;;
      memory) timeout 400 $tt --num-envs 8192 16384 --minibatch-envs 256 2>&1 | quiet | tail -9 > "$O/train_8192_16384.txt" ;;
      modules) timeout 70 python3 benchmarks/modules_throughput.py --device cuda --num-envs 4096 --iters 5 --compile 2>&1 | quiet | tail -14 > "$O/modules_compile.txt" ;;
      amp)
        timeout 70 $tt amp=true 2>&1 | quiet | tail -7 > "$O/train_4096_amp.txt"
        timeout 70 $tt amp=true cudagraph_policy=true 2>&1 | quiet | tail -7 > "$O/train_4096_amp_graph.txt" ;;
      envgraph) timeout 120 python3 benchmarks/env_throughput.py --backend warp --device cuda --robots go2 g1 --num-envs 4096 --pool-size 4096 --graph-resets 0 1 --steps 40 --repeats 1 --no-rollout 2>&1 | quiet | tail -12 > "$O/env_graph_resets.txt" ;;
      env) timeout 150 python3 benchmarks/env_throughput.py --backend warp --device cuda --num-envs 4096 8192 16384 --pool-size 4096 --steps 40 --repeats 1 --no-rollout 2>&1 | quiet | tail -20 > "$O/env_pool.txt" ;;
      tests) timeout 120 python3 -P -m pytest -m gpu --warp-device cuda -q tests/activeid/test_env_gpu.py tests/backends/test_warp_backend.py tests/recipes/test_update_gpu.py 2>&1 | quiet | tail -6 > "$O/gpu_tests.txt" ;;
      *) echo "unknown item: $it (split base update fast envgraph modules amp env memory tests)" >&2; exit 2 ;;
    esac
  done
done
tail -n 8 "$O"/*.txt
