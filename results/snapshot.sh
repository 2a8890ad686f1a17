#!/usr/bin/env bash
# Commit-ready snapshot of the experiment while trainers keep writing: stage the run files as they
# are now, regenerate the results page from exactly the staged files (in an export of the index),
# and the pages of CQL with alpha' fixed and of the archive, check them there with
# tests/test_results.py, then stage the pages. `git commit` afterwards.
# Usage (from anywhere in the repository, with its .venv installed): bash results/snapshot.sh
set -euo pipefail
root=$(git rev-parse --show-toplevel)
cd "$root"
python=${PYTHON:-$root/.venv/bin/python}
git add results/runs results/clusters
[ -d results/cql-fixed-alpha/runs ] && git add results/cql-fixed-alpha/runs
exp=$(mktemp -d)
trap 'rm -rf "$exp"' EXIT
git checkout-index -a --prefix="$exp/"
(cd "$exp" && PYTHONPATH="$exp" MPLBACKEND=Agg "$python" -m torchrl_duq.cli report results/runs \
    --sweep results/grid_clusters.yaml --sweep results/grid_clusters_iql.yaml --grid results/grid.yaml \
    --grid results/grid_extra.yaml --grid results/grid_weight_on.yaml --grid results/grid_iql_scale.yaml --grid results/grid_clusters.yaml \
    --grid results/grid_clusters_iql.yaml --grid results/grid_cql_fixed_alpha.yaml --out results > /dev/null)
(cd "$exp" && PYTHONPATH="$exp" MPLBACKEND=Agg "$python" -m torchrl_duq.cli report results/cql-fixed-alpha/runs \
    --grid results/grid_cql_fixed_alpha.yaml --out results/cql-fixed-alpha > /dev/null)
(cd "$exp" && PYTHONPATH="$exp" MPLBACKEND=Agg "$python" -m torchrl_duq.cli report \
    results/archive/cql-penalty-summed/runs --out results/archive/cql-penalty-summed --any-settings > /dev/null)
cp "$exp"/results/README.md "$exp"/results/table1.md results/
cp "$exp"/results/archive/cql-penalty-summed/README.md "$exp"/results/archive/cql-penalty-summed/table1.md \
    results/archive/cql-penalty-summed/
cp "$exp"/results/curves_*.png results/
mkdir -p results/cql-fixed-alpha
rm -f results/cql-fixed-alpha/curves_*.png
cp "$exp"/results/cql-fixed-alpha/*.md results/cql-fixed-alpha/
cp "$exp"/results/cql-fixed-alpha/curves_*.png results/cql-fixed-alpha/ 2>/dev/null || true
(cd "$exp" && PYTHONPATH="$exp" MPLBACKEND=Agg "$python" -m pytest -q -p no:cacheprovider tests/test_results.py | tail -1)
git add results/README.md results/table1.md results/curves_*.png results/archive/cql-penalty-summed/*.md \
    results/cql-fixed-alpha
git status --short results | head -20
