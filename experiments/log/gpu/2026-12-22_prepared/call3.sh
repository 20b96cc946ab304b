# Issue 39 (2026-12-22): finish the hopper pair (both seed sets) beside S = K = 32 lookahead arms
# ARM (both keys) of lookahead32_20*.json; rows, logs and branch states come back as tarballs.
set -u
mkdir -p /tmp/site && tar -xJf .carry/site.tar.xz -C /tmp/site && export PYTHONPATH=/tmp/site:$PWD NO_WHEELS=1
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
H=experiments/ablations/hopper; T0=$(date +%s); mkdir -p .cache /tmp/logs /tmp/st $OUT/a $OUT/b
[ -d .cache/prefix ] || { tar -xJf .carry/states.tar.xz -C /tmp/st && cp -r /tmp/st/* .cache/; }
ARM=${ARM:-lookahead_root_100_baseline}
pack() { tar -cf /tmp/rows.tar $H/lookahead32_20*.$ARM.jsonl /tmp/logs 2>/dev/null; mv /tmp/rows.tar $OUT/; tar -cf /tmp/state.tar .cache/branch; mv /tmp/state.tar $OUT/; }
(while sleep 20; do pack; done) & CP=$!
P=
for s in lookahead32_20 lookahead32_20_key40; do
  timeout -s INT $((545 - $(date +%s) + T0)) python3 experiments/branch_ablation.py $H/$s.json --only $ARM --resume > /tmp/logs/$s.$ARM.log 2>&1 & P="$P $!"
done
if [ -z "${NO_PAIR:-}" ]; then
  W=${PAIR_WALL:-490}
  OUT=$OUT/a bash benchmarks/gpu_run.sh hopper-pair $W > /tmp/logs/s0.log 2>&1 & P="$P $!"
  OUT=$OUT/b bash benchmarks/gpu_run.sh hopper-pair-1000 $W > /tmp/logs/s1000.log 2>&1 & P="$P $!"
fi
wait $P; kill $CP; pack; nvidia-smi --query-gpu=name --format=csv; tail -n 2 /tmp/logs/*.log
