"""Compile and run one CPU sweep program (mixed, lanes 1) for a horizon bucket, 50 steps of its 6 runs,
with MPCConfig.unroll from $UNROLL: UNROLL=5 python unroll_probe.py 50."""
import dataclasses, os, sys, time
import jax, numpy as np
import jaxsf
from jaxsf import sweep as sw
horizons = tuple(int(h) for h in sys.argv[1].split(","))
U = int(os.environ.get('UNROLL', '1'))
cfg = jaxsf.default_config()
cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, unroll=U))
sweep = jaxsf.SweepConfig(seeds=(0, 1), models=("quadratic", "rbfn", "ground_truth"), horizons=horizons)
(group,) = sw.plan(sweep, cfg, "pad", mixed=True)
runs = sw.build_runs(group, cfg, n_pad_to=1)
init = sw.make_init((group,), 1)
st = jax.block_until_ready(init((runs,)))
adv = sw.make_advance((group,), 50, 1)
t = time.perf_counter(); c = adv.lower((runs,), st).compile(); tc = time.perf_counter() - t
out = jax.block_until_ready(c((runs,), st)); t = time.perf_counter()
out = jax.block_until_ready(c((runs,), out[0])); tr = time.perf_counter() - t
x = np.asarray(out[1][0].x)
print(f"unroll {U} N={horizons} compile {tc:.1f} s, run 50 steps x {len(group.keys)} runs {tr:.2f} s, x checksum {x.sum():.12e}")
