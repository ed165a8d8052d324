# Session 13's planned device call (no machine started in session 13; run from the repo root; base/ holds
# `git archive dca4f1b jaxsf sims`: mkdir base && git archive dca4f1b jaxsf sims | tar -x -C base).
#   LIMIT=560 bash docs/results/h100_session13/commands.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
O=${OUT:-gpu_out}; mkdir -p $O; W=/tmp/s13; rm -rf $W; mkdir -p $W; T0=$(date +%s); LIMIT=${LIMIT:-560}
left() { echo $(( LIMIT - ($(date +%s) - T0) )); }
el() { echo "[t=$(( $(date +%s) - T0 )) s] $*"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > $O/gpu.txt 2>&1; python -c "import jax; print(jax.__version__, jax.devices())" >> $O/gpu.txt 2>&1; cat $O/gpu.txt
CB=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL
sw() { name=$1; dir=$2; cache=$3; shift 3; el "sweep $name XLA_FLAGS=$SWFLAGS $*" | tee -a $O/sweeps.log
  ( cd $dir && export PYTHONPATH=$PWD JAXSF_JAX_CACHE_DIR=$W/$cache XLA_FLAGS=$SWFLAGS; time timeout $(( $(left) - 5 )) python -m sims.sweep --out $W/s_$name --chunk 50 --no-progress "$@" ) > $O/$name.log 2>&1
  grep -v cuda_timer $O/$name.log | grep "computed\|total\|real\|rror\|post-processing\|note" | tee -a $O/sweeps.log; }
lp() { label=$1; dir=$2; shift 2; el "loop $label XLA_FLAGS=${LPFLAGS:-$CB} $*" | tee -a $O/loop.log
  ( cd $dir && export PYTHONPATH=$PWD XLA_FLAGS=${LPFLAGS:-$CB} && timeout 80 python -m sims.profile_gpu loop --models mixed "$@" 2>&1 ) | grep -v cuda_timer | grep "loop\|rror" | tee -a $O/loop.log; }
ms() { grep -A1 "^\[.*loop $1 " $O/loop.log | grep -o '[0-9.]* ms/step' | head -1 | cut -d' ' -f1; }
# Order: the layouts' loop probes (the faster, if it ran, for the sweeps), the sweeps, then comparisons.
SWFLAGS=$CB
lp dense . --ls-batch 4 --riccati-layout dense
lp blocked . --ls-batch 4 --riccati-layout blocked
d=$(ms dense); b=$(ms blocked); LAY=dense
[ -n "$b" ] && awk -v b=$b -v d=${d:-1e9} 'BEGIN{exit !(b < d)}' && LAY=blocked
el "sweep layout: $LAY (ms/step dense $d, blocked $b)" | tee -a $O/loop.log
sw cold . c_new --riccati-layout $LAY
cp $W/s_cold/results.json $O/results.json 2>/dev/null
sw warm . c_new --riccati-layout $LAY
[ "$(left)" -gt 70 ] && lp base base --ls-batch 4
[ "$(left)" -gt 60 ] && sw warm2 . c_new --riccati-layout $LAY
[ "$(left)" -gt 70 ] && LPFLAGS="$CB --xla_gpu_gemm_rewrite_size_threshold=2000" lp thr2000 . --ls-batch 4 --riccati-layout $LAY
if [ "$(left)" -gt 60 ]; then el "fused micro" | tee -a $O/loop.log
  timeout $(( $(left) - 3 )) python -m sims.profile_gpu fused 2>&1 | grep -v cuda_timer | grep "micro\|rror" | tee -a $O/loop.log; fi
[ "$(left)" -gt 70 ] && LPFLAGS="$CB --xla_gpu_gemm_rewrite_size_threshold=1000000" lp thr1e6 . --ls-batch 4 --riccati-layout $LAY
if [ "$(left)" -gt 60 ]; then el "trace new" | tee -a $O/loop.log; XLA_FLAGS=$CB timeout $(( $(left) - 3 )) python -m sims.profile_gpu trace --models mixed --ls-batch 4 --riccati-layout $LAY --out $W/prof 2>&1 | grep -v cuda_timer | grep "trace\|loop\|rror" > $O/profile.log; tail -3 $O/profile.log; fi
ls -la $W/c_new/exported >> $O/sweeps.log 2>&1
el done
