"""Armijo backtracking on the barrier merit function phi_mu, one
iteration's line search of the interior-point SQP (:mod:`jaxsf.mpc.solver`).

The iterates are dynamically feasible, so phi_mu
(:func:`jaxsf.mpc.barrier.merit`) is an exact merit function; the step
length starts at the fraction-to-boundary length a_p
(:func:`jaxsf.mpc.barrier.step_lengths`) and halves until Armijo's
condition holds (:func:`backtrack`).  Two forms, the same steps:
:func:`line_search` evaluates ``MPCConfig.ls_batch`` trials side by side
(task errors only), :func:`line_search_derivatives` one after another with
the whole derivatives, so that the accepted point's serve the next
iteration.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxsf.mpc import barrier
from jaxsf.mpc.barrier import IPState, Newton, Problem

_ARMIJO = 1e-4


def backtrack(trial, a_p, phi0, dphi, slack, max_ls: int, width: int, skip):
    """Armijo backtracking on the merit function: (alpha, k).

    alpha = a_p 2^-k for the first k in 0..max_ls - 1 with
    trial(alpha) <= phi0 + 1e-4 alpha dphi + slack, else k = max_ls (the
    step is taken anyway: the fraction-to-boundary rule keeps it interior).
    ``trial`` maps a () step length to the () merit at the trial point;
    a_p, phi0, dphi (the merit's directional derivative) and slack are ().
    ``width`` (static) trials are evaluated side by side per loop iteration
    (vmapped), so the result does not depend on it; a power-of-two scale
    makes alpha exact; ``width == max_ls`` is one pass and no loop.
    ``skip``: a problem whose step is discarded (it has finished and is in
    the loop only for its batch) evaluates no trial.
    """
    scale = jnp.asarray([0.5 ** k for k in range(max_ls + width)])
    offsets = jnp.arange(width)

    def cond(ls):
        b, k, found = ls
        return ~found & (b < max_ls)

    def body(ls):
        b, _, _ = ls
        ks = b + offsets
        a = a_p * scale[ks]
        phi = jax.vmap(trial)(a)
        ok = (phi <= phi0 + _ARMIJO * a * dphi + slack) & (ks < max_ls)
        found = jnp.any(ok)
        return b + width, jnp.where(found, b + jnp.argmax(ok), max_ls), found

    if width >= max_ls:
        # One pass holds every trial: no loop, so on a GPU no loop-condition
        # round trip to the host (a skipped problem's trials are discarded).
        _, k, _ = body((jnp.asarray(0), jnp.asarray(max_ls), skip))
        k = jnp.where(skip, max_ls, k)
    else:
        # k stays max_ls unless a trial is accepted (a skipped problem runs none).
        _, k, _ = jax.lax.while_loop(cond, body, (jnp.asarray(0), jnp.asarray(max_ls), skip))
    return a_p * scale[k], k


def line_search(pb: Problem, s: IPState, nt: Newton, a_p):
    """Armijo backtracking on phi_mu from the step length a_p ():
    (alpha (), halvings () int), MPCConfig.ls_batch >= 2 trials side by side
    (sequential trials are :func:`line_search_derivatives`).  A problem that
    is done evaluates no trial."""
    data, c, sol = pb.data, pb.c, s.sol
    # phi_mu at the iterate from the trials' function: s.E (of the derivatives)
    # rounds differently, and near the solution that alone can fail all trials.
    phi0, dphi, slack = _armijo_terms(pb, s, nt, barrier.errors(pb, sol.X))

    def trial(a):
        Ut, Xt = sol.U + a * nt.dU, sol.X + a * nt.dX
        return barrier.merit(data, c, Ut, Xt, barrier.errors(pb, Xt), sol.mu, pb.bnds)

    return backtrack(trial, a_p, phi0, dphi, slack, pb.cfg.max_ls, pb.cfg.ls_batch,
                     s.done | (s.it >= pb.cfg.max_iter))


def _armijo_terms(pb: Problem, s: IPState, nt: Newton, E=None):
    """(phi_mu at the iterate with task errors E (None: s.E), its directional
    derivative along the step, the rounding slack of the Armijo test), all ()."""
    sol = s.sol
    phi0 = barrier.merit(pb.data, pb.c, sol.U, sol.X, s.E if E is None else E, sol.mu, pb.bnds)
    dphi = jnp.sum(nt.r * nt.dU) + jnp.sum(nt.q * nt.dX)
    # Near the solution the predicted decrease is below the rounding of phi
    # (cost ~ 1e1 scaled, decrease ~ 1e-14): then Armijo compares noise, so
    # allow an increase at the level of machine precision (as IPOPT).
    slack = 10.0 * jnp.finfo(jnp.float64).eps * jnp.abs(phi0)
    return phi0, dphi, slack


def line_search_derivatives(pb: Problem, s: IPState, nt: Newton, a_p):
    """:func:`line_search` (sequential trials) whose trials evaluate the
    whole derivatives, so that the accepted point's are at hand: (alpha (),
    halvings () int, (U, X) the accepted point, (E, J, S) there).

    The same steps to the bit: the trials a_p 2^-k, k = 0..max_ls - 1, in
    turn, the first that satisfies Armijo accepted, else a_p 2^-max_ls
    (evaluated as the last trial).  The full step is accepted in most
    iterations, so this costs one evaluation of the derivatives and one
    copy of them in the program, where the plain search evaluates the task
    errors and then the derivatives again at the same point.  A problem
    that is done evaluates no trial (and returns its own derivatives)."""
    data, c, sol, max_ls = pb.data, pb.c, s.sol, pb.cfg.max_ls
    phi0, dphi, slack = _armijo_terms(pb, s, nt)
    scale = jnp.asarray([0.5 ** k for k in range(max_ls + 1)])

    def body(ls):
        k, _, _, _, _ = ls
        a = a_p * scale[k]
        U, X = sol.U + a * nt.dU, sol.X + a * nt.dX
        E, J, S = barrier.derivatives(pb, X)
        ok = (barrier.merit(data, c, U, X, E, sol.mu, pb.bnds) <= phi0 + _ARMIJO * a * dphi + slack) | (k >= max_ls)
        return k + jnp.where(ok, 0, 1), ok, (U, X), (E, J, S), a

    skip = s.done | (s.it >= pb.cfg.max_iter)
    k, _, UX, EJS, alpha = jax.lax.while_loop(lambda ls: ~ls[1], body,
                                              (jnp.asarray(0), skip, (sol.U, sol.X), (s.E, s.J, s.S), a_p * scale[max_ls]))
    return alpha, jnp.where(skip, max_ls, k), UX, EJS
