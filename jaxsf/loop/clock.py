"""Wall-clock time of a stage inside a jitted program (claim 5, Fig. 6).

``timed(fn, *args)`` runs ``fn(*args)`` between two host callbacks that read
``time.perf_counter`` and returns ``(fn(*args), seconds)``.  XLA orders ops
only by their data dependencies, so the callbacks are tied to the stage:
the first reads every leaf of ``args`` (it runs once they are computed) and
every floating-point leaf of ``args`` gets ``0 * t0`` added (the stage
starts after it); the second reads every leaf of the result, and the
result's floating-point leaves get ``0 * t1`` added (what follows waits for
it).  Adding an exact zero changes no value.

The time is that of the stage as the program runs it: single-instance
where the program runs one closed loop at a time (the CPU sweep, run by
run), a batch's under ``vmap``.  Each callback costs a few microseconds.
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import io_callback


def _now(_):
    return np.float64(time.perf_counter())


def _stamp(tree) -> jnp.ndarray:
    """perf_counter() [s] once every leaf of ``tree`` is computed."""
    leaves = [jnp.sum(jnp.asarray(v, jnp.float64)) for v in jax.tree.leaves(tree)]
    dep = jnp.sum(jnp.stack(leaves)) if leaves else jnp.float64(0.0)
    return io_callback(_now, jax.ShapeDtypeStruct((), jnp.float64), dep)


def after(t, tree):
    """``tree`` with ``0 * t`` added to its floating-point leaves."""
    z = 0.0 * t

    def tie(v):
        v = jnp.asarray(v)
        return v + z.astype(v.dtype) if jnp.issubdtype(v.dtype, jnp.floating) else v

    return jax.tree.map(tie, tree)


def timed(fn, *args, tie_in=None, tie_out=None):
    """(fn(*args), wall seconds of fn between two host clock reads).

    ``tie_in(args, t) -> args`` and ``tie_out(out, t) -> out`` attach the
    clock reads to the stage (default: every floating-point leaf, see
    :func:`after`).  A stage whose inputs feed a large loop (the MPC solve)
    ties one leaf its whole computation depends on instead: adding even an
    exact zero to every input of the solver's loop made XLA:CPU run it about
    100x slower."""
    tie_in = tie_in or (lambda a, t: after(t, a))
    tie_out = tie_out or (lambda o, t: after(t, o))
    t0 = _stamp(args)
    out = fn(*tie_in(args, t0))
    t1 = _stamp(out)
    return tie_out(out, t1), t1 - t0
