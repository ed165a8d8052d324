"""Iteration counts of the closed loop for several barrier strategies: muexp.py OUT key=val ..."""
import sys, time, dataclasses
import numpy as np
import jax
jax.config.update("jax_enable_x64", True)
from jaxsf.config import default_config, SweepConfig
from jaxsf import sweep as sw, solver
from iters import load
out = sys.argv[1]
kv = dict(a.split('=') for a in sys.argv[2:])
horizons = tuple(int(h) for h in kv.pop('H', '40,50').split(','))
seeds = tuple(int(s) for s in kv.pop('S', '0,1,2').split(','))
dur = float(kv.pop('T', '2.0'))
cfg = default_config()
mpc = {}
for k, v in kv.items():
    if hasattr(cfg.mpc, k):
        mpc[k] = float(v) if '.' in v or 'e' in v else int(v)
    else:
        setattr(solver, k, float(v)); print('set', k, v)
cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, **mpc), sim=dataclasses.replace(cfg.sim, duration=dur))
t = time.perf_counter()
res = sw.run_sweep(SweepConfig(seeds=seeds, horizons=horizons), cfg, out, strategy="group", progress=False, lanes=1, mixed=True)
wall = time.perf_counter() - t
I, S, J = load(out), load(out, 'mpc_status'), load(out, 'cost').sum(1)
print(f"{' '.join(sys.argv[2:])}: wall {wall:.1f} mean it {I.mean():.3f} sum max/step {I.max(0).sum()} p99 {np.percentile(I,99):.0f} max {I.max()} status {np.bincount(S.ravel(), minlength=4)}")
np.save(out + '/J.npy', J)
