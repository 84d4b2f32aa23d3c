# Paper-scale settings, merged when backend=warp (the authors' PPO defaults, method.md §5):
# 4096 envs x 128 steps per update, 16 minibatches, 10 epochs, lr 4e-4 annealed, gamma 0.99,
# lambda 0.9, clip 0.1, grad clip 5, 2e9 steps in total.
device: cuda
# CUDA graphs where they were measured to pay (H100, 4096 envs; benchmarks/results/*_h100_*): each
# PPO + identification minibatch step replayed as one graph, 69.0 -> 57.6 ms and 15.0 -> 8.2 GiB
# peak (the graph needs the scan GRU backend, which gives the same losses as pad); and the pool
# resets below replayed as graphs, env steps/s +18 % (go2) / +10 % (g1). A capture that fails
# warns and runs eagerly.
update_cudagraph: true
# torch.compile of the networks (inside the graphed minibatch step too): H100, four robots, 4096
# envs, with env.graph_step: update 9.32 -> 5.99 s per iteration, end to end 47,051 -> 66,186
# steps/s, torch peak 9.2 -> 8.1 GiB; the first iteration compiles for ~1.5 min
# (benchmarks/results/train_throughput_h100_2026-12-21.md).
compile: true
env:
  num_envs: 4096
  # Resets draw from a device-resident pool of pre-sampled embodiments (no host work in the step);
  # 256 entries per robot are replaced by fresh samples every iteration.
  pool_size: 4096
  pool_refresh: 256
  graph_resets: true
  # The env resets its done rows inside the step (TorchRL's native auto-reset), so nothing reads
  # the done flags on the host and the host queues steps while the GPU runs: env steps/s +11 %
  # (go2) / +39 % (g1), rollout +3 % (H100, 4096 envs; env/train_throughput_h100_2026-12-14).
  auto_reset: true
  # The whole env step (physics, observations, the auto-reset from the pool) replayed as CUDA
  # graphs, two per step with several robots: end to end 44,440 -> 47,051 steps/s, env/physics
  # 0.44 -> 0.60 (H100, four robots, 4096 envs; the same results file).
  graph_step: true
policy:
  num_slots: 64
  core_hidden: [512, 256, 128]
  decoder_hidden: 64
identifier:
  recurrent_backend: scan
  num_slots: 64
  encoder_hidden: 256
  gru_hidden: 256
  decoder_hidden: 128
loss:
  ppo_epochs: 10
  num_minibatches: 16
collector:
  rollout_steps: 128
  total_frames: 2000000000
checkpoint:
  every: 50
eval:
  num_embodiments: 64
  # Each passive baseline's identifier trains this many iterations, a budget bounded for cost
  # (the active run's ~3,800 would collect as many frames again per baseline); the report notes
  # the unequal budgets. 0 gives the baselines the active run's.
  baseline_iterations: 50
