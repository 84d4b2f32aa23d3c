#!/usr/bin/env bash
# One GPU call (issue 5, and issue 6's long run when chained): train backend=warp (all four robots,
# paper settings) for TRAIN_S seconds (default 300), then evaluate the checkpoint (active vs the
# passive baselines, each identifier trained BASELINE_ITERS iterations, default 2, with compile off: ~1.5 min of
# compilation per network set would not pay back in two iterations) within EVAL_S seconds (default 180; 0: no
# evaluation). RESUME=path resumes from a portable checkpoint brought in by carry;
# TRAIN_S=0 CHECKPOINT=path evaluates such a checkpoint without training (a long run's last call).
# EVAL_EXTRA adds evaluate.py arguments (e.g. EVAL_EXTRA=methods=active,random; BASELINE_ITERS=0: the run's budget).
# What comes back (at most 8 files): train_run.txt, weights.pt (~14 MiB with the paper's networks; the per-file
# limit is 16 MiB), scalars.tgz (the logged curves), eval.txt and eval_files.tgz (table, CSVs, figure).
#   bash scripts/device_train_eval.sh            # after the wheel calls
. scripts/device_prelude.sh
TRAIN_S=${TRAIN_S:-300}
EVAL_S=${EVAL_S:-180}
EXTRA=${EXTRA:-}
resume=${RESUME:+resume=$RESUME}
if [ "$TRAIN_S" != 0 ]; then  # TRAIN_S=0: no training, so nothing of /tmp/runs is brought back
  [ -z "$resume" ] && rm -rf /tmp/runs/gpu  # a fresh run on a warm machine: not into gpu_1 beside the old one
  timeout -k 60 -s TERM "$TRAIN_S" python3 recipes/ppo_active_id.py backend=warp logger.log_dir=/tmp/runs \
    logger.exp_name=gpu logger.progress_bar=false checkpoint.portable=true $resume $EXTRA 2>&1 | quiet > "$O/train_run.txt"
  cp /tmp/runs/gpu/weights.pt "$O/" 2>/dev/null  # portable checkpoint: resume= it in the next call
  tar -C /tmp/runs/gpu -czf "$O/scalars.tgz" scalars 2>/dev/null  # memory held per iteration: growth
fi
if [ "$EVAL_S" = 0 ]; then  # train only (timeout 0 would mean no limit): evaluate in a later call
  tail -n 30 "$O/train_run.txt"; exit 0
fi
# A warm machine's earlier outputs must not come back as this call's; the baselines' identifier trainings
# (/tmp/eval/baselines, kept by evaluate.py) stay, so that the same command in the next call continues them.
find /tmp/eval -mindepth 1 -maxdepth 1 ! -name baselines -exec rm -rf {} + 2>/dev/null
timeout -k 30 -s TERM "$EVAL_S" python3 recipes/evaluate.py checkpoint="${CHECKPOINT:-/tmp/runs/gpu/checkpoint.pt}" out=/tmp/eval \
  eval.num_embodiments=16 eval.baseline_iterations=${BASELINE_ITERS:-2} compile=false ${EVAL_EXTRA:-} 2>&1 | quiet > "$O/eval.txt"
[ -f /tmp/eval/table.txt ] && tar -C /tmp -czf "$O/eval_files.tgz" --exclude=eval/baselines eval
tail -n 30 $(ls "$O/train_run.txt" 2>/dev/null) "$O/eval.txt"
