#!/usr/bin/env bash
# Regenerate docs/sample-report/: short Hopper training runs of each of the five methods
# (two seeds each), then `rolah report` on the run directories. About 3 minutes of CPU
# (3.5 to 12 minutes of wall time on 2 shared cores).
#
#     benchmarks/sample_report.sh [OUT=docs/sample-report] [RUNS=/tmp/rolah-sample-runs]
#
# The agents are trained for a few iterations only: the report shows the layout and the
# pipeline, not the paper's numbers (those need 500 iterations of 4,000 steps per run).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-docs/sample-report}
RUNS=${2:-/tmp/rolah-sample-runs}
ROLAH=${ROLAH:-.venv/bin/rolah}
ITERATIONS=${ITERATIONS:-8}
SEEDS=${SEEDS:-"0 1"}
export OMP_NUM_THREADS=1  # small networks on shared cores: one torch thread is fastest

rm -rf "$RUNS" "$OUT"
inputs=()
for method in none rarl rap rolah rolah-all; do
  for seed in $SEEDS; do
    run="$RUNS/$method-seed$seed"
    "$ROLAH" train --env Hopper-v5 --method "$method" --seed "$seed" \
      --iterations "$ITERATIONS" --batch-size 1000 --adversary-batch-size 500 \
      --herd-size 4 --worst-k 2 --envs-per-adversary 2 --hidden-sizes 64,64 \
      --max-force 200 --num-procs 1 --checkpoint-interval "$ITERATIONS" --out "$run" --no-progress
    inputs+=("$run")
  done
done

# Adversaries push with +-50 N (max_force 200 x adv_fraction 0.25; the default 1.25 N barely
# moves a Hopper), in training and in the evaluation (the run's bound).
# Every run: the 11 x 11 grid (2 episodes per cell), action noise 0.1, a random adversary,
# 3 worst-adversary seeds trained 10 iterations of 1,000 steps each, and the herd of ROLAH
# seed 0 (cross-validation).
"$ROLAH" report "${inputs[@]}" --out "$OUT" \
  --grid mass=0.5:1.5:11,friction=0.5:1.5:11 --episodes 2 --noise 0.1 \
  --worst-adversary-seeds 3 --worst-adversary-iterations 10 --worst-adversary-batch-size 1000 \
  --cross-herd "$RUNS/rolah-seed0/checkpoints/iter-$(printf %06d "$ITERATIONS").pt" \
  --num-procs 1 --no-progress
du -sh "$OUT"
