"""The sweep's closed loops with every MPC solve done by FATROP (the paper's solver).

``python -m sims.fatrop_sweep [--seeds S ...] [--models M ...] [--horizons N ...]
[--steps K] [--out DIR] [--compare RESULTS_JSON] [--no-progress]``

Each (seed, model, horizon) run is the closed loop of docs/scenario.md of
:mod:`jaxsf.loop.closed_loop` with one difference: the OCP of every control step is
solved by FATROP through :mod:`jaxsf.reference.casadi_ocp` (tol
``cfg.mpc.tol`` = 1e-9 on the objective scaled by ``cfg.mpc.obj_scale`` =
1e4, docs/scenario.md, "Convergence"; at most 500 iterations; non-jit CasADi SX), not by
:func:`jaxsf.mpc.solver.solve`.  Scan, estimator, OCP data, safe input, plant and
cost are jaxsf's own: :func:`jaxsf.loop.closed_loop.loop_prepare` and
:func:`jaxsf.loop.closed_loop.loop_finish`, the parts of the closed loop's step
around its solve, are called around the FATROP solve, jitted with the run's
arrays as arguments so one compilation serves every seed of a (model,
horizon).

Warm start: FATROP's own previous plan shifted by
:func:`jaxsf.reference.casadi_ocp.shift_warm` (primal only; step 0 starts
from zero input).  A failed solve (FATROP ``success`` False, whatever the
reason, including its iteration limit) applies the *shifted previous plan's*
u_0 -- the fallback of :func:`jaxsf.mpc.solver.safe_input`, clipped to the limits
like every applied input -- and that shifted plan stays the plan, exactly as
jaxsf's loop does for a failed solve.  (Unlike jaxsf's feasible-path
iterates, an unconverged FATROP iterate need not satisfy the dynamics, so it
is never applied.)

Per run (one JSON, plus the step log as NPZ, under ``DIR/runs/`` through
:class:`jaxsf.sweep.store.RunStore`; atomic; a rerun skips finished runs): every
field of :func:`jaxsf.sweep.store.run_record` (J is the scenario's metric against the
true surface; ``status_counts`` uses jaxsf's codes: converged, max_iter =
FATROP stopped at its iteration limit, nonfinite = any other FATROP failure;
``fallbacks`` = steps that applied the shifted plan; ``max_kkt`` = FATROP's
IPOPT-scaled KKT error of the 1e4-scaled problem), plus ``fatrop_failures``,
``failures`` (step, FATROP status, iterations, applied input of each),
FATROP solve time per step (median / p95 / max [ms], total [s]; wall time
of the CasADi call), the jaxsf scan/estimator/plant time per step, and the
run's wall time [s].  At the end: ``DIR/fatrop_results.json`` ({"meta",
"runs"}) and ``DIR/fatrop_results.csv``.  ``--compare`` (a JAX sweep's
``results.json``) prints and writes ``DIR/compare.json`` / ``compare.csv``:
J_fatrop / J_jax run by run, its median and range per model, and the FATROP
runs' total wall time.
"""
from __future__ import annotations

import argparse
import csv
import functools
import io
import json
import os
import sys
import time
from typing import Callable, Dict, List, NamedTuple, Optional, Sequence

import jax
import numpy as np

from jaxsf.config import ExperimentConfig, HORIZONS, MODEL_KINDS, SweepConfig
from jaxsf.loop import closed_loop as sim
from jaxsf.mpc import solver
from jaxsf.sweep import (RunKey, RunStore, atomic_write_bytes, atomic_write_json, config_fingerprint,
                         plan, run_record)
from jaxsf.surface.spline import make_bspline, surface_frame
from sims import bench_mpc

PLANT = "double_integrator"
FATROP_MAX_ITER = 500  # casadi_ocp.get_solver's default
FALLBACK = "shifted previous plan u_0 (jaxsf.mpc.solver.safe_input fallback, clipped to the limits)"


# --------------------------------------------------------------------------
# The closed loop
# --------------------------------------------------------------------------

@functools.partial(jax.jit, static_argnums=0)
def _init(static, run):
    return sim.loop_init(static, run)


@functools.partial(jax.jit, static_argnums=0)
def _prepare(static, run, s):
    return sim.loop_prepare(static, run, s)


@functools.partial(jax.jit, static_argnums=0)
def _finish(static, run, s, p, sol, status, stats):
    return sim.loop_finish(static, run, s, p, sol, status, stats, np.float64(np.nan))


def _ref():
    from jaxsf.reference import casadi_ocp  # lazy: casadi only where FATROP runs

    return casadi_ocp


def fatrop_solver(static: sim.LoopStatic, surf):
    """The cached FATROP :class:`ReferenceOCP` for ``static`` (kind, horizon,
    robot, tool, dt, tol, obj_scale of ``static.cfg``) and the parameter shape
    of the surface model ``surf``."""
    ref = _ref()
    cfg = static.cfg
    return ref.get_solver(static.kind, static.horizon, ref.shape_of(static.kind, surf), "fatrop",
                          tol=cfg.mpc.tol, max_iter=FATROP_MAX_ITER, obj_scale=cfg.mpc.obj_scale,
                          dt=cfg.mpc.dt, robot=cfg.robot, tool=cfg.tool)


def _status_code(r: Dict, max_iter: int) -> solver.SolveStatus:
    """jaxsf status code of a FATROP result: CONVERGED on success, MAX_ITER at
    the iteration limit, NONFINITE for any other failure."""
    if r["success"]:
        return solver.SolveStatus.CONVERGED
    return solver.SolveStatus.MAX_ITER if r["iterations"] >= max_iter else solver.SolveStatus.NONFINITE


class LoopResult(NamedTuple):
    """One FATROP-driven closed loop.

    log: StepLog (numpy, leading axis n_steps; ``mpc_*`` fields are FATROP's:
      status code, iterations, IPOPT-scaled KKT error, unscaled objective).
    fatrop_s: (n_steps,) wall time of each FATROP call [s].
    jax_s: (n_steps,) time of the jaxsf parts of each step (scan, estimator,
      OCP data, safe input, plant, cost; first-call compilation included) [s].
    failures: one dict per failed solve: step, status (FATROP's string),
      iterations, kkt, applied_u (6,) [rad/s^2].
    setup_s: start state and FATROP build before step 0 [s].  wall_s: the
      whole loop, setup included [s].
    """

    log: sim.StepLog
    fatrop_s: np.ndarray
    jax_s: np.ndarray
    failures: List[Dict]
    setup_s: float
    wall_s: float


def fatrop_closed_loop(static: sim.LoopStatic, run: sim.RunParams, n_steps: Optional[int] = None,
                       on_step: Optional[Callable[[int, Dict], None]] = None) -> LoopResult:
    """Run the closed loop of ``static`` / ``run`` (see :mod:`jaxsf.loop.closed_loop`;
    double-integrator plant, exact sensor, no faults) for ``n_steps`` control
    steps (default ``static.cfg.sim.n_steps``), each OCP solved by FATROP
    warm-started from its own shifted previous plan (module docstring).
    ``static.horizon`` is the horizon solved (no padding: ``run.horizon`` must
    equal it).  ``on_step(k, fatrop_result)`` is called after each step.
    Returns a :class:`LoopResult`.
    """
    if static.plant != PLANT or static.sensor != "exact":
        raise ValueError("the FATROP loop supports the double-integrator plant and the exact sensor only")
    if int(run.horizon) != static.horizon:
        raise ValueError(f"run.horizon {int(run.horizon)} != static.horizon {static.horizon} (no padding here)")
    ref = _ref()
    cfg = static.cfg
    n = cfg.sim.n_steps if n_steps is None else int(n_steps)
    N, dt = static.horizon, cfg.mpc.dt
    t_start = time.perf_counter()
    s = _init(static, run)
    ocp = fatrop_solver(static, s.est.params)
    setup_s = time.perf_counter() - t_start
    plan_ = None  # FATROP's current plan (a result or shifted-warm dict); None: zero input
    logs, t_fat, t_jax, failures = [], np.zeros(n), np.zeros(n), []
    zero = lambda m: np.zeros((N, m))  # noqa: E731
    for k in range(n):
        t0 = time.perf_counter()
        p = _prepare(static, run, s)
        data = p.data
        x0 = np.asarray(data.x0)
        t1 = time.perf_counter()
        fwarm = None if plan_ is None else ref.shift_warm(plan_, dt)
        r = ocp.solve(x0, data.surf, data.frame, data.task, warm=fwarm)
        t2 = time.perf_counter()
        code = _status_code(r, ocp.max_iter)
        ok = code == solver.SolveStatus.CONVERGED
        sol = solver.Solution(np.asarray(r["u"]), np.asarray(r["x"])[1:], zero(6), zero(6), zero(12), zero(12),
                              np.float64(0.0))
        stats = solver.Stats(np.int32(r["iterations"]), np.float64(r["kkt"]["ipopt_scaled"]),
                             np.float64(r["kkt"]["stationarity"]), np.float64(r["kkt"]["complementarity"]),
                             np.float64(r["obj"]), np.int32(0))
        # Any failure: a status safe_input does not accept, so it applies warm.U[0]
        # (the shifted previous plan's u_0) and the shifted plan is kept.
        applied = solver.SolveStatus.CONVERGED if ok else solver.SolveStatus.NONFINITE
        s, log = _finish(static, run, s, p, sol, np.int32(applied), stats)
        log = jax.tree.map(np.asarray, log._replace(mpc_status=np.int32(code)))
        t_jax[k] = (t1 - t0) + (time.perf_counter() - t2)
        t_fat[k] = r["wall_time_s"]
        if ok:
            plan_ = r
        else:
            plan_ = fwarm
            failures.append(dict(step=k, status=r["status"], iterations=int(r["iterations"]),
                                 kkt=float(r["kkt"]["ipopt_scaled"]), applied_u=log.u.tolist(),
                                 used_fallback=bool(log.fallback)))
        logs.append(log)
        if on_step is not None:
            on_step(k, r)
    stacked = jax.tree.map(lambda *a: np.stack(a), *logs)
    return LoopResult(stacked, t_fat, t_jax, failures, setup_s, time.perf_counter() - t_start)


# --------------------------------------------------------------------------
# The sweep
# --------------------------------------------------------------------------

def fingerprint(cfg: ExperimentConfig, n_steps: int) -> str:
    """Run-store fingerprint: the configuration (as the JAX sweep's), the
    solver and its settings, the number of steps.  The JAX solver's speed-only
    settings (``MPCConfig.kkt_solver``, ``num_warps``, ``ls_batch``) are fixed to their
    defaults first: FATROP runs do not depend on them."""
    import dataclasses

    import casadi

    cfg = cfg.replace(mpc=dataclasses.replace(cfg.mpc, kkt_solver="riccati", num_warps=2, ls_batch=1))
    return config_fingerprint(cfg, PLANT, f"|fatrop max_iter={FATROP_MAX_ITER} casadi={casadi.__version__}"
                                          f"|n_steps={n_steps}")


def loop_static(key: RunKey, cfg: ExperimentConfig) -> sim.LoopStatic:
    """The LoopStatic of ``key``'s run alone (:func:`jaxsf.sweep.plan.plan`:
    horizon unpadded)."""
    (g,) = plan(SweepConfig(seeds=(key.seed,), models=(key.model,), horizons=(key.horizon,)), cfg, False)
    return g.static


def run_one(key: RunKey, cfg: ExperimentConfig, n_steps: int, fp: str, on_step=None):
    """One FATROP run: (record dict, StepLog).  The record is
    :func:`jaxsf.sweep.store.run_record` plus the FATROP fields of the module
    docstring (times in ms per step, or s for totals)."""
    static = loop_static(key, cfg)
    run = sim.make_run(make_bspline(key.seed, cfg.surface), surface_frame(cfg.surface), cfg, key.horizon,
                       seed=key.seed)
    res = fatrop_closed_loop(static, run, n_steps, on_step)
    fm, fp95 = bench_mpc.percentiles(res.fatrop_s)
    jm, jp95 = bench_mpc.percentiles(res.jax_s)
    extra = dict(solver="fatrop", n_steps=n_steps, fatrop_failures=len(res.failures), failures=res.failures,
                 fallback_input=FALLBACK, fatrop_ms_median=fm, fatrop_ms_p95=fp95,
                 fatrop_ms_max=float(1e3 * np.max(res.fatrop_s)), fatrop_total_s=float(np.sum(res.fatrop_s)),
                 jax_step_ms_median=jm, jax_step_ms_p95=jp95, setup_s=res.setup_s, wall_s=res.wall_s,
                 loadavg=list(os.getloadavg()))
    return run_record(key, sim.summarize(res.log, cfg.sim.follow_step), fp, extra), res.log


def run_keys(seeds: Sequence[int], models: Sequence[str], horizons: Sequence[int]) -> List[RunKey]:
    """The runs in the JAX sweep's order (model, horizon, seed)."""
    return [RunKey(int(s), m, int(n)) for m in models for n in horizons for s in seeds]


class SweepResult(NamedTuple):
    records: List[Dict]  # one per requested run, in the order of the keys
    computed: int  # runs computed by this call (the others were loaded)
    problems: List[str]  # run files that were unusable and recomputed
    wall_s: float  # this call's wall time [s]


def run_sweep(keys: Sequence[RunKey], out: str, cfg: Optional[ExperimentConfig] = None,
              n_steps: Optional[int] = None, progress: bool = True) -> SweepResult:
    """FATROP closed loops for ``keys``; finished runs are loaded from
    ``out/runs`` (and not recomputed), new ones written there one by one,
    atomically (JSON record + NPZ step log).  ``n_steps`` default:
    ``cfg.sim.n_steps`` (600).  Returns a :class:`SweepResult`."""
    cfg = ExperimentConfig() if cfg is None else cfg
    n = cfg.sim.n_steps if n_steps is None else int(n_steps)
    store = RunStore(out, fingerprint(cfg, n))
    t0 = time.perf_counter()
    recs = {k: store.load(k) for k in keys}
    todo = [k for k in keys if recs[k] is None]
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo) * n, unit="step", desc=f"fatrop ({len(todo)} runs)", file=sys.stderr)
    for k in todo:
        def on_step(i, r, k=k):
            if bar is not None:
                bar.update(1)
                if i % 20 == 0:
                    bar.set_postfix_str(f"{k.name} fatrop {1e3 * r['wall_time_s']:.1f} ms it {r['iterations']}")
        rec, log = run_one(k, cfg, n, store.fingerprint, on_step)
        store.save_trace(k, log)
        store.save(k, rec)  # the record last: a run counts as finished only once both are written
        recs[k] = rec
    if bar is not None:
        bar.close()
    return SweepResult([recs[k] for k in keys], len(todo), store.problems, time.perf_counter() - t0)


CSV_COLUMNS = ["model", "horizon", "seed", "J", "max_abs_u", "max_abs_qd", "max_abs_q", "fatrop_failures",
               "fallbacks", "mean_iterations", "max_iterations", "max_kkt", "fatrop_ms_median", "fatrop_ms_p95",
               "fatrop_ms_max", "fatrop_total_s", "jax_step_ms_median", "wall_s"]


def _csv(rows: Sequence[Dict], cols: Sequence[str]) -> str:
    b = io.StringIO()
    w = csv.writer(b)
    w.writerow(cols)
    for r in rows:
        w.writerow([repr(r[c]) if isinstance(r[c], float) else r[c] for c in cols])
    return b.getvalue()


# --------------------------------------------------------------------------
# Run-by-run comparison with a JAX sweep
# --------------------------------------------------------------------------

def compare(fatrop_records: Sequence[Dict], jax_results: Dict, cfg: Optional[ExperimentConfig] = None) -> Dict:
    """Run-by-run comparison of FATROP runs with a JAX sweep's ``results.json``
    content ({"meta", "runs"}).

    Returns {"rows": [{seed, model, horizon, J_jax, J_fatrop, ratio =
    J_fatrop / J_jax, fatrop_failures, jax_fallbacks, jax_nonconverged,
    wall_s}], "per_model": {model: {n, median, min, max, worst_run}},
    "missing": [run names without a JAX record], "fatrop_wall_s",
    "fatrop_solve_s" (sums over the compared runs [s]), "notes": [...]}.
    Runs of different length (n_steps) or configuration are flagged in notes.
    """
    cfg = ExperimentConfig() if cfg is None else cfg
    jrec = {(r["seed"], r["model"], r["horizon"]): r for r in jax_results["runs"]}
    notes = []
    jn = jax_results.get("meta", {}).get("n_steps")
    fn = {r["n_steps"] for r in fatrop_records}
    if jn is not None and fn != {jn}:
        notes.append(f"step counts differ (JAX {jn}, FATROP {sorted(fn)}): J is not comparable")
    want = config_fingerprint(cfg, PLANT)
    fps = {r.get("fingerprint") for r in jrec.values()}
    if fps != {want}:
        notes.append(f"JAX records' configuration fingerprints {sorted(map(str, fps))} != this configuration's {want}")
    rows, missing = [], []
    for r in fatrop_records:
        j = jrec.get((r["seed"], r["model"], r["horizon"]))
        if j is None:
            missing.append(RunKey(r["seed"], r["model"], r["horizon"]).name)
            continue
        sc = j["status_counts"]
        rows.append(dict(seed=r["seed"], model=r["model"], horizon=r["horizon"], J_jax=j["J"], J_fatrop=r["J"],
                         ratio=r["J"] / j["J"], fatrop_failures=r["fatrop_failures"], jax_fallbacks=j["fallbacks"],
                         jax_nonconverged=int(sum(sc) - sc[0]), wall_s=r["wall_s"]))
    per_model = {}
    for m in MODEL_KINDS:
        rs = [x for x in rows if x["model"] == m]
        if rs:
            q = np.array([x["ratio"] for x in rs])
            w = rs[int(np.argmax(np.abs(np.log(q))))]
            per_model[m] = dict(n=len(rs), median=float(np.median(q)), min=float(q.min()), max=float(q.max()),
                                worst_run=RunKey(w["seed"], m, w["horizon"]).name)
    keys = {(x["seed"], x["model"], x["horizon"]) for x in rows}
    done = [r for r in fatrop_records if (r["seed"], r["model"], r["horizon"]) in keys]
    return dict(rows=rows, per_model=per_model, missing=missing, notes=notes,
                fatrop_wall_s=float(sum(r["wall_s"] for r in done)),
                fatrop_solve_s=float(sum(r["fatrop_total_s"] for r in done)))


def compare_table(cmp: Dict) -> str:
    """The comparison as printable text."""
    lines = [f"{'model':<13}{'N':>3}{'seed':>5} | {'J_jax':>11}{'J_fatrop':>11}{'ratio':>9} | "
             f"{'fat fail':>8}{'jax fb':>7}{'jax !conv':>10}{'wall s':>8}"]
    lines.append("-" * len(lines[0]))
    for r in cmp["rows"]:
        lines.append(f"{r['model']:<13}{r['horizon']:>3}{r['seed']:>5} | {r['J_jax']:>11.4e}{r['J_fatrop']:>11.4e}"
                     f"{r['ratio']:>9.4f} | {r['fatrop_failures']:>8}{r['jax_fallbacks']:>7}"
                     f"{r['jax_nonconverged']:>10}{r['wall_s']:>8.1f}")
    lines.append("")
    lines.append("J_fatrop / J_jax per model:  n   median      min      max   worst run")
    for m, p in cmp["per_model"].items():
        lines.append(f"  {m:<26}{p['n']:>3}{p['median']:>9.4f}{p['min']:>9.4f}{p['max']:>9.4f}   {p['worst_run']}")
    lines.append(f"FATROP runs compared: {len(cmp['rows'])}; total wall time {cmp['fatrop_wall_s']:.1f} s "
                 f"(of which FATROP solves {cmp['fatrop_solve_s']:.1f} s)")
    for m in cmp["missing"]:
        lines.append(f"no JAX record for {m}")
    for n_ in cmp["notes"]:
        lines.append(f"note: {n_}")
    return "\n".join(lines)


# --------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------

def _parse(argv):
    p = argparse.ArgumentParser(prog="python -m sims.fatrop_sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(10)), help="surface seeds (default 0..9)")
    p.add_argument("--models", nargs="+", default=list(MODEL_KINDS), choices=list(MODEL_KINDS))
    p.add_argument("--horizons", type=int, nargs="+", default=list(HORIZONS), help=f"default {list(HORIZONS)}")
    p.add_argument("--steps", type=int, default=None, help="control steps per run (default: the scenario 600)")
    p.add_argument("--out", default="results_fatrop", help="output folder (default: results_fatrop)")
    p.add_argument("--compare", default=None, help="a JAX sweep's results.json to compare with run by run")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def main(argv=None) -> int:
    bench_mpc.require_single_thread_xla()  # as FATROP is
    args = _parse(sys.argv[1:] if argv is None else argv)
    cfg = ExperimentConfig()
    n = cfg.sim.n_steps if args.steps is None else args.steps
    if n < 1:
        print("error: --steps must be >= 1", file=sys.stderr)
        return 2
    # validates seeds, models and horizons
    SweepConfig(seeds=tuple(args.seeds), models=tuple(args.models), horizons=tuple(args.horizons))
    keys = run_keys(args.seeds, args.models, args.horizons)
    info = bench_mpc.machine()
    print(f"FATROP sweep: {len(keys)} runs x {n} steps; tol {cfg.mpc.tol} on the objective x "
          f"{cfg.mpc.obj_scale:g}, max_iter {FATROP_MAX_ITER}, CasADi SX (non-jit); failed solve -> {FALLBACK}")
    print(f"machine: {info['processor']}, {info['cpu_count']} CPUs, load average at start {info['loadavg']}",
          flush=True)
    res = run_sweep(keys, args.out, cfg, n, progress=not args.no_progress)
    for p in res.problems:
        print("note:", p)
    load_end = list(os.getloadavg())
    recs = res.records
    fm = [r["fatrop_ms_median"] for r in recs]
    print(f"computed {res.computed} runs in {res.wall_s:.1f} s ({len(recs) - res.computed} loaded); "
          f"FATROP failures {sum(r['fatrop_failures'] for r in recs)} of {len(recs) * n} solves; "
          f"max|u| {max(r['max_abs_u'] for r in recs):.6f}, max|qd| {max(r['max_abs_qd'] for r in recs):.6f}")
    print(f"{'model':<13}{'N':>3}{'seed':>5}{'J':>12}{'fail':>5}{'it mean':>8}{'ms med':>8}{'ms p95':>8}"
          f"{'wall s':>8}")
    for r in recs:
        print(f"{r['model']:<13}{r['horizon']:>3}{r['seed']:>5}{r['J']:>12.4e}{r['fatrop_failures']:>5}"
              f"{r['mean_iterations']:>8.1f}{r['fatrop_ms_median']:>8.2f}{r['fatrop_ms_p95']:>8.2f}{r['wall_s']:>8.1f}")
    wall, fat = sum(r["wall_s"] for r in recs), sum(r["fatrop_total_s"] for r in recs)
    print(f"FATROP solve time per step over all runs: median of run medians {np.median(fm):.2f} ms; total wall "
          f"time of the runs {wall:.1f} s (FATROP solves {fat:.1f} s); load average at end {load_end}")
    meta = dict(machine=info, loadavg_end=load_end, args=vars(args), n_steps=n, fingerprint=fingerprint(cfg, n),
                computed_runs=res.computed, wall_s=res.wall_s, solver="fatrop", tol=cfg.mpc.tol,
                obj_scale=cfg.mpc.obj_scale, max_iter=FATROP_MAX_ITER, fallback_input=FALLBACK)
    os.makedirs(args.out, exist_ok=True)
    atomic_write_json(os.path.join(args.out, "fatrop_results.json"), dict(meta=meta, runs=recs))
    atomic_write_bytes(os.path.join(args.out, "fatrop_results.csv"), _csv(recs, CSV_COLUMNS).encode())
    print(f"wrote {os.path.join(args.out, 'fatrop_results.json')} and .csv")
    if args.compare:
        with open(args.compare) as f:
            cmp = compare(recs, json.load(f), cfg)
        cmp["jax_results"] = os.path.abspath(args.compare)
        print("\nRun-by-run comparison with " + args.compare)
        print(compare_table(cmp))
        atomic_write_json(os.path.join(args.out, "compare.json"), cmp)
        cols = ["model", "horizon", "seed", "J_jax", "J_fatrop", "ratio", "fatrop_failures", "jax_fallbacks",
                "jax_nonconverged", "wall_s"]
        atomic_write_bytes(os.path.join(args.out, "compare.csv"), _csv(cmp["rows"], cols).encode())
        print(f"wrote {os.path.join(args.out, 'compare.json')} and .csv")
    return 0


if __name__ == "__main__":
    sys.exit(main())
