#!/usr/bin/env bash
# Every GPU table of bench/results (losses, environments, models, the train step's MEE cost, physics stability),
# in stages that each fit one device call of under 10 minutes. Run from the repository root on the device machine, with the wheels made by
# `../shared/tools/device-wheels` in .whl/ (carried with the call); results go to $OUT (or OUT_DIR below).
#
#   bash bench/gpu.sh BUDGET_S STAGE...
#
# STAGE: losses   bench/losses.py, N = 3,200 to 65,536 (5 rounds), then 10^6 (1 round; its rows are in the log)
#        envs     python -m bench.envs, all four suites, batches 1, 1,024 and 4,096, both 64-px cameras
#        models   python -m bench.models, every policy at the paper, small (the VLA families) and tiny presets
#        experts  the scripted experts' 2,000 episodes (4 suites × 10 tasks × 50 fixed states), timed
#        physics  bench/physics_stability.py: 10,000 random-action control steps × 64 envs per suite, the four
#                 suites as four processes side by side
#        mee_cost python -m bench.mee_cost at the paper presets, B = 128
# A stage starts only while BUDGET_S seconds have not run out, and is stopped when they do.
set -u
out=${OUT_DIR:-${OUT:?set OUT or OUT_DIR}}
mkdir -p "$out"
. bench/gpu_stages.sh
prepare_gpu_run
echo "card: $card; jax $jaxv"
budget=${1:?usage: bash bench/gpu.sh BUDGET_S STAGE...}
shift
end=$(( $(date +%s) + budget ))

show_stage_log() { grep -v -i "warp\|warning" "$1" | tail -n 25; }

for stage in "$@"; do
  case $stage in
    losses)
      # Blocks of 2^22, 2^24 and 2^28 pairs beside the default 2^26 (losses_gpu.md: 2^28 ran out of memory at N = 65,536).
      run_stage losses_a python3 bench/losses.py --sizes 3200,12800,65536 --repeats 5 --out "$out/losses_gpu.md" \
        --block-pairs 4194304,16777216,268435456
      run_stage losses_b python3 bench/losses.py --sizes 1000000 --repeats 1 --max-dense 65536 \
        --block-pairs 4194304,268435456 --out "$out/losses_gpu.md";;
    envs)
      run_stage envs python3 -m bench.envs --suites spatial,object,goal,long --batches 1,1024,4096 --steps 20 \
        --repeats 2 --out "$out/envs_gpu.md";;
    models)
      run_stage models python3 -m bench.models --presets paper,small,tiny --out "$out/models_gpu.md";;
    experts)
      run_stage experts python3 eval.py --policy expert --suites spatial,object,goal,long --trials 50 \
        --tasks-per-batch 10 --seed 0 --out "$out/experts_gpu.json";;
    physics)
      # One process per suite, sharing the card: at batch 64 each is bound by kernel latency, not by the GPU.
      # PHYSICS_BUDGET_S caps each suite's stepping (default 420 s); the table says how many steps were run.
      for suite in spatial object goal long; do
        run_stage "physics_$suite" python3 bench/physics_stability.py --suites "$suite" --batch 64 --steps 10000 \
          --budget-s "${PHYSICS_BUDGET_S:-420}" --out "$out/physics_stability_${suite}_gpu.md" &
      done
      wait;;
    mee_cost)
      run_stage mee_cost python3 -m bench.mee_cost --presets paper --batch-size 128 --blocks 5 --steps 5 \
        --out "$out/mee_cost_gpu.md";;
    *) echo "unknown stage: $stage (losses, envs, models, experts, physics, mee_cost)"; exit 2;;
  esac
done
ls -la "$out"
