"""Ground-truth surfaces: the uniform bicubic B-spline of docs/scenario.md, "Surfaces".

    s(x, y) = sum_i sum_j C[i, j] B((x - X0 - i h)/h) B((y - Y0 - j h)/h)

with B the centred cardinal cubic B-spline.  The coefficient matrix is an
array inside :class:`BSpline`, so a batch of surfaces is a batch of pytrees
(``jax.vmap`` over the leading axis).  Also holds the surface frame (eq. 10).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsf.config import SurfaceConfig


class BSpline(NamedTuple):
    """Parameters of a bicubic B-spline surface (all arrays, traceable).

    coef: (nx, ny) coefficients C, first axis x [m].
    h, x0, y0: () knot spacing and grid origin [m].
    """

    coef: jnp.ndarray
    h: jnp.ndarray
    x0: jnp.ndarray
    y0: jnp.ndarray


class SurfaceFrame(NamedTuple):
    """Rigid transform of the surface frame in the world: p_w = R p_s + t."""

    R: jnp.ndarray  # (3, 3)
    t: jnp.ndarray  # (3,)

    def to_surface_point(self, p_w):
        return self.R.T @ (p_w - self.t)

    def to_surface_vector(self, v_w):
        return self.R.T @ v_w

    def to_world_point(self, p_s):
        return self.R @ p_s + self.t

    def to_world_vector(self, v_s):
        return self.R @ v_s


def surface_frame(cfg: SurfaceConfig) -> SurfaceFrame:
    """The surface frame of a :class:`SurfaceConfig` as arrays."""
    return SurfaceFrame(jnp.asarray(cfg.frame_rotation, dtype=jnp.float64).reshape(3, 3),
                        jnp.asarray(cfg.frame_translation, dtype=jnp.float64))


def coefficients(seed: int, cfg: SurfaceConfig = SurfaceConfig()) -> np.ndarray:
    """C = numpy.random.default_rng(seed).uniform(-A, A, size=(nx, ny)), exactly."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return np.random.default_rng(int(seed)).uniform(-cfg.amplitude, cfg.amplitude, size=(cfg.nx, cfg.ny))


def make_bspline(seed_or_coef, cfg: SurfaceConfig = SurfaceConfig()) -> BSpline:
    """A :class:`BSpline` from a seed (docs/scenario.md, "Surfaces") or from a coefficient array."""
    if isinstance(seed_or_coef, (int, np.integer)) and not isinstance(seed_or_coef, bool):
        coef = coefficients(seed_or_coef, cfg)
    else:
        coef = np.asarray(seed_or_coef, dtype=np.float64)
        if coef.shape != (cfg.nx, cfg.ny):
            raise ValueError(f"coef must have shape ({cfg.nx}, {cfg.ny}), got {coef.shape}")
    f = lambda v: jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
    return BSpline(f(coef), f(cfg.h), f(cfg.x0), f(cfg.y0))


def stack_bsplines(splines) -> BSpline:
    """Stack a list of :class:`BSpline` into one batched pytree."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *splines)


def cubic_bspline_basis(t):
    """Centred cardinal cubic B-spline B(t) (C2, support [-2, 2])."""
    at = jnp.abs(t)
    inner = 2.0 / 3.0 - t * t + 0.5 * at ** 3
    outer = (2.0 - jnp.minimum(at, 2.0)) ** 3 / 6.0
    return jnp.where(at < 1.0, inner, jnp.where(at < 2.0, outer, 0.0))


def bspline_height(spline: BSpline, x, y):
    """s(x, y) [m] at scalar surface-frame coordinates x, y [m]."""
    nx, ny = spline.coef.shape
    bx = cubic_bspline_basis((x - spline.x0 - spline.h * jnp.arange(nx)) / spline.h)
    by = cubic_bspline_basis((y - spline.y0 - spline.h * jnp.arange(ny)) / spline.h)
    return bx @ spline.coef @ by


def bspline_gradient(spline: BSpline, x, y):
    """(ds/dx, ds/dy) at (x, y)."""
    return jnp.stack(jax.grad(bspline_height, argnums=(1, 2))(spline, x, y))


def bspline_hessian(spline: BSpline, x, y):
    """2x2 Hessian of s at (x, y)."""
    f = lambda xy: bspline_height(spline, xy[0], xy[1])  # noqa: E731
    return jax.hessian(f)(jnp.stack([x, y]))
