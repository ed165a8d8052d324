"""The CPU worker processes of the sweep (sims.workers): same records as one
process, pinned cores, every task run once, the makespan-aware choice."""
import json
import os

import pytest


def test_cli_workers_equal_one_process_and_resume(tmp_path):
    """``sims.sweep --workers 2`` (two pinned worker processes sharing the
    output folder, one task each) gives the records of a one-process sweep
    (J to 1e-12 relative), and a rerun recomputes nothing."""
    import subprocess
    import sys

    args = ["--seeds", "0", "--models", "quadratic", "--horizons", "1", "10", "--duration", "0.2", "--follow-start", "0.1",
            "--no-progress", "--chunk", "10"]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def run(out, workers):
        p = subprocess.run([sys.executable, "-m", "sims.sweep", "--out", str(out), "--workers", str(workers), *args],
                           cwd=repo, env=env, capture_output=True, text=True, timeout=1200)
        assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
        with open(os.path.join(out, "results.json")) as f:
            return p.stdout, json.load(f)

    out2, two = run(tmp_path / "two", 2)
    _, one = run(tmp_path / "one", 1)
    tasks = two["meta"]["workers"]  # one summary per task
    assert "2 worker processes" in out2 and sorted({t["worker"] for t in tasks}) == [0, 1]
    assert len({t["pid"] for t in tasks}) == 2 and os.getpid() not in {t["pid"] for t in tasks}
    assert all(t["max_rss_mib"] > 50 for t in tasks)  # a JAX process holds > 50 MiB
    if hasattr(os, "sched_setaffinity"):  # each worker ran pinned to its own cores
        from sims.workers import worker_cpus
        assert all(t["cpus"] == sorted(worker_cpus(t["worker"], 2)) for t in tasks)
    assert not os.path.exists(tmp_path / "two" / "workers")
    # every task (program) was run by exactly one worker
    assert sorted((t["models"][0], tuple(t["horizons"])) for t in tasks) == [("quadratic", (1,)), ("quadratic", (10,))]
    j1 = {(r["model"], r["horizon"], r["seed"]): r["J"] for r in one["runs"]}
    j2 = {(r["model"], r["horizon"], r["seed"]): r["J"] for r in two["runs"]}
    assert j1.keys() == j2.keys() and len(j1) == 2
    for k in j1:
        assert abs(j1[k] - j2[k]) <= 1e-12 * j1[k], (k, j1[k], j2[k])
    again, rec = run(tmp_path / "two", 2)
    assert rec["meta"]["computed_runs"] == 0 and "computed 0 runs" in again


def test_pick_task_splits_the_cpu_buckets_evenly():
    """With the estimated costs of the 5 mixed CPU tasks and 2 workers, the
    choices give the even split {N50, N40} / {N10-20, N30, N<=5} that
    longest-first misses; a lone task or a too-large search falls back to the
    longest; the estimates are those sweep_tasks orders by."""
    from jaxsf.config import SweepConfig
    from jaxsf.sweep import sweep_tasks, task_cost, task_name
    from sims.workers import pick_task

    tasks = sweep_tasks(SweepConfig(), False)
    est = {task_name(t): task_cost(t) for t in tasks}
    assert list(est) == ["mixed_N50", "mixed_N10-15-20", "mixed_N40", "mixed_N30", "mixed_N1-2-5"]
    assert sorted(est.values(), reverse=True) == list(est.values())
    # simulate two workers taking decisions as they become free
    free, remaining, load = [0.0, 0.0], dict(est), [[], []]
    while remaining:
        w = min(range(2), key=lambda i: (free[i], i))
        pick = pick_task(remaining, free[w], [free[1 - w]])
        load[w].append(pick)
        free[w] += remaining.pop(pick)
    spans = sorted(sum(est[n] for n in ws) for ws in load)
    assert {frozenset(ws) for ws in load} == {frozenset({"mixed_N50", "mixed_N40"}),
                                             frozenset({"mixed_N10-15-20", "mixed_N30", "mixed_N1-2-5"})}
    # longest first would have been worse
    assert spans[1] < est["mixed_N50"] + est["mixed_N30"] + est["mixed_N1-2-5"]
    assert pick_task({"a": 1.0}, 0.0, [5.0]) == "a"
    assert pick_task({f"t{i}": float(i) for i in range(12)}, 0.0, [0.0] * 7) == "t11"  # 8^11: longest
    with pytest.raises(ValueError):
        pick_task({}, 0.0, [])
