#!/usr/bin/env bash
# The population table (bench/results/population_*.md) on one GPU, unattended, in under 10 minutes: bench/population.py with the demo
# preset's Spatial dataset (built on the card first), P = 1, 4, 16, 64 against 1 and 4 separate runs, then the
# 16-member evaluation against the scripted expert's rollout of the same 800 episodes. Run from the repository
# root on the device machine, with the wheels made by `../shared/tools/device-wheels` in .whl/ (as bench/gpu.sh).
#
#   bash bench/gpu_population.sh BUDGET_S          # results in $OUT (or OUT_DIR): population_gpu.md, logs
#   DRY_RUN=1 bash bench/gpu_population.sh 600     # print the commands only (no GPU, no install)
#
# Each stage starts only while BUDGET_S seconds have not run out, and is stopped when they do.
set -u
budget=${1:?usage: bash bench/gpu_population.sh BUDGET_S}
dry=${DRY_RUN:-}
out=${OUT_DIR:-${OUT:-/tmp/population_gpu}}
mkdir -p "$out"
. bench/gpu_stages.sh
prepare_gpu_run
echo "card: $card; jax $jaxv"
end=$(( $(date +%s) + budget ))

show_stage_log() { tail -n 30 "$1"; }

run_stage dataset python3 -c "from mee_jax.training.config import PRESETS; from mee_jax.training.loop import \
dataset_dir_for; print(dataset_dir_for(PRESETS['demo']))"
run_stage population python3 bench/population.py --sizes 1,4,16,64 --separate 1,4 --steps 1000 \
  --dataset-dir demo --eval-members 16 --eval-trials 50 --eval-alone 2 --machine "one GPU: $card, jax $jaxv" \
  --out "$out/population_gpu.md"
[ -n "$dry" ] || ls -la "$out"
