export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
O=${OUT:-gpu_out}; mkdir -p $O; W=/tmp/s12; rm -rf $W; mkdir -p $W; T0=$(date +%s)
el() { echo "[t=$(( $(date +%s) - T0 )) s] $*"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > $O/gpu.txt 2>&1; cat $O/gpu.txt
sw() { name=$1; cache=$2; shift 2; el "sweep $name $XLA_FLAGS $*" | tee -a $O/sweeps.log
  ( export JAXSF_JAX_CACHE_DIR=$W/$cache; time timeout 150 python -m sims.sweep --out $W/s_$name --chunk 50 --no-progress "$@" ) > $O/$name.log 2>&1
  grep -v cuda_timer $O/$name.log | grep "computed\|total\|real\|rror" | tee -a $O/sweeps.log; }
lp() { el "loop $XLA_FLAGS $*" | tee -a $O/loop.log; timeout 70 python -m sims.profile_gpu loop --models mixed "$@" 2>&1 | grep -v cuda_timer | grep "loop\|rror" | tee -a $O/loop.log; }
sw cold c_new
cp $W/s_cold/results.json $O/results.json
sw warm c_new
CB=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL
XLA_FLAGS=$CB lp --ls-batch 4
lp --ls-batch 1
XLA_FLAGS=$CB lp --ls-batch 2
XLA_FLAGS=--xla_gpu_enable_command_buffer=+FUSION sw cold_nocb c_nocb --ls-batch 4
el done
