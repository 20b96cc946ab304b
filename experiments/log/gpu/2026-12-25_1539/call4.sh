# Issue 39 (2026-12-25): finish the 5-seed S = K = 32 hopper pair on both seed sets (parts in
# experiments/inflight/), nothing else beside it.
set -u
mkdir -p /tmp/site && tar -xJf .carry/site.tar.xz -C /tmp/site && export PYTHONPATH=/tmp/site:$PWD NO_WHEELS=1
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
mkdir -p /tmp/logs $OUT/a $OUT/b
W=${PAIR_WALL:-450}
OUT=$OUT/a bash benchmarks/gpu_run.sh hopper-pair $W > /tmp/logs/s0.log 2>&1 & P="$!"
OUT=$OUT/b bash benchmarks/gpu_run.sh hopper-pair-1000 $W > /tmp/logs/s1000.log 2>&1 & P="$P $!"
wait $P; cp /tmp/logs/s0.log /tmp/logs/s1000.log $OUT/; nvidia-smi --query-gpu=name --format=csv; tail -n 4 /tmp/logs/*.log
