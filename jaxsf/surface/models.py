"""Surface models behind one interface (paper eqs. 2-4 and the ground truth).

A model is a *static* kind string plus a parameter pytree of arrays:

* ``"quadratic"`` (eq. 2): :class:`QuadraticParams`,
  s(x, y) = t0 + t1 x + t2 y + t3 x^2 + t4 x y + t5 y^2.
* ``"rbfn"`` (eqs. 3-4): :class:`RBFNParams`,
  s(x, y) = sum_i a_i exp(-eps_i^2 ((x - cx_i)^2 + (y - cy_i)^2)).
* ``"ground_truth"``: :class:`jaxsf.surface.spline.BSpline`.

All coordinates are surface-frame coordinates [m].  ``height``,
``gradient`` and ``normal`` have the same signature for every kind, so the
MPC and the sweep switch model by a static choice while a batch (vmap over
the parameter pytree) mixes surfaces.

* ``"mixed"``: :class:`MixedParams`, the kind is *data* (an index into
  :data:`KINDS`) and the parameters hold one slot per kind.  Every function
  dispatches with ``lax.switch``: with an unbatched index only the run's own
  kind executes, so one compiled program (one solver, one estimator) serves
  runs of all three models (the CPU sweep compiles a third of the programs);
  under ``vmap`` over a batched index every branch runs and the results are
  selected.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsf.config import MODEL_KINDS
from jaxsf.surface.spline import BSpline, bspline_height


class QuadraticParams(NamedTuple):
    theta: jnp.ndarray  # (6,) [t0, t1, t2, t3, t4, t5]


class RBFNParams(NamedTuple):
    a: jnp.ndarray  # (n,) weights [m]
    eps: jnp.ndarray  # (n,) shape parameters [1/m]
    c: jnp.ndarray  # (n, 2) centres [m]


def quadratic_features(x, y):
    """Regressors of eq. 2, (6,) for scalar x, y (the model is linear in them)."""
    return jnp.stack([jnp.ones_like(x), x, y, x * x, x * y, y * y])


def quadratic_height(p: QuadraticParams, x, y):
    return quadratic_features(x, y) @ p.theta


def rbfn_height(p: RBFNParams, x, y):
    r2 = (x - p.c[:, 0]) ** 2 + (y - p.c[:, 1]) ** 2
    return jnp.sum(p.a * jnp.exp(-(p.eps ** 2) * r2))


_HEIGHT = {"quadratic": quadratic_height, "rbfn": rbfn_height, "ground_truth": bspline_height}
_PARAMS = {"quadratic": QuadraticParams, "rbfn": RBFNParams, "ground_truth": BSpline}


# The concrete kinds (the configuration's), in the order of MixedParams.kind.
KINDS = MODEL_KINDS
MIXED = "mixed"


class MixedParams(NamedTuple):
    """Parameters of a run whose model kind is data (kind ``"mixed"``).

    kind: () int32, index of the run's model in :data:`KINDS`; the other
    fields hold one parameter pytree per kind, of which only the run's own
    is used (the others keep their placeholder values, see
    :func:`mixed_params`).
    """

    kind: jnp.ndarray
    quadratic: QuadraticParams
    rbfn: RBFNParams
    ground_truth: BSpline


def kind_index(kind: str) -> int:
    """Index of a concrete kind in :data:`KINDS` (ValueError otherwise)."""
    if kind not in KINDS:
        raise ValueError(f"model kind must be one of {KINDS}, got {kind!r}")
    return KINDS.index(kind)


def mixed_params(index, spline: BSpline, n_rbf: int) -> MixedParams:
    """Placeholder MixedParams of a run of model ``KINDS[index]`` (index may
    be traced): zero quadratic coefficients, ``n_rbf`` zero-weight Gaussians
    (eps = 1, centres at 0), and the true surface ``spline`` (used by the
    ground-truth kind, ignored by the others)."""
    return MixedParams(jnp.asarray(index, jnp.int32), QuadraticParams(jnp.zeros(6)),
                       RBFNParams(jnp.zeros(n_rbf), jnp.ones(n_rbf), jnp.zeros((n_rbf, 2))), spline)


def switch_kind(params: MixedParams, fn):
    """``fn(kind, params_of_kind)`` for the run's own kind, by ``lax.switch``
    over :data:`KINDS` (every branch must return the same structure)."""
    return jax.lax.switch(params.kind, [lambda k=k: fn(k, getattr(params, k)) for k in KINDS])


def check_kind(kind: str) -> str:
    if kind not in _HEIGHT and kind != MIXED:
        raise ValueError(f"model kind must be one of {tuple(_HEIGHT) + (MIXED,)}, got {kind!r}")
    return kind


def height(kind: str, params, x, y):
    """s(x, y) [m] for a static model ``kind`` and its parameter pytree."""
    if check_kind(kind) == MIXED:
        return switch_kind(params, lambda k, p: _HEIGHT[k](p, x, y))
    return _HEIGHT[kind](params, x, y)


def gradient(kind: str, params, x, y):
    """(ds/dx, ds/dy), (2,)."""
    if check_kind(kind) == MIXED:
        return switch_kind(params, lambda k, p: gradient(k, p, x, y))
    return jnp.stack(jax.grad(lambda xx, yy: height(kind, params, xx, yy), argnums=(0, 1))(x, y))


def height_jet(kind: str, params, x, y):
    """s and its derivatives up to third order at (x, y), by nested AD.

    Returns (s (), g (2,), H (2, 2), T (2, 2, 2)) with g_m = ds/dx_m,
    H[m, l] = d^2 s / dx_m dx_l, T[m, l, k] = d^3 s / dx_m dx_l dx_k
    (x_0 = x, x_1 = y).  The task Hessian needs T because the normal
    (eq. 14) contains the gradient.
    """
    if check_kind(kind) == MIXED:
        return switch_kind(params, lambda k, p: height_jet(k, p, x, y))
    f = lambda xy: height(kind, params, xy[0], xy[1])  # noqa: E731

    def grad_aux(xy):
        val, g = jax.value_and_grad(f)(xy)
        return g, (val, g)

    def hess_aux(xy):
        H, (val, g) = jax.jacfwd(grad_aux, has_aux=True)(xy)
        return H, (val, g, H)

    T, (val, g, H) = jax.jacfwd(hess_aux, has_aux=True)(jnp.stack([x, y]))
    return val, g, H, T


def normal(kind: str, params, x, y):
    """Unit normal pointing *into* the surface from above, n/|n| with
    n = (ds/dx, ds/dy, -1) (eq. 14)."""
    g = gradient(kind, params, x, y)
    n = jnp.concatenate([g, -jnp.ones((1,), g.dtype)])
    return n / jnp.linalg.norm(n)
