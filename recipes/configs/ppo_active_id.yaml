# Active embodiment identification with PPO: the small CPU default (backend=mujoco).
# `python recipes/ppo_active_id.py backend=warp` also merges ppo_active_id.warp.yaml (paper scale).
backend: mujoco
device: cpu
seed: 0
robots: [go2, anymal_c, g1, t1]

env:
  num_envs: 8
  episode_length_s: 20.0
  alive_reward: 0.0
  init_joint_noise: 0.0

policy:
  num_slots: 32
  joint_latent_dim: 4
  core_hidden: [128, 64]
  decoder_hidden: 32
  init_std: 1.0
  critic_privileged: false

identifier:
  num_slots: 32
  joint_latent_dim: 4
  encoder_hidden: 128
  gru_hidden: 128
  decoder_hidden: 64

reward:
  temperature: 0.1

loss:
  gamma: 0.99
  lmbda: 0.9
  clip_epsilon: 0.1
  entropy_coef: 0.0
  critic_coef: 1.0
  identification_coef: 1.0
  ppo_epochs: 4
  num_minibatches: 4
  normalize_advantage: true

collector:
  rollout_steps: 64
  total_frames: 20480

optim:
  lr: 4.0e-4
  anneal_lr: true
  max_grad_norm: 5.0

logger:
  backend: csv
  log_dir: runs
  exp_name: ppo_active_id
  progress_bar: true

checkpoint:
  every: 5

eval:
  num_embodiments: 4
  seed: 10000
  baseline_iterations: 0   # 0: as many identifier iterations as the evaluated run had
  sine_frequency_hz: 1.0
