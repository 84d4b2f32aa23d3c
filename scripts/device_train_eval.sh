#!/usr/bin/env bash
# One GPU call (issue 5, and issue 6's long run when chained): train backend=warp (all four robots,
# paper settings) for TRAIN_S seconds (default 300), then evaluate the checkpoint (active vs the
# passive baselines, each identifier trained BASELINE_ITERS iterations, default 2) within EVAL_S
# seconds (default 240; 0: no evaluation). RESUME=path resumes from a portable checkpoint brought in by carry;
# TRAIN_S=0 CHECKPOINT=path evaluates such a checkpoint without training (a long run's last call).
#   bash scripts/device_train_eval.sh            # after the wheel calls
. scripts/device_prelude.sh
TRAIN_S=${TRAIN_S:-300}
EVAL_S=${EVAL_S:-240}
EXTRA=${EXTRA:-}
resume=${RESUME:+resume=$RESUME}
if [ "$TRAIN_S" != 0 ]; then  # TRAIN_S=0: no training, so nothing of /tmp/runs is brought back
  timeout -s TERM "$TRAIN_S" python3 recipes/ppo_active_id.py backend=warp logger.log_dir=/tmp/runs \
    logger.exp_name=gpu logger.progress_bar=false checkpoint.portable=true $resume $EXTRA 2>&1 | quiet | tail -12 > "$O/train_run.txt"
  cp /tmp/runs/gpu/weights.pt "$O/" 2>/dev/null  # portable checkpoint: resume= it in the next call
  for s in steps_per_s mse_joint gpu_memory_gib gpu_peak_memory_gib; do  # memory held per iteration: growth
    cp "/tmp/runs/gpu/scalars/$s.csv" "$O/" 2>/dev/null
  done
fi
if [ "$EVAL_S" = 0 ]; then  # train only (timeout 0 would mean no limit): evaluate in a later call
  tail -n 30 "$O/train_run.txt"; exit 0
fi
timeout -s TERM "$EVAL_S" python3 recipes/evaluate.py checkpoint="${CHECKPOINT:-/tmp/runs/gpu/checkpoint.pt}" out=/tmp/eval \
  eval.num_embodiments=16 eval.baseline_iterations=${BASELINE_ITERS:-2} 2>&1 | quiet | tail -40 > "$O/eval.txt"
cp /tmp/eval/table.txt /tmp/eval/final_errors.csv /tmp/eval/*.png "$O/" 2>/dev/null
tail -n 30 $(ls "$O/train_run.txt" 2>/dev/null) "$O/eval.txt"
