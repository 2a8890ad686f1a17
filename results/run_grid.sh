#!/usr/bin/env bash
# Issue 5's grid on this 2-core machine, in the background, resumable: first the extra IQL and
# TD3+BC rows (results/grid_extra.yaml: ~10 minutes a run) and TD3+BC weighing the current state
# (results/grid_weight_on.yaml), then the CQL and BCQ rows seed by seed
# (every cell gets a seed before any gets three), two trainers at a time, one torch thread each.
# Finished runs are skipped and interrupted ones resume from their checkpoints, so after any stop:
#   nohup setsid bash results/run_grid.sh > runs/grid.out 2>&1 &
# (needs the four 1M datasets: torchrl-duq dataset make NAME --size 1000000 --seed 0). Commit
# progress with: bash results/snapshot.sh && git commit -m "..."
# Bash reads a script as it runs it: replace this file (write a copy, then mv) rather than edit it
# in place while it runs.
set -uo pipefail
root=$(git -C "$(dirname "$0")" rev-parse --show-toplevel)
cd "$root"
cli=${TORCHRL_DUQ:-$root/.venv/bin/torchrl-duq}
echo "=== $(date -u +%FT%T) extra rows (IQL, TD3+BC)"
"$cli" sweep results/grid_extra.yaml --parallel 2 --threads 1
echo "=== $(date -u +%FT%T) TD3+BC weighing the current state"
"$cli" sweep results/grid_weight_on.yaml --parallel 2 --threads 1
for seed in 0 1 2; do
  for algo in cql bcq; do
    echo "=== $(date -u +%FT%T) $algo seed $seed"
    "$cli" sweep results/grid.yaml --only algo=$algo --only seed=$seed --parallel 2 --threads 1
  done
done
echo "=== $(date -u +%FT%T) grid done"
