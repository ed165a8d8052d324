"""The closed loop stepped from Python, with the MPC solve as its own jitted call.

:func:`jaxsf.simulation.loop_step` fuses scan, estimate, solve and plant into
one program, so the solve inside it cannot be timed, and every step's OCP is
lost.  :class:`SteppedLoop` runs the *same* step split in three jitted parts:

    prepare(s)                -> (est, data, warm)     scan + estimator + OCP data
    solve(data, warm)         -> (sol, status, stats)  jaxsf.solver.solve, jitted alone
    finish(s, est, warm, ...) -> (s_next, StepLog)     safe input, plant, bookkeeping

``finish`` o ``solve`` o ``prepare`` is ``loop_step`` line by line (the
benchmark times ``solve`` in the loop; the tests re-solve the recorded
OCPs), so a :class:`SteppedLoop` follows the closed loop's trajectory (to
rounding: XLA fuses differently across jit boundaries).  Each step also
returns the OCP it posed, as a :class:`StepRecord`.
"""
from __future__ import annotations

import time
from typing import List, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsf import estimation, plants, simulation, solver, tasks
from jaxsf.ocp import OCPData, make_data
from jaxsf.simulation import LoopState, LoopStatic, RunParams, StepLog


class StepRecord(NamedTuple):
    """One step's OCP as the closed loop posed it (numpy/jax arrays).

    data: the :class:`OCPData` (measured state x_k, the estimate, frame, task).
    warm: the warm start (shift of the previous solution).  sol, status,
    stats: what the jitted solve returned.  solve_s: its wall time [s]
    (``block_until_ready``).  log: the step's StepLog.
    """

    data: OCPData
    warm: solver.Solution
    sol: solver.Solution
    status: int
    stats: solver.Stats
    solve_s: float
    log: StepLog


class SteppedLoop:
    """A closed loop of ``static`` and ``run`` (see :mod:`jaxsf.simulation`)
    driven step by step; ``solve_fn`` (default: jit of ``solver.solve`` for
    ``static``) may be shared between loops of the same static structure."""

    def __init__(self, static: LoopStatic, run: RunParams, solve_fn=None):
        self.static, self.run = static, run
        st, cfg = static.ocp, static.cfg
        self.solve = solve_fn or jax.jit(lambda d, w: solver.solve(st, cfg.mpc, d, w))
        self._prepare = jax.jit(self._prepare_impl)
        self._finish = jax.jit(self._finish_impl)

    # The two halves of simulation.loop_step around its solver.solve call.
    def _prepare_impl(self, s: LoopState):
        static, run, cfg = self.static, self.run, self.static.cfg
        key, sk = jax.random.split(s.key)
        sc = simulation._scan(static, run, s.x, sk)
        stepped = estimation.estimator_step(static.kind, s.est, sc, cfg.estimator)
        est = jax.tree.map(lambda a, b: jnp.where(s.k == 0, a, b), s.est, stepped)
        data = make_data(s.x, est.params, run.frame, run.task, static.horizon, run.horizon)
        return est, data, solver.shift(s.sol, run.horizon), key, jnp.sum(sc.valid)

    def _finish_impl(self, s: LoopState, est, warm, key, n_valid, sol, status, stats):
        static, run, cfg = self.static, self.run, self.static.cfg
        st = static.ocp
        u, fb = solver.safe_input(st, s.x, sol, status, warm.U[0])
        x_next = plants.plant_step(static.plant, run.plant, s.x, u, cfg.sim.dt)
        sol = jax.tree.map(lambda a, b: jnp.where(fb, a, b), warm, sol)
        ev = tasks.task_params(cfg.task)
        e = tasks.task_errors(x_next, "ground_truth", run.spline, run.frame, ev, cfg.robot, cfg.tool)
        cost = cfg.sim.dt * tasks.stage_cost(e, u, ev)
        log = StepLog(x_next, u, e, cost, status, stats.iterations, stats.kkt, stats.objective, fb,
                      est.status, est.iterations, n_valid)
        return LoopState(x_next, est, sol, key, s.k + 1, s.ik_residual), log

    def init(self) -> LoopState:
        return simulation.loop_init(self.static, self.run)

    def step(self, s: LoopState):
        """One control step: (next LoopState, StepRecord)."""
        est, data, warm, key, n_valid = self._prepare(s)
        jax.block_until_ready((data, warm))
        t0 = time.perf_counter()
        sol, status, stats = jax.block_until_ready(self.solve(data, warm))
        dt_solve = time.perf_counter() - t0
        s_next, log = self._finish(s, est, warm, key, n_valid, sol, status, stats)
        return s_next, StepRecord(data, warm, sol, int(status), stats, dt_solve, log)

    def run_steps(self, n_steps: int, warmup: bool = True) -> List[StepRecord]:
        """``n_steps`` steps from :meth:`init`.  ``warmup``: call (compile) every
        jitted part once first, so no recorded time includes compilation."""
        s = self.init()
        if warmup:
            self.step(s)
        out = []
        for _ in range(n_steps):
            s, rec = self.step(s)
            out.append(rec)
        return out


def stack(records: List[StepRecord], field: str):
    """Stack one field (a pytree) of a list of StepRecords along a new axis 0 (numpy)."""
    return jax.tree.map(lambda *a: np.stack([np.asarray(v) for v in a]), *[getattr(r, field) for r in records])


def closed_loop_cost(records: List[StepRecord]) -> float:
    """The run's J (SPEC "What is measured per run") over the recorded steps."""
    return float(sum(float(r.log.cost) for r in records))
