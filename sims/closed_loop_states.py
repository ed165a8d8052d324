"""The closed loop stepped from Python, with the MPC solve as its own jitted call.

:func:`jaxsf.loop.closed_loop.loop_step` runs a step's three parts in one program,
so the solve inside it cannot be timed from Python, and every step's OCP is
lost.  :class:`SteppedLoop` jits the same three parts apart:

    loop_prepare(s)                   -> Prepared (estimate, OCP data, warm start)
    solver.solve(data, warm)          -> (sol, status, stats), jitted alone
    loop_finish(s, prepared, sol ...) -> (s_next, StepLog)

so it is ``loop_step`` by construction (to rounding: XLA fuses differently
across jit boundaries), and each step also returns the OCP it posed, as a
:class:`StepRecord`.
"""
from __future__ import annotations

import functools
import time
from typing import List, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsf.loop import closed_loop as simulation
from jaxsf.loop.closed_loop import LoopState, LoopStatic, RunParams, StepLog
from jaxsf.mpc import solver
from jaxsf.mpc.ocp import OCPData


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
    """A closed loop of ``static`` and ``run`` (see :mod:`jaxsf.loop.closed_loop`)
    driven step by step; ``solve_fn`` (default: jit of ``solver.solve`` for
    ``static``) may be shared between loops of the same static structure."""

    def __init__(self, static: LoopStatic, run: RunParams, solve_fn=None):
        if static.differentiable or static.timed:
            raise ValueError("SteppedLoop times the solve itself: give it a LoopStatic with differentiable=False "
                             "and timed=False")
        self.static, self.run = static, run
        st, cfg = static.ocp, static.cfg
        self.solve = solve_fn or jax.jit(lambda d, w: solver.solve(st, cfg.mpc, d, w))
        self._prepare, self._finish = _parts(static)

    def init(self) -> LoopState:
        return simulation.loop_init(self.static, self.run)

    def step(self, s: LoopState):
        """One control step: (next LoopState, StepRecord)."""
        p = jax.block_until_ready(self._prepare(self.run, s))
        t0 = time.perf_counter()
        sol, status, stats = jax.block_until_ready(self.solve(p.data, p.warm))
        dt_solve = time.perf_counter() - t0
        s_next, log = self._finish(self.run, s, p, sol, status, stats)
        return s_next, StepRecord(p.data, p.warm, sol, int(status), stats, dt_solve, log)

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


@functools.lru_cache(maxsize=32)
def _parts(static: LoopStatic):
    """The jitted prepare and finish parts of ``static``'s step, the run an
    argument: loops of one static structure share the compiled programs."""
    prepare = jax.jit(lambda run, s: simulation.loop_prepare(static, run, s))
    finish = jax.jit(lambda run, s, p, sol, status, stats: simulation.loop_finish(
        static, run, s, p, sol, status, stats, jnp.float64(jnp.nan)))
    return prepare, finish


def stack(records: List[StepRecord], field: str):
    """Stack one field (a pytree) of a list of StepRecords along a new axis 0 (numpy)."""
    return jax.tree.map(lambda *a: np.stack([np.asarray(v) for v in a]), *[getattr(r, field) for r in records])


def closed_loop_cost(records: List[StepRecord]) -> float:
    """The run's J (docs/scenario.md, "What is measured per run") over the recorded steps."""
    return float(sum(float(r.log.cost) for r in records))
