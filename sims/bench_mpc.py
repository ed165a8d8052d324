"""MPC latency along closed-loop trajectories: jaxsf's SQP against FATROP.

``python -m sims.bench_mpc [--horizons N ...] [--models M ...] [--steps K]
[--loop-steps S] [--fatrop compiled|vm|both] [--out DIR]`` prints, and writes
as ``DIR/bench_mpc.json``:

1. **Latency table.**  For every model and horizon the JAX closed loop
   (surface ``--seed``, ``S`` steps) is stepped with
   :class:`sims.closed_loop_states.SteppedLoop`, whose MPC solve is one
   jitted single-instance :func:`jaxsf.mpc.solver.solve` call, warm-started from
   the shifted previous JAX solution.  At ``K`` steps spread evenly over the
   run, that same OCP (same state, same estimate, same warm start) is timed
   again (``--repeats`` calls, ``block_until_ready``, fastest kept; the jit
   is warmed up before any timing), and FATROP (tol 1e-9 on the 1e4-scaled
   objective, docs/scenario.md, "Convergence") solves it warm-started from *its own*
   shifted solution of the previous step (FATROP first solves step k - 1,
   untimed, from the JAX warm start of that step).  FATROP's time is the
   wall time of the CasADi call (its own fastest of ``--repeats``).  FATROP's
   functions are compiled to C by default, as a user of the paper's stack
   gets them (the objects are cached on disk, jaxsf.reference.cc_cache, and
   the build time is reported apart); ``--fatrop vm`` runs them by CasADi's
   virtual machine instead, ``--fatrop both`` times both on the same states.
   Reported: median and 95th percentile [ms], mean iterations, converged
   counts, the largest relative objective difference, ratio of medians
   jaxsf / FATROP.
2. **Real-time mode.**  The closed loop with a fixed iteration budget
   (``MPCConfig(max_iter=k)``, k in ``--rt-budgets``; an unconverged iterate
   is strictly feasible, so its u_0 is applied) against the converged loop:
   closed-loop J, per-solve latency, how many steps hit the budget.
3. **Batched throughput.**  Solves per second of one ``jit(vmap(solve))``
   call on ``--batch`` OCPs (states, estimates and warm starts recycled from
   the ``--batch-horizon`` loop of each of ``--batch-models``, default the
   first model).  ``--batch-only`` skips 1 and 2 and needs no casadi, so it
   runs on the GPU machine.

XLA runs single-threaded, as FATROP is: :func:`main` applies
:func:`jaxsf.runtime.setup` with ``single_thread`` before the first JAX
computation; importing this module changes nothing.
The machine and the load average (the CPU may be shared) are printed.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

import jax
import numpy as np

from jaxsf.config import ExperimentConfig, HORIZONS, MODEL_KINDS
from jaxsf.loop.closed_loop import LoopStatic, make_run
from jaxsf.mpc import solver
from jaxsf.surface import spline as surfaces
from sims.closed_loop_states import SteppedLoop, closed_loop_cost, stack
from sims.common import add_solver_options, apply_solver_options

def require_single_thread_xla() -> None:
    """Single-threaded XLA:CPU (:func:`jaxsf.runtime.setup`), or a note on
    stderr that the timings that follow are not (a backend had started)."""
    from jaxsf import runtime

    if not runtime.setup(single_thread=True, gpu=False):
        print("note: JAX's backend was initialised before XLA_FLAGS could be set: XLA is not "
              "single-threaded", file=sys.stderr)


def machine() -> dict:
    return dict(platform=platform.platform(), processor=platform.processor() or platform.machine(),
                cpu_count=os.cpu_count(), jax=jax.__version__, backend=jax.devices()[0].platform,
                xla_flags=os.environ.get("XLA_FLAGS", ""), loadavg=list(os.getloadavg()))


def sample_steps(n_loop: int, k: int) -> np.ndarray:
    """K step indices spread evenly over 1..n_loop-1 (step 0 has no previous step)."""
    return np.unique(np.linspace(1, n_loop - 1, min(k, n_loop - 1)).round().astype(int))


def percentiles(t):
    """(median, 95th percentile) [ms] of the times ``t`` [s]."""
    t = 1e3 * np.asarray(t)
    return float(np.median(t)), float(np.percentile(t, 95))


FATROP_MODES = ("compiled", "vm", "both")


def fatrop_modes(choice: str):
    """The FATROP builds to time, primary first: ``compiled`` (CasADi jit,
    C compiled once and cached on disk, jaxsf.reference.cc_cache), ``vm``
    (CasADi's virtual machine), or both."""
    return ("compiled", "vm") if choice == "both" else (choice,)


def time_jax(loop: SteppedLoop, rec, repeats: int):
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(loop.solve(rec.data, rec.warm))
        best = min(best, time.perf_counter() - t0)
    return best


def _ref_warm(rec):
    """A JAX warm start (Solution, states x_1..x_N) as the reference's (x_traj, u_traj)."""
    x0 = np.asarray(rec.data.x0)
    return np.vstack([x0, np.asarray(rec.warm.X)]), np.asarray(rec.warm.U)


def _ref():
    """The CasADi reference, imported only where FATROP runs (``--batch-only`` needs no casadi)."""
    from jaxsf.reference import casadi_ocp

    return casadi_ocp


def fatrop_at(ocp, recs, k: int, frame, task, repeats: int):
    """FATROP on step k's OCP, warm-started from its own shifted solution of step k - 1."""
    ref = _ref()
    prev = recs[k - 1]
    r_prev = ocp.solve(np.asarray(prev.data.x0), prev.data.surf, frame, task, warm=_ref_warm(prev))
    warm = ref.shift_warm(r_prev)
    rec = recs[k]
    best, out = np.inf, None
    for _ in range(repeats):
        r = ocp.solve(np.asarray(rec.data.x0), rec.data.surf, frame, task, warm=warm)
        if r["wall_time_s"] < best:
            best, out = r["wall_time_s"], r
    return best, out


def latency_row(model, N, cfg, spline, frame, args):
    static = LoopStatic(model, N, cfg)
    loop = SteppedLoop(static, make_run(spline, frame, cfg, N, seed=args.seed))
    t0 = time.perf_counter()
    recs = loop.run_steps(args.loop_steps)
    t_loop = time.perf_counter() - t0
    idx = sample_steps(args.loop_steps, args.steps)
    ref = _ref()
    shape = ref.shape_of(model, recs[0].data.surf)
    tj, ij, cj = [], [], []
    for k in idx:
        rec = recs[k]
        tj.append(time_jax(loop, rec, args.repeats))
        ij.append(int(rec.stats.iterations))
        cj.append(rec.status == solver.SolveStatus.CONVERGED)
    jm, jp = percentiles(tj)
    row = dict(model=model, N=N, n_samples=len(idx), jax_median_ms=jm, jax_p95_ms=jp,
               jax_iters=float(np.mean(ij)), jax_converged=int(np.sum(cj)), J=closed_loop_cost(recs),
               loop_steps=args.loop_steps, jax_all_steps_median_ms=percentiles([r.solve_s for r in recs])[0],
               loop_wall_s=t_loop)
    for i, mode in enumerate(fatrop_modes(args.fatrop)):
        # The first mode is the primary comparison (fields fatrop_*), the other's are fatrop_<mode>_*.
        pre = "fatrop" if i == 0 else f"fatrop_{mode}"
        t0 = time.perf_counter()
        ocp = ref.get_solver(model, N, shape, "fatrop", tol=cfg.mpc.tol, obj_scale=cfg.mpc.obj_scale,
                             jit=mode == "compiled")
        t_build = time.perf_counter() - t0
        tf, itf, cf, dobj = [], [], [], []
        for k in idx:
            t, r = fatrop_at(ocp, recs, k, frame, cfg.task, args.repeats)
            tf.append(t)
            itf.append(r["iterations"])
            cf.append(bool(r["success"]))
            oj = float(recs[k].stats.objective)
            dobj.append((oj - r["obj"]) / abs(r["obj"]))
        fm, fp = percentiles(tf)
        row.update({f"{pre}_mode": mode, f"{pre}_median_ms": fm, f"{pre}_p95_ms": fp,
                    f"{pre}_iters": float(np.mean(itf)), f"{pre}_converged": int(np.sum(cf)),
                    f"{pre}_build_s": t_build, f"ratio_median_{mode}": jm / fm, f"ratio_p95_{mode}": jp / fp,
                    f"obj_rel_diff_jax_minus_{pre}_max": float(np.max(dobj)),
                    f"obj_rel_diff_jax_minus_{pre}_min": float(np.min(dobj))})
    return row, recs


def realtime_rows(model, N, cfg, spline, frame, args, J_conv):
    rows = []
    for k in args.rt_budgets:
        c = cfg.replace(mpc=dataclasses.replace(cfg.mpc, max_iter=k))
        loop = SteppedLoop(LoopStatic(model, N, c), make_run(spline, frame, c, N, seed=args.seed))
        recs = loop.run_steps(args.loop_steps)
        status = np.array([r.status for r in recs])
        u = np.array([np.asarray(r.log.u) for r in recs])
        x = np.array([np.asarray(r.log.x) for r in recs])
        m, p = percentiles([r.solve_s for r in recs])
        J = closed_loop_cost(recs)
        rows.append(dict(model=model, N=N, max_iter=k, J=J, J_converged=J_conv, J_ratio=J / J_conv,
                         median_ms=m, p95_ms=p, steps_at_budget=int(np.sum(status == solver.SolveStatus.MAX_ITER)),
                         steps_fallback=int(sum(bool(r.log.fallback) for r in recs)),
                         max_abs_u=float(np.max(np.abs(u))), max_abs_qd=float(np.max(np.abs(x[:, 6:]))),
                         steps=len(recs)))
    return rows


def batch_throughput(model, N, cfg, recs, batch: int, repeats: int):
    st = LoopStatic(model, N, cfg).ocp
    data = stack(recs, "data")
    warm = stack(recs, "warm")
    idx = np.arange(batch) % len(recs)
    take = lambda t: jax.tree.map(lambda a: jax.numpy.asarray(a[idx]), t)  # noqa: E731
    data, warm = take(data), take(warm)
    f = jax.jit(jax.vmap(lambda d, w: solver.solve(st, cfg.mpc, d, w)))
    t0 = time.perf_counter()
    jax.block_until_ready(f(data, warm))
    t_compile = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        _, status, stats = jax.block_until_ready(f(data, warm))
        best = min(best, time.perf_counter() - t0)
    return dict(model=model, N=N, batch=batch, seconds=best, solves_per_s=batch / best,
                converged=int(np.sum(np.asarray(status) == solver.SolveStatus.CONVERGED)),
                max_iterations=int(np.max(stats.iterations)), compile_and_first_s=t_compile)


def print_latency(rows):
    """The latency table: jaxsf, then each FATROP build timed (primary first)."""
    if not rows:
        return
    pres = [k[:-len("_mode")] for k in rows[0] if k.endswith("_mode")]
    h = f"{'model':<13}{'N':>3} | {'jax med':>8}{'p95':>8}{'it':>6}{'conv':>6}"
    for pre in pres:
        h += f" | {rows[0][pre + '_mode'] + ' med':>13}{'p95':>8}{'it':>6}{'conv':>6}{'ratio':>7}{'ratio95':>8}{'dobj max':>9}"
    print(h)
    print("-" * len(h))
    for r in rows:
        n = r["n_samples"]
        line = (f"{r['model']:<13}{r['N']:>3} | {r['jax_median_ms']:>8.2f}{r['jax_p95_ms']:>8.2f}"
                f"{r['jax_iters']:>6.1f}{r['jax_converged']:>3}/{n:<2}")
        for pre in pres:
            mode = r[pre + "_mode"]
            line += (f" | {r[pre + '_median_ms']:>13.2f}{r[pre + '_p95_ms']:>8.2f}{r[pre + '_iters']:>6.1f}"
                     f"{r[pre + '_converged']:>3}/{n:<2}{r['ratio_median_' + mode]:>7.2f}{r['ratio_p95_' + mode]:>8.2f}"
                     f"{r['obj_rel_diff_jax_minus_' + pre + '_max']:>9.1e}")
        print(line)


def main(argv=None):
    require_single_thread_xla()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", type=int, nargs="+", default=list(HORIZONS))
    ap.add_argument("--models", nargs="+", default=list(MODEL_KINDS), choices=list(MODEL_KINDS))
    ap.add_argument("--steps", type=int, default=100, help="timed steps per trajectory")
    ap.add_argument("--loop-steps", type=int, default=None, help="closed-loop length (default: the scenario 600)")
    ap.add_argument("--seed", type=int, default=0, help="surface seed")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rt-budgets", type=int, nargs="*", default=[3, 5, 10])
    ap.add_argument("--rt-models", nargs="*", default=None, help="default: --models")
    ap.add_argument("--rt-horizons", type=int, nargs="*", default=None, help="default: --horizons")
    ap.add_argument("--batch", type=int, default=270)
    ap.add_argument("--batch-horizon", type=int, default=50)
    ap.add_argument("--fatrop", default="compiled", choices=FATROP_MODES,
                    help="FATROP's functions compiled to C (default; the first build of an OCP compiles for "
                         "minutes, later ones load the cached objects), run by CasADi's virtual machine, or both "
                         "(both timed on the same states)")
    ap.add_argument("--batch-only", action="store_true",
                    help="only the batched throughput (no FATROP, no casadi needed; e.g. on a GPU)")
    ap.add_argument("--batch-models", nargs="*", default=None, help="models for the throughput (default: first of --models)")
    add_solver_options(ap)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    cfg = ExperimentConfig()
    cfg = apply_solver_options(cfg, args)
    args.loop_steps = args.loop_steps or cfg.sim.n_steps
    rt_models = args.models if args.rt_models is None else args.rt_models
    rt_horizons = args.horizons if args.rt_horizons is None else args.rt_horizons
    spline = surfaces.make_bspline(args.seed)
    frame = surfaces.surface_frame(cfg.surface)
    info = machine()
    print(f"machine: {info['processor']}, {info['cpu_count']} CPUs, {info['platform']}, jax {info['jax']} "
          f"on {info['backend']}, XLA_FLAGS={info['xla_flags']!r}")
    print(f"load average at start: {info['loadavg']}")
    print(f"surface {args.seed}; closed loop {args.loop_steps} steps; {args.steps} timed steps per trajectory; "
          f"tol {cfg.mpc.tol} on the objective x {cfg.mpc.obj_scale:g} (jaxsf and FATROP); FATROP "
          f"{' and '.join({'compiled': 'compiled (gcc -O2)', 'vm': 'CasADi virtual machine (SX, expand=True)'}[m] for m in fatrop_modes(args.fatrop))}, "
          f"warm start primal only, time = wall time of the CasADi call; best of {args.repeats}")
    rows, rt, records = [], [], {}
    for model in ([] if args.batch_only else args.models):
        for N in args.horizons:
            row, recs = latency_row(model, N, cfg, spline, frame, args)
            row["loadavg"] = list(os.getloadavg())
            rows.append(row)
            records[(model, N)] = recs
            print(f"  done {model} N={N}: jax {row['jax_median_ms']:.2f} ms, fatrop {row['fatrop_median_ms']:.2f} ms,"
                  f" load {row['loadavg'][0]:.2f}", flush=True)
    print("\nLatency per solve [ms] (conv = converged/timed steps; ratio = jaxsf / FATROP; "
          "dobj = max (J_jax - J_fatrop)/J_fatrop); FATROP build times [s] are in the JSON (*_build_s)")
    print_latency(rows)
    for model in rt_models:
        for N in rt_horizons:
            if (model, N) not in records:
                continue
            rt += realtime_rows(model, N, cfg, spline, frame, args, closed_loop_cost(records[(model, N)]))
    if rt:
        print("\nReal-time mode (fixed iteration budget) vs converged: closed-loop J over the run")
        print(f"{'model':<13}{'N':>3}{'budget':>7}{'J':>11}{'J conv':>11}{'ratio':>7}{'med ms':>8}"
              f"{'p95 ms':>8}{'at budget':>10}{'fallback':>9}{'max|u|':>8}{'max|qd|':>8}")
        for r in rt:
            print(f"{r['model']:<13}{r['N']:>3}{r['max_iter']:>7}{r['J']:>11.4e}{r['J_converged']:>11.4e}"
                  f"{r['J_ratio']:>7.3f}{r['median_ms']:>8.2f}{r['p95_ms']:>8.2f}{r['steps_at_budget']:>10}"
                  f"{r['steps_fallback']:>9}{r['max_abs_u']:>8.4f}{r['max_abs_qd']:>8.4f}")
    batch = []
    for bmodel in (args.batch_models or args.models[:1]) if args.batch > 0 else []:
        bkey = (bmodel, args.batch_horizon)
        if bkey not in records:
            static = LoopStatic(bkey[0], bkey[1], cfg)
            records[bkey] = SteppedLoop(static, make_run(spline, frame, cfg, bkey[1], seed=args.seed)).run_steps(
                min(args.loop_steps, args.batch))
        b = batch_throughput(bkey[0], bkey[1], cfg, records[bkey], args.batch, args.repeats)
        batch.append(b)
        print(f"\nBatched throughput ({info['backend']}, {jax.devices()[0].device_kind}): {b['batch']} OCPs at "
              f"N = {b['N']} ({b['model']}) in {b['seconds']:.3f} s = {b['solves_per_s']:.1f} "
              f"solves/s; converged {b['converged']}/{b['batch']}, max iterations {b['max_iterations']}; "
              f"compile + first call {b['compile_and_first_s']:.1f} s", flush=True)
    load_end = list(os.getloadavg())
    print(f"\nload average at end: {load_end}")
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        path = os.path.join(args.out, "bench_mpc.json")
        with open(path, "w") as f:
            json.dump(dict(machine=info, loadavg_end=load_end, args=vars(args), latency=rows, realtime=rt,
                           batch=batch), f, indent=1)
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
