"""Per-iteration trace of one MPC solve of a closed loop (eager, Python while loops)."""
import sys, dataclasses
import jax
jax.config.update("jax_enable_x64", True)
from jaxsf.config import default_config, SweepConfig
from jaxsf import simulation as sim, solver, estimation, sweep as sw
model, N, seed, k = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
mu_init = float(sys.argv[5]) if len(sys.argv) > 5 else 1e-4
cfg = default_config()
g = sw.plan(SweepConfig(seeds=(seed,), models=(model,), horizons=(N,)), cfg, "group", mixed=False)[0]
runs = sw.build_runs(g, cfg, seeds=(seed,))
run = jax.tree.map(lambda a: a[0], runs)
static = g.static
s = jax.jit(lambda r: sim.loop_init(static, r))(run)
if k:
    s, _ = jax.jit(lambda r, s: sim.loop_advance(static, r, s, k))(run, s)
st = static.ocp
sc, _ = sim._faulty_scan(static, run, s.x, jax.random.split(s.key)[1], s.k)
est = estimation.estimator_step(static.kind, s.est, sc, cfg.estimator)
if k == 0: est = s.est
data = sim.make_data(s.x, est.params, run.frame, run.task, static.horizon, run.horizon)
warm = solver.shift(s.sol, run.horizon)
rec = []
orig = jax.lax.while_loop
def pywhile(cond, body, init):
    v = init
    while bool(cond(v)):
        v = body(v)
        if hasattr(v, 'sol') and hasattr(v, 'kkt'):
            rec.append((int(v.it), float(v.sol.mu), float(v.kkt), float(v.comp), float(v.stat), int(v.backtracks), bool(v.use_gn)))
    return v
jax.lax.while_loop = pywhile
ab = []
_bt = solver._backtrack
def bt(trial, a_p, *a, **kw):
    out = _bt(trial, a_p, *a, **kw); ab.append((float(a_p), float(out[0]))); return out
solver._backtrack = bt
fr = []
_f = solver._ftb
def ftb(a, b, c):
    out = _f(a, b, c); fr.append(float(out)); return out
solver._ftb = ftb
mcfg = dataclasses.replace(cfg.mpc, mu_init=mu_init)
with jax.disable_jit():
    sol, status, stats = solver.solve(st, mcfg, data, warm)
jax.lax.while_loop = orig
print(f"{model} N{N} s{seed} step {k} mu_init {mu_init}: status {int(status)} it {int(stats.iterations)}")
prevb = 0
for j, ((it, mu, kkt, comp, stat, bt, gn), (ap, al)) in enumerate(zip(rec, ab)):
    ad = min(fr[8*j+4:8*j+8])  # solve calls _ftb 8 times per iteration: 4 primal, then 4 dual
    print(f"  it {it:2d} mu_next {mu:.1e} kkt {kkt:.2e} stat {stat:.2e} comp {comp:.2e} backtracks {bt-prevb} gn {gn} a_p {ap:.3f} alpha {al:.3f} a_d {ad:.3f}")
    prevb = bt
