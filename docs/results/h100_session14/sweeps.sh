# Session 14's short device call: the full sweep cold then warm (twice) for each layout in LAYS,
# each layout with its own empty cache (each sweep at most CAP s; the second warm sweeps last, if time is left).  Run from the repo root:
#   LIMIT=420 LAYS="blocked dense" bash docs/results/h100_session14/sweeps.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
O=${OUT:-gpu_out}; mkdir -p $O; W=/tmp/s14; rm -rf $W; mkdir -p $W; T0=$(date +%s); LIMIT=${LIMIT:-420}
left() { echo $(( LIMIT - ($(date +%s) - T0) )); }
el() { echo "[t=$(( $(date +%s) - T0 )) s] $*"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > $O/gpu.txt 2>&1; python -c "import jax; print(jax.__version__, jax.devices())" >> $O/gpu.txt 2>&1; cat $O/gpu.txt
export XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL
sw() { name=$1; cache=$2; shift 2; el "sweep $name XLA_FLAGS=$XLA_FLAGS $*" | tee -a $O/sweeps.log
  ( export JAXSF_JAX_CACHE_DIR=$W/$cache; t=$(( $(left) - 5 )); [ $t -gt ${CAP:-150} ] && t=${CAP:-150}; time timeout $t python -m sims.sweep --out $W/s_$name --chunk 50 --no-progress $EXTRA "$@" ) > $W/$name.log 2>&1
  grep -v cuda_timer $W/$name.log | grep "computed\|total\|real\|rror\|post-processing\|note" | tee -a $O/sweeps.log; }
for L in ${LAYS:-dense}; do
  [ "$(left)" -gt 90 ] && sw cold_$L c_$L --riccati-layout $L
  [ -f $W/s_cold_$L/results.json ] || continue  # failed or not run: the next layout gets the time
  [ "$(left)" -gt 50 ] && sw warm_$L c_$L --riccati-layout $L
done
for L in ${LAYS:-dense}; do [ -f $W/s_cold_$L/results.json ] && [ "$(left)" -gt 50 ] && sw warm2_$L c_$L --riccati-layout $L; done
# The baseline tree base/ (git archive dca4f1b jaxsf sims), if there and time is left.
[ -d base ] && [ "$(left)" -gt 150 ] && ( cd base && sw cold_base c_base && sw warm_base c_base )
for L in ${LAYS:-dense}; do cp $W/s_cold_$L/results.json $O/results_$L.json 2>/dev/null; done
python - $W <<'PY' 2>&1 | tee -a $O/sweeps.log
import glob, json, sys
runs = {p.split('/')[-2]: json.load(open(p))['runs'] for p in sorted(glob.glob(sys.argv[1] + '/s_*/results.json'))}
keys = sorted(runs)
for k in keys:
    d = max((abs(a['J'] - b['J']) / abs(b['J']) for a, b in zip(runs[k], runs[keys[0]])), default=0.0)
    print(f"results {k}: {len(runs[k])} runs, largest |dJ|/J against {keys[0]}: {d:.2e}")
PY
tar czf $O/logs.tgz -C $W $(cd $W && ls *.log)
el done
