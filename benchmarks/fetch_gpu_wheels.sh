#!/usr/bin/env bash
# Fetches, here (where pip reaches PyPI), the wheels the GPU machine lacks, into .whl/ (ignored):
# its image has Python 3.12 with torch 2.11, scikit-learn, h5py, matplotlib, pyyaml, tqdm, pytest,
# but no TorchRL, tensordict, Gymnasium or MuJoCo, and it reaches no registry.
# Then: benchmarks/gpu_check.sh there (see benchmarks/README.md, "GPU check").
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
exclude=$(git rev-parse --git-path info/exclude)
mkdir -p "$(dirname "$exclude")"
grep -qx '/.whl/' "$exclude" 2>/dev/null || echo '/.whl/' >> "$exclude"
mkdir -p .whl
platforms=()
for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64 manylinux1_x86_64; do
  platforms+=(--platform "$p")
done
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  "${platforms[@]}" -d .whl \
  torchrl==0.15.0 tensordict==0.15.7 pyvers==0.2.3 hoptorch==0.1.4 gymnasium==1.4.0 \
  farama-notifications==0.0.6 mujoco==4.0.1 mujoco-core==4.0.1 glfw==2.11.1 pyopengl==4.0.0
ls -la .whl
