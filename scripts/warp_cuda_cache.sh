#!/usr/bin/env bash
# Builds .warp_cache/warp_cache.tgz.NN on this GPU-less machine: warp's CUDA kernels (sm_90: H100 and
# H200) for what scripts/device_gpu_figures.sh runs, so that a fresh GPU machine loads them instead of
# compiling them (carry .warp_cache with the last wheel call; scripts/device_prelude.sh restores it).
# MuJoCo-Warp specializes a few kernels on the number of worlds of a robot (the collision broadphase
# indexes its batched geom fields modulo that number), so each robot is stepped here at the world
# counts the device items use: 1024 / 2048 / 4096 per robot (train_throughput at 4096 / 8192 / 16384
# envs, four robots) and 4096 / 8192 / 16384 for go2 and g1 (the env items). ~10 minutes on 2 cores.
# Each run packs every sm_90 kernel in ~/.cache/warp: to add what a GPU machine compiled itself (its
# `savecache` parts), untar those into ~/.cache first (tar -C ~/.cache -xzf PART --skip-old-files).
set -euo pipefail
cd "$(dirname "$0")/.."
cache="python scripts/warp_cuda_cache.py --out .warp_cache --"
env="benchmarks/env_throughput.py --backend warp --device cpu --steps 1 --warmup 1 --repeats 1 --no-rollout
  --pool-size 8 --auto-reset 1"
$cache $env --robots go2 anymal_c g1 t1 --num-envs 1024 2048 4096
$cache $env --robots go2 g1 --num-envs 4096 --deterministic-physics 0 1 --nconmax 0 16
$cache $env --robots go2 g1 --num-envs 8192 16384
