"""Tune the MPC weights (w_1..w_5, lambda) and the estimator's mu by gradient descent
through the closed loop, then compare with Table I on held-out surfaces.

    python -m sims.tune [--model rbfn] [--horizon 10] [--objective J|J_follow] [--iters K]
                        [--steps 600] [--seeds 100 ... 109] [--eval-seeds 0 ... 9]
                        [--eval-steps 600] [--lr 0.1] [--shrink 0.5] [--estimator-window W]
                        [--out DIR]

Tuning pays at short horizons, where the MPC is short-sighted (median J at
N = 5 is 16x that at N = 50): it buys long-horizon quality at a short
horizon's compute cost.  Adam with a backtracking step (:func:`jaxsf.tuning.tune`)
minimises the mean training objective; a step that does not lower it is
rejected and the step length shrunk, so the result is the best iterate.

Writes DIR/tuned_weights.json (see :func:`jaxsf.tuning.load_weights`),
DIR/tuning_curve.png (training objective per iteration and held-out J and
J_follow per accepted iterate), DIR/tuning_log.json (the full history) and
DIR/evaluation.json, and prints J and J_follow of the tuned and the Table I
weights on the held-out surfaces (per surface and mean).  Training uses seeds
100..109 and evaluation 0..9 by default (docs/scenario.md).  ``--steps``
shortens the training runs (the evaluation always runs ``--eval-steps``,
default the full 600).
"""
from __future__ import annotations

import argparse
import os
import resource
import sys

import numpy as np

from jaxsf import tuning
from jaxsf.config import MODEL_KINDS, ExperimentConfig
from sims.common import add_cpu_devices_option, add_solver_options, apply_solver_options, check_cpu_devices, setup_runtime


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m sims.tune", description=__doc__.split("\n")[0])
    p.add_argument("--model", default="rbfn", choices=MODEL_KINDS)
    p.add_argument("--horizon", type=int, default=10, help="MPC horizon N to tune for (default 10)")
    p.add_argument("--objective", default="J", choices=tuning.OBJECTIVES,
                   help="training objective: the whole run's J or J_follow (t >= 2 s)")
    p.add_argument("--iters", type=int, default=20, help="evaluations after the initial one (default 20)")
    p.add_argument("--steps", type=int, default=600, help="closed-loop steps of a training run")
    p.add_argument("--seeds", type=int, nargs="+", default=list(tuning.TRAIN_SEEDS))
    p.add_argument("--eval-seeds", type=int, nargs="*", default=list(tuning.EVAL_SEEDS))
    p.add_argument("--eval-steps", type=int, default=None, help="default: the full run (600)")
    p.add_argument("--lr", type=float, default=0.1, help="Adam step on the log-parameters (default 0.1)")
    p.add_argument("--shrink", type=float, default=0.5, help="step factor after a rejected step (default 0.5)")
    p.add_argument("--estimator-window", type=int, default=1,
                   help="estimator warm-start steps the gradient goes back through (1: cut at every step, "
                        "the default; 0: never cut, exact)")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="stop once this much wall time is spent (the iterations done are recorded)")
    add_solver_options(p)
    add_cpu_devices_option(p)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--out", default="out/tune")
    a = p.parse_args(argv)
    for name, lo in (("horizon", 1), ("iters", 0), ("steps", 1), ("estimator_window", 0)):
        if getattr(a, name) < lo:
            p.error(f"--{name.replace('_', '-')} must be an integer >= {lo}, got {getattr(a, name)}")
    if a.eval_steps is not None and a.eval_steps < 1:
        p.error(f"--eval-steps must be an integer >= 1, got {a.eval_steps}")
    if not (np.isfinite(a.lr) and a.lr > 0):
        p.error(f"--lr must be a finite number > 0, got {a.lr}")
    if not 0.0 < a.shrink < 1.0:
        p.error(f"--shrink must be in (0, 1), got {a.shrink}")
    check_cpu_devices(p, a, len(a.seeds), len(a.eval_seeds))
    if a.max_minutes is not None and not a.max_minutes > 0:
        p.error(f"--max-minutes must be > 0, got {a.max_minutes}")
    try:
        tuning.objective_start(ExperimentConfig(), a.objective, a.steps)
    except ValueError as e:
        p.error(f"--steps: {e}")
    return a


def plot_curve(history, path, title):
    """Training objective of every evaluation (rejected ones open) and held-out
    J and J_follow of the accepted iterates, each relative to Table I's."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    it = np.array([h["iter"] for h in history])
    J = np.array([h["J"] for h in history])
    acc = np.array([h["accepted"] for h in history])
    fig, ax = plt.subplots(figsize=(6.0, 3.8))
    best = np.minimum.accumulate(J)
    ax.step(it, best / J[0], where="post", color="C0", label="training objective, best so far")
    ax.plot(it[acc], J[acc] / J[0], "o", color="C0", ms=4, label="accepted step")
    ax.plot(it[~acc], J[~acc] / J[0], "o", mfc="none", color="C0", ms=4, label="rejected step (step shrunk)")
    held = [(h["iter"], h["held_out"]) for h in history if "held_out" in h]
    if held:
        hi = np.array([i for i, _ in held])
        for key, c in (("J", "C1"), ("J_follow", "C2")):
            v = np.array([np.mean(h[key]) for _, h in held])
            ax.plot(hi, v / v[0], "s--", color=c, ms=4, label=f"held-out mean {key}")
    ax.set_xlabel("iteration (one evaluation of objective and gradient)")
    ax.set_ylabel("relative to Table I")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path + ".tmp.png", dpi=120)
    plt.close(fig)
    os.replace(path + ".tmp.png", path)


def _device_peak() -> str:
    from jaxsf.runtime import device_memory

    peak = device_memory().get("peak_bytes_in_use")
    return "" if peak is None else f", peak device memory {peak / 2**20:.0f} MiB"


def held_out_table(seeds, base: dict, tuned: dict) -> str:
    """Per-seed J and J_follow of Table I and the tuned weights, and their ratios."""
    lines = [f"{'seed':>6} {'J Table I':>11} {'J tuned':>11} {'ratio':>7}   "
             f"{'Jf Table I':>11} {'Jf tuned':>11} {'ratio':>7}"]
    rows = list(zip(seeds, base["J"], tuned["J"], base["J_follow"], tuned["J_follow"]))
    rows.append(("mean", *(float(np.mean(v)) for v in (base["J"], tuned["J"], base["J_follow"], tuned["J_follow"]))))
    for s, j0, j1, f0, f1 in rows:
        lines.append(f"{s:>6} {j0:11.4e} {j1:11.4e} {j1 / j0:7.3f}   {f0:11.4e} {f1:11.4e} {f1 / f0:7.3f}")
    med = lambda a, b: float(np.median(np.asarray(b) / np.asarray(a)))  # noqa: E731
    lines.append(f"median per-seed ratio: J {med(base['J'], tuned['J']):.3f}, "
                 f"J_follow {med(base['J_follow'], tuned['J_follow']):.3f}")
    return "\n".join(lines)


def main(argv=None):
    from sims.sweep import compile_cache_dir

    a = parse_args(argv)
    setup_runtime(a, compile_cache_dir())
    import jax

    from jaxsf.loop import closed_loop as sim
    from jaxsf.sweep import atomic_write_json

    os.makedirs(a.out, exist_ok=True)
    cfg = apply_solver_options(ExperimentConfig(), a)
    window = a.estimator_window if a.model == "rbfn" else 0
    static = sim.LoopStatic(a.model, a.horizon, cfg, estimate_window=window)
    theta0 = tuning.initial_params(cfg, a.model)
    runs = tuning.make_runs(a.seeds, cfg, a.horizon)
    start = tuning.objective_start(cfg, a.objective, a.steps)
    device = jax.devices()[0].device_kind
    if len(jax.devices()) > 1:
        device = f"{len(jax.devices())} x {device}"
    print(f"tuning {a.model} N={a.horizon} on {a.objective}: {a.iters} iterations, lr {a.lr}, shrink {a.shrink}, "
          f"{a.steps} steps x seeds {a.seeds}"
          + (f", estimator warm-start gradient window {window}" if a.model == "rbfn" else "")
          + f"; device {device}", flush=True)
    held_out = tuning.held_out_fn(static, a.eval_seeds, a.eval_steps) if a.eval_seeds else None
    log_path = os.path.join(a.out, "tuning_log.json")
    hist = []

    def save_log(rec):
        hist.append(rec)
        atomic_write_json(log_path, dict(model=a.model, horizon=a.horizon, objective=a.objective, steps=a.steps,
                                         seeds=a.seeds, eval_seeds=a.eval_seeds, lr=a.lr, shrink=a.shrink,
                                         estimator_window=window, device=device, history=hist))

    res = tuning.tune(tuning.batch_value_and_grad_fn(static, a.steps, start), runs, theta0, a.iters, lr=a.lr,
                      shrink=a.shrink, progress=not a.no_progress, desc=f"tune {a.model} N={a.horizon}",
                      held_out=held_out, callback=save_log,
                      max_seconds=None if a.max_minutes is None else 60.0 * a.max_minutes)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    secs = [h["seconds"] for h in res.history]
    print(f"tuning wall time {res.wall_s:.1f} s: training evaluations {res.train_s:.1f} s (first incl. compile "
          f"{secs[0]:.1f} s, then median {np.median(secs[1:]) if secs[1:] else float('nan'):.1f} s), held-out "
          f"evaluations {res.wall_s - res.train_s:.1f} s; {len(res.history)} evaluations, "
          f"{sum(h['accepted'] for h in res.history[1:])} steps accepted; peak host RSS {rss:.0f} MiB{_device_peak()}")
    J_hist = [h["J"] for h in res.history]
    best_it = int(np.argmin(J_hist))
    rec = tuning.save_weights(os.path.join(a.out, "tuned_weights.json"), res.theta, a.model, a.horizon,
                              cfg.task, objective=a.objective, train_seeds=list(a.seeds), train_steps=a.steps,
                              iterations=len(res.history) - 1, lr=a.lr, shrink=a.shrink, best_iteration=best_it,
                              train_objective_initial=J_hist[0], train_objective_best=J_hist[best_it],
                              wall_s=res.wall_s, train_s=res.train_s, device=device, estimator_window=window)
    plot_curve(res.history, os.path.join(a.out, "tuning_curve.png"),
               f"{a.model}, N={a.horizon}, {a.objective}: {a.steps} steps x {len(a.seeds)} training surfaces")
    print("tuned: weights", ["%.4g" % w for w in rec["weights"]], "lam %.3g" % rec["lam"],
          "mu %.3g" % rec["estimator_mu"], f"(best iteration {best_it}, training {a.objective} "
          f"{J_hist[0]:.4e} -> {J_hist[best_it]:.4e}, x{J_hist[best_it] / J_hist[0]:.4f})")
    if held_out is None:
        return 0
    base, tuned = res.history[0]["held_out"], res.history[best_it]["held_out"]
    print(f"held-out surfaces ({a.eval_steps or cfg.sim.n_steps} steps), Table I vs tuned:")
    print(held_out_table(a.eval_seeds, base, tuned))
    atomic_write_json(os.path.join(a.out, "evaluation.json"),
                      dict(model=a.model, horizon=a.horizon, objective=a.objective, seeds=list(a.eval_seeds),
                           J_table_I=base["J"], J_tuned=tuned["J"], J_follow_table_I=base["J_follow"],
                           J_follow_tuned=tuned["J_follow"], wall_s=res.wall_s, train_s=res.train_s,
                           device=device))
    return 0


if __name__ == "__main__":
    sys.exit(main())
