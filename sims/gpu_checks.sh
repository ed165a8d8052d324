#!/bin/bash
# One device call's worth of GPU measurements of the sweep (sessions 10-11 plan).
#
#   LIMIT=570 [BASE=DIR] bash sims/gpu_checks.sh      # run from the repo root; logs go to $OUT (or ./gpu_out)
#
# In order, each step only if the time left (LIMIT seconds from the start)
# allows it:
#   1. `sims.profile_gpu loop --models mixed` (the GPU sweep's one program,
#      ms per step and per interior-point iteration) with --ls-batch 4 (the
#      GPU default since session 12) and 2, with while-loop command buffers
#      as sims.sweep sets them, and with the baseline tree BASE (a
#      `git archive REV jaxsf sims` of an older revision, for a same-machine
#      comparison) if given;
#   2. the full sweep (`sims.sweep --chunk 50`, GPU defaults) with the faster
#      --ls-batch, into an empty persistent compilation cache, then again warm;
#   3. --ls-batch 1; the baseline's cold sweep; compile-time and step-time
#      probes with XLA_FLAGS (--xla_gpu_autotune_level=0; XLA's default
#      command buffers, i.e. none for loops); `sims.profile_gpu fused`
#      (kernel micro-benchmark, padded vs ragged on the sweep's horizon mix).
# WORK (default /tmp/jaxsf_gpu_checks) holds the sweeps' folders and caches.
# Results: loop.log, sweeps.log, one log per sweep, results.json of the cold
# sweep, gpu.txt (card, driver, jax).
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
R=$PWD
OUT=${OUT:-$R/gpu_out}
W=${WORK:-/tmp/jaxsf_gpu_checks}  # sweep folders and compilation caches, emptied first
rm -rf "$W"
mkdir -p "$OUT" "$W"
T0=$(date +%s)
LIMIT=${LIMIT:-570}
left() { echo $(( LIMIT - ($(date +%s) - T0) )); }
el() { echo "[t=$(( $(date +%s) - T0 )) s] $*"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt" 2>&1
python -c "import jax; print(jax.__version__, jax.devices())" >> "$OUT/gpu.txt" 2>&1
cat "$OUT/gpu.txt"
L=$OUT/loop.log
CB=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL  # what sims.sweep sets (sims.common.gpu_command_buffers)
lp() {  # label, code dir, profile_gpu loop args...
  local label=$1 dir=$2; shift 2
  el "loop $label" | tee -a "$L"
  (cd "$dir" && export XLA_FLAGS=${XLA_FLAGS:-$CB} && PYTHONPATH=$PWD timeout 75 python -m sims.profile_gpu loop --models mixed "$@" 2>&1 \
     | grep -v cuda_timer | tee -a "$L")
}
sw() {  # name, code dir, cache dir, sims.sweep args...
  local name=$1 dir=$2 cache=$3; shift 3
  el "sweep $name" | tee -a "$OUT/sweeps.log"
  ( cd "$dir" && export PYTHONPATH=$PWD JAXSF_JAX_CACHE_DIR=$cache \
    && time timeout $(( $(left) - 5 )) python -m sims.sweep --out "$W/s_$name" --chunk 50 --no-progress "$@" ) \
    > "$OUT/$name.log" 2>&1
  grep -v cuda_timer "$OUT/$name.log" | grep "computed\|total\|real\|Error\|error" | tee -a "$OUT/sweeps.log"
}
lp "ls4" "$R" --ls-batch 4
lp "ls2" "$R" --ls-batch 2
if [ -n "$BASE" ] && [ "$(left)" -gt 300 ]; then lp "base ls1" "$BASE" --ls-batch 1; fi
best=$(grep -o '[0-9.]* ms/step' "$L" | head -2 \
       | awk 'BEGIN{split("4 2",w," ")} {i++; v=$1+0; if (min=="" || v<min){min=v; b=w[i]}} END{print b}')
best=${best:-4}; el "faster ls_batch: $best" | tee -a "$L"
sw cold "$R" "$W/c_new" --ls-batch "$best"
cp "$W/s_cold/results.json" "$OUT/results.json" 2>/dev/null
[ "$(left)" -gt 70 ] && sw warm "$R" "$W/c_new" --ls-batch "$best"
[ "$(left)" -gt 60 ] && lp "ls1" "$R" --ls-batch 1
if [ -n "$BASE" ] && [ "$(left)" -gt 80 ]; then sw base_cold "$BASE" "$W/c_base"; fi
for flags in "$CB --xla_gpu_autotune_level=0" --xla_gpu_enable_command_buffer=+FUSION; do
  if [ "$(left)" -gt 60 ]; then XLA_FLAGS=$flags lp "ls$best XLA_FLAGS=$flags" "$R" --ls-batch "$best"; fi
done
if [ "$(left)" -gt 40 ]; then
  el "fused micro" | tee -a "$L"
  PYTHONPATH=$R timeout $(( $(left) - 3 )) python -m sims.profile_gpu fused 2>&1 | grep -v cuda_timer | tee -a "$L"
fi
el done
