"""The sweep's figures (Figs. 4-6 and one run's traces) as jobs drawn in this
process or side by side in worker processes started while the sweep computes.

A job is ``(fn, args, kwargs)``: ``fn`` a module-level function (picklable by
name), its arguments plain data (run records, the timing table, the frozen
ExperimentConfig, a RunKey, a StepLog of numpy arrays).  :func:`sweep_figures`
lists a sweep's jobs; :class:`FigurePool` runs them, in ``workers`` spawned
processes or, with 0, one after another here: the same functions either way,
so the PNGs are the same.

Why processes: drawn one after another in the sweep's process, the figures
took several seconds of a ~38 s GPU sweep (on a 16-core host: importing
matplotlib ~0.8 s, each savefig 0.3-0.5 s, tight_layout ~0.24 s per figure,
Fig. 4's two small CPU jits); matplotlib holds the GIL while drawing, so
threads would not overlap them.  The processes start, and import matplotlib
and jaxsf, when the pool is made (before the sweep), so at the end only the
drawing remains.
"""
from __future__ import annotations

import os
import sys
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np

# The pool never needs more processes than a sweep has figures.
MAX_WORKERS = 4

Job = Tuple[Callable, tuple, dict]


def figure_workers(requested: Optional[int] = None) -> int:
    """Processes the figures are drawn in: ``requested`` if given (0: in this
    process), else :data:`MAX_WORKERS` when the default JAX backend is not the
    CPU or this machine has at least 8 cores, and 0 otherwise.

    Why serial on a small CPU: there the sweep itself runs on every core (one
    worker process per core), so processes warming up beside it slow it down,
    and at the end 4 processes would share 2 cores.
    """
    if requested is not None:
        if requested < 0:
            raise ValueError(f"--figure-workers must be >= 0, got {requested}")
        return min(requested, MAX_WORKERS)
    import jax

    return MAX_WORKERS if jax.default_backend() != "cpu" or (os.cpu_count() or 1) >= 8 else 0


def fig4(cfg, key, log, path: str) -> None:
    """Fig. 4 of run ``key`` (jaxsf.report.figures.fig4): its surface and the task
    frame's path computed from the logged states ``log.x``."""
    import jax
    import jax.numpy as jnp

    from jaxsf.report import figures
    from jaxsf.robot import kinematics
    from jaxsf.surface.spline import bspline_height, make_bspline, surface_frame
    from jaxsf.sweep import on_host

    # On the CPU and jitted: on a GPU the eager vmapped kinematics were
    # dozens of small device ops, each compiled on its own.
    with on_host():
        sp = make_bspline(key.seed, cfg.surface)
        fr = surface_frame(cfg.surface)
        P = jax.jit(jax.vmap(lambda x: fr.to_surface_point(kinematics.task_position(x[:6], cfg.robot, cfg.tool))))(
            jnp.asarray(log.x))
        h = jax.jit(lambda x, y: jax.vmap(bspline_height, (None, 0, 0))(sp, x.reshape(-1), y.reshape(-1))
                    .reshape(x.shape))
        figures.fig4(lambda x, y: np.asarray(h(jnp.asarray(x), jnp.asarray(y))), np.asarray(P), path,
                    title=f"surface {key.seed} and the task-frame path ({key.name})")


def sweep_figures(out: str, records, timing, cfg, key, log) -> List[Job]:
    """The jobs drawing a sweep's figures into ``out``: fig5.png (J against
    horizon, from ``records``), fig6.png (compute times, from ``timing``,
    may be None) and, when ``log`` (run ``key``'s StepLog) is not None,
    fig4.png and trace_<key>.png.  Fig. 4 first: the longest (it compiles
    two small functions), so it starts first in a pool."""
    from jaxsf.report import figures

    jobs = []
    if log is not None:
        jobs.append((fig4, (cfg, key, log, os.path.join(out, "fig4.png")), {}))
    jobs += [(figures.fig5, (records, os.path.join(out, "fig5.png")), dict(follow_start=cfg.sim.follow_start)),
             (figures.fig6, (timing, os.path.join(out, "fig6.png")), {})]
    if log is not None:
        jobs.append((figures.trace_figure, (log, os.path.join(out, f"trace_{key.name}.png")),
                     dict(title=key.name, u_max=cfg.robot.u_max, qd_max=cfg.robot.qd_max, dt=cfg.sim.dt,
                          follow_start=cfg.sim.follow_start)))
    return jobs


def _warm() -> None:
    """Initializer of a pool process: CPU-only JAX, and the imports the jobs
    need (matplotlib with Agg, jaxsf.report.figures and what :func:`fig4` uses), paid
    while the sweep computes.  The process ignores Ctrl-C (the sweep's
    process shuts the pool down; the terminal's SIGINT reaches the whole
    process group), exits when the sweep's process is gone, even SIGKILLed
    (an idle pool process otherwise waits on its queue forever), and exits
    without Python's teardown when shut down (:func:`_exit_now`)."""
    import atexit
    import signal
    import threading
    from multiprocessing import connection, parent_process

    # Before jax is imported: a figure process must never take a GPU (its
    # memory, a context).  Hiding the devices also covers a library that
    # initialises CUDA itself.
    os.environ["JAX_PLATFORMS"] = "cpu"
    os.environ["CUDA_VISIBLE_DEVICES"] = ""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = parent_process()
    if parent is not None:
        def watch():
            connection.wait([parent.sentinel])
            os._exit(3)

        threading.Thread(target=watch, daemon=True).start()
    import jax

    # In case a __main__ the spawn re-ran imported jax before the line above.
    jax.config.update("jax_platforms", "cpu")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401
    from mpl_toolkits import mplot3d  # noqa: F401  (Fig. 4's 3-D axes)

    from jaxsf import runtime  # noqa: F401
    from jaxsf.report import figures
    from jaxsf.robot import kinematics
    from jaxsf.surface import spline as surfaces
    from jaxsf import sweep

    runtime.setup(gpu=False)  # float64, as in the sweep's process

    # Registered after jax's and matplotlib's own handlers, so run before
    # them: once the pool shuts the process down (its results sent, its
    # files written and closed) it exits without Python's teardown, which
    # with jax loaded took ~1.3 s per process on the 2-core CPU, time the
    # sweep's process spends waiting in shutdown(wait=True).
    atexit.register(_exit_now)


def _exit_now() -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _noop() -> None:
    """A task that makes a process start (a spawn pool starts one per task
    submitted while none is idle)."""


def _run(job: Job):
    fn, args, kwargs = job
    return fn(*args, **kwargs)


class FigurePool:
    """Draws figure jobs (:func:`sweep_figures`) in ``workers`` processes, or
    one after another in this process with ``workers`` 0.

    The processes are spawned (never forked: the sweep's process runs JAX's
    threads and may hold a GPU) when the pool is made, and warm up at once
    (:func:`_warm`), so make it before the sweep computes.  If the pool cannot
    start, or breaks (a process dies), the jobs it did not finish are drawn
    here, after a one-line ``note:``.  Use it as a context manager: leaving
    shuts the processes down and waits for them, cancelling queued jobs when
    leaving on an exception (Ctrl-C included).
    """

    def __init__(self, workers: int):
        self.workers = 0  # processes drawing; 0 once the pool is gone (cannot start, broke)
        self._pool = None
        if workers <= 0:
            return
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures.process import BrokenProcessPool

        try:
            self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_warm)
            for _ in range(workers):
                self._pool.submit(_noop)
            self.workers = workers
        except (OSError, BrokenProcessPool) as exc:
            self._give_up(exc)

    def _give_up(self, exc: BaseException) -> None:
        print(f"note: figure processes unavailable ({type(exc).__name__}: {exc}); drawing the figures here",
              flush=True)
        self.workers = 0
        if self._pool is not None:
            pool, self._pool = self._pool, None
            pool.shutdown(wait=True, cancel_futures=True)

    def render(self, jobs: Sequence[Job]) -> int:
        """Draw ``jobs`` and return when all are done; returns how many
        processes drew them (0: this process).  A job's exception is
        re-raised (the first in job order, with the worker's traceback as its
        cause) after the other jobs have finished."""
        from concurrent.futures import wait
        from concurrent.futures.process import BrokenProcessPool

        futures = [None] * len(jobs)
        refused = None
        if self._pool is not None:
            try:
                for i, job in enumerate(jobs):
                    futures[i] = self._pool.submit(_run, job)
            except (OSError, BrokenProcessPool) as exc:
                refused = exc  # the jobs not submitted are drawn below
            wait([f for f in futures if f is not None])
        failed = None
        for f, job in zip(futures, jobs):
            exc = None if f is None else f.exception()
            if f is not None and exc is None:
                continue
            if f is None or isinstance(exc, BrokenProcessPool):  # never taken, or its process died
                if self._pool is not None:
                    self._give_up(exc or refused)
                _run(job)
            elif failed is None:
                failed = f
        if failed is not None:
            failed.result()  # raises the job's exception
        return self.workers

    def close(self, cancel: bool = False) -> None:
        """Shut the processes down and wait for them (``cancel``: drop queued jobs)."""
        if self._pool is not None:
            pool, self._pool = self._pool, None
            pool.shutdown(wait=True, cancel_futures=cancel)

    def __enter__(self) -> "FigurePool":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(cancel=exc_type is not None)
