#!/usr/bin/env bash
# The VLA families' demo (`python train.py --preset vla-demo --policy FAMILY`: low-dim Spatial, 10,000 steps, the
# 50 fixed episodes) on one GPU, one family after another, each under the budget left. The dataset build and the
# evaluation run in MuJoCo C on the host's cores (`--physics c`), as on a CPU, so that success rates compare with
# bench/results/vla_cpu.md. Run from the repository root on the device machine with the wheels of
# `../shared/tools/device-wheels` in .whl/ (carried with the call):
#
#   bash bench/gpu_vla.sh BUDGET_S FAMILY...      e.g.  bash bench/gpu_vla.sh 560 vla_pi0 vla_dual
#
# Each family's run directory (without checkpoints) and log go to $OUT/<family>/; wall times to $OUT/timings.txt.
set -u
out=${OUT_DIR:-${OUT:?set OUT or OUT_DIR}}
mkdir -p "$out"
. bench/gpu_stages.sh
prepare_gpu_run
echo "card: ${card:-none}; jax $jaxv"
budget=${1:?usage: bash bench/gpu_vla.sh BUDGET_S FAMILY...}
shift
end=$(( $(date +%s) + budget ))
show_stage_log() { grep -v -i "warp\|warning" "$1" | tr '\r' '\n' | grep -v "it/s\|step/s\|ep/s" | tail -n 20; }

for family in "$@"; do
  mkdir -p "$out/$family"
  run_stage "$family" python3 train.py --preset vla-demo --policy "$family" --physics c --workdir "/tmp/vla_$family"
  mv "$out/$family.log" "$out/$family/train.log"
  find "/tmp/vla_$family" -maxdepth 1 -type f -exec cp {} "$out/$family/" \;
done
ls -la "$out"
