#!/bin/bash
# The GPU tuning runs: quadratic at N = 10 and 5 on J and J_follow, and the
# RBFN at N = 10 on J, as parallel processes on one GPU (each is bound by the
# latency of its 600 sequential steps), then a warm-cache restart at N = 10.
# Usage: gpu/tune_all.sh OUTDIR MINUTES KILL_S (no new iteration after
# MINUTES; a run still going after KILL_S seconds is killed, its
# tuning_log.json holds what it did).
set -u
out=$1; minutes=$2; kill_s=$3
export PYTHONUNBUFFERED=1 JAXSF_JAX_CACHE_DIR=$out/jaxcache
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
run() {  # name, then sims.tune options
  local name=$1; shift
  timeout "$kill_s" python -m sims.tune --iters 20 --lr 0.3 --max-minutes "$minutes" --no-progress --out "$out/$name" "$@" \
    > "$out/$name.log" 2>&1
  echo "$name rc=$?"
}
run quadratic_N10_J --model quadratic --horizon 10 --objective J &
run quadratic_N10_Jf --model quadratic --horizon 10 --objective J_follow &
run quadratic_N5_J --model quadratic --horizon 5 --objective J &
run quadratic_N5_Jf --model quadratic --horizon 5 --objective J_follow &
run rbfn_N10_J --model rbfn --horizon 10 --objective J &
wait
# Warm compilation cache, this process alone: the first evaluation's time
# (cache load + one evaluation) and the per-evaluation time of the same program.
timeout 90 python -m sims.tune --model quadratic --horizon 10 --iters 1 --lr 0.3 --eval-seeds --no-progress \
  --out "$out/warm_N10" > "$out/warm_N10.log" 2>&1; echo "warm rc=$?"
