"""The 270-run sweep (docs/scenario.md, "The sweep"): ``python -m sims.sweep [--quick] [--out DIR]``.

Writes DIR/results.csv, DIR/results.json, DIR/claims.json, DIR/fig4.png,
DIR/fig5.png, DIR/fig6.png and DIR/trace_<run>.png, and prints the claims
table (:mod:`jaxsf.report.claims`).  Finished runs live under DIR/runs (one JSON +
one NPZ each); an interrupted sweep resumes from its checkpoints when rerun
with the same command.  ``--replicas K`` adds K perturbed replicas of every
run and prints their spread.

Execution follows the backend.  CPU: one worker process per core, pinned to
it (DIR/workers/w<i>.log, .json), one program per horizon bucket holding all
three models (the model is data, see :mod:`jaxsf.sweep.execute`), runs one after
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


def _parse(argv):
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
    p.add_argument("--strategy", default="auto", choices=("auto", "pad", "group", "bucket"),
                   help="pad: one batch per model, horizons padded; group: one per model and horizon; "
                        "bucket: horizons <= 5 and 6..20 share a padded batch, longer ones alone; "
                        "auto (default): bucket on a CPU, pad on a GPU")
    p.add_argument("--mixed", default="auto", choices=("auto", "on", "off"),
                   help="on: one program for all models per horizon set (the model is data); off: one per model; "
                        "auto (default): on with several models")
    p.add_argument("--chunk", type=int, default=50, help="control steps per jitted call / checkpoint")
    p.add_argument("--plant", default="double-integrator", choices=("double-integrator", "mjx-ideal", "mjx-dynamic"),
                   help="plant (default: the paper's double integrator)")
    p.add_argument("--sensor", default="exact", choices=("exact", "mjx-ray"),
                   help="laser: exact B-spline intersection (default) or mjx.ray against surface meshes")
    p.add_argument("--weights", default=None, help="tuned MPC weights JSON (from sims.tune)")
    p.add_argument("--bench", default=None, help="bench_mpc.json of sims.bench_mpc: FATROP's times beside the "
                                                 "sweep's own in Fig. 6")
    p.add_argument("--trace", default=None, help="run to plot traces for, e.g. rbfn_N20_s0 (default: first run)")
    add_solver_options(p)
    add_set_option(p)
    p.add_argument("--lanes", type=int, default=None,
                   help="runs vmapped side by side per device; 0: all (default on a GPU), 1: one after "
                        "another (default on a CPU, the faster there)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes, each compiling and running its share of the (model, horizon) "
                        "programs on one core (default: one per core on a CPU, 1 on a GPU)")
    p.add_argument("--no-pin", dest="pin", action="store_false",
                   help="do not pin worker processes to their own cores (default: pinned, see worker_cpus)")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)  # internal: "i/K OUT AMPLITUDE"
    p.add_argument("--figure-workers", type=int, default=None,
                   help="processes drawing the figures, started before the sweep computes (0: drawn in this "
                        "process; default: 4 on a GPU or a CPU of >= 8 cores, else 0)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    args.argv = list(argv)
    if args.workers is not None and args.workers < 1:
        p.error(f"--workers must be >= 1, got {args.workers}")
    if args.figure_workers is not None and args.figure_workers < 0:
        p.error(f"--figure-workers must be >= 0, got {args.figure_workers}")
    if args.chunk < 1:
        p.error(f"--chunk must be >= 1 control steps, got {args.chunk}")
    if not 0 <= args.replicas <= 1000:
        p.error(f"--replicas must be in [0, 1000], got {args.replicas}")
    if args.bench is not None and not os.path.isfile(args.bench):
        p.error(f"--bench {args.bench}: no such file")
    return args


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
    if args.weights:
        from jaxsf.tuning import load_weights

        cfg = cfg.replace(task=load_weights(args.weights))
    return cfg, sweep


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


def _execution(args, sweep):
    """(strategy, lanes, mixed) of the CLI options, "auto"/None resolved for the backend."""
    from jaxsf.sweep.execute import default_lanes, default_mixed, default_strategy

    return (default_strategy() if args.strategy == "auto" else args.strategy,
            default_lanes() if args.lanes is None else args.lanes,
            default_mixed(len(sweep.models)) if args.mixed == "auto" else args.mixed == "on")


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
    from jaxsf.report import claims, tables as report
    from jaxsf.sweep.execute import (RunKey, RunStore, atomic_write_bytes, atomic_write_json, config_fingerprint,
                             run_sweep, sweep_tasks)
    import jax

    from sims.figures import sweep_figures

    report.ensure_dir(out)
    plant = _plant_name(args.plant)
    print(f"sweep: {len(sweep.seeds)} surfaces x {len(sweep.models)} models x {len(sweep.horizons)} horizons = "
          f"{len(sweep.seeds) * len(sweep.models) * len(sweep.horizons)} runs, {cfg.sim.n_steps} steps each, "
          f"amplitude {cfg.surface.amplitude} m, devices {jax.devices()}", flush=True)
    sensor = _plant_name(args.sensor)
    strategy, lanes, mixed = _execution(args, sweep)
    tasks = sweep_tasks(sweep, strategy, mixed=mixed)
    default_workers = (os.cpu_count() or 1) if jax.default_backend() == "cpu" else 1
    n_workers = min(len(tasks), args.workers or default_workers)
    workers = []
    t_w = time.perf_counter()
    if n_workers > 1:
        workers = run_workers(args, out, cfg, sweep, n_workers, not args.no_progress, plant, sensor)
    t_w = time.perf_counter() - t_w
    res = run_sweep(sweep, cfg, out, strategy=strategy, chunk_steps=args.chunk, plant=plant,
                    progress=not args.no_progress, sensor=sensor, lanes=lanes, mixed=mixed,
                    program_cache=program_cache_dir())
    t_post = time.perf_counter()
    for p in res.problems:
        print("note:", p)
    records = res.records
    wall = t_w + res.wall_s
    computed = res.computed + sum(w["computed"] for w in workers)
    # with workers: the busiest worker's time in its programs' first chunks (compilation + one chunk)
    first_call = res.compile_s if not workers else max(w["first_call_s"] for w in workers)
    meta = {"computed_runs": computed, "wall_s": wall, "first_call_s": first_call, "records_s": None if workers else res.records_s,
            "chunk_s": None if workers else list(res.chunk_s),
            "workers": workers,
            "machine": f"{platform.machine()} {os.cpu_count()} cpus, {jax.devices()[0].platform}",
            "strategy": strategy, "mixed": mixed, "plant": plant, "amplitude": cfg.surface.amplitude,
            "n_steps": cfg.sim.n_steps, "kkt_solver": cfg.mpc.kkt_solver, "ls_batch": cfg.mpc.ls_batch,
            "lanes": lanes, "host_max_rss_mib": max([_max_rss_mib()] + [w["max_rss_mib"] for w in workers]),
            **{f"device_{k}": v for k, v in report.device_memory().items()}}
    # With workers the programs ran in the workers: peak device memory is the
    # largest of any process's (each process has its own allocations).
    peaks = [w.get("device_peak_bytes_in_use") for w in workers] + [meta.get("device_peak_bytes_in_use")]
    peaks = [p for p in peaks if p is not None]
    if peaks:
        meta["device_peak_bytes_in_use"] = max(peaks)
    peak = meta.get("device_peak_bytes_in_use")
    print(f"computed {computed} runs in {wall:.1f} s (first call incl. compilation {first_call:.1f} s"
          + (f"; {len(workers)} worker processes" if workers else f"; records and traces {res.records_s:.1f} s"
             + (f"; later chunks median {np.median(res.chunk_s):.2f} s, max {max(res.chunk_s):.2f} s"
                if res.chunk_s else ""))
          + f"; peak host memory per process {meta['host_max_rss_mib']:.0f} MiB)"
          + ("" if peak is None else f"; peak device memory {peak / 2**20:.0f} MiB"))
    atomic_write_bytes(os.path.join(out, "results.csv"), report.results_csv(records).encode())
    atomic_write_json(os.path.join(out, "results.json"), {"meta": meta, "runs": records})
    timing = claims.timing_from_records(records, _machine())
    fatrop = load_fatrop(args.bench)
    if timing and fatrop:
        timing["fatrop"] = fatrop
    rows = claims.judge(records, timing, (cfg.robot.u_max, cfg.robot.qd_max))
    spread = claims.replica_spread(records)
    atomic_write_json(os.path.join(out, "claims.json"), {"claims": rows, "replica_spread": spread,
                                                         "timing": timing, "follow_start_s": cfg.sim.follow_start})
    store = RunStore(out, config_fingerprint(cfg, plant, "" if sensor == "exact" else sensor))
    first = RunKey(sweep.seeds[0], sweep.models[-1], max(sweep.horizons))
    key = first
    if args.trace:
        m, n, s = args.trace.rsplit("_", 2)
        key = RunKey(int(s.lstrip("s")), m, int(n.lstrip("N")))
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


def run_workers(args, out, cfg, sweep, n, progress, plant, sensor):
    """Run the sweep's tasks (:func:`jaxsf.sweep.execute.sweep_tasks`) in ``n`` worker
    processes of one XLA CPU device each, wait for them with a progress bar
    over finished runs, and return each worker's summary.

    Why processes: on a CPU much of a cold sweep is XLA compilation (about
    13-30 s per program), which holds the GIL, so threads do not overlap it
    (measured); processes compile and run on all cores.

    The tasks are not split in advance: a worker that is free takes, of the
    tasks not yet taken, the one that keeps the predicted makespan smallest
    (:func:`_next_task`; a task is claimed by creating its file in
    ``workers/claims_<token>/`` exclusively, the token new for every sweep
    process, so workers left over from a killed sweep cannot claim for this
    one).  Estimated costs only guide the choice, each decision is taken
    when a worker is free, so a worker that drew cheap tasks takes more.
    Finished runs go to the shared run store and each task keeps its own checkpoint
    (``checkpoint_<task>.npz``), so an interrupted sweep resumes with the
    same command, whichever worker picks a task up.
    """
    import shutil
    import subprocess

    from tqdm.auto import tqdm

    from jaxsf import runtime
    from jaxsf.sweep.execute import RunStore, all_keys, config_fingerprint

    store = RunStore(out, config_fingerprint(cfg, plant, "" if sensor == "exact" else sensor))
    keys = all_keys(sweep)
    count = lambda: sum(os.path.exists(store.path(k)) for k in keys)  # noqa: E731
    if count() == len(keys):
        return []  # all finished: nothing to start (run_sweep validates and loads them)
    wdir = os.path.join(out, "workers")
    os.makedirs(wdir, exist_ok=True)
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=1").strip()
    for d in os.listdir(wdir):  # claims of an earlier (killed) sweep
        if d.startswith("claims_"):
            shutil.rmtree(os.path.join(wdir, d), ignore_errors=True)
    token = f"{os.getpid()}_{time.time_ns()}"
    os.makedirs(os.path.join(wdir, f"claims_{token}"))
    procs = []
    pin = args.pin and hasattr(os, "sched_setaffinity")
    for i in range(n):
        spec = f"{i}/{n} {os.path.abspath(out)} {cfg.surface.amplitude!r} {token}"
        argv = [*args.argv, "--worker", spec, "--no-progress"]
        cmd = (runtime.pinned_command(worker_cpus(i, n), "sims.sweep", argv) if pin
               else [sys.executable, "-m", "sims.sweep", *argv])
        log = open(os.path.join(wdir, f"w{i}.log"), "w")
        procs.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), log))
    bar = tqdm(total=len(keys), initial=count(), desc=f"sweep ({n} workers)", unit="run", disable=not progress)
    try:
        while any(p.poll() is None for p, _ in procs):
            time.sleep(2.0)
            bar.update(count() - bar.n)
    except BaseException:
        for p, _ in procs:
            p.terminate()
        raise
    finally:
        bar.close()
        for _, log in procs:
            log.close()
        shutil.rmtree(os.path.join(wdir, f"claims_{token}"), ignore_errors=True)
    bad = [i for i, (p, _) in enumerate(procs) if p.returncode != 0]
    if bad:
        tails = []
        for i in bad:
            with open(os.path.join(wdir, f"w{i}.log")) as f:
                tails.append(f"worker {i} (exit {procs[i][0].returncode}): " + f.read()[-2000:])
        raise RuntimeError("sweep worker failed; finished runs are kept, rerun to resume\n" + "\n".join(tails))
    summaries = []
    for i in range(n):
        with open(os.path.join(wdir, f"w{i}.json")) as f:
            summaries.append(json.load(f))
    return summaries


def worker_cpus(i: int, n: int, cpus=None):
    """The cores worker ``i`` of ``n`` is pinned to: the cores this process
    may use (``cpus``, default ``os.sched_getaffinity(0)``), sorted, split
    into ``n`` contiguous groups whose sizes differ by at most one (more
    workers than cores: worker i gets core i mod count).

    Why pin: XLA:CPU hands work between the threads of its pools; a process
    free to run on both cores of this 2-core CPU ran 100 closed-loop steps of
    2 GT N = 50 runs in 1.92-2.31 s, the same process pinned to one core
    (``taskset -c 0``) in 1.52-1.61 s (RBFN N = 10: 0.28-0.33 vs 0.27 s).
    """
    cpus = sorted(os.sched_getaffinity(0) if cpus is None else cpus)
    if not cpus:
        raise ValueError("worker_cpus needs at least one core")
    if not isinstance(n, int) or n < 1 or not isinstance(i, int) or not 0 <= i < n:
        raise ValueError(f"worker index must be in [0, {n}) with n >= 1, got i={i!r}, n={n!r}")
    if n >= len(cpus):
        return {cpus[i % len(cpus)]}
    q, r = divmod(len(cpus), n)
    start = i * q + min(i, r)
    return set(cpus[start:start + q + (1 if i < r else 0)])


def _max_rss_mib() -> float:
    """Peak resident memory of this process [MiB] (host memory: what a CPU
    sweep uses; GPU memory is reported by jaxsf.report.tables.device_memory)."""
    import resource

    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    return kb / (2**20 if sys.platform == "darwin" else 1024)


def _exit_with_parent():
    """A worker never outlives its sweep (a killed sweep rerun must not race
    orphaned workers over the same checkpoints): exit once the parent is gone,
    even if it was SIGKILLed.  A watchdog thread, so the exit waits at most
    for a compilation in progress (XLA holds the GIL while compiling)."""
    import threading

    ppid = os.getppid()

    def watch():
        while os.getppid() == ppid:
            time.sleep(0.5)
        os._exit(3)

    threading.Thread(target=watch, daemon=True).start()


def _next_task(claims: str, by_name, n_steps: int, n_workers: int):
    """The task this (free) worker should claim next, or None when every
    task is taken: :func:`jaxsf.sweep.execute.pick_task` over the unclaimed tasks,
    with the other workers predicted free when their claimed tasks end
    (claim time, the claim file's mtime, plus the estimated cost scaled by
    actual/estimated time of the tasks finished so far, ``<name>.done``)."""
    import json

    from jaxsf.sweep.execute import pick_task, task_cost

    est = {n: task_cost(t, n_steps) for n, t in by_name.items()}
    files = set(os.listdir(claims))
    remaining = {n: c for n, c in est.items() if n not in files}
    if not remaining:
        return None
    done = {}
    for n in est:
        if n + ".done" in files:
            try:
                with open(os.path.join(claims, n + ".done")) as f:
                    done[n] = float(json.load(f)["wall_s"])
            except (OSError, ValueError, KeyError, TypeError):
                pass
    scale = sum(done.values()) / sum(est[n] for n in done) if done else 1.0
    now = time.time()
    others = []
    for n in est:
        if n in files and n not in done:
            try:
                others.append(os.stat(os.path.join(claims, n)).st_mtime + scale * est[n])
            except OSError:
                others.append(now + scale * est[n])
    others = sorted(others, reverse=True)[:max(n_workers - 1, 0)]
    others += [now] * (n_workers - 1 - len(others))  # idle workers
    return pick_task({n: scale * c for n, c in remaining.items()}, now, others)


def worker_main(args) -> int:
    """A worker process: take the task that keeps the predicted makespan
    smallest among those no other worker has taken (:func:`_next_task`),
    run it, repeat (one program at a time)."""
    from jaxsf.report import tables as report
    from jaxsf.sweep.execute import atomic_write_json, run_sweep, sweep_tasks, task_name

    _exit_with_parent()
    spec, out, amp, token = args.worker.split(" ")
    i = int(spec.split("/")[0])
    claims = os.path.join(out, "workers", f"claims_{token}")
    with open(os.path.join(out, "workers", f"w{i}.pid"), "w") as f:
        f.write(str(os.getpid()))
    cfg, sweep = configs(args, amplitude=float(amp))
    strategy, lanes, mixed = _execution(args, sweep)
    plant, sensor = _plant_name(args.plant), _plant_name(args.sensor)
    t0 = time.perf_counter()
    tasks = []
    n_workers = int(spec.split("/")[1])
    by_name = {task_name(t): t for t in sweep_tasks(sweep, strategy, cfg.sim.n_steps, mixed=mixed)}
    while True:
        name = _next_task(claims, by_name, cfg.sim.n_steps, n_workers)
        if name is None:
            break
        task = by_name[name]
        try:  # claim the task: exactly one worker creates its file
            os.close(os.open(os.path.join(claims, name), os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            continue
        res = run_sweep(task, cfg, out, strategy=strategy, chunk_steps=args.chunk, plant=plant, progress=False,
                        sensor=sensor, lanes=lanes, checkpoint=f"checkpoint_{name}.npz", mixed=mixed,
                        program_cache=program_cache_dir())
        for p in res.problems:
            print("note:", p)
        tasks.append({"models": list(task.models), "horizons": list(task.horizons), "computed": res.computed,
                      "wall_s": res.wall_s, "first_call_s": res.compile_s})
        atomic_write_json(os.path.join(claims, name + ".done"), {"wall_s": res.wall_s})
        print(f"worker {i}: {'+'.join(task.models)} N={list(task.horizons)}: {res.computed} runs in {res.wall_s:.1f} s "
              f"(first call {res.compile_s:.1f} s)", flush=True)
    wall = time.perf_counter() - t0
    atomic_write_json(os.path.join(out, "workers", f"w{i}.json"),
                      {"worker": i, "wall_s": wall, "computed": sum(t["computed"] for t in tasks),
                       "max_rss_mib": _max_rss_mib(),
                       "cpus": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
                       "device_peak_bytes_in_use": report.device_memory().get("peak_bytes_in_use"),
                       "first_call_s": sum(t["first_call_s"] for t in tasks), "tasks": tasks})
    return 0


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


def _cache_dir() -> str:
    return os.environ.get("JAXSF_JAX_CACHE_DIR", os.path.expanduser("~/.cache/jaxsf/jax"))


def program_cache_dir():
    """Folder of the exported (traced) programs (:mod:`jaxsf.sweep.programs`):
    ``exported/`` in the compilation cache's folder; None when that cache is
    disabled (JAXSF_JAX_CACHE_DIR empty)."""
    d = _cache_dir()
    return os.path.join(d, "exported") if d else None


def main(argv=None):
    args = _parse(sys.argv[1:] if argv is None else argv)
    from jaxsf import runtime

    # One XLA CPU device per core, so a one-process CPU sweep shards its runs
    # over every core (a worker's environment already names one device);
    # the persistent compilation cache (JAXSF_JAX_CACHE_DIR, default
    # ~/.cache/jaxsf/jax; empty disables), beside which the traced programs
    # are kept (program_cache_dir).
    runtime.setup(cpu_devices=os.cpu_count() or 1, compile_cache=_cache_dir())
    try:
        if args.worker:
            return worker_main(args)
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
            one_sweep(args, cfg, sweep, args.out)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    t = time.time()
    rc = main()
    print(f"total {time.time() - t:.1f} s")
    sys.exit(rc)
