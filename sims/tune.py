"""Tune the MPC weights (w_1..w_5, lambda) and the estimator's mu by gradient descent
through the closed loop, then compare with Table I on held-out surfaces.

    python -m sims.tune [--model rbfn] [--horizon 20] [--iters K] [--steps 600]
                        [--seeds 100 ... 109] [--eval-seeds 0 ... 9] [--eval-steps 600]
                        [--lr 0.1] [--out DIR]

Writes DIR/tuned_weights.json (see :func:`jaxsf.tuning.load_weights`),
DIR/tuning_curve.png (training J per Adam iteration) and DIR/tuning_log.json
(the full history), and prints J of the tuned and the Table I weights on the
held-out surfaces (per surface and mean).  Training uses seeds 100..109 and
evaluation 0..9 by default (docs/scenario.md).  ``--steps`` shortens the training runs
(the evaluation always runs ``--eval-steps``, default the full 600).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jaxsf.loop import closed_loop as sim  # noqa: E402
from jaxsf import tuning  # noqa: E402
from jaxsf.config import MODEL_KINDS, ExperimentConfig  # noqa: E402
from sims.common import add_solver_options, apply_solver_options  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default="rbfn", choices=MODEL_KINDS)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--iters", type=int, default=20, help="Adam updates")
    p.add_argument("--steps", type=int, default=600, help="closed-loop steps of a training run")
    p.add_argument("--seeds", type=int, nargs="+", default=list(tuning.TRAIN_SEEDS))
    p.add_argument("--eval-seeds", type=int, nargs="*", default=list(tuning.EVAL_SEEDS))
    p.add_argument("--eval-steps", type=int, default=None, help="default: the full run (600)")
    p.add_argument("--lr", type=float, default=0.1, help="Adam step on the log-parameters")
    p.add_argument("--exact-estimator-grad", action="store_true",
                   help="differentiate through the estimator's warm start too (default for rbfn: cut)")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="stop Adam once this much wall time is spent (the iterations done are recorded)")
    add_solver_options(p)
    p.add_argument("--out", default="out/tune")
    return p.parse_args(argv)


def plot_curve(history, path, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    it = [h["iter"] for h in history]
    J = np.array([h["J"] for h in history])
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    ax.plot(it, J / J[0], "o-", label="mean training J / J(Table I)")
    per = np.array([h["J_per_run"] for h in history])
    ax.plot(it, per / per[0], color="0.7", lw=0.6, zorder=0)
    ax.set_xlabel("Adam iteration")
    ax.set_ylabel("J relative to Table I")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _device_peak() -> str:
    from jaxsf.runtime import device_memory

    peak = device_memory().get("peak_bytes_in_use")
    return "" if peak is None else f", peak device memory {peak / 2**20:.0f} MiB"


def main(argv=None):
    from jaxsf import runtime

    runtime.setup()
    a = parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    cfg = ExperimentConfig()
    cfg = apply_solver_options(cfg, a)
    detach = a.model == "rbfn" and not a.exact_estimator_grad
    static = sim.LoopStatic(a.model, a.horizon, cfg, detach_estimate=detach)
    theta0 = tuning.initial_params(cfg, a.model)
    runs = tuning.make_runs(a.seeds, cfg, a.horizon)
    print(f"tuning {a.model} N={a.horizon}: {a.iters} Adam iterations, lr {a.lr}, "
          f"{a.steps} steps x seeds {a.seeds}, estimator warm-start gradient "
          f"{'cut' if detach else 'kept'}; device {jax.devices()[0].device_kind}", flush=True)
    log_path = os.path.join(a.out, "tuning_log.json")

    def save_log(history):
        with open(log_path, "w") as f:
            json.dump(dict(model=a.model, horizon=a.horizon, steps=a.steps, seeds=a.seeds, lr=a.lr,
                           history=history), f, indent=1)

    hist = []
    res = tuning.tune(static, runs, theta0, a.iters, a.steps, lr=a.lr,
                      callback=lambda r: (hist.append(r), save_log(hist)),
                      max_seconds=None if a.max_minutes is None else 60.0 * a.max_minutes)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    first = res.history[0]["seconds"]
    rest = [h["seconds"] for h in res.history[1:]]
    print(f"tuning wall time {res.wall_s:.1f} s (first iteration incl. compile {first:.1f} s, "
          f"then {np.mean(rest) if rest else float('nan'):.1f} s per iteration), {len(res.history)} gradient "
          f"evaluations; peak host RSS {rss:.0f} MiB{_device_peak()}")
    J_hist = [h["J"] for h in res.history]
    best_it = int(np.argmin(J_hist))
    rec = tuning.save_weights(os.path.join(a.out, "tuned_weights.json"), res.theta, a.model, a.horizon,
                              cfg.task, train_seeds=list(a.seeds), train_steps=a.steps, iterations=len(res.history) - 1,
                              lr=a.lr, best_iteration=best_it, train_J_initial=J_hist[0],
                              train_J_best=J_hist[best_it], wall_s=res.wall_s,
                              device=jax.devices()[0].device_kind, detach_estimate=detach)
    plot_curve(res.history, os.path.join(a.out, "tuning_curve.png"),
               f"{a.model}, N={a.horizon}: {a.steps} steps x {len(a.seeds)} training surfaces")
    print("tuned: weights", ["%.4g" % w for w in rec["weights"]], "lam %.3g" % rec["lam"],
          "mu %.3g" % rec["estimator_mu"], f"(best iteration {best_it}, training J "
          f"{J_hist[0]:.4e} -> {J_hist[best_it]:.4e})")
    if not a.eval_seeds:
        return 0
    tuned = tuning.load_weights(os.path.join(a.out, "tuned_weights.json"))
    t0 = time.perf_counter()
    J = tuning.evaluate(sim.LoopStatic(a.model, a.horizon, cfg), a.eval_seeds,
                        [theta0, tuning.params_from_weights(tuned, cfg)], a.eval_steps)
    print(f"held-out evaluation ({a.eval_steps or cfg.sim.n_steps} steps) in {time.perf_counter() - t0:.1f} s")
    print(f"{'seed':>6} {'J Table I':>12} {'J tuned':>12} {'tuned/TableI':>13}")
    for s, j0, j1 in zip(a.eval_seeds, J[0], J[1]):
        print(f"{s:>6} {j0:12.5e} {j1:12.5e} {j1 / j0:13.4f}")
    print(f"{'mean':>6} {J[0].mean():12.5e} {J[1].mean():12.5e} {J[1].mean() / J[0].mean():13.4f}")
    with open(os.path.join(a.out, "evaluation.json"), "w") as f:
        json.dump(dict(seeds=list(a.eval_seeds), J_table_I=J[0].tolist(), J_tuned=J[1].tolist()), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
