#!/usr/bin/env bash
# One GPU call (at most ~9 minutes) for the open GPU measurements. Run it after the 5 wheel calls
# of shared/device/README.md:  bash scripts/device_gpu_figures.sh [ITEM ...]
# Items (all of them, in this order, when none is named):
#   warm     first on a fresh machine: compiles warp's kernels for the four robots (64 worlds,
#            a few steps) into ~/.cache/warp, so that later items time work, not compilation;
#   gru      issue 6: the identifier's GRU alone, backend pad / scan / triton, eager and CUDA graph,
#            with the first call's seconds (triton compiles and autotunes on first use;
#            $GRU_BACKENDS, if set, names the backends: GRU_BACKENDS="pad scan");
#   split    issue 6: a paper-scale iteration at 4096 envs, its time split, then a torch.profiler
#            table of one such iteration (the table comes back even if the profile is cut short);
#   base     issue 6: the split of a paper-scale iteration at 4096 envs, without the profile
#            (the recipe's warp defaults: graphed update step on the scan GRU, compiled networks,
#            graphed pool resets, auto_reset, the env step as CUDA graphs; ~90 s of compilation);
#   eager    issue 6: the same with every CUDA graph and compile off (the baseline they are measured by);
#   update   issue 6: one minibatch step of the update, variant against variant (update_throughput.py;
#            $VARIANTS, if set, names them: VARIANTS='"" "amp=true"');
#   uprofile issue 6: a torch.profiler table of the update's minibatch step launched eagerly (scan GRU,
#            compile off, as every update_throughput trainer: the graph step's kernels), sorted by device time;
#   fast     issue 6: the iteration with the recipe's warp defaults plus the CUDA-graph rollout
#            policy, at $FAST_ENVS envs (default 4096 8192 16384; minibatches of 256 envs), with
#            the split and peak memory;
#   memory   issue 6: the split and peak memory at 8192 and 16384 envs (minibatches of 256 envs;
#            $EXTRA, if set, adds recipe options, e.g. EXTRA=env.auto_reset=true; $MEMORY_ENVS
#            replaces the env counts);
#   growth   issue 6: 15 timed iterations at 4096 envs, the memory held after each (no growth over
#            a long run; $GROWTH_ITERS and $GROWTH_TIMEOUT replace 15 and its 330 s);
#   modules  issue 4: the modules with and without torch.compile;
#   amp      issue 6: the iteration with bf16 autocast, then also with the rollout policy as a CUDA graph
#            (both with compile=false);
#   envgraph issue 3: go2 and g1 at 4096 worlds, pool resets eager against CUDA-graph replays;
#   autoreset issue 3: go2 and g1 at 4096 worlds (graphed pool resets), TorchRL's resets against
#            the env resetting itself (env.auto_reset: no host read of the done flags);
#   determinism issue 3: go2 and g1 at 4096 worlds (the warp defaults), MuJoCo-Warp's default
#            stepping against its bitwise reproducible mode (env.deterministic_physics; compiles
#            its own kernel variants on first use);
#   graph_policy issue 6: the paper-scale iteration at 4096 envs with the rollout policy replayed
#            as a CUDA graph (as base; the eighth session ran it as `fast_auto`, and `base_auto` is
#            `base` now that the warp defaults turn env.auto_reset on);
#   graphstep issue 3: go2 and g1 at 4096 worlds (graphed pool resets, auto_reset), the step
#            launched op by op against the whole step replayed as one CUDA graph (env.graph_step);
#   sprofile issue 3: go2 at 4096 worlds (as graphstep), a torch.profiler table of the step op by
#            op and of the graphed step: which kernels (glue, resets, physics) take the device time;
#   compile  issue 3: go2 and g1 at 4096 worlds, the graphed step (as graphstep) with its tensor work
#            eager against torch.compile'd (env.compile_step: inductor fuses the small kernels;
#            $COMPILE_ROBOTS replaces "go2 g1", $COMPILE_FLAGS the --kernel-profile flag, e.g.
#            COMPILE_FLAGS="--repeats 3");
#   train_graph_step issue 6: the paper-scale iteration at 4096 envs with env.graph_step=true and
#            compile=false (the warp defaults before the thirtieth session, plus the graph step);
#   train_compile issue 6: base with env.compile_step=true too;
#   env      issue 3: env vs physics with the embodiment pool, 4096 / 8192 / 16384 worlds per robot;
#   contactpool issue 6: go2 and g1 at 4096 worlds (graphed step), MuJoCo-Warp's contact pool at its
#            default (48 per world) against 16 per world (benchmarks/contact_alloc.py measured at most
#            4.4 in use): does a smaller pool make the physics faster?
#   envfull  issue 3: env vs physics with every env speed option (pool, graphed resets, auto_reset,
#            graph_step, compile_step) at $FULL_ENVS worlds (default 8192 16384) for $FULL_ROBOTS
#            (default go2 g1; each configuration compiles for ~50 s);
#   tests    the GPU tests (CPU/GPU parity, graphs, masked resets), but the triton GRU ones (its
#            first use compiles and autotunes for longer than the item may take; $TESTS_K, if set,
#            replaces the -k selection);
#   startnoise issue 3: go2 and g1 at 4096 worlds (graphed step), starts at the nominal pose against
#            0.05 rad of joint noise (env.init_joint_noise: the start pose's kinematics in every pool
#            reset, which graph_step runs at every step): what a noisy start costs the step;
#   backend_tests  the warp backend's contract and CPU-MuJoCo parity tests (marked warp, not gpu) on
#            CUDA: reset torques, snapshots, divergence and masked model writes (2 worlds: MuJoCo-Warp
#            compiles the world-count kernels for it);
#   savecache  warp's kernel cache into $OUT as warp_cache.tgz.NN parts (15 MiB each; what comes
#            back is at most 64 MiB together), and inductor's (compile_step's compiled kernels) as
#            inductor_cache.tgz.NN: copy them into .warp_cache/ here and carry that
#            folder with the last wheel call, and device_prelude.sh restores them.
# Each item writes its table into $OUT/<item>.txt as soon as it ends and a line (exit status,
# seconds) into $OUT/timeline.txt; an item past its limit is stopped with SIGABRT, and its file
# ends with the Python stacks of where it was. Keep the sum of the limits under the call's limit.
# Then, in the next call, scripts/device_train_eval.sh (issue 5).
# Seconds measured on an H100 (eighth session, warp cache restored, item after item on one machine):
# install 34, warm 23, autoreset 37, base 75, graph_policy (as fast_auto) 74, tests 90, gru (pad scan) 22,
# uprofile 53, graphstep 33 (ninth session); sprofile 36, compile 98, train_graph_step 73, train_compile 129
# (tenth session; compile and train_compile include ~50 s of inductor compilation).
# The git-ignored .warp_cache/ starts empty in a fresh checkout, and a machine without a cache compiles warp's
# kernels first (`warm`: ~160 s on an H100, 84 s on the twelfth session's H200). `bash scripts/warp_cuda_cache.sh`
# (here, no GPU: warp's NVRTC compiles sm_90 CUBINs offline, ~10 min on 2 cores) fills .warp_cache/ with the kernels
# these items launch, at their world counts; carry .warp_cache with the last wheel call. Each item's timeline line
# counts warp's CUDA module loads from the cache and those compiled there (kernels MuJoCo-Warp builds differently on
# CUDA); `savecache` after the first item brings back the union for the next machine (H100 and H200 are both sm_90).
# Device time of the eighteenth session's start: ~285 s to the first call's end, ~15 s for the other four wheel
# calls, install 34 s; so a start and item 0 need ~600 s. Refused starts cost 90-180 s each. A machine can be
# taken back mid-call, and then nothing of that call comes back: keep calls short. The eighteenth session's later
# starts (11:21 to 12:31 UTC) were all refused.
# History: the twelfth session's H200 passed the GPU tests of the failed-capture recovery, the two-graph multi-robot
# graph_step, compile_step and robot_groups, and was taken back during its next call; the eighteenth session's H100
# ran `memory` at 8192 envs, `savecache` and `base`, and was taken back during the next. The thirteenth to
# seventeenth and the nineteenth to twenty-ninth sessions got no machine (11 to 21 refused starts each, 90-180 s of
# budget per refusal). The thirtieth session's first H100 start (18:13 UTC, after two refusals) ran, in five calls
# on one machine (~1,680 s of device time): `tests backend_tests memory` (backend_tests 11 passed; gpu_tests 19
# passed, 1 failed: test_deterministic_stepping_repeats_bitwise, since rewritten: joint friction is a constraint row
# and mujoco_warp 4.0.0 leaves rows unsorted; memory at 16384 envs: 22.0 GiB torch peak), `growth base
# train_graph_step` (no growth over 8 iterations; 44,440 -> 47,051 steps/s with the graph step), `update startnoise`
# (compile=true 57.6 -> 36.3 ms per graphed minibatch; a noisy start costs the env 13-14 %), compile=true with the graph
# step (66,186 steps/s: compile and env.graph_step became warp defaults) and envfull for the four robots at 8192 and
# 16384 worlds (0.92-0.98). Results: benchmarks/results/*_2026-12-21.md.
# The thirty-first session's first start (19:54 UTC, an H100, no refusal; its checkout kept the wheels and the kernel
# cache) ran, after the wheel calls, three calls on one machine (~1,290 s held): the rewritten determinism test and
# the scan-GRU graphed update tests (2 passed on CUDA, 30 s) and 106 training iterations (call 5), an exact resume
# (call 6; 55.6 M steps in all, 69.8 k steps/s steady), the evaluation and envfull at 4096 worlds (call 7: anymal_c
# 0.91, t1 0.93); benchmarks/results/train_long_run_h100_2026-12-21.md. The machine was taken back during the next
# call (the update variants of item 0 below), with 252 s of budget left.
# Queue for the next machine (most informative first). A fresh checkout has no wheels and no kernel cache: build
# them (shared/device/wheels.sh; scripts/warp_cuda_cache.sh, ~10 min) before the first start.
#   0. MEMORY_ENVS=8192 MEMORY_TIMEOUT=200 bash scripts/device_gpu_figures.sh memory (issue 6's 8192 row with the
#      per-iteration peak measure; the 41.2 GiB of the eighteenth session measured the whole run with a rollout clone),
#      then VARIANTS='"update_cudagraph=true identifier.recurrent_backend=scan compile=true"
#      "update_cudagraph=true identifier.recurrent_backend=scan compile=true loss.robot_groups=true"
#      "update_cudagraph=true identifier.recurrent_backend=scan compile=true amp=true"' UPDATE_TIMEOUT=360 \
#      bash scripts/device_gpu_figures.sh update (without compile robot_groups was 10 % faster and amp 5 % slower: with it?)
#   1. The long run further: the thirty-first session's portable checkpoint (iteration 106, 55.6 M steps, ~14 MiB) was
#      kept outside git in .long_run/ (git-ignored; only a checkout that survives between sessions has it). Carry
#      .long_run and resume it from where the script looks for the run (resumed from any other path, the recipe
#      writes beside that file instead, and nothing comes back):
#      mkdir -p /tmp/runs/gpu && cp .long_run/weights_it106_55.6M.pt /tmp/runs/gpu/weights.pt &&
#      RESUME=/tmp/runs/gpu/weights.pt TRAIN_S=520 EVAL_S=0 bash scripts/device_train_eval.sh (later calls on the same
#      machine: RESUME=/tmp/runs/gpu/checkpoint.pt); keep the last call's weights.pt in .long_run/ under a new name
#      (~30 M steps per 9-minute call).
#   2. An evaluation at equal identifier budget (a baseline's identifier-only iteration is not timed yet; 106 of them
#      are estimated at 7-15 min): TRAIN_S=0 CHECKPOINT=.long_run/weights_it106_55.6M.pt BASELINE_ITERS=0
#      EVAL_EXTRA=methods=active,random EVAL_S=520 bash scripts/device_train_eval.sh; cut at its limit, evaluate.py
#      keeps the baseline's training in /tmp/eval/baselines (SIGTERM: written at the iteration's end), and the same
#      command in the next call on the same machine continues it.
#   3. GRU_BACKENDS="pad scan" bash scripts/device_gpu_figures.sh gru determinism contactpool
. scripts/device_prelude.sh
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$O/card.txt"
tt="python3 benchmarks/train_throughput.py --num-envs 4096 --iterations 1"
FAST="cudagraph_policy=true"
EAGER="update_cudagraph=false identifier.recurrent_backend=pad env.graph_resets=false compile=false env.graph_step=false"
eb="python3 benchmarks/env_throughput.py --backend warp --device cuda --steps 40 --repeats 1 --no-rollout"
for it in ${@:-warm gru split base eager update fast envgraph modules amp env memory tests}; do
  case "$it" in
    warm) item warm 240 8 $eb --robots go2 anymal_c g1 t1 --num-envs 64 --steps 5 --warmup 2 ;;
    gru) item gru "${GRU_TIMEOUT:-200}" 40 python3 benchmarks/gru_backends.py ${GRU_BACKENDS:+--backends $GRU_BACKENDS} ;;
    split) item train_4096 330 70 $tt --profile ;;
    base) item train_4096_base 200 7 $tt ;;
    eager) item train_4096_eager 150 7 $tt $EAGER ;;
    update)  # VARIANTS: shell words, one per variant (quoted; newlines between them are fine)
      eval "variants=(${VARIANTS:-})"
      item update_4096 "${UPDATE_TIMEOUT:-450}" 60 python3 benchmarks/update_throughput.py \
        ${variants[@]+--variants "${variants[@]}"} ;;
    fast) item train_fast "${FAST_TIMEOUT:-450}" 30 $tt --num-envs ${FAST_ENVS:-4096 8192 16384} --minibatch-envs 256 $FAST ;;
    memory) item train_8192_16384 "${MEMORY_TIMEOUT:-400}" 24 $tt --num-envs ${MEMORY_ENVS:-8192 16384} --minibatch-envs 256 ${EXTRA:-} ;;
    uprofile) item update_profile "${UPROFILE_TIMEOUT:-200}" 45 python3 benchmarks/update_throughput.py --variants "update_cudagraph=false identifier.recurrent_backend=scan" --steps 4 --warmup 3 --profile ;;
    growth) item train_growth "${GROWTH_TIMEOUT:-330}" 30 python3 benchmarks/train_throughput.py --num-envs 4096 --iterations "${GROWTH_ITERS:-15}" ;;
    modules) item modules_compile 70 14 python3 benchmarks/modules_throughput.py --device cuda --num-envs 4096 --iters 5 --compile ;;
    amp)
      item train_4096_amp 70 7 $tt amp=true compile=false
      item train_4096_amp_graph 70 7 $tt amp=true compile=false cudagraph_policy=true ;;
    autoreset) item env_auto_reset 200 14 $eb --robots go2 g1 --num-envs 4096 --pool-size 4096 --graph-resets 1 --auto-reset 0 1 ;;
    determinism) item env_deterministic 240 14 $eb --robots go2 g1 --num-envs 4096 --pool-size 4096 --graph-resets 1 --auto-reset 1 --deterministic-physics 0 1 ;;
    graph_policy) item train_4096_graph_policy 150 7 $tt $FAST ;;
    graphstep) item env_graph_step 200 14 $eb --robots go2 g1 --num-envs 4096 --pool-size 4096 --graph-resets 1 --auto-reset 1 --graph-step 0 1 ;;
    sprofile) item env_step_profile 200 150 $eb --robots go2 --num-envs 4096 --pool-size 4096 --graph-resets 1 --auto-reset 1 --graph-step 0 1 --kernel-profile ;;
    compile) item env_compile_step 300 260 $eb --robots ${COMPILE_ROBOTS:-go2 g1} --num-envs 4096 --pool-size 4096 --graph-resets 1 --auto-reset 1 --graph-step 1 --compile-step 0 1 ${COMPILE_FLAGS:---kernel-profile} ;;
    train_graph_step) item train_4096_graph_step 150 7 $tt compile=false env.graph_step=true ;;
    train_compile) item train_4096_compile_step 240 7 $tt env.compile_step=true ;;
    envgraph) item env_graph_resets 120 14 $eb --robots go2 g1 --num-envs 4096 --pool-size 4096 --graph-resets 0 1 ;;
    env) item env_pool 150 20 $eb --num-envs 4096 8192 16384 --pool-size 4096 ;;
    startnoise) item env_start_noise 200 14 $eb --robots go2 g1 --num-envs 4096 --pool-size 4096 --graph-resets 1 --auto-reset 1 --graph-step 1 --init-joint-noise 0 0.05 ;;
    contactpool) item env_contact_pool 300 20 $eb --robots go2 g1 --num-envs 4096 --pool-size 4096 --graph-resets 1 --auto-reset 1 --graph-step 1 --nconmax 0 16 ;;
    envfull) item env_full "${FULL_TIMEOUT:-540}" 40 $eb --robots ${FULL_ROBOTS:-go2 g1} --num-envs ${FULL_ENVS:-8192 16384} --pool-size 4096 --graph-resets 1 --auto-reset 1 --graph-step 1 --compile-step 1 ;;
    backend_tests) item backend_tests "${BACKEND_TESTS_TIMEOUT:-150}" 100 python3 -P -m pytest -m warp --warp-device cuda -q -p no:logging --tb=short tests/backends/test_backend_contract.py tests/backends/test_backend_parity.py ;;
    tests) item gpu_tests "${TESTS_TIMEOUT:-240}" 150 python3 -P -m pytest -m gpu --warp-device cuda -q -p no:logging --tb=short -k "${TESTS_K:-not triton}" tests/activeid/test_env_gpu.py tests/backends/test_warp_backend.py tests/recipes/test_update_gpu.py ;;
    savecache)
      tar -C ~/.cache -czf - warp | split -b 15M -d - "$O/warp_cache.tgz."
      echo "savecache: $(du -ch "$O"/warp_cache.tgz.* | tail -1)" >> "$O/timeline.txt"
      ind=$(python3 -c "from torch._inductor.runtime.cache_dir_utils import cache_dir; print(cache_dir())" 2>/dev/null)
      if [ -n "$ind" ] && [ -d "$ind" ]; then
        tar -C "$(dirname "$ind")" -czf - "$(basename "$ind")" | split -b 15M -d - "$O/inductor_cache.tgz."
        echo "savecache inductor ($ind): $(du -ch "$O"/inductor_cache.tgz.* | tail -1)" >> "$O/timeline.txt"
      fi ;;
    *) echo "unknown item: $it (warm gru split base eager update uprofile fast envgraph autoreset determinism graph_policy graphstep sprofile compile train_graph_step train_compile modules amp env contactpool envfull memory growth tests backend_tests startnoise savecache)" >&2; exit 2 ;;
  esac
done
cat "$O/timeline.txt"
tail -n 12 "$O"/*.txt
