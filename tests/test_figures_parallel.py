"""The sweep's figures drawn in worker processes (sims.figures.FigurePool):
the same PNGs as drawn in the sweep's process, errors re-raised, a broken
pool drawn in-process, no process left behind, serial by default on a small
CPU."""
import json
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest

from sims.figures import MAX_WORKERS, FigurePool, figure_workers

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SWEEP = ["--seeds", "0", "--models", "quadratic", "--horizons", "1", "2", "--duration", "0.1", "--follow-start", "0.05", "--no-progress"]
PNGS = ["fig4.png", "fig5.png", "fig6.png", "trace_quadratic_N02_s0.png"]


def _sweep(out, *extra):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-m", "sims.sweep", "--out", str(out), *SWEEP, *extra], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return p.stdout


def _pixels(path):
    import matplotlib.image

    return matplotlib.image.imread(str(path))


def _records():
    return [{"model": m, "horizon": n, "seed": s, "J": 1.0 + n + s + (m == "rbfn"), "J_follow": 0.5 + s + (m == "rbfn")}
            for m in ("quadratic", "rbfn") for n in (1, 5) for s in (0, 1)]


def _jobs(out):
    from jaxsf.report import figures

    timing = {"mpc": {"rbfn": {1: {"median_ms": 1.0, "p95_ms": 2.0}, 5: {"median_ms": 3.0, "p95_ms": 4.0}}}}
    return [(figures.fig5, (_records(), os.path.join(out, "fig5.png")), {}),
            (figures.fig6, (timing, os.path.join(out, "fig6.png")), {})]


def test_cli_figures_in_processes_equal_those_drawn_in_process(tmp_path):
    """A finished sweep's figures (Figs. 4-6, the trace) drawn by 2 worker
    processes (``--figure-workers 2``) have the pixels of those the sweep's
    process draws (``--figure-workers 0``); the summary says where they were
    drawn and how long post-processing took, results.json does not."""
    out = tmp_path / "sweep"
    serial = _sweep(out, "--figure-workers", "0")
    assert "post-processing" in serial and "(figures in this process)" in serial
    (tmp_path / "serial").mkdir()
    for f in PNGS:
        shutil.move(str(out / f), str(tmp_path / "serial" / f))
    parallel = _sweep(out, "--figure-workers", "2")  # all runs finished: loads the records, draws
    assert "computed 0 runs" in parallel and "(figures in 2 processes)" in parallel
    assert parallel.index("post-processing") < parallel.index("HOLDS")  # before the claims table
    for f in PNGS:
        a, b = _pixels(tmp_path / "serial" / f), _pixels(out / f)
        assert a.shape == b.shape and np.array_equal(a, b), f
    with open(out / "results.json") as f:  # its schema is the sweep's: no figure timing in it
        assert not any("post" in k or "figure" in k for k in json.load(f)["meta"])


def test_a_job_error_is_reraised_after_the_other_jobs(tmp_path):
    """An exception in a worker's job reaches the caller (the first failing
    job's), once the other jobs are drawn; the processes are gone after."""
    jobs = _jobs(str(tmp_path))
    bad = (jobs[1][0], ({"mpc": {"rbfn": {1: {}}}}, str(tmp_path / "bad.png")), {})  # no "median_ms"
    with FigurePool(2) as pool:
        with pytest.raises(KeyError, match="median_ms"):
            pool.render([bad] + jobs)
    assert (tmp_path / "fig5.png").exists() and (tmp_path / "fig6.png").exists()
    assert multiprocessing.active_children() == []
    with pytest.raises(KeyError, match="median_ms"):  # the same in-process
        FigurePool(0).render([bad])


def test_pool_shut_down_on_an_exception(tmp_path):
    """Leaving the pool on an exception (as on Ctrl-C) cancels its queued
    jobs and waits for its processes: none is left."""
    with pytest.raises(RuntimeError, match="interrupted"):
        with FigurePool(2) as pool:
            assert pool.workers == 2 and len(multiprocessing.active_children()) == 2
            raise RuntimeError("interrupted")
    assert multiprocessing.active_children() == []


def test_broken_pool_draws_in_process(tmp_path, capsys):
    """A pool whose processes died draws the jobs here, after a note; so does
    one that could not start."""
    with FigurePool(2) as pool:
        procs = list(pool._pool._processes.values())
        for p in procs:
            os.kill(p.pid, signal.SIGKILL)
        for p in procs:
            p.join(10)
        assert pool.render(_jobs(str(tmp_path))) == 0
    assert "note: figure processes unavailable" in capsys.readouterr().out
    serial = tmp_path / "serial"
    serial.mkdir()
    FigurePool(0).render(_jobs(str(serial)))
    for f in ("fig5.png", "fig6.png"):
        assert np.array_equal(_pixels(tmp_path / f), _pixels(serial / f)), f
    assert multiprocessing.active_children() == []


def test_pool_that_cannot_start_draws_in_process(tmp_path, capsys, monkeypatch):
    import concurrent.futures

    def refuse(*a, **k):
        raise OSError("no processes here")

    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", refuse)
    with FigurePool(3) as pool:
        assert pool.workers == 0
        assert pool.render(_jobs(str(tmp_path))) == 0
    assert "note: figure processes unavailable (OSError: no processes here)" in capsys.readouterr().out
    assert (tmp_path / "fig5.png").exists()


@pytest.mark.parametrize("backend, cpus, requested, want", [
    ("cpu", 2, None, 0), ("cpu", None, None, 0), ("cpu", 8, None, MAX_WORKERS), ("cpu", 16, None, MAX_WORKERS),
    ("gpu", 2, None, MAX_WORKERS), ("cpu", 2, 2, 2), ("gpu", 16, 0, 0), ("cpu", 2, 9, MAX_WORKERS)])
def test_figure_workers_default_follows_backend_and_cores(monkeypatch, backend, cpus, requested, want):
    """Auto: processes on a GPU or a CPU of >= 8 cores, in-process on a small
    CPU (there the sweep uses every core); a given number is kept, capped at
    the figures' count."""
    import jax

    monkeypatch.setattr(jax, "default_backend", lambda: backend)
    monkeypatch.setattr(os, "cpu_count", lambda: cpus)
    assert figure_workers(requested) == want


def test_figure_workers_option():
    from sims.sweep import parse

    assert parse([]).figure_workers is None
    assert parse(["--figure-workers", "0"]).figure_workers == 0
    with pytest.raises(SystemExit):
        parse(["--figure-workers", "-1"])
    with pytest.raises(ValueError, match=">= 0"):
        figure_workers(-1)


def test_step_log_pickles():
    """The trace jobs send a run's StepLog (numpy arrays, unset fields None)
    to a worker process."""
    import pickle

    from jaxsf.loop.closed_loop import StepLog

    log = StepLog(*[np.arange(6.0).reshape(3, 2)] * 12)
    back = pickle.loads(pickle.dumps(log))
    assert type(back) is StepLog and back.tau_peak is None and np.array_equal(back.x, log.x)

