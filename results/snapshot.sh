#!/usr/bin/env bash
# Commit-ready snapshot of the experiment while trainers keep writing: stage the run files as they
# are now, regenerate the results page from exactly the staged files (in an export of the index),
# check it there with tests/test_results.py, then stage the page. `git commit` afterwards.
# Usage (from anywhere in the repository, with its .venv installed): bash results/snapshot.sh
set -euo pipefail
root=$(git rev-parse --show-toplevel)
cd "$root"
python=${PYTHON:-$root/.venv/bin/python}
git add results/runs results/clusters
exp=$(mktemp -d)
trap 'rm -rf "$exp"' EXIT
git checkout-index -a --prefix="$exp/"
(cd "$exp" && PYTHONPATH="$exp" MPLBACKEND=Agg "$python" -m torchrl_duq.cli report results/runs \
    --sweep results/grid_clusters.yaml --sweep results/grid_clusters_iql.yaml --grid results/grid.yaml \
    --grid results/grid_extra.yaml --grid results/grid_weight_on.yaml --grid results/grid_clusters.yaml \
    --grid results/grid_clusters_iql.yaml --out results > /dev/null)
cp "$exp"/results/README.md "$exp"/results/table1.md results/
cp "$exp"/results/curves_*.png results/
(cd "$exp" && PYTHONPATH="$exp" MPLBACKEND=Agg "$python" -m pytest -q -p no:cacheprovider tests/test_results.py | tail -1)
git add results/README.md results/table1.md results/curves_*.png
git status --short results | head -20
