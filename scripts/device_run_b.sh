#!/usr/bin/env bash
# GPU call B: evaluate the call-A checkpoint (active vs passive), then continue training.
set -u
. /tmp/site/env.sh
O=${OUT:-/tmp/out}; mkdir -p "$O"
export PYTHONWARNINGS=ignore
timeout -s TERM 260 python3 recipes/evaluate.py checkpoint=/tmp/runs/gpu4096/checkpoint.pt out=/tmp/eval_a \
  eval.num_embodiments=16 eval.baseline_iterations=6 env.num_envs=2048 collector.rollout_steps=64 2>&1 | grep -v "^Module " | tail -50 > "$O/eval_a.txt"
cp /tmp/eval_a/final_errors.csv /tmp/eval_a/identification_errors.png /tmp/eval_a/table.txt "$O/" 2>/dev/null
timeout -s TERM 230 python3 recipes/ppo_active_id.py backend=warp logger.log_dir=/tmp/runs logger.exp_name=gpu4096 logger.progress_bar=false checkpoint.every=5 resume=/tmp/runs/gpu4096/checkpoint.pt 2>&1 | grep -v "^Module " | tail -8 > "$O/train_b.txt"
for f in steps_per_s mse_joint mse_general reward_id; do cp /tmp/runs/gpu4096/scalars/$f.csv "$O/" 2>/dev/null; done
cat "$O"/*.txt
