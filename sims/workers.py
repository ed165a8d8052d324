"""CPU worker processes for the sweep: one per core, each pinned to its core.

Why processes: much of a cold CPU sweep is XLA compilation, which holds the
GIL, so threads do not overlap it; processes compile and run on all cores.
Why pinned: XLA:CPU hands work between the threads of its pools, and a
process free to use every core runs the unbatched closed loop slower than
one held to its own (docs/benchmarks.md).

Each worker is a ``concurrent.futures.ProcessPoolExecutor`` of one process
(spawned, so it starts without the parent's JAX backend), set up by
:func:`_init_worker` before it imports JAX: pinned to its cores, one XLA CPU
device, killed by the kernel if the sweep process dies (``PR_SET_PDEATHSIG``,
so a killed sweep rerun never races orphaned workers over a checkpoint).
This process hands out the tasks (:func:`jaxsf.sweep.plan.sweep_tasks`):
whenever a worker is free, the task that keeps the predicted makespan
smallest (:func:`pick_task`), with the estimated costs scaled by the
measured/estimated time of the tasks finished so far.  Finished runs go to
the shared run store and each task keeps its own checkpoint, so an
interrupted sweep resumes with the same command.
"""
from __future__ import annotations

import itertools
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Dict, List, Sequence


def worker_cpus(i: int, n: int, cpus=None):
    """The cores worker ``i`` of ``n`` is pinned to: the cores this process
    may use (``cpus``, default ``os.sched_getaffinity(0)``), sorted, split
    into ``n`` contiguous groups whose sizes differ by at most one (more
    workers than cores: worker i gets core i mod count)."""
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


def pick_task(remaining: Dict[str, float], now: float, others_free: Sequence[float],
              max_search: int = 20000) -> str:
    """The task a worker that is free at ``now`` should take next.

    ``remaining``: name -> estimated duration of the tasks not yet taken;
    ``others_free``: when each other worker is predicted to be free (same
    time unit).  Returns the task whose choice now allows the smallest
    makespan when the rest are then split optimally over all workers (brute
    force over the assignments), ties broken longest first.  Where the
    search would exceed ``max_search`` assignments, the longest task (list
    scheduling, longest first).

    Why: with 5 tasks on 2 workers, longest-first puts the N = 50, N = 30
    and N <= 5 buckets on one worker where {50, 40} and {10-20, 30, <= 5}
    split evenly.  Deterministic.
    """
    if not remaining:
        raise ValueError("pick_task needs at least one remaining task")
    names = sorted(remaining, key=lambda n: (-remaining[n], n))
    n_workers = 1 + len(others_free)
    if n_workers ** (len(names) - 1) * len(names) > max_search:
        return names[0]
    base = [max(now, float(f)) for f in others_free]
    best, best_span = names[0], float("inf")
    for c in names:
        rest = [remaining[n] for n in names if n != c]
        span = float("inf")
        for assign in itertools.product(range(n_workers), repeat=len(rest)):
            loads = [now + remaining[c]] + base
            for w, d in zip(assign, rest):
                loads[w] += d
            span = min(span, max(loads))
        if span < best_span * (1.0 - 1e-12):
            best, best_span = c, span
    return best


def max_rss_mib() -> float:
    """Peak resident memory of this process [MiB]."""
    import resource

    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    return kb / (2**20 if sys.platform == "darwin" else 1024)


def _init_worker(cpus, compile_cache: str, parent: int) -> None:
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the sweep died before the line above
            os._exit(3)
    from jaxsf import runtime

    runtime.setup(cpu_devices=1, compile_cache=compile_cache, cpus=cpus)


def _run_task(task, cfg, out: str, checkpoint: str, kwargs: Dict) -> Dict:
    from jaxsf import runtime
    from jaxsf.sweep import run_sweep

    res = run_sweep(task, cfg, out, vmap=False, progress=False, checkpoint=checkpoint, **kwargs)
    return {"models": list(task.models), "horizons": list(task.horizons), "computed": res.computed,
            "wall_s": res.wall_s, "first_call_s": res.compile_s, "problems": res.problems,
            "pid": os.getpid(), "max_rss_mib": max_rss_mib(),
            "cpus": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_setaffinity") else None,
            "device_peak_bytes_in_use": runtime.device_memory().get("peak_bytes_in_use")}


def run_pool(tasks: List, cfg, out: str, n: int, *, pin: bool = True, compile_cache: str = "",
             progress: bool = True, count_done=None, n_runs: int = 0, **kwargs) -> List[Dict]:
    """Run ``tasks`` (SweepConfigs) in ``n`` worker processes, each with its
    own checkpoint under ``out``; ``kwargs`` go to
    :func:`jaxsf.sweep.run_sweep`.  ``count_done()``: finished runs, for the
    progress bar over ``n_runs``.  Returns one summary per task, in the
    order they finished.  A failed task raises once the running ones are
    done (their runs are kept)."""
    import multiprocessing

    from tqdm.auto import tqdm

    from jaxsf.sweep import task_cost, task_name

    ctx = multiprocessing.get_context("spawn")
    est_all = {task_name(t): task_cost(t, cfg.sim.n_steps) for t in tasks}
    est = dict(est_all)  # the tasks not yet handed out
    by_name = {task_name(t): t for t in tasks}
    pools = [ProcessPoolExecutor(1, mp_context=ctx, initializer=_init_worker,
                                 initargs=(worker_cpus(i, n) if pin and hasattr(os, "sched_setaffinity") else None,
                                           compile_cache, os.getpid())) for i in range(n)]
    running, free, summaries, failure = {}, list(range(n)), [], None
    bar = tqdm(total=n_runs, initial=count_done() if count_done else 0, desc=f"sweep ({n} workers)", unit="run",
               disable=not progress)
    try:
        while est or running:
            while free and est and failure is None:
                scale = _scale(summaries, est_all)
                now = time.time()
                others = [t0 + scale * c for (_, _, t0, c) in running.values()]
                others += [now] * (len(free) - 1)
                name = pick_task({k: scale * c for k, c in est.items()}, now, others)
                w = free.pop(0)
                fut = pools[w].submit(_run_task, by_name[name], cfg, out, f"checkpoint_{name}.npz", kwargs)
                running[fut] = (w, name, now, est.pop(name))
            if not running:
                break
            finished, _ = wait(running, timeout=2.0, return_when=FIRST_COMPLETED)
            if count_done:
                bar.update(count_done() - bar.n)
            for fut in finished:
                w, name, _, _ = running.pop(fut)
                free.append(w)
                try:
                    summaries.append({"task": name, "worker": w, **fut.result()})
                except Exception as exc:  # noqa: BLE001  (reported once the others finish)
                    failure = failure or RuntimeError(f"sweep task {name} failed in worker {w}: "
                                                      f"{type(exc).__name__}: {exc}; finished runs are kept, "
                                                      "rerun to resume")
                    est.clear()
    finally:
        bar.close()
        for p in pools:
            p.shutdown(wait=False, cancel_futures=True)
    if failure is not None:
        raise failure
    return summaries


def _scale(summaries: List[Dict], est_all: Dict[str, float]) -> float:
    """Measured over estimated time of the tasks finished so far (1 before any)."""
    if not summaries:
        return 1.0
    return sum(s["wall_s"] for s in summaries) / sum(est_all[s["task"]] for s in summaries)
