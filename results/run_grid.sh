#!/usr/bin/env bash
# Issue 5's grid on this 2-core machine, in the background, resumable: first the CQL rows of
# results/grid.yaml seed by seed (every cell gets a seed before any gets three), then CQL with
# alpha' fixed at 1 on halfcheetah and walker2d (results/grid_cql_fixed_alpha.yaml, a diagnostic of
# the CQL row: ~2 h 20 min a pair here, like the CQL runs), then the DUQ settings sweep of IQL on
# hopper (results/grid_clusters_iql.yaml, the issue's sweep on an algorithm that learns on our data;
# ~13 minutes a run), then the BCQ rows seed by seed (~4 h a pair here), then the extra IQL and
# TD3+BC rows (results/grid_extra.yaml) and TD3+BC weighing the current state
# (results/grid_weight_on.yaml), then IQL's DUQ row at the original reward's scale
# (results/grid_iql_scale.yaml); two trainers at a time, one torch thread each.
# Finished runs are skipped and interrupted ones resume from their checkpoints, so after any stop:
#   nohup setsid bash results/run_grid.sh > runs/grid.out 2>&1 &
# On a machine held for a fixed time, TIME_LIMIT (e.g. TIME_LIMIT=2h40m) is passed on to each sweep
# as what is left of it (`sweep --time-limit`): a run starts only if it should finish in time.
# (needs the grid's four 1M datasets, generator v2: bash results/make_datasets.sh). Commit
# progress with: bash results/snapshot.sh && git commit -m "..."
# Bash reads a script as it runs it: replace this file (write a copy, then mv) rather than edit it
# in place while it runs.
set -uo pipefail
root=$(git -C "$(dirname "$0")" rev-parse --show-toplevel)
cd "$root"
cli=${TORCHRL_DUQ:-$root/.venv/bin/torchrl-duq}
python=${PYTHON:-$root/.venv/bin/python}
deadline=""
if [ -n "${TIME_LIMIT:-}" ]; then
  deadline=$(( $(date +%s) + $("$python" -c "import sys; from torchrl_duq.sweep import parse_duration; print(int(parse_duration(sys.argv[1])))" "$TIME_LIMIT") ))
fi
sweep() {  # sweep GRID [ARGS...], within what is left of TIME_LIMIT
  local limit=()
  if [ -n "$deadline" ]; then
    local left=$(( deadline - $(date +%s) ))
    [ "$left" -le 0 ] && { echo "time limit reached: $1 not swept"; return 0; }
    limit=(--time-limit "${left}s")
  fi
  "$cli" sweep "$@" --parallel 2 --threads 1 "${limit[@]}"
}
for algo in cql bcq; do
  for seed in 0 1 2; do
    echo "=== $(date -u +%FT%T) $algo seed $seed"
    sweep results/grid.yaml --only algo=$algo --only seed=$seed
  done
  if [ "$algo" = cql ]; then
    echo "=== $(date -u +%FT%T) CQL with alpha' fixed at 1 (halfcheetah, walker2d)"
    sweep results/grid_cql_fixed_alpha.yaml
    # the last 3 runs of the IQL settings sweep (~0.6 CPU-h) complete it before BCQ's ~50 CPU-h
    echo "=== $(date -u +%FT%T) DUQ settings, IQL on hopper"
    sweep results/grid_clusters_iql.yaml
  fi
done
echo "=== $(date -u +%FT%T) extra rows (IQL, TD3+BC)"
sweep results/grid_extra.yaml
echo "=== $(date -u +%FT%T) TD3+BC weighing the current state"
sweep results/grid_weight_on.yaml
echo "=== $(date -u +%FT%T) IQL's DUQ row at the original reward's scale"
sweep results/grid_iql_scale.yaml
echo "=== $(date -u +%FT%T) grid done"
