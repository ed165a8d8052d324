"""Where a sweep step's time goes on an accelerator (or a CPU).

``python -m sims.profile_gpu PART [--kkt-solver K] [--ls-batch K] [--models M ...] [--run-by-run] [--seeds S ...] [--out DIR]``

Parts (several may be given; each prints lines tagged with its name):

* ``fused``: the fused Riccati kernel (``kkt_solver="fused"``) on the
  sweep's batch (B = 270 problems, N = 50): its largest relative difference
  from ``riccati_solve`` and its median time per Triton warp count (1, 2, 4,
  8), then padded against ragged (``n_active``) on the sweep's horizon mix.
* ``tasks``: the fused task-derivative kernel (jaxsf.mpc.fused_tasks) on
  the sweep's batch (B = 270 problems of all three models, N = 50): its
  largest difference from XLA's ``stage_derivatives`` relative to each
  output's largest entry, both median times and both compilation times, per
  block size and warp count, for the errors alone and for the whole
  derivatives.
* ``flops``: the floating-point operations of one interior-point iteration
  of one N = 50 problem at its least work (the derivatives, one QP solve,
  the errors of one line-search trip of ``--ls-batch`` trials and at the
  iterate), per model, by XLA's cost analysis of the XLA forms
  (:func:`iteration_flops`); ``trace`` divides the batch's by its device
  time, a roofline-style rate to set against the card's FP64 peak.
* ``loop``: one padded program per model (vmapped, the GPU
  sweep's program), 25 closed-loop steps after a compiling 25: ms per step,
  interior-point iterations per step (the vmapped loop runs the *largest*
  count of its batch), ms per such iteration, and the sequential depth of
  those steps (:func:`sequential_depth`): lockstep against each run alone.
* ``trace``: a ``jax.profiler`` trace of 5 steps of the first model's padded
  program; device kernel time summed by kernel name (:func:`aggregate_trace`)
  against the wall time, i.e. whether the step is bound by kernel time or by
  the host (launches, loop predicates).  The profiler's own overhead inflates
  the wall time, not the kernel times.  The same events summed by pipeline
  stage (:func:`aggregate_scopes`): the ``jax.named_scope("sf_...")`` labels
  of jaxsf.loop.closed_loop's loop step (sensor, estimate, mpc, plant) and, inside
  the interior-point iteration of jaxsf.mpc.solver.solve, ip_qp (QP data),
  ip_riccati (the QP's factorisation and solve, every inertia-correction
  try), ip_derivatives (task errors, Jacobians and curvature, also those
  of the line search's trials), ip_line_search, ip_update; per stage its time, its
  events and events per iteration (launches are what a GPU step pays for);
  leaf events only, so a CPU trace's control-flow thunks are not counted
  twice.  ``--run-by-run`` profiles the CPU sweep's run-by-run form (its trace
  holds every run's events: limit it with ``--seeds``).
"""
from __future__ import annotations

import argparse
import dataclasses
import glob
import gzip
import json
import os
import re
import time
from typing import Dict

import numpy as np

from sims.common import KKT_CHOICES, kkt_solver
from sims.flops import flops, iteration_flops, task_batch

PARTS = ("fused", "tasks", "flops", "loop", "trace")


def read_trace(path: str) -> list:
    """The events of a Chrome/Perfetto trace JSON (``.gz`` or plain)."""
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        data = json.load(f)
    return data["traceEvents"] if isinstance(data, dict) else data


def _names(events):
    """({pid: process name}, {(pid, tid): thread name}) of a trace's metadata events."""
    pname, tname = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            pname[e["pid"]] = e["args"]["name"]
        elif e.get("ph") == "M" and e.get("name") == "thread_name":
            tname[(e["pid"], e["tid"])] = e["args"]["name"]
    return pname, tname


def aggregate_trace(trace, device_tag: str = "/device:") -> Dict:
    """Sum the complete ("X") events of a trace (a path, or the events of
    :func:`read_trace`) by process/thread and, for processes whose name
    contains ``device_tag``, by event name.

    Returns {"threads": [(process, thread, events, busy_us)], "kernels":
    [(name, count, total_us)] (largest first), "device_events": int,
    "device_busy_us": float}.  Busy time is the sum of durations (kernels on
    one stream do not overlap, so on one stream it is the busy time).
    """
    events = read_trace(trace) if isinstance(trace, str) else trace
    pname, tname = _names(events)
    threads, kernels = {}, {}
    for e in events:
        if e.get("ph") != "X":
            continue
        p = pname.get(e["pid"], str(e["pid"]))
        t = tname.get((e["pid"], e.get("tid")), str(e.get("tid")))
        dur = float(e.get("dur", 0.0))
        acc = threads.setdefault((p, t), [0, 0.0])
        acc[0] += 1
        acc[1] += dur
        if device_tag in p:
            k = kernels.setdefault(e["name"], [0, 0.0])
            k[0] += 1
            k[1] += dur
    return dict(
        threads=sorted(((p, t, c, d) for (p, t), (c, d) in threads.items()), key=lambda r: -r[3]),
        kernels=sorted(((n, c, d) for n, (c, d) in kernels.items()), key=lambda r: -r[2]),
        device_events=sum(c for c, _ in kernels.values()),
        device_busy_us=sum(d for _, d in kernels.values()),
    )


# An HLO instruction with its op_name metadata, in a compiled module's text.
_HLO_INSTR = re.compile(r'^\s*(?:ROOT\s+)?%?([\w.\-]+) = (?:.*?metadata=\{[^}]*?op_name="([^"]*)")?')


def _kernel_key(name: str) -> str:
    # XLA:GPU names a fusion's kernel after the instruction with '.' -> '_'.
    return re.sub(r"[^\w]", "_", name)


def hlo_scopes(hlo_text: str, prefix: str = "sf_") -> Dict[str, str]:
    """Instruction name (kernel-name spelling) -> its innermost named scope
    starting with ``prefix`` ('' where none or no metadata), from a compiled module's text
    (``jit(f).lower(...).compile().as_text()``).

    The stages of a sweep step are labelled with ``jax.named_scope("sf_...")``
    (jaxsf.loop.closed_loop.loop_step, jaxsf.mpc.solver.solve); a fusion carries the
    op_name of its root, so a fusion of ops of two stages counts to one.
    """
    out = {}
    for line in hlo_text.splitlines():
        m = _HLO_INSTR.match(line)
        if m:
            tags = [c for c in (m.group(2) or "").split("/") if c.startswith(prefix)]
            out[_kernel_key(m.group(1))] = tags[-1] if tags else ""
    return out


def aggregate_scopes(trace, scopes: Dict[str, str], device_tag: str = "/device:") -> Dict[str, list]:
    """Sum a trace's (a path, or the events of :func:`read_trace`) complete
    events by named scope: {scope: [events, us]}.

    An event is matched to an instruction by its ``hlo_op`` argument, else
    (device events only) by its name.  Device events are counted where the
    trace has any, otherwise (a CPU backend) every event with an ``hlo_op``.
    On a CPU only leaf events count (an event spanning the next one on its
    thread, a control-flow thunk, is its children's sum); a GPU's kernel
    events do not nest, but they may overlap (kernels of a command buffer
    run concurrently), so all count there.
    Scope '' is an instruction outside every sf_ scope, '(unmatched)' an
    event matching no instruction of the module (a library kernel whose
    event names no ``hlo_op``, another module).
    """
    events = read_trace(trace) if isinstance(trace, str) else trace
    pname, _ = _names(events)
    dev = {pid for pid, n in pname.items() if device_tag in n}
    has_dev = any(e.get("ph") == "X" and e.get("pid") in dev for e in events)
    # The events that count, with the instruction they match.
    picked: Dict[tuple, list] = {}
    for e in events:
        if e.get("ph") != "X":
            continue
        op = (e.get("args") or {}).get("hlo_op")
        if has_dev:
            if e.get("pid") not in dev:
                continue
            key = op or e["name"]
        elif op:
            key = op
        else:
            continue
        picked.setdefault((e.get("pid"), e.get("tid")), []).append((e, key))
    acc: Dict[str, list] = {}
    for evs in picked.values():
        # Only leaves: on a CPU a control-flow thunk's event (while, the
        # lax.map of runs) spans its body's events on the same thread.
        evs.sort(key=lambda ek: (float(ek[0].get("ts", 0.0)), -float(ek[0].get("dur", 0.0))))
        for i, (e, key) in enumerate(evs):
            end = float(e.get("ts", 0.0)) + float(e.get("dur", 0.0))
            if not has_dev and i + 1 < len(evs) and float(evs[i + 1][0].get("ts", 0.0)) < end:
                continue
            scope = scopes.get(_kernel_key(key), "(unmatched)")
            a = acc.setdefault(scope, [0, 0.0])
            a[0] += 1
            a[1] += float(e.get("dur", 0.0))
    return acc


def _median_ms(f, *args, repeats: int = 10) -> float:
    import jax

    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def fused(batch: int = 270, N: int = 50):
    """The fused Riccati kernel (jaxsf.mpc.fused) against riccati_solve:
    largest relative difference of the step on fresh random SPD problems,
    and the median time of a batched call per Triton warp count."""
    import jax
    import jax.numpy as jnp

    from jaxsf.mpc import riccati
    from jaxsf.mpc.fused import riccati_solve_fused

    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(1), 4)
    Q = jax.random.normal(k1, (batch, N, 12, 12))
    Q = Q @ jnp.swapaxes(Q, -1, -2) / 12 + 0.1 * jnp.eye(12)
    q, r = jax.random.normal(k2, (batch, N, 12)), jax.random.normal(k4, (batch, N, 6))
    R = 0.5 + jax.random.uniform(k3, (batch, N, 6))
    ref = jax.jit(jax.vmap(lambda *a: riccati.riccati_solve(0.01, *a)))(Q, q, R, r)
    from jaxsf.config import SweepConfig

    # The sweep's batch: 30 problems of each of its 9 horizons, padded to N
    # (as jaxsf.mpc.solver pads), swept padded and ragged (n_active).
    hs = SweepConfig().horizons
    n_act = jnp.asarray([hs[i % len(hs)] for i in range(batch)])
    act = (jnp.arange(N)[None, :] < n_act[:, None])
    Qm, qm = jnp.where(act[..., None, None], Q, 0.0), jnp.where(act[..., None], q, 0.0)
    Rm, rm = jnp.where(act[..., None], R, 1.0), jnp.where(act[..., None], r, 0.0)
    line = f"fused B={batch} N={N}:"
    best = (float("inf"), None)
    for w in (1, 2, 4, 8):
        f = jax.jit(jax.vmap(lambda *a, w=w: riccati_solve_fused(0.01, *a, num_warps=w)))
        try:
            got = f(Q, q, R, r)
            err = max(float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(a))) for a, b in zip(ref, got))
            ms = _median_ms(f, Q, q, R, r)
            line += f" warps {w} {ms:.3f} ms (rel diff {err:.1e});"
            if err <= 1e-10:
                best = min(best, (ms, w))
        except Exception as exc:  # a Triton lowering failure is a result here, not a crash
            line += f" warps {w} failed: {type(exc).__name__}: {str(exc)[:300]};"
    print(line, flush=True)
    print(f"fused best_warps {best[1]}", flush=True)
    w = best[1] or 2
    fp = jax.jit(jax.vmap(lambda *a, w=w: riccati_solve_fused(0.01, *a, num_warps=w)))
    fr = jax.jit(jax.vmap(lambda *a, w=w: riccati_solve_fused(0.01, *a[:4], num_warps=w, n_active=a[4])))
    try:
        same = all(bool(jnp.all(a == b)) for a, b in zip(fp(Qm, qm, Rm, rm), fr(Qm, qm, Rm, rm, n_act)))
        print(f"fused horizons {hs} x {batch // len(hs)}, warps {w}: padded "
              f"{_median_ms(fp, Qm, qm, Rm, rm):.3f} ms; ragged {_median_ms(fr, Qm, qm, Rm, rm, n_act):.3f} ms; "
              f"bitwise equal {same}", flush=True)
    except Exception as exc:  # noqa: BLE001
        print(f"fused ragged failed: {type(exc).__name__}: {str(exc)[:300]}", flush=True)


def tasks_kernel(batch: int = 270, N: int = 50, blocks=(16, 32, 64), warps=(1, 2, 4)):
    """The fused task-derivative kernel against XLA's stage_derivatives on
    the sweep's batch: per output set, block size and warp count a line with
    the compilation time, the median time and the largest difference
    relative to each output's largest entry, XLA's beside it."""
    import jax
    import jax.numpy as jnp

    from jaxsf.mpc import ocp
    from jaxsf.mpc.fused_tasks import stage_derivatives_fused

    cfg, data, X = task_batch(batch, N)
    st = ocp.OCPStatic("mixed", N, cfg.sim.dt, cfg.robot, cfg.tool)

    def compiled(fn):
        t0 = time.perf_counter()
        c = jax.jit(jax.vmap(fn)).lower(data, X).compile()
        return c, time.perf_counter() - t0

    for outputs in ("e", "ejs"):
        def xla(d, x, outputs=outputs):
            if outputs == "e":
                return (ocp.stage_errors(st, d, x),)
            return ocp.stage_derivatives(st, d, x)

        fx, tx = compiled(xla)
        ref = fx(data, X)
        base = f"XLA {_median_ms(fx, data, X):.3f} ms, compiled in {tx:.1f} s"
        for block in blocks:
            for w in warps:
                def fz(d, x, block=block, w=w, outputs=outputs):
                    out = stage_derivatives_fused("mixed", d.surf, d.frame, d.task, d.mask, x, cfg.robot, cfg.tool,
                                                  outputs=outputs, block=block, num_warps=w)
                    return (out,) if outputs == "e" else out

                head = f"tasks {outputs} B={batch} N={N} block {block} warps {w}:"
                try:
                    f, tc = compiled(fz)
                    got = f(data, X)
                    err = max(float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(a))) for a, b in zip(ref, got))
                    print(f"{head} {_median_ms(f, data, X):.3f} ms, compiled in {tc:.1f} s (rel diff {err:.1e});"
                          f" {base}", flush=True)
                except Exception as exc:  # a Triton lowering failure is a result here, not a crash
                    print(f"{head} failed: {type(exc).__name__}: {str(exc)[:400]}", flush=True)
                    return


def _group_program(model: str, mpc: Dict, chunk: int, steps: int, vmap: bool = True, seeds=None):
    from jaxsf import config
    from jaxsf import sweep as sw

    cfg0 = config.default_config()
    cfg = cfg0.replace(mpc=dataclasses.replace(cfg0.mpc, **mpc),
                       sim=dataclasses.replace(cfg0.sim, duration=steps * cfg0.sim.dt, follow_start=0.0))
    # "mixed": the GPU sweep's program, all three models in one padded batch.
    models = tuple(config.MODEL_KINDS) if model == "mixed" else (model,)
    sweep = config.SweepConfig(models=models, **({} if seeds is None else {"seeds": tuple(seeds)}))
    (g,) = sw.plan(sweep, cfg, True)
    runs = sw.build_runs(g, cfg)
    return runs, sw.make_init((g,), vmap)((runs,)), sw.make_advance((g,), chunk, vmap)


def _label(mpc: Dict) -> str:
    return f"{mpc['kkt_solver']} ls{mpc.get('ls_batch', 1)}"


def sequential_depth(iterations) -> Dict[str, float]:
    """The interior-point iterations a batch's steps run one after another.

    ``iterations``: (runs, steps) integer counts, each run's per control step.
    ``lockstep``: the sum over steps of the batch's largest count (the vmapped
    loop waits for its slowest problem every step); ``slowest_run`` and
    ``median_run``: the largest and median per-run sums, the depth if every run
    advanced its own closed loop (one run per thread block); ``ratio``:
    lockstep over slowest_run."""
    it = np.asarray(iterations)
    if it.ndim != 2 or it.shape[0] < 1 or it.shape[1] < 1:
        raise ValueError(f"iterations must be a (runs, steps) array with both >= 1, got shape {it.shape}")
    lockstep = float(it.max(axis=0).sum())
    per_run = it.sum(axis=1)
    return {"lockstep": lockstep, "slowest_run": float(per_run.max()), "median_run": float(np.median(per_run)),
            "ratio": lockstep / max(float(per_run.max()), 1.0)}


def loop(models, mpc: Dict, chunk: int = 25, vmap: bool = True, seeds=None):
    """``mpc``: MPCConfig fields (kkt_solver, num_warps, ls_batch)."""
    import jax

    for model in models:
        runs, s, adv = _group_program(model, mpc, chunk, 2 * chunk, vmap, seeds)
        t0 = time.perf_counter()
        s, _ = jax.block_until_ready(adv((runs,), s))
        t_first = time.perf_counter() - t0
        t0 = time.perf_counter()
        s, logs = jax.block_until_ready(adv((runs,), s))
        t = time.perf_counter() - t0
        it = np.asarray(logs[0].mpc_iterations)  # (runs, steps)
        d = sequential_depth(it)
        mx = d["lockstep"]
        print(f"loop {_label(mpc)} {model}: {it.shape[0]} runs, compile + first {t_first:.1f} s; {1e3 * t / chunk:.2f} ms/step;"
              f" largest iterations/step {mx / chunk:.1f} (mean {it.mean():.1f}); {1e3 * t / mx:.3f} ms per iteration",
              flush=True)
        print(f"loop {_label(mpc)} {model}: sequential iterations over {chunk} steps: {d['lockstep']:.0f} in lockstep,"
              f" {d['slowest_run']:.0f} for the slowest run alone (median run {d['median_run']:.0f}),"
              f" ratio {d['ratio']:.2f}", flush=True)


def trace(model: str, mpc: Dict, out: str, steps: int = 5, top: int = 20, vmap: bool = True, seeds=None):
    import jax

    runs, s, adv = _group_program(model, mpc, steps, 2 * steps, vmap, seeds)
    # One compiled executable, run and read: its text maps kernels to stages.
    adv = adv.lower((runs,), s).compile()
    scopes = hlo_scopes(adv.as_text())
    s, _ = jax.block_until_ready(adv((runs,), s))
    d = os.path.join(out, f"trace_{model}_{mpc['kkt_solver']}")
    t0 = time.perf_counter()
    with jax.profiler.trace(d, create_perfetto_trace=True):
        s, logs = jax.block_until_ready(adv((runs,), s))
    wall = time.perf_counter() - t0
    files = sorted(glob.glob(os.path.join(d, "**", "*.trace.json.gz"), recursive=True))
    if not files:
        print(f"trace: no perfetto trace written under {d}")
        return
    events = read_trace(files[-1])  # read once, summed twice
    agg = aggregate_trace(events)
    # Vmapped every run does the batch's largest count; run by run, each its own.
    it = np.asarray(logs[0].mpc_iterations)
    mx = int(it.max(axis=0).sum() if vmap else it.sum())
    print(f"trace {model} {_label(mpc)}: {steps} steps, wall {1e3 * wall:.1f} ms (profiler on), iterations"
          f" ({'largest per step' if vmap else 'all runs'})"
          f" {mx}; device events {agg['device_events']}, device busy {agg['device_busy_us'] / 1e3:.1f} ms")
    kinds = [m for m in ("ground_truth", "quadratic", "rbfn") if model in (m, "mixed")]
    per = iteration_flops(ls_batch=mpc.get("ls_batch", 1))
    solves = it.shape[0] * mx if vmap else mx  # vmapped, every run does the largest count
    fl = solves * np.mean([per[k]["total"] for k in kinds])
    busy = agg["device_busy_us"] * 1e6  # us -> ps: flop / ps is TFLOP/s
    print(f"trace {model}: {fl / 1e9:.2f} GFLOP at least ({solves} problem-iterations, flops part), TFLOP/s"
          f" {fl / busy if busy else float('nan'):.3f} of device time, {fl / (wall * 1e12):.3f} of wall")
    for p, t, c, us in agg["threads"][:6]:
        print(f"trace thread {p[:30]:30s} {t[:45]:45s} {c:8d} events {us / 1e3:9.1f} ms")
    for name, c, us in agg["kernels"][:top]:
        print(f"trace kernel {us / 1e3:8.2f} ms {c:7d}x {name[:90]}")
    by_scope = aggregate_scopes(events, scopes)
    for scope, (c, us) in sorted(by_scope.items(), key=lambda kv: -kv[1][1]):
        print(f"trace scope {scope or '(no sf_ scope)':20s} {us / 1e3:9.2f} ms {c:8d} events"
              f" {c / max(mx, 1):7.1f} per iteration", flush=True)


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("parts", nargs="+", choices=PARTS)
    ap.add_argument("--kkt-solver", default="auto", choices=KKT_CHOICES,
                    help="QP linear solver of the loop/trace program; auto as the sweep's (sims.common.kkt_solver)")
    ap.add_argument("--models", nargs="+", default=["ground_truth", "quadratic", "rbfn"],
                    help="models of the loop/trace parts; 'mixed' = the sweep's one program of all models")
    ap.add_argument("--out", default="/tmp/jaxsf_profile", help="folder for the trace files")
    ap.add_argument("--num-warps", type=int, default=2, help="Triton warps per problem of the fused kernel")
    ap.add_argument("--ls-batch", type=int, default=1, help="Armijo trials side by side (MPCConfig.ls_batch)")
    ap.add_argument("--run-by-run", action="store_true",
                    help="the loop/trace program runs one run after another (the CPU sweep's form; its trace "
                         "records every run's events: limit --seeds) instead of vmapping them (the GPU sweep's)")
    ap.add_argument("--seeds", type=int, nargs="+", default=None, help="surface seeds of the program (default 0..9)")
    return ap.parse_args(argv)


def main(argv=None):
    from jaxsf import runtime

    runtime.setup()
    args = _parse(argv)
    import jax


    mpc = {"kkt_solver": kkt_solver(args.kkt_solver), "num_warps": args.num_warps, "ls_batch": args.ls_batch}

    print(f"device {jax.devices()[0].device_kind}, jax {jax.__version__}, XLA_FLAGS={os.environ.get('XLA_FLAGS')!r}")
    for part in args.parts:
        if part == "fused":
            fused()
        elif part == "tasks":
            tasks_kernel()
        elif part == "flops":
            flops(args.ls_batch)
        elif part == "loop":
            loop(args.models, mpc, vmap=not args.run_by_run, seeds=args.seeds)
        else:
            trace(args.models[0], mpc, args.out, vmap=not args.run_by_run, seeds=args.seeds)


if __name__ == "__main__":
    main()
