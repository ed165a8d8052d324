"""Plants the closed loop drives: ``plant_step(kind, params, x, u, dt) -> x``.

``"double_integrator"`` is the paper's simulation plant, the same exact ZOH
double integrator as the MPC model (eq. 7).  Other plants (MJX) register
here behind the same signature.
"""
from __future__ import annotations

from typing import Callable, Dict

import jax.numpy as jnp

from jaxsf.ocp import NU

PLANT_KINDS = ("double_integrator",)


def double_integrator_step(params, x, u, dt: float):
    """x+ = (q + dt qd + dt^2/2 u, qd + dt u) for x = (q, qd) (12,), u (6,)."""
    del params
    q, qd = x[:NU], x[NU:]
    return jnp.concatenate([q + dt * qd + 0.5 * dt * dt * u, qd + dt * u])


_PLANTS: Dict[str, Callable] = {"double_integrator": double_integrator_step}


def register_plant(kind: str, step: Callable) -> None:
    """Add a plant ``step(params, x, u, dt) -> x`` under a static name."""
    _PLANTS[kind] = step


def plant_step(kind: str, params, x, u, dt: float):
    if kind not in _PLANTS:
        raise ValueError(f"plant must be one of {tuple(_PLANTS)}, got {kind!r}")
    return _PLANTS[kind](params, x, u, dt)
