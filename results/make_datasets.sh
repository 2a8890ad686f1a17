#!/usr/bin/env bash
# The four 1M medium datasets results/grid.yaml trains on, as its runs made them: generator v2 (the
# code of commit b8942df, the last before v3), seed 0, 2 rollout workers of 16 envs, D4RL format.
# `torchrl-duq dataset make` now writes generator v3 files, which hold other rows (v3 cuts only the
# last episode of each worker's share), so a grid resumed on them would mix files in its cells
# (the report flags such cells) and an interrupted run refuses to resume on them. This script makes
# the v2 files from a temporary worktree of that commit with this checkout's .venv, skips the
# files that are there, and prints each file's return mean and the CPU it was made on beside the
# runs' (a file made on another CPU is another sample: see results/README.md, Datasets).
# On an AVX-512 machine, hopper's file of the AMD EPYC runs is made with ATen's AVX2 kernels:
#   ATEN_CPU_CAPABILITY=avx2 bash results/make_datasets.sh hopper
# (return mean 1151.9039668 on the AMD EPYC of 2026-12-25, family 26, against 1149.1705919 without;
# its walker2d, halfcheetah and ant files were those of the AMD runs without it). Each file's line
# names the kernels torch takes under this call's settings: those that made it, if made by this call.
# Usage: bash results/make_datasets.sh [ENV...]   (default: walker2d halfcheetah ant hopper; ~2 min
# each on 2 cores; DATASETS_ROOT or $TORCHRL_DUQ_DATASETS or ~/.cache/torchrl_duq/datasets; SIZE, the
# transitions, 1000000 unless set)
set -euo pipefail
root=$(git -C "$(dirname "$0")" rev-parse --show-toplevel)
cd "$root"
python=${PYTHON:-$root/.venv/bin/python}
v2_commit=b8942df
data_root=${DATASETS_ROOT:-${TORCHRL_DUQ_DATASETS:-$HOME/.cache/torchrl_duq/datasets}}
envs=("$@")
[ ${#envs[@]} -eq 0 ] && envs=(walker2d halfcheetah ant hopper)
tree=$(mktemp -d)
trap 'git -C "$root" worktree remove --force "$tree" 2>/dev/null || rm -rf "$tree"' EXIT
git worktree add -q --detach "$tree" "$v2_commit"
for env in "${envs[@]}"; do
  file="$data_root/$env-medium.hdf5"
  if [ -e "$file" ]; then
    echo "$file is there: not made again"
  else
    (cd "$tree" && PYTHONPATH="$tree" "$python" -m torchrl_duq.cli dataset make "$env-medium" --size "${SIZE:-1000000}" \
        --seed 0 --workers 2 --format d4rl --root "$data_root")
  fi
  "$python" - "$file" "$env" <<'EOF'
import h5py, json, pathlib, sys
from collections import Counter
meta = json.loads(h5py.File(sys.argv[1], "r").attrs.get("torchrl_duq", "{}"))
seen = Counter()
for cfg in pathlib.Path("results").rglob("config.json"):
    m = json.loads(cfg.read_text()).get("dataset_metadata") or {}
    if m.get("name") == f"{sys.argv[2]}-medium":
        seen[m.get("generator_version"), m.get("cpu"), m.get("return_mean")] += 1
import torch
print(f"{sys.argv[1]}: generator v{meta.get('generator_version')}, {meta.get('cpu')}, return mean {meta.get('return_mean')} "
      f"(torch's kernels in this call: {torch.backends.cpu.get_cpu_capability()})")
for (version, cpu, mean), n in sorted(seen.items(), key=lambda kv: -kv[1]):
    mark = "  <- this file" if (version, cpu, mean) == (meta.get("generator_version"), meta.get("cpu"), meta.get("return_mean")) else ""
    print(f"  runs on v{version}, {cpu}, return mean {mean}: {n}{mark}")
EOF
done
