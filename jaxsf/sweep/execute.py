"""The sweep: every run of a :class:`jaxsf.SweepConfig` in one call, resumable.

Recipe (:func:`run_sweep`)::

    done    = store.load(keys)                    # finished runs are never recomputed
    groups  = plan(sweep, cfg, vmap)              # jaxsf.sweep.plan: programs and their runs
    runs    = build_runs(group, cfg)              # stacked RunParams per program
    states, advance = _programs(groups, runs)     # one start + one advance program each
    resume from the checkpoint, then per chunk of control steps:
        states, logs = advance(runs, states)      # progress bar + atomic checkpoint
    write one record and one trace per run        # jaxsf.sweep.store

Inside a program the runs are vmapped (``vmap=True``, accelerators: every
run's solver loop in one vectorised kernel sequence) or mapped one after
another with ``lax.map`` (CPUs: a vmapped solver loop runs until its slowest
run converges, and small batched ops vectorise poorly there); see
:func:`batched`.  Each batch is split over ``jax.devices()`` with
``shard_map``: every device runs its own runs and its own solver loops, so
results do not depend on how the runs are split.  Several processes can
share one output folder, each running some of the tasks
(:func:`jaxsf.sweep.plan.sweep_tasks`) with its own checkpoint.
"""
from __future__ import annotations

import functools
import os
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Dict, List, NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsf.config import ExperimentConfig, SweepConfig, replica_offset
from jaxsf.loop import closed_loop as sim
from jaxsf.mpc import solver
from jaxsf.surface import models as models_mod
from jaxsf.surface.spline import make_bspline, surface_frame
from jaxsf.sweep.plan import Group, all_keys, plan, sensor_name
from jaxsf.sweep.programs import cached_program
from jaxsf.sweep.store import (RunStore, config_fingerprint, peek_checkpoint, resume_checkpoint, run_record,
                               save_checkpoint, sweep_fingerprint)


def default_vmap() -> bool:
    """Whether a program vmaps its runs: on accelerators yes, on CPUs no
    (run by run there)."""
    return jax.default_backend() != "cpu"


def on_host():
    """Context in which eager JAX ops and jit calls run on the CPU: small
    host-side work (building runs, summaries, figures) that on a GPU would
    be many tiny kernels, each compiled on its own."""
    return jax.default_device(jax.devices("cpu")[0])


def build_runs(group: Group, cfg: ExperimentConfig, n_pad_to: int | None = None,
               seeds: Tuple[int, ...] | None = None) -> sim.RunParams:
    """Stacked RunParams of a group, padded (by repeating the last run) to a
    multiple of ``n_pad_to`` (default: the device count) so the batch splits
    evenly.  With an MJX ray sensor each run gets the index of its surface
    in ``seeds`` (the scene's order)."""
    ray = group.static.sensor != "exact"
    if ray and seeds is None:
        raise ValueError("build_runs needs the scene's seeds for an mjx_ray sensor")
    mixed = group.static.kind == models_mod.MIXED
    # Built eagerly on the CPU and moved to the default device once: on a GPU
    # the hundreds of small eager ops per run would each compile and run as
    # their own kernel, and this way every backend runs on the same surfaces
    # to the bit.
    with on_host():
        frame = surface_frame(cfg.surface)
        runs = [sim.make_run(make_bspline(k.seed, cfg.surface), frame, cfg, k.horizon, seed=k.seed,
                             sensor=jnp.asarray(list(seeds).index(k.seed)) if ray else None,
                             model=k.model if mixed else None, q0_offset=replica_offset(k.seed, k.replica))
                for k in group.keys]
        mult = n_pad_to or len(jax.devices())
        while len(runs) % mult:
            runs.append(runs[-1])
        stacked = jax.tree.map(lambda *a: np.stack(a), *runs)
    return jax.device_put(stacked)


def _sharded(fn):
    """Apply a batched fn over the leading axis, split across all devices."""
    devs = jax.devices()
    if len(devs) == 1:
        return fn
    mesh = jax.sharding.Mesh(np.array(devs), ("runs",))
    spec = jax.sharding.PartitionSpec("runs")
    return jax.shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)


def batched(fn, vmap: bool):
    """Batch an unbatched ``fn`` over the leading axis of every argument:
    one ``vmap`` over the whole batch, or ``lax.map``, one run after another,
    each the unbatched program."""
    if vmap:
        return jax.vmap(fn)
    return lambda *xs: jax.lax.map(lambda a: fn(*a), xs)


@functools.lru_cache(maxsize=16)
def _init_one(static: sim.LoopStatic):
    """jitted unbatched loop_init of one run, for a static whose horizon is 1
    (loop_init depends on the horizon only through the cold MPC start)."""
    return jax.jit(lambda r: sim.loop_init(static, r))


@functools.lru_cache(maxsize=16)
def make_init(groups: Tuple[Group, ...], vmap: bool):
    """(runs per group) -> (LoopState per group).

    Vmapped: one jitted program.  Run by run: one unbatched jitted program
    per model kind, configuration and plant that serves every horizon and
    batch size (a start is a few ms; per-run calls cost less than a compile
    per horizon bucket would).
    """
    statics = tuple(g.static for g in groups)
    if vmap:
        def init(runs):
            return tuple(_sharded(batched(lambda r, st=st: sim.loop_init(st, r), True))(rs)
                         for st, rs in zip(statics, runs))

        return jax.jit(init)

    def init_mapped(runs):
        out = []
        for st, rs in zip(statics, runs):
            f = _init_one(st._replace(horizon=1))
            n = jax.tree.leaves(rs)[0].shape[0]
            ss = [f(jax.tree.map(lambda a, i=i: a[i], rs)) for i in range(n)]
            ss = [s._replace(sol=solver.cold_solution(st.horizon)) for s in ss]
            out.append(jax.tree.map(lambda *a: jnp.stack(a), *ss))
        return tuple(out)

    return init_mapped


@functools.lru_cache(maxsize=16)
def make_advance(groups: Tuple[Group, ...], n_steps: int, vmap: bool):
    """jitted (runs, states) -> (states, logs): ``n_steps`` control steps of
    every run of every group; the logs stack the steps on axis 1, after the
    run axis."""
    statics = tuple(g.static for g in groups)

    def advance(runs, states):
        out = [_sharded(batched(lambda r, s, st=st: sim.loop_advance(st, r, s, n_steps), vmap))(rs, ss)
               for st, rs, ss in zip(statics, runs, states)]
        return tuple(o[0] for o in out), tuple(o[1] for o in out)

    return jax.jit(advance)


@functools.partial(jax.jit, static_argnums=1)
def _summarize_batch(logs, follow_step: int):
    return jax.vmap(lambda lg: sim.summarize(lg, follow_step))(logs)


def summarize_on_host(logs, follow_step: int) -> sim.RunSummary:
    """:func:`jaxsf.loop.closed_loop.summarize` of every run of a batch of
    host (numpy) logs with a leading run axis, as one jitted call on the CPU
    (on a GPU, run by run, each summary would be ~10 eager device ops with
    their transfers).  Returns a RunSummary of numpy arrays, run axis first."""
    with on_host():
        return jax.tree.map(np.asarray, _summarize_batch(logs, follow_step))


class SweepResult(NamedTuple):
    records: List[Dict]  # one per finished run, in all_keys order (model, horizon, seed, replica)
    computed: int  # runs computed in this call (the rest came from the store)
    wall_s: float  # wall time of this call's computation (compile included)
    compile_s: float  # time of the first (compiling) chunk
    problems: List[str]  # store/checkpoint files that were rejected, program-cache notes
    records_s: float = 0.0  # of wall_s: summarising and writing the records and traces at the end
    # Wall time from one chunk's completion to the next's, chunks 2.. (the
    # first is in compile_s): the device's time per chunk unless the host's
    # copying and checkpointing falls behind it.
    chunk_s: Tuple[float, ...] = ()
    resumed_from: int = 0  # control steps restored from the checkpoint (0: started from the start)
    chunks: int = 0  # chunks of control steps computed in this call


class _Progress(NamedTuple):
    """Where the chunk loop stands: loop states, host logs so far, steps done."""

    states: tuple
    logs: Optional[tuple]
    steps_done: int


def run_sweep(sweep: SweepConfig, cfg: ExperimentConfig, out_dir: str, *, vmap: bool | None = None,
              chunk_steps: int = 50, plant: str = "double_integrator", sensor: str = "exact",
              progress: bool = True, save_traces: bool = True, max_chunks: int | None = None,
              checkpoint: str = "checkpoint.npz", program_cache: str | None = None,
              timed: bool | None = None) -> SweepResult:
    """Run every run of ``sweep`` not already finished under ``out_dir``.

    All unfinished runs advance together, ``chunk_steps`` control steps per
    call (the largest divisor of the run length not above it); after every
    chunk the loop states and logs so far are saved atomically to
    ``out_dir/checkpoint`` (worker processes sharing an ``out_dir`` each use
    their own), so a killed sweep resumes where it stopped, and finished
    runs are stored one file each under ``out_dir/runs``.  ``max_chunks``
    stops after that many chunks, as an interruption would (the records of
    unfinished runs are then absent).

    ``vmap``: the layout (:mod:`jaxsf.sweep.plan`); None: :func:`default_vmap`.
    ``program_cache``: folder of exported (traced) programs,
    :func:`jaxsf.sweep.programs.cached_program`; None: trace every time.
    ``timed``: log the single-instance estimator and MPC times of every step
    (records' ``est_ms``/``mpc_ms``); None: when the runs go one by one,
    where a step's time is one run's.
    """
    if not isinstance(chunk_steps, int) or isinstance(chunk_steps, bool) or chunk_steps < 1:
        raise ValueError(f"chunk_steps must be a positive integer, got {chunk_steps!r}")
    vmap = default_vmap() if vmap is None else vmap
    timed = not vmap if timed is None else timed
    for name, v in (("vmap", vmap), ("timed", timed)):
        if not isinstance(v, bool):
            raise ValueError(f"{name} must be True, False or None, got {v!r}")
    n_steps = cfg.sim.n_steps
    chunk = max(c for c in range(1, min(chunk_steps, n_steps) + 1) if n_steps % c == 0)
    t0 = time.perf_counter()
    fp = sweep_fingerprint(cfg, plant, sensor)
    store = RunStore(out_dir, fp)
    keys = all_keys(sweep)
    done = {k: rec for k in keys if (rec := store.load(k)) is not None}
    if len(done) == len(keys):
        return SweepResult([done[k] for k in keys], 0, time.perf_counter() - t0, 0.0, store.problems)
    groups = tuple(plan(sweep, cfg, vmap, plant, exclude=list(done), sensor=sensor_name(sensor, sweep, cfg),
                        timed=timed))
    runs = tuple(build_runs(g, cfg, seeds=sweep.seeds) for g in groups)
    ck_path = os.path.join(out_dir, checkpoint)
    ck_fp = config_fingerprint(cfg, plant, repr([g.keys for g in groups]) + f"chunk{chunk}vmap{vmap}")
    t_c = time.perf_counter()
    states, advance, logs_shape = _programs(groups, runs, chunk, vmap, program_cache, store.problems)
    start = _resume(ck_path, ck_fp, _Progress(states, None, 0), logs_shape, n_steps, store.problems)
    n_todo = (n_steps - start.steps_done) // chunk
    if max_chunks is not None:
        n_todo = min(n_todo, max_chunks)
    bar = _bar(progress, n_steps, start.steps_done, sum(len(g.keys) for g in groups))
    end, compile_s, chunk_s = _advance_chunks(advance, runs, start, n_todo, chunk, n_steps, t_c,
                                              lambda p: save_checkpoint(ck_path, ck_fp, p.steps_done,
                                                                        (p.states, p.logs)), bar)
    bar.close()
    if end.steps_done < n_steps:  # stopped by max_chunks: the checkpoint holds the rest
        return SweepResult([done[k] for k in keys if k in done], 0, time.perf_counter() - t0, compile_s,
                           store.problems, 0.0, chunk_s, start.steps_done, n_todo)
    t_rec = time.perf_counter()
    done.update(_write_records(store, groups, end, cfg.sim.follow_step, fp, save_traces))
    if os.path.exists(ck_path):
        os.unlink(ck_path)
    return SweepResult([done[k] for k in keys], sum(len(g.keys) for g in groups), time.perf_counter() - t0,
                       compile_s, store.problems, time.perf_counter() - t_rec, chunk_s, start.steps_done, n_todo)


def _bar(progress: bool, n_steps: int, initial: int, n_runs: int):
    from tqdm.auto import tqdm

    return tqdm(total=n_steps, initial=initial, desc=f"sweep ({n_runs} runs)", unit="step", disable=not progress)


def _resume(path: str, fp: str, fresh: _Progress, logs_shape, n_steps: int, problems: List[str]) -> _Progress:
    """The checkpoint's progress where it belongs to this sweep, else ``fresh``."""
    meta = peek_checkpoint(path)
    if meta is None:
        return fresh
    sd = meta.get("steps_done")
    if meta.get("fingerprint") == fp and type(sd) is int and 0 < sd < n_steps:
        steps, tree, msg = resume_checkpoint(path, fp, fresh.states, logs_shape, sd)
        if tree is not None:
            return _Progress(tree[0], tree[1], steps)
        problems.append(msg)
    else:
        problems.append(f"{path}: checkpoint from another sweep or unreadable; starting over")
    return fresh


def _advance_chunks(advance, runs, p: _Progress, n_todo: int, chunk: int, n_steps: int, t_c: float, save, bar):
    """Run ``n_todo`` chunks from ``p``, saving each but the last with
    ``save``: (progress, time to the first chunk's end, later chunks' times).

    Chunk k + 1 is dispatched before chunk k's logs are copied and
    checkpointed (JAX dispatches asynchronously), so the host's work
    overlaps the device's."""
    compile_s, chunk_s, t_last = 0.0, [], t_c
    pending = advance(runs, p.states) if n_todo else None
    for i in range(n_todo):
        states, new_logs = pending
        jax.block_until_ready(new_logs)
        t_done = time.perf_counter()
        if i == 0:
            compile_s = t_done - t_c
        else:
            chunk_s.append(t_done - t_last)
        t_last = t_done
        if i + 1 < n_todo:
            pending = advance(runs, states)
        new_logs = jax.tree.map(np.asarray, new_logs)
        logs = new_logs if p.logs is None else jax.tree.map(lambda a, b: np.concatenate([a, b], axis=1), p.logs,
                                                             new_logs)
        p = _Progress(states, logs, p.steps_done + chunk)
        if p.steps_done < n_steps:
            save(p)
        bar.update(chunk)
    return p, compile_s, tuple(chunk_s)


def run_extras(log, ik_residual) -> Dict:
    """Record fields beside the summary, from one run's host log (steps on
    axis 0) and its start pose's IK residual: ``blind_steps``, the steps
    whose scan had no laser point (the surface out of the laser's range),
    and ``ik_residual``, the max-norm pose residual of the start pose [m,
    rad] (docs/scenario.md, "Closed loop": far above round-off, the run did
    not start on the surface)."""
    return {"blind_steps": int(np.sum(np.asarray(log.n_valid) == 0)), "ik_residual": float(ik_residual)}


def _write_records(store: RunStore, groups, end: _Progress, follow_step: int, fp: str, save_traces: bool) -> Dict:
    """Summarise and store every run of ``end`` (final states, whole logs);
    returns {key: record}.

    Threads: each file is written and fsync'ed on its own, which waits on
    the disk, not the GIL.  A run's trace is written before its record: a
    record on disk means its run is finished."""
    def write(k, rec, log_i):
        if log_i is not None:
            store.save_trace(k, log_i)
        store.save(k, rec)

    out = {}
    with ThreadPoolExecutor(max_workers=8) as pool:
        writes = []
        for g, glog, gstate in zip(groups, end.logs, end.states):
            summaries = summarize_on_host(glog, follow_step)
            ik = np.asarray(gstate.ik_residual)
            for i, k in enumerate(g.keys):
                log_i = jax.tree.map(lambda a: a[i], glog)
                out[k] = run_record(k, jax.tree.map(lambda a: a[i], summaries), fp, run_extras(log_i, ik[i]))
                log_i = log_i if save_traces else None
                writes.append(pool.submit(write, k, out[k], log_i))
        for w in writes:
            w.result()  # a failed write raises here, after the others finished
    return out


def _programs(groups: Tuple[Group, ...], runs, chunk: int, vmap: bool, program_cache: str | None,
              problems: List[str]):
    """One start and one advance program per group, each jitted on its own:
    (initial states per group, advance(runs, states) -> (states, logs) over
    all groups, shapes of one chunk's logs).  Notes of the program cache go
    to ``problems``.

    Groups are independent, so separate programs give the same results as
    one holding all of them, without one large module to compile (XLA:CPU
    warns of a very slow compile for a module of every horizon).
    Compilation happens at each program's first call.  ``program_cache``:
    a folder of exported programs (traced once, later loaded instead of
    traced); the start programs go through it where they are one program
    (vmapped).  A timed loop holds host callbacks, which ``jax.export``
    refuses: it is traced as usual.
    """
    def program(fn, args, name, g, cache):
        p = cached_program(fn, args, name, repr((g.static, chunk, vmap)), cache)
        problems.extend([p.problem] if p.problem else [])
        return p

    # The programs read only a group's static, so they are made for the
    # static alone: every sweep with the same static (another seed set, or a
    # configuration that differs only in data, jaxsf.sweep.plan.program_config)
    # reuses the same lru-cached jitted functions, traced and compiled once.
    shape = [Group(g.static, ()) for g in groups]
    inits = [program(make_init((p,), True), ((r,),), "init", g, program_cache).call if vmap
             else make_init((p,), False) for p, g, r in zip(shape, groups, runs)]
    states = tuple(f((r,))[0] for f, r in zip(inits, runs))
    advs = [program(make_advance((p,), chunk, vmap), ((r,), (s,)), "advance", g,
                    None if g.static.timed else program_cache)
            for p, g, r, s in zip(shape, groups, runs, states)]
    logs_shape = tuple(p.out_shapes[1][0] for p in advs)
    calls = [p.call for p in advs]

    def advance(runs, states):
        out = [f((r,), (s,)) for f, r, s in zip(calls, runs, states)]
        return tuple(o[0][0] for o in out), tuple(o[1][0] for o in out)

    jax.block_until_ready(states)
    return states, advance, logs_shape
