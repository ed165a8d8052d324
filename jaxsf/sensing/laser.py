"""The line laser: exact beam/surface intersection (docs/scenario.md, "Frames", laser).

Each beam i starts at o_i (world) and points along the task +z axis d.  In
the surface frame the hit is the smallest t in [0, range] with

    g(t) = o_z + t d_z - s(o_x + t d_x, o_y + t d_y) = 0,   g(0) > 0,

found by a fixed sampling bracket followed by a fixed number of safeguarded
Newton steps (Newton inside the bracket, bisection when Newton leaves it), so
the sensor jits and vmaps.  A beam whose origin is not above the surface or
that finds no sign change within range returns ``valid = False`` and a zero
point (never NaN).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsf.config import RobotConfig, ToolConfig
from jaxsf.robot import kinematics
from jaxsf.surface import models
from jaxsf.surface.spline import SurfaceFrame

N_BRACKET = 33  # samples along the beam; 0.40 m / 32 = 12.5 mm spacing
N_REFINE = 30  # safeguarded Newton/bisection steps


class Scan(NamedTuple):
    points: jnp.ndarray  # (n_beams, 3) surface-frame hit points [m], zero where invalid
    valid: jnp.ndarray  # (n_beams,) bool
    ranges: jnp.ndarray  # (n_beams,) distance along the beam [m], laser_range where invalid


def intersect_beam(origin_s, direction_s, kind: str, surf_params, max_range: float, height_fn=None):
    """Range t (scalar) and validity of one beam against a surface model.

    origin_s, direction_s: (3,) in surface-frame coordinates (direction unit).
    ``height_fn(x, y)``: optional surface replacing ``models.height(kind,
    surf_params, .)`` (e.g. the stepped surface of :mod:`jaxsf.loop.faults`); the
    safeguarded bracket/bisection also handles a discontinuous surface.
    """
    if height_fn is None:
        height_fn = lambda x, y: models.height(kind, surf_params, x, y)  # noqa: E731

    def g(t):
        p = origin_s + t * direction_s
        return p[2] - height_fn(p[0], p[1])

    ts = jnp.linspace(0.0, max_range, N_BRACKET)
    gs = jax.vmap(g)(ts)
    above0 = gs[0] > 0.0
    crossing = (gs[:-1] > 0.0) & (gs[1:] <= 0.0)
    idx = jnp.argmax(crossing)  # first sign change
    found = above0 & jnp.any(crossing)
    lo0, hi0 = ts[idx], ts[idx + 1]

    def body(_, c):
        lo, hi, t = c
        gt, dg = jax.value_and_grad(g)(t)
        lo = jnp.where(gt > 0.0, t, lo)
        hi = jnp.where(gt > 0.0, hi, t)
        tn = t - gt / jnp.where(dg == 0.0, -1.0, dg)
        ok = (tn > lo) & (tn < hi) & jnp.isfinite(tn)
        return lo, hi, jnp.where(ok, tn, 0.5 * (lo + hi))

    _, _, t = jax.lax.fori_loop(0, N_REFINE, body, (lo0, hi0, 0.5 * (lo0 + hi0)))
    t = jnp.where(found & jnp.isfinite(t), t, max_range)
    return t, found & jnp.isfinite(t)


def scan(q, kind: str, surf_params, frame: SurfaceFrame, robot: RobotConfig = RobotConfig(),
         tool: ToolConfig = ToolConfig(), key=None, height_fn=None) -> Scan:
    """One laser scan at joint angles ``q`` (6,) against a surface model.

    ``key``: optional PRNG key; with ``tool.noise_sigma > 0`` Gaussian noise of
    that sigma [m] is added to each valid range.  ``height_fn``: see
    :func:`intersect_beam`.
    """
    o_w, d_w = kinematics.laser_beams(q, robot, tool)
    o_s = jax.vmap(frame.to_surface_point)(o_w)
    d_s = frame.to_surface_vector(d_w)
    t, valid = jax.vmap(lambda o: intersect_beam(o, d_s, kind, surf_params, tool.laser_range, height_fn))(o_s)
    if key is not None and tool.noise_sigma > 0.0:
        t = jnp.where(valid, t + tool.noise_sigma * jax.random.normal(key, t.shape), t)
    pts = o_s + t[:, None] * d_s[None, :]
    pts = jnp.where(valid[:, None], pts, 0.0)
    return Scan(pts, valid, jnp.where(valid, t, tool.laser_range))
