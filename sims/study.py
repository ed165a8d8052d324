"""The design-space study (docs/scenario.md, "The design-space study"):
``python -m sims.study --out DIR [--quick] [--configs NAME ...]``.

Runs every configuration of :func:`jaxsf.sweep.study.default_study` (13
sweeps of 270 runs: the (amplitude, spacing) grid, two acceleration limits,
two speeds), then three of them again on seeds 1000..1009, and writes

    DIR/study.json        per configuration: feasible or why not, wall times, start checks, per model and
                          horizon median J and J_follow with 95 % intervals, failures, limit margins, the
                          RBFN / quadratic ratios, the needed horizons; the heuristic, its fit and its check
    DIR/study.csv         the same per configuration, model and horizon, one row a line
    DIR/study.md          the summary table and the heuristic in words
    DIR/heatmaps.png      median J_follow(RBFN) / J_follow(quadratic) over (a, h) at N = 10, 20, 50
    DIR/needed_horizon.png  per configuration and model, the shortest horizon within 10 % of N = 50
    DIR/limits_speed.png  median J_follow against N at the acceleration limits and the speeds
    DIR/configs/NAME[-validation]/  each configuration's sweep (results.csv/json, runs/, case.json)

Each configuration is a sweep (:func:`sims.sweep.run_and_record`: worker
processes on a CPU, one vmapped program on a GPU) and resumes like one:
rerun the command and finished runs and configurations are loaded, not
computed.  Configurations whose coefficient arrays have the same shape and
whose limits and speed agree share their programs (compiled once; see
:func:`jaxsf.sweep.plan.program_config`).  A configuration where the robot
cannot follow (no start pose, the laser loses the surface, a limit
exceeded) is reported with the reason and the study goes on.
``--configs`` runs a subset (e.g. one configuration per call on a small
CPU); the outputs then cover the configurations named.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

from sims.common import apply_solver_options
from sims.sweep import add_run_options, check_run_options, run_and_record, setup_runtime


def parse(argv):
    p = argparse.ArgumentParser(prog="python -m sims.study", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="study", help="output folder (default: study)")
    p.add_argument("--quick", action="store_true",
                   help="smoke study: 2 configurations (a = 0.05, 0.10 m at h = 0.2 m) and a deliberately "
                        "infeasible one (a = 1 m), 2 seeds, horizons 1 and 5, 1 s runs, checked on 2 seeds")
    p.add_argument("--configs", nargs="+", default=None, metavar="NAME",
                   help="run only these configurations (names as in study.json, e.g. a0.05_h0.2 u0.5 v0.375)")
    p.add_argument("--no-validation", dest="validation", action="store_false",
                   help="skip the check of the heuristic on seeds 1000..1009")
    add_run_options(p)
    p.set_defaults(plant="double-integrator", sensor="exact")
    args = p.parse_args(argv)
    check_run_options(p, args)
    return args


def study_of(args):
    """The StudyConfig of the options (ValueError naming a bad --configs name)."""
    from jaxsf.sweep import study

    s = study.quick_study() if args.quick else study.default_study()
    return s.select(args.configs) if args.configs else s


def _read_json(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def run_case(args, study, case, validation: bool, out: str) -> dict:
    """One configuration: its start check, then (if the robot can start) its
    sweep; returns its case result (:mod:`jaxsf.report.study`), also written
    to ``out/configs/NAME/case.json``."""
    from jaxsf.report.study import summarize_case
    from jaxsf.sweep import atomic_write_json
    from jaxsf.sweep import study as st

    name = case.name + ("-validation" if validation else "")
    d = os.path.join(out, "configs", name)
    cfg = apply_solver_options(study.experiment(case), args)
    sweep = study.sweep_of(validation)
    res = {**case.as_dict(), "slope": case.slope, "validation": validation, "seeds": list(sweep.seeds),
           "models": list(sweep.models), "horizons": list(sweep.horizons), "duration_s": cfg.sim.duration,
           "follow_start_s": cfg.sim.follow_start, "folder": os.path.relpath(d, out), "computed_runs": 0}
    prev = _read_json(os.path.join(d, "case.json")) or {}
    t0 = time.perf_counter()
    checks = st.start_check(cfg, sweep.seeds)
    why = st.start_problem(checks)
    res["start_check"] = checks
    if why:
        res.update(feasible=False, status="infeasible", reason=why)
    else:
        try:
            records, meta = run_and_record(args, cfg, sweep, d)
        except Exception as exc:  # noqa: BLE001  (reported with the configuration; the study goes on)
            res.update(feasible=False, status="error", reason=f"{type(exc).__name__}: {str(exc)[:500]}")
        else:
            why = st.infeasibility(records, cfg.robot)
            res.update(summarize_case(records, cfg.robot.u_max, cfg.robot.qd_max, cfg.robot.q_max,
                                      lambda r: st.run_failures(r, cfg.robot)),
                       feasible=why is None, status="done" if why is None else "infeasible", reason=why,
                       computed_runs=meta["computed_runs"], runs=len(records))
    res["wall_s"] = time.perf_counter() - t0
    # The time the configuration's runs took to compute, over the calls that computed some.
    res["compute_s"] = (prev.get("compute_s") or 0.0) + (res["wall_s"] if res["computed_runs"] else 0.0)
    atomic_write_json(os.path.join(d, "case.json"), res)
    return res


def write_outputs(study, results, out: str, meta: dict) -> dict:
    """study.json, study.csv, study.md and the figures from the case results."""
    from jaxsf.report import study as rs
    from jaxsf.report.heuristic import heuristic
    from jaxsf.report.study_figures import study_figures
    from jaxsf.sweep import atomic_write_bytes, atomic_write_json, on_host

    fit = [r for r in results if not r["validation"]]
    val = [r for r in results if r["validation"]]
    heur = None
    if any(r["feasible"] for r in fit) and any(r["feasible"] for r in val):
        heur = heuristic(fit, val, study.sweep.horizons)
    doc = {"meta": meta, "configurations": fit, "validation": val, "heuristic": heur}
    atomic_write_json(os.path.join(out, "study.json"), doc)
    atomic_write_bytes(os.path.join(out, "study.csv"), rs.study_csv(results).encode())
    atomic_write_bytes(os.path.join(out, "study.md"), rs.markdown(results, heur).encode())
    with on_host():
        study_figures(fit, out)
    return doc


def main(argv=None):
    args = parse(sys.argv[1:] if argv is None else argv)
    try:
        study = study_of(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    setup_runtime()
    import jax

    todo = [(c, False) for c in study.cases]
    if args.validation:
        todo += [(study.case(n), True) for n in study.validate]
    runs = len(study.sweep.models) * len(study.sweep.horizons) * (study.sweep.replicas + 1)
    print(f"study: {len(todo)} configurations ({len(study.cases)} on seeds {study.sweep.seeds[0]}.."
          f"{study.sweep.seeds[-1]}, {len(todo) - len(study.cases)} checks on seeds {study.validation_seeds[0]}.."
          f"{study.validation_seeds[-1]}), {runs} runs per seed; devices {jax.devices()}", flush=True)
    t0 = time.perf_counter()
    results = []
    for i, (case, validation) in enumerate(todo, 1):
        label = case.name + (" (check seeds)" if validation else "")
        print(f"\n=== [{i}/{len(todo)}] {label}: a = {case.amplitude:g} m, h = {case.h:g} m, "
              f"u_max = {case.u_max:g} rad/s^2, v = {case.v_ref:g} m/s ===", flush=True)
        r = run_case(args, study, case, validation, args.out)
        results.append(r)
        verdict = "follows" if r["feasible"] else f"{r['status']}: {r['reason']}"
        print(f"[{i}/{len(todo)}] {label}: {verdict}; {r['computed_runs']} runs computed in {r['wall_s']:.1f} s",
              flush=True)
    meta = {"command": "python -m sims.study " + " ".join(sys.argv[1:] if argv is None else argv),
            "machine": f"{os.cpu_count()} cpus, {jax.devices()[0].platform} ({jax.devices()[0].device_kind})",
            "wall_s": time.perf_counter() - t0, "quick": args.quick}
    doc = write_outputs(study, results, args.out, meta)
    print()
    with open(os.path.join(args.out, "study.md")) as f:
        print(f.read())
    print("time per configuration [s]: " + ", ".join(f"{r['name']}{'-validation' if r['validation'] else ''} "
                                                     f"{r['wall_s']:.1f}" for r in results))
    if doc["heuristic"] is None:
        print("heuristic: not fitted (needs a feasible configuration and a feasible check)")
    errors = [r for r in results if r["status"] == "error"]
    for r in errors:
        print(f"error in {r['name']}: {r['reason']}", file=sys.stderr)
    return 1 if errors else 0


if __name__ == "__main__":
    t = time.time()
    rc = main()
    print(f"total {time.time() - t:.1f} s")
    sys.exit(rc)
