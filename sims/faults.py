"""Fault-injection report: ``python -m sims.faults [--out DIR] [--seeds ...] [--steps K]``.

For each sensor fault type and severity (jaxsf.loop.faults), runs the closed loop
on the given surfaces (default seeds 0..9) with one model and horizon
(default RBFN, N = 20) and writes

* DIR/faults.csv: one row per (estimator, fault, severity): J (median, max
  over the surfaces, and the median ratio to the fault-free run of the same
  surface), the constraint margins 1 - max|u| and 1 - max|qd| (worst over
  the surfaces, 0 or above means the limits held), MPC solves not CONVERGED,
  fallback steps, estimator steps with an empty scan, points the outlier
  gate rejected, steps whose scan carried the fault;
* DIR/faults.png: J ratio and margins per fault.

All runs of one estimator configuration are one vmapped batch of one
compiled program (fault severities are traced).  ``--estimator plain gated``
(default) compares the scenario's estimator with the outlier gate
(EstimatorConfig.outlier_gate); each costs one compilation.  J is summed over
the K steps run (default 600, the scenario's 6 s), so compare rows at equal K.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import os
import sys
import time

import numpy as np


def fault_cases(steps: int):
    """[(fault, severity label, FaultConfig)]: two severities of each fault
    type after the fault-free reference.  Positions are on the path (the
    laser line starts at y = -0.70 and moves +y at up to 0.25 m/s)."""
    from jaxsf.loop.faults import FaultConfig as FC

    d0 = min(20, steps // 4)  # dropout start step
    return [
        ("none", "-", FC()),
        ("miss", "p=0.2", FC(miss_prob=0.2)),
        ("miss", "p=0.5", FC(miss_prob=0.5)),
        ("hole", "5cm", FC(hole=(0.6, 0.8, -0.68, -0.63))),
        ("hole", "15cm", FC(hole=(0.6, 0.8, -0.68, -0.53))),
        ("nonfinite", "p=0.1", FC(nan_prob=0.05, inf_prob=0.05)),
        ("nonfinite", "p=0.5", FC(nan_prob=0.25, inf_prob=0.25)),
        ("dropout", "10 steps", FC(dropout_start=d0, dropout_len=10)),
        ("dropout", "50 steps", FC(dropout_start=d0, dropout_len=50)),
        ("outlier", "5% 5cm", FC(outlier_frac=0.05, outlier_mag=0.05)),
        ("outlier", "20% 5cm", FC(outlier_frac=0.2, outlier_mag=0.05)),
        ("noise", "1mm", FC(noise_sigma=0.001)),
        ("noise", "5mm", FC(noise_sigma=0.005)),
        ("step", "1cm", FC(step_height=0.01, step_y=-0.69)),
        ("step", "3cm", FC(step_height=0.03, step_y=-0.69)),
    ]


COLUMNS = ("estimator", "fault", "severity", "n_surfaces", "steps", "J_median", "J_max", "J_ratio_median",
           "margin_u", "margin_qd", "not_converged", "fallbacks", "empty_scans", "gated", "fault_steps")


def run_cases(cfg, model: str, horizon: int, seeds, steps: int, cases):
    """Logs (numpy StepLog, leading axis len(cases) * len(seeds), case-major)."""
    import jax
    import jax.numpy as jnp

    from jaxsf.loop import closed_loop as sim
    from jaxsf.surface.spline import make_bspline, surface_frame

    frame = surface_frame(cfg.surface)
    splines = {s: make_bspline(s, cfg.surface) for s in seeds}
    runs = [sim.make_run(splines[s], frame, cfg, horizon, seed=s, faults=fc.params())
            for _, _, fc in cases for s in seeds]
    batch = jax.tree.map(lambda *a: jnp.stack(a), *runs)
    static = sim.LoopStatic(model, horizon, cfg)
    fn = jax.jit(jax.vmap(lambda r: sim.closed_loop(static, r, steps)[1]))
    return jax.tree.map(np.asarray, fn(batch))


def table_rows(label, logs, cases, seeds, steps, cfg):
    """CSV rows (dicts) of one estimator configuration."""
    from jaxsf.mpc import solver
    from jaxsf.sensing import estimator as estimation

    n = len(seeds)
    J = logs.cost.sum(axis=1).reshape(len(cases), n)
    rows = []
    for i, (fault, sev, _) in enumerate(cases):
        sl = slice(i * n, (i + 1) * n)
        u, qd = logs.u[sl], logs.x[sl][..., 6:]
        with np.errstate(invalid="ignore"):
            ratio = J[i] / J[0]
        rows.append({
            "estimator": label, "fault": fault, "severity": sev, "n_surfaces": n, "steps": steps,
            "J_median": float(np.median(J[i])), "J_max": float(np.max(J[i])),
            "J_ratio_median": float(np.median(ratio)),
            "margin_u": float(cfg.robot.u_max - np.max(np.abs(u))),
            "margin_qd": float(cfg.robot.qd_max - np.max(np.abs(qd))),
            "not_converged": int(np.sum(logs.mpc_status[sl] != solver.SolveStatus.CONVERGED)),
            "fallbacks": int(np.sum(logs.fallback[sl])),
            "empty_scans": int(np.sum(logs.est_status[sl] == estimation.EstimatorStatus.EMPTY_SCAN)),
            "gated": int(np.sum(logs.n_gated[sl])),
            "fault_steps": int(np.sum(logs.fault[sl] != 0)),
        })
    return rows


def csv_text(rows) -> str:
    b = io.StringIO()
    w = csv.DictWriter(b, fieldnames=COLUMNS)
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return b.getvalue()


def text_table(rows) -> str:
    head = (f"{'estimator':9s} {'fault':9s} {'severity':9s} {'J_med':>9s} {'J_max':>9s} {'J/J0':>7s} "
            f"{'marg_u':>7s} {'marg_qd':>7s} {'notconv':>7s} {'fallbk':>6s} {'empty':>6s} {'gated':>6s}")
    lines = [head]
    for r in rows:
        lines.append(f"{r['estimator']:9s} {r['fault']:9s} {r['severity']:9s} {r['J_median']:9.3e} "
                     f"{r['J_max']:9.3e} {r['J_ratio_median']:7.2f} {r['margin_u']:7.3f} {r['margin_qd']:7.3f} "
                     f"{r['not_converged']:7d} {r['fallbacks']:6d} {r['empty_scans']:6d} {r['gated']:6d}")
    return "\n".join(lines)


def figure(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = sorted({r["estimator"] for r in rows}, key=lambda s: s != "plain")
    cases = [(r["fault"], r["severity"]) for r in rows if r["estimator"] == labels[0]]
    x = np.arange(len(cases))
    w = 0.8 / len(labels)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(12, 7), sharex=True)
    for j, lab in enumerate(labels):
        rs = {(r["fault"], r["severity"]): r for r in rows if r["estimator"] == lab}
        a1.bar(x + j * w, [rs[c]["J_ratio_median"] for c in cases], w, label=lab)
        a2.bar(x + j * w, [rs[c]["margin_u"] for c in cases], w / 2, label=f"{lab}: 1 - max|u|")
        a2.bar(x + j * w + w / 2, [rs[c]["margin_qd"] for c in cases], w / 2, label=f"{lab}: 1 - max|qd|")
    a1.axhline(1.0, color="k", lw=0.8)
    a1.set_yscale("log")
    a1.set_ylabel("J / J(no fault), median over surfaces")
    a1.legend()
    a2.axhline(0.0, color="r", lw=0.8)
    a2.set_ylabel("constraint margin (worst)")
    a2.legend(fontsize=7, ncol=2)
    a2.set_xticks(x + 0.4 - w / 2)
    a2.set_xticklabels([f"{f}\n{s}" for f, s in cases], fontsize=7)
    n, k = rows[0]["n_surfaces"], rows[0]["steps"]
    fig.suptitle(f"sensor faults: {n} surfaces, {k} steps")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _parse(argv):
    from jaxsf.config import MODEL_KINDS

    p = argparse.ArgumentParser(prog="python -m sims.faults", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/faults", help="output folder (default: results/faults)")
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(10)), help="surface seeds (default 0..9)")
    p.add_argument("--steps", type=int, default=600, help="control steps per run (default 600 = 6 s)")
    p.add_argument("--model", default="rbfn", choices=MODEL_KINDS)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--estimator", nargs="+", default=["plain", "gated"], choices=("plain", "gated"),
                   help="estimator configurations (gated: EstimatorConfig.outlier_gate)")
    p.add_argument("--faults", nargs="+", default=None, help="only these fault types (plus the reference)")
    return p.parse_args(argv)


def main(argv=None):
    from jaxsf import runtime

    runtime.setup()
    args = _parse(sys.argv[1:] if argv is None else argv)
    import jaxsf
    from jaxsf.sweep import atomic_write_bytes

    try:
        if args.steps < 1:
            raise ValueError(f"--steps must be >= 1, got {args.steps}")
        base = jaxsf.default_config()
        base = base.replace(sim=dataclasses.replace(base.sim, duration=args.steps * base.sim.dt,
                                                             follow_start=0.0),
                            mpc=dataclasses.replace(base.mpc, horizon=args.horizon),
                            estimator=dataclasses.replace(base.estimator, model=args.model))
        jaxsf.SweepConfig(seeds=tuple(args.seeds), models=(args.model,), horizons=(args.horizon,))  # validates
        cases = fault_cases(args.steps)
        if args.faults:
            known = {c[0] for c in cases}
            bad = [f for f in args.faults if f not in known]
            if bad:
                raise ValueError(f"--faults: unknown {bad}; known {sorted(known)}")
            cases = [c for c in cases if c[0] == "none" or c[0] in args.faults]
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    rows = []
    for label in args.estimator:
        if label == "gated" and args.model == "ground_truth":
            continue  # nothing to gate
        cfg = base.replace(estimator=dataclasses.replace(base.estimator, outlier_gate=(label == "gated")))
        t = time.perf_counter()
        logs = run_cases(cfg, args.model, args.horizon, tuple(args.seeds), args.steps, cases)
        print(f"{label}: {len(cases) * len(args.seeds)} runs x {args.steps} steps in "
              f"{time.perf_counter() - t:.0f} s (compilation included)", flush=True)
        rows += table_rows(label, logs, cases, tuple(args.seeds), args.steps, cfg)
        # Written after each configuration: a long report keeps what it has finished.
        atomic_write_bytes(os.path.join(args.out, "faults.csv"), csv_text(rows).encode())
    figure(rows, os.path.join(args.out, "faults.png"))
    print(f"model {args.model}, N = {args.horizon}, surfaces {list(args.seeds)}, {args.steps} steps")
    print(text_table(rows))
    print(f"wrote {os.path.join(args.out, 'faults.csv')} and {os.path.join(args.out, 'faults.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
