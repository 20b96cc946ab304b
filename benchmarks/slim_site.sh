#!/usr/bin/env bash
# The MuJoCo/MJX/brax wheels of .whl/ (../shared/tools/device-wheels.sh) unpacked into one
# site-packages folder without what training never imports (mujoco's experimental studio and
# headers, mjx's test data), packed as .carry/site.tar.xz: about 8 MB where the wheels are 35,
# so the device call stays under its 64 MiB of working tree and carry. On the device:
#
#   mkdir -p /tmp/site && tar -xJf .carry/site.tar.xz -C /tmp/site
#   export PYTHONPATH=/tmp/site:$PWD NO_WHEELS=1   # then benchmarks/gpu_run.sh, gpu_sweep.sh
set -eu
ls .whl/*.whl > /dev/null
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
for w in .whl/*.whl; do
  case "$w" in *pyopengl*|*glfw*) continue ;; esac  # rendering only
  python3 -c "import sys, zipfile; zipfile.ZipFile(sys.argv[1]).extractall(sys.argv[2])" "$w" "$tmp"
done
rm -rf "$tmp/mujoco/experimental" "$tmp/mujoco/mjx/test_data" "$tmp/mujoco/include"
mkdir -p .carry
tar -cJf .carry/site.tar.xz -C "$tmp" .
ls -la .carry/site.tar.xz
