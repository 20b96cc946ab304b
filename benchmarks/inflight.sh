#!/usr/bin/env bash
# Here, after a device call of benchmarks/gpu_run.sh: make the returned archive of run NAME the
# committed state of that run in flight, experiments/inflight/NAME/ (the previous parts replaced).
#
#   bash benchmarks/inflight.sh NAME DIR     # DIR: the folder holding NAME.manifest.json + parts
#   bash benchmarks/inflight.sh --done NAME  # the run finished and its metrics are committed
#
# It checks the parts (every one present, sizes and SHA-256 as the manifest says) before it
# replaces anything, then stages the folder for commit.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "${1:-}" = "--done" ]; then
  git rm -rq "experiments/inflight/$2" && echo "removed experiments/inflight/$2 (commit it)"
  exit 0
fi
name=$1; src=$2
[ -f "$src/$name.manifest.json" ] || { echo "error: $src/$name.manifest.json not found" >&2; exit 2; }
PY=${PYTHON:-python3}
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
mkdir -p "$tmp/parts"; cp "$src/$name".manifest.json "$src/$name".tar.gz.* "$tmp/parts/"
PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} $PY -m tpo_jax.archive unpack "$tmp/parts" "$tmp/check" > /dev/null
dest=experiments/inflight/$name
rm -rf "$dest"; mkdir -p "$dest"; cp "$tmp/parts/"* "$dest/"
git add -A "$dest" 2>/dev/null || true
echo "experiments/inflight/$name: $(ls "$dest" | wc -l) files, $(du -sh "$dest" | cut -f1) (staged)"
