"""The tuning objective's landscape around Table I: training and held-out J and
J_follow along the descent direction of the training objective and along each
tuned parameter.

    python -m sims.tune_landscape [--model quadratic] [--horizon 10] [--objective J|J_follow]
                                  [--steps-along 0.05 0.1 ...] [--offsets -0.5 ...] [--out DIR]

The direction is d = -g / max|g|, g the training objective's gradient at Table I
(:func:`jaxsf.tuning.batch_value_and_grad_fn`), so a step t moves the largest
log-parameter by t; the offsets move one log-parameter at a time.  Every point
is a full forward closed loop (the fast path) on the training seeds 100..109
and the held-out seeds 0..9.  Writes DIR/landscape.json (every point) and
DIR/landscape.png, and prints each point relative to Table I: a local map of
what a tuner's steps of these sizes, along these directions, can reach.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from jaxsf import tuning
from jaxsf.config import MODEL_KINDS, ExperimentConfig
from sims.common import add_cpu_devices_option, check_cpu_devices, setup_runtime

NAMES = ("w1", "w2", "w3", "w4", "w5", "lambda", "mu")  # the flattened TuneParams, in order


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m sims.tune_landscape", description=__doc__.split("\n")[0])
    p.add_argument("--model", default="quadratic", choices=MODEL_KINDS)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--objective", default="J", choices=tuning.OBJECTIVES, help="whose gradient gives the direction")
    p.add_argument("--steps-along", type=float, nargs="+", default=[0.05, 0.1, 0.2, 0.4, 0.8],
                   help="steps t along the descent direction (log units of the largest entry)")
    p.add_argument("--offsets", type=float, nargs="+", default=[-0.5, -0.2, 0.2, 0.5],
                   help="offsets of one log-parameter at a time")
    p.add_argument("--estimator-window", type=int, default=1, help="as for sims.tune (RBFN only)")
    add_cpu_devices_option(p)
    p.add_argument("--out", default="out/landscape")
    a = p.parse_args(argv)
    check_cpu_devices(p, a, len(tuning.TRAIN_SEEDS), len(tuning.EVAL_SEEDS))
    if a.horizon < 1:
        p.error(f"--horizon must be an integer >= 1, got {a.horizon}")
    if a.estimator_window < 0:
        p.error(f"--estimator-window must be an integer >= 0, got {a.estimator_window}")
    for name in ("steps_along", "offsets"):
        if not all(np.isfinite(getattr(a, name))):
            p.error(f"--{name.replace('_', '-')} must be finite numbers, got {getattr(a, name)}")
    return a


def main(argv=None):
    from sims.sweep import compile_cache_dir

    a = parse_args(argv)
    setup_runtime(a, compile_cache_dir())
    from jax.flatten_util import ravel_pytree

    from jaxsf.loop import closed_loop as sim
    from jaxsf.sweep import atomic_write_json

    cfg = ExperimentConfig()
    n = cfg.sim.n_steps
    static = sim.LoopStatic(a.model, a.horizon, cfg, estimate_window=a.estimator_window if a.model == "rbfn" else 0)
    theta0 = tuning.initial_params(cfg, a.model)
    train = tuning.make_runs(tuning.TRAIN_SEEDS, cfg, a.horizon)
    _, g, _ = tuning.batch_value_and_grad_fn(static, n, tuning.objective_start(cfg, a.objective, n))(theta0, train)
    flat0, unravel = ravel_pytree(theta0)
    g = np.asarray(ravel_pytree(g)[0])
    direction = -g / np.max(np.abs(g))
    train_f = tuning.held_out_fn(static, tuning.TRAIN_SEEDS)
    held_f = tuning.held_out_fn(static, tuning.EVAL_SEEDS)
    points = [("table I", 0.0, np.zeros_like(g))]
    points += [("descent", t, t * direction) for t in a.steps_along]
    points += [(name, o, o * np.eye(g.size)[i]) for i, name in enumerate(NAMES) for o in a.offsets]
    os.makedirs(a.out, exist_ok=True)
    rows = []
    print(f"{a.model} N={a.horizon}: gradient of the training {a.objective} at Table I "
          + " ".join(f"{k}={v:.3e}" for k, v in zip(NAMES, g)))
    print(f"{'along':>8} {'step':>6}  train J  train Jf   held J  held Jf   (mean, relative to Table I)")
    from tqdm import tqdm
    for along, t, dx in tqdm(points, desc="landscape", unit="point", file=sys.stderr):
        th = unravel(flat0 + dx)
        tr, ho = train_f(th), held_f(th)
        rows.append(dict(along=along, step=float(t), train=tr, held_out=ho))
        m = [np.mean(tr["J"]), np.mean(tr["J_follow"]), np.mean(ho["J"]), np.mean(ho["J_follow"])]
        m0 = m if not rows[1:] else [np.mean(rows[0][s][k]) for s in ("train", "held_out") for k in ("J", "J_follow")]
        print(f"{along:>8} {t:6.2f}  " + "  ".join(f"{v / v0:7.3f}" for v, v0 in zip(m, m0)), flush=True)
        atomic_write_json(os.path.join(a.out, "landscape.json"),
                          dict(model=a.model, horizon=a.horizon, objective=a.objective, gradient=g.tolist(),
                               names=list(NAMES), direction=direction.tolist(), points=rows))
    plot(rows, os.path.join(a.out, "landscape.png"), f"{a.model}, N={a.horizon}: mean J relative to Table I")
    return 0


def plot(rows, path, title):
    """Training and held-out mean J along the descent direction and each parameter."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    base = {s: np.mean(rows[0][s]["J"]) for s in ("train", "held_out")}
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
    for ax, s in zip(axes, ("train", "held_out")):
        for along in dict.fromkeys(r["along"] for r in rows[1:]):
            pts = sorted([(0.0, 1.0)] + [(r["step"], np.mean(r[s]["J"]) / base[s]) for r in rows if r["along"] == along])
            ax.plot(*zip(*pts), "o-" if along == "descent" else ".-", lw=2 if along == "descent" else 0.8, label=along)
        ax.axhline(0.8, color="k", ls=":", lw=0.8)
        ax.set_title(f"{s} seeds", fontsize=9)
        ax.set_xlabel("step / offset in log-parameter")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean J / Table I")
    axes[1].legend(fontsize=7, ncol=2)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path + ".tmp.png", dpi=110)
    plt.close(fig)
    os.replace(path + ".tmp.png", path)


if __name__ == "__main__":
    sys.exit(main())
