#!/usr/bin/env bash
# The study of docs/study_plan.md at paper scale on one GPU: the image-based paper-small BC-Transformer (64-px
# cameras, 50 demos per task) on Spatial, as many (arm, seed) cells as fit in BUDGET_S seconds, processes sharing
# the card, each evaluated on 50 fixed initial states per task. Run from the repository root on the device
# machine, with the wheels made by `../shared/tools/device-wheels` in .whl/ (carried with the call), unattended:
#
#   bash bench/gpu_study.sh BUDGET_S [FIRST_SEED]
#
# Each call trains seeds FIRST_SEED .. FIRST_SEED + SEEDS_PER_CALL - 1 (default FIRST_SEED 0) of every arm and
# writes $OUT/study_gpu_seeds<first>-<last>.json in the format of mee_jax.study.results. Copied into one
# directory (docs/results/<study>/), the files of several calls merge run by run in
# `python -m mee_jax.study.tables DIR`, so seeds accumulate: give each call a new FIRST_SEED. Cells that do not
# finish within the budget are left out of the file (a partial call still gives whole cells).
#
# Environment (defaults in brackets): PRESET [paper-small], SUITE [spatial], STEPS [2000], DEMOS [50], IMAGE_SIZE [64],
# TRIALS [50], SEEDS_PER_CALL [1], JOBS [4 processes on the card], POPULATION_SIZE [16 cells per program],
# REGIMES [standard],
# ARMS [mse tmee variance tmee:match_gradient_scale=true], PRIMARY [tmee:mse tmee:variance
# tmee:tmee_match_gradient_scaleTrue], EXTRA_SETS [more --set FIELD=VALUE words], PYTHON [python3].
# The copied tree has no .git: set MEE_JAX_COMMIT to the commit it was copied from, or the runs record
# "unknown". EXTRA_SETS="physics=c" evaluates (and builds the dataset) with MuJoCo C on the host's cores, as a CPU
# study does; the results then merge with a CPU study's (mee_jax.study.results).
# Without nvidia-smi (a CPU) it runs with the current Python environment: a dry run, e.g.
#   OUT=/some/dir PRESET=demo STEPS=20 DEMOS=10 TRIALS=1 JOBS=1 bash bench/gpu_study.sh 900
set -u
out=${OUT_DIR:-${OUT:?set OUT or OUT_DIR}}
budget=${1:?usage: bash bench/gpu_study.sh BUDGET_S [FIRST_SEED]}
first_seed=${2:-0}
case $budget$first_seed in *[!0-9]*) echo "BUDGET_S and FIRST_SEED must be whole numbers, got '$budget' '$first_seed'"; exit 2;; esac
end=$(( $(date +%s) + budget ))
mkdir -p "$out"
py=${PYTHON:-python3}
if command -v nvidia-smi > /dev/null && ls .whl/*.whl > /dev/null 2>&1; then
  if [ ! -d /tmp/site/mee_jax_ok ]; then
    "$py" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/*.whl \
      || exit 1
    mkdir -p /tmp/site/mee_jax_ok
  fi
  export PYTHONPATH=/tmp/site:$PWD
else
  export PYTHONPATH=$PWD
fi
export MEE_JAX_CACHE=${MEE_JAX_CACHE:-/tmp/mee_jax_cache} PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
card=$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null | head -n 1)
card=${card:-"none (CPU dry run)"}
echo "card: $card; jax $("$py" -c 'import jax; print(jax.__version__)')"

last_seed=$(( first_seed + ${SEEDS_PER_CALL:-1} - 1 ))
seeds=$first_seed-$last_seed
# shellcheck disable=SC2206  # word lists on purpose
arms=(${ARMS:-mse tmee variance tmee:match_gradient_scale=true})
# shellcheck disable=SC2206
regimes=(${REGIMES:-standard})
# shellcheck disable=SC2206
primary=(${PRIMARY:-tmee:mse tmee:variance tmee:tmee_match_gradient_scaleTrue})
sets=(--set "suite=${SUITE:-spatial}" --set "demos_per_task=${DEMOS:-50}" --set "steps=${STEPS:-2000}")
# IMAGE_SIZE=none leaves the preset's observation as it is (the low-dimensional demo preset has no cameras)
[ "${IMAGE_SIZE:-64}" = none ] || sets+=(--set "image_size=${IMAGE_SIZE:-64}")
for assignment in ${EXTRA_SETS:-}; do sets+=(--set "$assignment"); done
study=(-m mee_jax.study --out "$out/study" --preset "${PRESET:-paper-small}" "${sets[@]}" --objectives "${arms[@]}"
       --regimes "${regimes[@]}" --seeds "$seeds" --vary-data-seed --trials "${TRIALS:-50}" --primary "${primary[@]}"
       --population-size "${POPULATION_SIZE:-16}")

# Train and evaluate until 60 s before the end (the report needs them), then the report of whatever finished.
left=$(( end - $(date +%s) - 60 ))
if [ "$left" -lt 60 ]; then echo "budget too small: $budget s (needs > 120)"; exit 2; fi
began=$(date +%s)
timeout -k 10 "$left" "$py" "${study[@]}" --jobs "${JOBS:-4}" > "$out/study.log" 2>&1
echo "study: exit $? after $(( $(date +%s) - began )) s (seeds $seeds; card: $card)" | tee -a "$out/timings.txt"
grep -v -i "warp\|warning" "$out/study.log" | grep -E "^\[|study in|error" | tail -n 20
"$py" "${study[@]}" --report-only > "$out/report.log" 2>&1 || { tail -n 5 "$out/report.log"; exit 1; }
result="$out/study_gpu_seeds${first_seed}-${last_seed}.json"
cp "$out/study/results.json" "$result"
"$py" -c "import json, sys; r = json.load(open(sys.argv[1])); print(f'{sys.argv[1]}: {len(r[\"runs\"])} finished runs')" \
  "$result"
cp "$out/study/timings.json" "$out/timings_cells.json" 2>/dev/null
# The bulky run directories stay on the machine: only the results, logs and the study's report come back.
rm -rf "$out/study/runs"
ls -la "$out"
