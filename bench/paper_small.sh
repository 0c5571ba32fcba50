#!/usr/bin/env bash
# MSE vs MSE + α·T-MEE on one accelerator: the paper-small BC-Transformer (or any preset) on the Spatial suite,
# several arms (objective × seed) trained side by side as processes sharing the card, then evaluated on 50 fixed
# initial states per task. Every stage is timed; a stage that runs out of its time budget is stopped and the
# next stage works from the last checkpoint, so a short time budget still gives a (partial, labelled) result.
#
#   bench/paper_small.sh OUT_DIR [STEPS] [IMAGE_SIZE] [DEMOS_PER_TASK] [TRAIN_BUDGET_S] [EVAL_BUDGET_S]
#
# Environment:
#   ARMS         space-separated LOSS:SEED pairs (default "mse:0 tmee:0")
#   STAGES       comma-separated subset of build,train,eval,report (default all), so that one budget can run
#                them as separate calls on the same warm machine
#   TRAIN_FLAGS  extra train.py flags for every arm (e.g. "--binarize-gripper true --lr-schedule cosine")
#   PRESET       train.py preset (default paper-small); ALPHA the MEE weight (default 1.0, the appendix's Spatial α)
#
# OUT_DIR receives the cache (dataset), the runs (checkpoints, metrics, curves.png), one log per stage, GIFs of
# three evaluation episodes per run, and results.md.
set -uo pipefail
out=${1:?usage: bench/paper_small.sh OUT_DIR [STEPS] [IMAGE_SIZE] [DEMOS] [TRAIN_BUDGET_S] [EVAL_BUDGET_S]}
steps=${2:-2000}
size=${3:-64}
demos=${4:-50}
train_budget=${5:-270}
eval_budget=${6:-150}
arms=${ARMS:-"mse:0 tmee:0"}
stages=${STAGES:-build,train,eval,report}
preset=${PRESET:-paper-small}
alpha=${ALPHA:-1.0}
flags=${TRAIN_FLAGS:-}
mkdir -p "$out"
export MEE_JAX_CACHE=$out/cache PYTHONUNBUFFERED=1
py=${PYTHON:-python3}
stamp() { date +%s; }
has_stage() { [[ ",$stages," == *",$1,"* ]]; }
name_of() { echo "${1%%:*}_seed${1##*:}"; }
# Several processes share the card: each gets an equal slice of its memory.
fraction=$("$py" -c "print(round(0.9 / len('$arms'.split()), 2))")

if has_stage build; then
  began=$(stamp)
  "$py" -m mee_jax.data.build --suite spatial --demos-per-task "$demos" --image-size "$size" \
    --rollout-batch $((2 * demos)) --out "$MEE_JAX_CACHE/datasets/${demos}_demos" > "$out/build.log" 2>&1
  echo "build_s=$(( $(stamp) - began ))" >> "$out/timings.txt"
  tail -n 1 "$out/build.log"
fi

if has_stage train; then
  began=$(stamp)
  for arm in $arms; do
    # shellcheck disable=SC2086  # TRAIN_FLAGS is a list of flags
    XLA_PYTHON_CLIENT_MEM_FRACTION=$fraction timeout --signal=TERM "$train_budget" \
      "$py" train.py --preset "$preset" --objective.loss "${arm%%:*}" --seed "${arm##*:}" --objective.alpha "$alpha" --steps "$steps" \
        --image-size "$size" --demos-per-task "$demos" --checkpoint-every 500 --log-every 50 --eval-trials 0 \
        $flags $( [ -d "$out/runs/$(name_of "$arm")/checkpoints" ] && echo --resume ) \
        --workdir "$out/runs/$(name_of "$arm")" > "$out/train_$(name_of "$arm").log" 2>&1 &
  done
  wait
  echo "train_s=$(( $(stamp) - began ))" >> "$out/timings.txt"
  for arm in $arms; do "$py" -m mee_jax.training.metrics "$out/runs/$(name_of "$arm")" > /dev/null 2>&1; done
fi

if has_stage eval; then
  began=$(stamp)
  for arm in $arms; do
    run=$(name_of "$arm")
    XLA_PYTHON_CLIENT_MEM_FRACTION=$fraction timeout "$eval_budget" \
      "$py" eval.py --checkpoint "$out/runs/$run" --suites spatial --trials 50 --out "$out/eval_$run.json" \
        --videos 3 --video-dir "$out/videos_$run" > "$out/eval_$run.log" 2>&1 &
  done
  wait
  echo "eval_s=$(( $(stamp) - began ))" >> "$out/timings.txt"
fi

if has_stage report; then
  {
    echo "# $preset on Spatial: MSE vs MSE + ${alpha}·T-MEE"
    echo
    echo "Device: $(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -n 1), jax $("$py" -c 'import jax; print(jax.__version__)')."
    echo "Command: \`ARMS=\"$arms\" TRAIN_FLAGS=\"$flags\" bench/paper_small.sh OUT $steps $size $demos $train_budget $eval_budget\`"
    echo "Wall time (s; the arms of a stage run at once): $(tr '\n' ' ' < "$out/timings.txt" 2>/dev/null)"
    echo
    for arm in $arms; do
      run=$(name_of "$arm")
      echo "## $run"
      echo
      "$py" - "$out/runs/$run/metrics.jsonl" <<'PY'
import json, sys
try:
    rows = [json.loads(line) for line in open(sys.argv[1])]
except OSError:
    rows = []
trained = [row for row in rows if "loss" in row]
held_out = [row for row in rows if "val_mse" in row]
if trained:
    last = trained[-1]
    print(f"Trained {last['step'] + 1} steps; last logged: loss {last['loss']:.4f}, mse {last['mse']:.4f}, "
          f"mee {last.get('mee', float('nan')):.4f}, {last['examples_per_s']:.0f} examples/s.")
    if held_out:
        print(f"Held-out action MSE (normalised): {held_out[-1]['val_mse']:.4f} at step {held_out[-1]['step'] + 1}.")
else:
    print("No metrics logged (see the training log).")
PY
      echo
      echo '```'
      sed -n '/^Method/,/^(/p' "$out/eval_$run.log" 2>/dev/null
      echo '```'
      echo
    done
  } > "$out/results.md"
  cat "$out/results.md"
fi
