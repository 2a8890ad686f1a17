#!/usr/bin/env bash
# Issue 5's grid on this 2-core machine, in the background, resumable: the CQL and BCQ rows seed by
# seed (every cell gets a seed before any gets three), two trainers at a time, one torch thread each.
# Finished runs are skipped and interrupted ones resume from their checkpoints, so after any stop:
#   nohup setsid bash results/run_grid.sh > runs/grid.out 2>&1 &
# (needs the four 1M datasets: torchrl-duq dataset make NAME --size 1000000 --seed 0). Commit
# progress with: bash results/snapshot.sh && git commit -m "..."
set -uo pipefail
root=$(git -C "$(dirname "$0")" rev-parse --show-toplevel)
cd "$root"
cli=${TORCHRL_DUQ:-$root/.venv/bin/torchrl-duq}
for seed in 0 1 2; do
  for algo in cql bcq; do
    echo "=== $(date -u +%FT%T) $algo seed $seed"
    "$cli" sweep results/grid.yaml --only algo=$algo --only seed=$seed --parallel 2 --threads 1
  done
done
echo "=== $(date -u +%FT%T) grid done"
