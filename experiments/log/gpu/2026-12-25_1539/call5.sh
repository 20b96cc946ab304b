# Issue 39 (2026-12-25): finish the 5-seed S = K = 32 hopper pair on both seed sets (parts in
# experiments/inflight/) beside S = K = 32 lookahead arms of lookahead32_20r*.json (ARMS, both
# keys, from the prefixes carried in .carry/states.tar.xz); rows, logs and branch states come
# back as tarballs, repacked every 20 s. NO_PAIR=1: the arms alone (a call on the warm machine).
set -u
mkdir -p /tmp/site && tar -xJf .carry/site.tar.xz -C /tmp/site && export PYTHONPATH=/tmp/site:$PWD NO_WHEELS=1
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
H=experiments/ablations/hopper; T0=$(date +%s); mkdir -p .cache /tmp/logs $OUT/a $OUT/b
[ -d .cache/prefix ] || tar -xJf .carry/states.tar.xz -C .cache
[ -d .cache/branch ] || { [ -f .carry/branch.tar ] && tar -xf .carry/branch.tar; }
ARMS=${ARMS:-lookahead_root_100_uniform}
pack() { tar -cf /tmp/rows.tar $H/lookahead32_20r*.jsonl /tmp/logs 2>/dev/null; mv /tmp/rows.tar $OUT/; tar -cf /tmp/state.tar .cache/branch 2>/dev/null; mv /tmp/state.tar $OUT/; }
(while sleep 20; do pack; done) & CP=$!
P=
for a in $ARMS; do for s in lookahead32_20r lookahead32_20r_key40; do
  timeout -s INT $((545 - $(date +%s) + T0)) python3 experiments/branch_ablation.py $H/$s.json --only $a --resume > /tmp/logs/$s.$a.log 2>&1 & P="$P $!"
done; done
if [ -z "${NO_PAIR:-}" ]; then
  W=${PAIR_WALL:-450}
  OUT=$OUT/a bash benchmarks/gpu_run.sh hopper-pair $W > /tmp/logs/s0.log 2>&1 & P="$P $!"
  OUT=$OUT/b bash benchmarks/gpu_run.sh hopper-pair-1000 $W > /tmp/logs/s1000.log 2>&1 & P="$P $!"
fi
wait $P; kill $CP; pack; nvidia-smi --query-gpu=name --format=csv; tail -n 2 /tmp/logs/*.log
