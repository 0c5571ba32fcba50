#!/usr/bin/env bash
# The paper-small comparison on one accelerator: BC-Transformer (paper preset) on the Spatial suite, trained with
# MSE and with MSE + α·T-MEE side by side (two processes sharing the card), then evaluated on 50 fixed initial
# states per task. Every stage is timed; a stage that runs out of its time budget is stopped and the next stage
# works from the last checkpoint, so a short lease still gives a (partial, labelled) result.
#
#   bench/paper_small.sh OUT_DIR [STEPS] [IMAGE_SIZE] [DEMOS_PER_TASK] [TRAIN_BUDGET_S] [EVAL_BUDGET_S]
#
# OUT_DIR receives the cache (dataset), the runs (checkpoints, metrics, curves.png), one log per stage, GIFs of
# three evaluation episodes per run, and results.md. Defaults: 2,000 steps, 64 px,
# 50 demos per task, 270 s of training, 150 s of evaluation.
set -uo pipefail
out=${1:?usage: bench/paper_small.sh OUT_DIR [STEPS] [IMAGE_SIZE] [DEMOS] [TRAIN_BUDGET_S] [EVAL_BUDGET_S]}
steps=${2:-2000}
size=${3:-64}
demos=${4:-50}
train_budget=${5:-270}
eval_budget=${6:-150}
alpha=1.0  # the appendix's α for Spatial
mkdir -p "$out"
export MEE_JAX_CACHE=$out/cache PYTHONUNBUFFERED=1
results=$out/results.md
stamp() { date +%s; }
py=${PYTHON:-python3}

began=$(stamp)
"$py" -m mee_jax.data.build --suite spatial --demos-per-task "$demos" --image-size "$size" \
  --rollout-batch $((2 * demos)) --out "$MEE_JAX_CACHE/datasets/${demos}_demos" > "$out/build.log" 2>&1
build_s=$(( $(stamp) - began ))
tail -n 1 "$out/build.log"

began=$(stamp)
for loss in mse tmee; do
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 timeout --signal=TERM "$train_budget" \
    "$py" train.py --preset paper-small --loss "$loss" --alpha "$alpha" --steps "$steps" --image-size "$size" \
      --demos-per-task "$demos" --checkpoint-every 250 --log-every 50 --eval-trials 0 \
      --workdir "$out/runs/$loss" > "$out/train_$loss.log" 2>&1 &
done
wait
train_s=$(( $(stamp) - began ))
for loss in mse tmee; do "$py" -m mee_jax.training.metrics "$out/runs/$loss" > /dev/null 2>&1; done  # curves.png

began=$(stamp)
for loss in mse tmee; do
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 timeout "$eval_budget" \
    "$py" eval.py --checkpoint "$out/runs/$loss" --suites spatial --trials 50 --out "$out/eval_$loss.json" \
      --videos 3 --video-dir "$out/videos_$loss" > "$out/eval_$loss.log" 2>&1 &
done
wait
eval_s=$(( $(stamp) - began ))

{
  echo "# BC-Transformer paper-small on Spatial: MSE vs MSE + ${alpha}·T-MEE"
  echo
  echo "Device: $(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -n 1), jax $("$py" -c 'import jax; print(jax.__version__)')."
  echo "Command: \`bench/paper_small.sh OUT $steps $size $demos $train_budget $eval_budget\`"
  echo "Wall time: dataset ${build_s} s, training ${train_s} s (both runs at once), evaluation ${eval_s} s (both at once)."
  echo
  for loss in mse tmee; do
    echo "## $loss"
    echo
    "$py" - "$out/runs/$loss/metrics.jsonl" <<'PY'
import json, sys
try:
    rows = [json.loads(line) for line in open(sys.argv[1])]
except OSError:
    rows = []
if rows:
    last = rows[-1]
    print(f"Trained {last['step'] + 1} steps; last logged: loss {last['loss']:.4f}, mse {last['mse']:.4f}, "
          f"mee {last.get('mee', float('nan')):.4f}, {last['examples_per_s']:.0f} examples/s.")
else:
    print("No metrics logged (see the training log).")
PY
    echo
    echo '```'
    sed -n '/^Method/,/^(/p' "$out/eval_$loss.log"
    echo '```'
    echo
  done
} > "$results"
cat "$results"
