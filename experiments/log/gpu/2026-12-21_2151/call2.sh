# Continue the two hopper pairs on a warm machine from /tmp/runs (the previous call's runs).
set -u
export PYTHONPATH=/tmp/site:$PWD JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
W=${PAIR_WALL:-530}; mkdir -p $OUT/a $OUT/b /tmp/logs
for n in hopper-pair hopper-pair-1000; do [ -d /tmp/runs/$n ] || { echo "no /tmp/runs/$n: machine not warm"; exit 3; }; done
go() { timeout -s INT -k 30 $W python3 -m tpo_jax.train --name $1 --run_dir /tmp/runs --no-progress --resume > /tmp/logs/$1.log 2>&1; echo "$1 exit $?" >> /tmp/logs/$1.log; python3 -m tpo_jax.archive pack /tmp/runs/$1 $2; }
go hopper-pair $OUT/a & go hopper-pair-1000 $OUT/b & wait
tail -n 3 /tmp/logs/*.log; tar -cf $OUT/logs.tar /tmp/logs
