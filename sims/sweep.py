"""The 270-run sweep (docs/scenario.md, "The sweep"): ``python -m sims.sweep [--quick] [--out DIR]``.

Writes DIR/results.csv, DIR/results.json, DIR/claims.json, DIR/fig4.png,
DIR/fig5.png, DIR/fig6.png and DIR/trace_<run>.png, and prints the claims
table (:mod:`jaxsf.report.claims`).  Finished runs live under DIR/runs (one JSON +
one NPZ each); an interrupted sweep resumes from its checkpoints when rerun
with the same command.  ``--replicas K`` adds K perturbed replicas of every
run and prints their spread.

Execution follows the backend.  CPU: one worker process per core, pinned to
it (:mod:`sims.workers`), one program per horizon bucket holding all three
models (the model is data, see :mod:`jaxsf.sweep.plan`), runs one after
another, so every step's estimator and MPC times are single-instance times
(claim 5, Fig. 6).  GPU: one process, one vmapped program of all runs, the
fused Riccati kernel for the QP steps.  The measured times of both are in
docs/benchmarks.md.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

from sims.common import add_set_option, add_solver_options, apply_sets, apply_solver_options


def parse(argv):
    from jaxsf.config import HORIZONS, MODEL_KINDS

    p = argparse.ArgumentParser(prog="python -m sims.sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results", help="output folder (default: results)")
    p.add_argument("--quick", action="store_true", help="smoke run: 2 surfaces, 3 horizons, 1 s")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="surface seeds (default 0..9)")
    p.add_argument("--models", nargs="+", default=None, choices=MODEL_KINDS)
    p.add_argument("--horizons", type=int, nargs="+", default=None, help=f"default {HORIZONS}")
    p.add_argument("--duration", type=float, default=None, help="seconds per run (default 6.0)")
    p.add_argument("--follow-start", type=float, default=None,
                   help="J_follow sums the steps from this time [s] on (default 2.0; 0.5 with --quick)")
    p.add_argument("--replicas", type=int, default=0,
                   help="perturbed replicas per run (start q_0 + d_r, d_r ~ N(0, 1e-9 rad)); claims pool each "
                        "surface's replicas by their median (default 0)")
    p.add_argument("--amplitude", type=float, default=None, help="surface coefficient half-range [m] (0.05)")
    p.add_argument("--roughness", action="store_true", help="study amplitudes 0.025, 0.05, 0.10 m")
    p.add_argument("--plant", default="double-integrator", choices=("double-integrator", "mjx-ideal", "mjx-dynamic"),
                   help="plant (default: the paper's double integrator)")
    p.add_argument("--sensor", default="exact", choices=("exact", "mjx-ray"),
                   help="laser: exact B-spline intersection (default) or mjx.ray against surface meshes")
    p.add_argument("--weights", default=None, help="tuned MPC weights JSON (from sims.tune): adds J and J_follow of "
                                                   "its model and horizon, tuned beside Table I, to the report")
    p.add_argument("--bench", default=None, help="bench_mpc.json of sims.bench_mpc: FATROP's times beside the "
                                                 "sweep's own in Fig. 6")
    p.add_argument("--trace", default=None, help="run to plot traces for, e.g. rbfn_N20_s0 (default: first run)")
    add_set_option(p)
    add_run_options(p)
    p.add_argument("--figure-workers", type=int, default=None,
                   help="processes drawing the figures, started before the sweep computes (0: drawn in this "
                        "process; default: 4 on a GPU or a CPU of >= 8 cores, else 0)")
    args = p.parse_args(argv)
    check_run_options(p, args)
    if args.figure_workers is not None and args.figure_workers < 0:
        p.error(f"--figure-workers must be >= 0, got {args.figure_workers}")
    if not 0 <= args.replicas <= 1000:
        p.error(f"--replicas must be in [0, 1000], got {args.replicas}")
    if args.weights is not None and not os.path.isfile(args.weights):
        p.error(f"--weights {args.weights}: no such file")
    if args.bench is not None and not os.path.isfile(args.bench):
        p.error(f"--bench {args.bench}: no such file")
    return args


def add_run_options(p) -> None:
    """The options of how a sweep executes, not what it computes: the
    solver's speed settings, --chunk, --workers, --no-pin, --no-progress
    (read by :func:`run_and_record`; checked by :func:`check_run_options`)."""
    p.add_argument("--chunk", type=int, default=50, help="control steps per jitted call / checkpoint")
    add_solver_options(p)
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes, each compiling and running its share of the (model, horizon) "
                        "programs on one core (default: one per core on a CPU, 1 on a GPU)")
    p.add_argument("--no-pin", dest="pin", action="store_false",
                   help="do not pin worker processes to their own cores (default: pinned, sims.workers)")
    p.add_argument("--no-progress", action="store_true")


def check_run_options(p, args) -> None:
    """Refuse bad :func:`add_run_options` values (argparse's exit 2, naming the option)."""
    if args.workers is not None and args.workers < 1:
        p.error(f"--workers must be >= 1, got {args.workers}")
    if args.chunk < 1:
        p.error(f"--chunk must be >= 1 control steps, got {args.chunk}")


def configs(args, amplitude=None):
    """(ExperimentConfig, SweepConfig) from the CLI options (validated)."""
    import dataclasses

    import jaxsf

    cfg = jaxsf.default_config()
    sweep = jaxsf.default_sweep()
    if args.quick:
        sweep = jaxsf.SweepConfig(seeds=(0, 1), models=sweep.models, horizons=(1, 5, 20))
        cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, duration=1.0, follow_start=0.5))
    sweep = jaxsf.SweepConfig(seeds=tuple(args.seeds) if args.seeds else sweep.seeds,
                              models=tuple(args.models) if args.models else sweep.models,
                              horizons=tuple(args.horizons) if args.horizons else sweep.horizons,
                              replicas=args.replicas)
    sim = {k: v for k, v in (("duration", args.duration), ("follow_start", args.follow_start)) if v is not None}
    if sim:
        cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, **sim))
    amp = amplitude if amplitude is not None else args.amplitude
    if amp is not None:
        cfg = cfg.replace(surface=dataclasses.replace(cfg.surface, amplitude=amp))
    cfg = apply_solver_options(apply_sets(cfg, args.set), args)
    return cfg, sweep


def tuned_report(path, cfg, seeds, out):
    """J and J_follow per surface of the tuned file's model at its horizon with
    Table I's and with the tuned weights, side by side (printed, and written to
    out/tuned.json).  The tuned values drive the MPC only; J is Table I's."""
    from jaxsf import tuning
    from jaxsf.loop import closed_loop as sim
    from jaxsf.sweep import atomic_write_json
    from sims.tune import held_out_table

    tuned = tuning.load_weights(path)
    static = sim.LoopStatic(tuned.model, tuned.horizon, cfg)
    J, Jf = tuning.evaluate(static, seeds, [tuning.initial_params(cfg, tuned.model),
                                            tuning.params_from_weights(tuned, cfg)])
    base, mine = dict(J=J[0].tolist(), J_follow=Jf[0].tolist()), dict(J=J[1].tolist(), J_follow=Jf[1].tolist())
    print(f"\ntuned weights {path} ({tuned.model}, N={tuned.horizon}, tuned on "
          f"{tuned.meta.get('objective', 'J')}) against Table I, {cfg.sim.n_steps} steps:")
    print(held_out_table(list(seeds), base, mine))
    atomic_write_json(os.path.join(out, "tuned.json"),
                      dict(weights_file=path, model=tuned.model, horizon=tuned.horizon, seeds=list(seeds),
                           weights=list(tuned.task.weights), lam=tuned.task.lam, estimator_mu=tuned.estimator_mu,
                           J_table_I=base["J"], J_tuned=mine["J"], J_follow_table_I=base["J_follow"],
                           J_follow_tuned=mine["J_follow"]))


def _plant_name(s: str) -> str:
    return s.replace("-", "_")


def load_fatrop(path):
    """FATROP's median solve times {model: {N: {"median_ms"}}} from the JSON
    ``sims.bench_mpc --out`` writes (its latency rows), for Fig. 6; None
    without a file."""
    if path is None:
        return None
    if not os.path.exists(path):
        raise ValueError(f"--bench {path}: no such file")
    with open(path) as f:
        data = json.load(f)
    if not isinstance(data, dict) or not isinstance(data.get("latency"), list):
        raise ValueError(f"--bench {path}: not a timing file of sims.bench_mpc (no 'latency' rows)")
    out = {}
    for row in data["latency"]:
        try:
            out.setdefault(str(row["model"]), {})[int(row["N"])] = {"median_ms": float(row["fatrop_median_ms"])}
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"--bench {path}: latency row {row!r}: {exc}") from None
    return out


def _machine() -> str:
    import jax

    cpu = platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} cores, jax {jax.__version__}, one core per run"


def one_sweep(args, cfg, sweep, out):
    """Run (or resume) one sweep into ``out`` and post-process it
    (results.csv/json, claims.json, the figures, the claims table printed);
    returns (records, claims rows).

    The figures are drawn by a :class:`sims.figures.FigurePool` made before
    the sweep computes (``--figure-workers``; by default processes on a GPU
    or a CPU of >= 8 cores, this process otherwise), so its processes have
    imported matplotlib and jaxsf by the time the records are in; it is shut
    down when this returns or raises."""
    from sims.figures import FigurePool, figure_workers

    with FigurePool(figure_workers(args.figure_workers)) as figures:
        return _one_sweep(args, cfg, sweep, out, figures)


def _one_sweep(args, cfg, sweep, out, figures):
    from jaxsf.report import claims
    from jaxsf.sweep import RunKey, RunStore, atomic_write_json, sweep_fingerprint
    from sims.figures import sweep_figures

    records, _ = run_and_record(args, cfg, sweep, out)
    t_post = time.perf_counter()
    timing = claims.timing_from_records(records, _machine())
    fatrop = load_fatrop(args.bench)
    if timing and fatrop:
        timing["fatrop"] = fatrop
    rows = claims.judge(records, timing, (cfg.robot.u_max, cfg.robot.qd_max))
    spread = claims.replica_spread(records)
    atomic_write_json(os.path.join(out, "claims.json"), {"claims": rows, "replica_spread": spread,
                                                         "timing": timing, "follow_start_s": cfg.sim.follow_start})
    first = RunKey(sweep.seeds[0], sweep.models[-1], max(sweep.horizons))
    key = first
    if args.trace:
        m, n, s = args.trace.rsplit("_", 2)
        key = RunKey(int(s.lstrip("s")), m, int(n.lstrip("N")))
    store = RunStore(out, sweep_fingerprint(cfg, _plant_name(args.plant), _plant_name(args.sensor)))
    log = store.load_trace(key)
    n_proc = figures.render(sweep_figures(out, records, timing, cfg, key, log))
    print(f"post-processing {time.perf_counter() - t_post:.1f} s (figures in "
          + (f"{n_proc} process{'es' if n_proc > 1 else ''})" if n_proc else "this process)"))
    if spread:
        print()
        print("replica spread (per surface: max over replicas of |J_r / median_r J - 1|):")
        print(claims.spread_table(spread))
    print()
    print(claims.table(rows))
    return records, rows


def run_and_record(args, cfg, sweep, out):
    """Run (or resume) one sweep into ``out`` and write its records,
    ``out/results.csv`` and ``out/results.json``; returns (records, meta)
    with meta the results.json header (computed runs, wall times, machine,
    memory).

    Execution follows the backend (the module docstring): on a CPU the
    worker processes of :mod:`sims.workers` where the sweep has several
    programs, then :func:`jaxsf.sweep.run_sweep` in this process, which
    loads what the workers finished (and on a GPU computes everything,
    vmapped).  ``args``: the options of :func:`add_run_options` and
    ``plant``, ``sensor``."""
    import jax

    from jaxsf import runtime
    from jaxsf.report import tables
    from jaxsf.sweep import (RunStore, all_keys, atomic_write_bytes, atomic_write_json, default_vmap, run_sweep,
                             sweep_fingerprint, sweep_tasks)
    from sims import workers as pool

    os.makedirs(out, exist_ok=True)
    plant, sensor = _plant_name(args.plant), _plant_name(args.sensor)
    print(f"sweep: {len(sweep.seeds)} surfaces x {len(sweep.models)} models x {len(sweep.horizons)} horizons = "
          f"{len(sweep.seeds) * len(sweep.models) * len(sweep.horizons)} runs, {cfg.sim.n_steps} steps each, "
          f"amplitude {cfg.surface.amplitude} m, devices {jax.devices()}", flush=True)
    vmap = default_vmap()
    tasks = sweep_tasks(sweep, vmap, cfg.sim.n_steps)
    n_workers = min(len(tasks), args.workers or (1 if vmap else (os.cpu_count() or 1)))
    store = RunStore(out, sweep_fingerprint(cfg, plant, sensor))
    keys = all_keys(sweep)

    def count_done():
        return sum(os.path.exists(store.path(k)) for k in keys)

    kw = dict(chunk_steps=args.chunk, plant=plant, sensor=sensor, program_cache=program_cache_dir())
    workers, t_w = [], time.perf_counter()
    if n_workers > 1 and count_done() < len(keys):
        workers = pool.run_pool(tasks, cfg, out, n_workers, pin=args.pin, compile_cache=compile_cache_dir(),
                                progress=not args.no_progress, n_runs=len(keys), count_done=count_done, **kw)
    t_w = time.perf_counter() - t_w
    res = run_sweep(sweep, cfg, out, vmap=vmap, progress=not args.no_progress, **kw)
    for p in res.problems + [p for w in workers for p in w["problems"]]:
        print("note:", p)
    records = res.records
    wall = t_w + res.wall_s
    computed = res.computed + sum(w["computed"] for w in workers)
    # with workers: the busiest worker's time in its programs' first chunks (compilation + one chunk)
    per_worker = {}
    for w in workers:
        per_worker[w["worker"]] = per_worker.get(w["worker"], 0.0) + w["first_call_s"]
    first_call = max(per_worker.values()) if workers else res.compile_s
    meta = {"computed_runs": computed, "wall_s": wall, "first_call_s": first_call,
            "records_s": None if workers else res.records_s, "chunk_s": None if workers else list(res.chunk_s),
            "workers": workers, "machine": f"{platform.machine()} {os.cpu_count()} cpus, {jax.devices()[0].platform}",
            "vmap": vmap, "plant": plant, "amplitude": cfg.surface.amplitude,
            "n_steps": cfg.sim.n_steps, "kkt_solver": cfg.mpc.kkt_solver, "ls_batch": cfg.mpc.ls_batch,
            "host_max_rss_mib": max([pool.max_rss_mib()] + [w["max_rss_mib"] for w in workers]),
            **{f"device_{k}": v for k, v in runtime.device_memory().items()}}
    # With workers the programs ran in the workers: peak device memory is the
    # largest of any process's (each process has its own allocations).
    peaks = [w.get("device_peak_bytes_in_use") for w in workers] + [meta.get("device_peak_bytes_in_use")]
    peaks = [p for p in peaks if p is not None]
    if peaks:
        meta["device_peak_bytes_in_use"] = max(peaks)
    peak = meta.get("device_peak_bytes_in_use")
    print(f"computed {computed} runs in {wall:.1f} s (first call incl. compilation {first_call:.1f} s"
          + (f"; {len(per_worker)} worker processes" if workers else f"; records and traces {res.records_s:.1f} s"
             + (f"; later chunks median {np.median(res.chunk_s):.2f} s, max {max(res.chunk_s):.2f} s"
                if res.chunk_s else ""))
          + f"; peak host memory per process {meta['host_max_rss_mib']:.0f} MiB)"
          + ("" if peak is None else f"; peak device memory {peak / 2**20:.0f} MiB"))
    atomic_write_bytes(os.path.join(out, "results.csv"), tables.results_csv(records).encode())
    atomic_write_json(os.path.join(out, "results.json"), {"meta": meta, "runs": records})
    return records, meta


def roughness_table(per_amp):
    """Which model and horizon suit which surface amplitude."""
    lines = ["amplitude  best model (median J)        knee horizon per model (smallest N within 10% of its best)"]
    for amp, records in per_amp:
        models = sorted({r["model"] for r in records})
        horizons = sorted({r["horizon"] for r in records})
        med = {m: {n: float(np.median([r["J"] for r in records if r["model"] == m and r["horizon"] == n]))
                   for n in horizons} for m in models}
        est = [m for m in models if m != "ground_truth"] or models
        best = min(est, key=lambda m: min(med[m].values()))
        knees = []
        for m in models:
            jbest = min(med[m].values())
            knee = min(n for n in horizons if med[m][n] <= 1.1 * jbest)
            knees.append(f"{m}: N={knee} (J={med[m][knee]:.3g})")
        lines.append(f"{amp:<10g} {best:<10s} J={min(med[best].values()):.3g}   " + "; ".join(knees))
    return "\n".join(lines)


def compile_cache_dir() -> str:
    """The persistent compilation cache's folder: JAXSF_JAX_CACHE_DIR, default ~/.cache/jaxsf/jax ("" disables it)."""
    return os.environ.get("JAXSF_JAX_CACHE_DIR", os.path.expanduser("~/.cache/jaxsf/jax"))


def program_cache_dir():
    """Folder of the exported (traced) programs (:mod:`jaxsf.sweep.programs`):
    ``exported/`` in the compilation cache's folder; None when that cache is
    disabled (JAXSF_JAX_CACHE_DIR empty)."""
    d = compile_cache_dir()
    return os.path.join(d, "exported") if d else None


def setup_runtime() -> None:
    """The process settings of a sweep command (:func:`jaxsf.runtime.setup`):
    one XLA CPU device per core, so a one-process CPU sweep shards its runs
    over every core (a worker's environment already names one device); the
    persistent compilation cache (:func:`compile_cache_dir`), beside which
    the traced programs are kept (:func:`program_cache_dir`)."""
    from jaxsf import runtime

    runtime.setup(cpu_devices=os.cpu_count() or 1, compile_cache=compile_cache_dir())


def main(argv=None):
    args = parse(sys.argv[1:] if argv is None else argv)
    setup_runtime()
    try:
        if args.roughness:
            per_amp = []
            for amp in (0.025, 0.05, 0.10):
                cfg, sweep = configs(args, amplitude=amp)
                print(f"\n=== amplitude {amp} m ===")
                records, _ = one_sweep(args, cfg, sweep, os.path.join(args.out, f"amp_{amp:g}"))
                per_amp.append((amp, records))
            print("\n" + roughness_table(per_amp))
        else:
            cfg, sweep = configs(args)
            if args.weights:  # a bad file fails now, not after the sweep
                from jaxsf.tuning import load_weights

                load_weights(args.weights)
            one_sweep(args, cfg, sweep, args.out)
            if args.weights:
                tuned_report(args.weights, cfg, sweep.seeds, args.out)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    t = time.time()
    rc = main()
    print(f"total {time.time() - t:.1f} s")
    sys.exit(rc)
