"""Cost of the MJX plants and the mjx.ray laser on this machine.

    python -m sims.bench_mjx [--runs 10] [--steps 100] [--horizon 10] [--skip-loop] [--skip-micro]

Prints, as JSON lines: per control step, the vmapped plant step of a batch
(double integrator, mjx_ideal, mjx_dynamic) and the laser scan of a batch of
270 (exact vs mjx.ray with a 10-surface scene); then the wall time of
closed loops (``--runs`` runs of surfaces 0.. x ``--steps`` steps, ground
truth model, horizon ``--horizon``) with each plant, compile excluded, and
the extrapolation to the 270-run x 600-step sweep.
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxsf.config import default_config
from jaxsf.loop import closed_loop as sim
from jaxsf.mjx import plant as mjx_plant, sensor as mjx_sensor
from jaxsf.mpc import tasks
from jaxsf.robot import plants
from jaxsf.sensing import laser as sensor
from jaxsf.surface import spline as S

PLANTS = ("double_integrator", "mjx_ideal", "mjx_dynamic")


def timed(f, *args, reps=3, out=None):
    """(first call incl. compile [s], mean of ``reps`` further calls [s]);
    the result is appended to ``out`` when given."""
    t = time.perf_counter()
    r = jax.block_until_ready(f(*args))
    first = time.perf_counter() - t
    t = time.perf_counter()
    for _ in range(reps):
        r = jax.block_until_ready(f(*args))
    if out is not None:
        out.append(r)
    return first, (time.perf_counter() - t) / reps


def main(argv=None):
    from jaxsf import runtime

    runtime.setup()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--horizon", type=int, default=10)
    ap.add_argument("--batch", type=int, default=270)
    ap.add_argument("--skip-loop", action="store_true")
    ap.add_argument("--skip-micro", action="store_true", help="closed loops only")
    a = ap.parse_args(argv)
    cfg = default_config()
    frame = S.surface_frame(cfg.surface)
    sps = [S.make_bspline(s) for s in range(10)]
    x0s = jnp.stack([tasks.start_state(sp, frame, cfg)[0] for sp in sps])
    B = a.batch
    X = x0s[jnp.arange(B) % 10]
    U = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (B, 6)))

    for kind in () if a.skip_micro else PLANTS:
        ps = jax.vmap(lambda x: plants.plant_init(kind, None, x))(X)
        f = jax.jit(jax.vmap(lambda p, x, u: plants.plant_advance(kind, None, p, x, u, cfg.sim.dt)))
        c, t = timed(f, ps, X, U)
        print(json.dumps(dict(what="plant_step", plant=kind, batch=B, n_sub=mjx_plant.DEFAULT_N_SUB,
                              compile_s=round(c, 2), step_ms=round(1e3 * t, 3))), flush=True)

    if not a.skip_micro:
        t0 = time.perf_counter()
        scene = mjx_sensor.ray_scene(sps)
        name = mjx_sensor.register_scene(scene)
        build = time.perf_counter() - t0
        SP = S.stack_bsplines([sps[i % 10] for i in range(B)])
        idx = jnp.arange(B) % 10
        fe = jax.jit(jax.vmap(lambda q, sp: sensor.scan(q, "ground_truth", sp, frame)))
        fm = jax.jit(jax.vmap(lambda q, i: mjx_sensor.scan(name, i, q, frame)))
        ce, te = timed(fe, X[:, :6], SP)
        cm, tm = timed(fm, X[:, :6], idx, reps=1)
        err = float(jnp.max(jnp.abs(fe(X[:, :6], SP).ranges - fm(X[:, :6], idx).ranges)))
        print(json.dumps(dict(what="scan", batch=B, exact_ms=round(1e3 * te, 3), mjx_ray_ms=round(1e3 * tm, 1),
                              ratio=round(tm / te, 1), scene_build_s=round(build, 2), n_surfaces=10,
                              triangles_per_surface=scene.n_triangles, resolution=mjx_sensor.RESOLUTION,
                              triangle_tests_per_scan=10 * scene.n_triangles * cfg.tool.n_beams,
                              max_range_diff_m=err, compile_s=[round(ce, 2), round(cm, 2)])), flush=True)
    if a.skip_loop:
        return

    R = a.runs
    runs = jax.tree.map(lambda *l: jnp.stack(l), *[sim.make_run(sps[i % 10], frame, cfg, a.horizon, seed=i)
                                                  for i in range(R)])
    Js = {}
    for kind in PLANTS:
        st = sim.LoopStatic("ground_truth", a.horizon, cfg, kind)
        f = jax.jit(jax.vmap(lambda r: sim.closed_loop(st, r, a.steps)[1]))
        res = []
        c, t = timed(f, runs, reps=1, out=res)
        log = res[0]
        Js[kind] = np.asarray(jnp.sum(log.cost, axis=1))
        full = t * (270 / R) * (600 / a.steps)
        print(json.dumps(dict(what="closed_loop", plant=kind, runs=R, steps=a.steps, horizon=a.horizon,
                              compile_s=round(c, 1), run_s=round(t, 2), sweep_extrapolated_s=round(full),
                              J=[float(j) for j in Js[kind]],
                              peak_tau=np.nanmax(np.asarray(log.tau_peak), axis=(0, 1)).tolist()
                              if kind != "double_integrator" else None)), flush=True)
    for kind in PLANTS[1:]:
        rel = (Js[kind] - Js["double_integrator"]) / Js["double_integrator"]
        print(json.dumps(dict(what="J_vs_double_integrator", plant=kind, rel_min=float(rel.min()),
                              rel_max=float(rel.max()))), flush=True)


if __name__ == "__main__":
    main()
