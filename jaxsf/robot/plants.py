"""Plants the closed loop drives.

A plant maps the measured state x = (q, qd) (12,) and the applied input
u = qddot_ref (6,) over one control interval dt to the next state.  Plants
may carry internal state ``pstate`` beyond x (e.g. the motion controller's
integrated reference of the MJX dynamic plant), threaded through the loop:

    pstate = plant_init(kind, params, x0)
    x, pstate = plant_advance(kind, params, pstate, x, u, dt)
    tau = peak_torque(kind, pstate)   # (6,) peak |joint torque| of the last step

``"double_integrator"`` is the paper's simulation plant, the same exact ZOH
double integrator as the MPC model (eq. 7); its pstate is None and it has no
torque model (``peak_torque`` is NaN).  ``"mjx_ideal"`` and ``"mjx_dynamic"``
(:mod:`jaxsf.mjx.plant`) are registered on first use, so ``import jaxsf``
does not import MJX.  ``plant_step(kind, params, x, u, dt) -> x`` remains for
stateless plants.
"""
from __future__ import annotations

import importlib
from typing import Callable, Dict, NamedTuple, Optional

import jax.numpy as jnp

from jaxsf.robot.kinematics import N_JOINTS

PLANT_KINDS = ("double_integrator", "mjx_ideal", "mjx_dynamic")


def double_integrator_step(params, x, u, dt: float):
    """x+ = (q + dt qd + dt^2/2 u, qd + dt u) for x = (q, qd) (12,), u (6,)."""
    del params
    q, qd = x[:N_JOINTS], x[N_JOINTS:]
    return jnp.concatenate([q + dt * qd + 0.5 * dt * dt * u, qd + dt * u])


class Plant(NamedTuple):
    """A registered plant.

    advance(params, pstate, x, u, dt) -> (x, pstate); init(params, x0) -> pstate;
    peak_torque(pstate) -> (6,) peak |torque| per joint over the last step [N m].
    stateless: True when pstate is always None (``plant_step`` may be used).
    """

    advance: Callable
    init: Callable
    peak_torque: Callable
    stateless: bool


def _no_torque(pstate):
    del pstate
    return jnp.full((N_JOINTS,), jnp.nan)


_PLANTS: Dict[str, Plant] = {}
# Kinds whose module registers them on import (kept out of ``import jaxsf``).
_LAZY = {"mjx_ideal": "jaxsf.mjx.plant", "mjx_dynamic": "jaxsf.mjx.plant"}


def register_plant(kind: str, step: Callable, init: Optional[Callable] = None,
                   peak_torque: Optional[Callable] = None) -> None:
    """Add a plant under a static name.

    Without ``init``, ``step(params, x, u, dt) -> x`` is a stateless plant
    (pstate None, no torque model).  With ``init(params, x0) -> pstate``,
    ``step(params, pstate, x, u, dt) -> (x, pstate)`` and ``peak_torque(pstate)
    -> (6,)`` (NaN when omitted).
    """
    if init is None:
        _PLANTS[kind] = Plant(lambda p, s, x, u, dt: (step(p, x, u, dt), None), lambda p, x0: None,
                              _no_torque, True)
    else:
        _PLANTS[kind] = Plant(step, init, peak_torque or _no_torque, False)


register_plant("double_integrator", double_integrator_step)


def get_plant(kind: str) -> Plant:
    """The registered plant ``kind`` (importing its module on first use)."""
    if kind not in _PLANTS and kind in _LAZY:
        importlib.import_module(_LAZY[kind])
    if kind not in _PLANTS:
        raise ValueError(f"plant must be one of {tuple(sorted(set(_PLANTS) | set(_LAZY)))}, got {kind!r}")
    return _PLANTS[kind]


def plant_init(kind: str, params, x0):
    """Internal state of plant ``kind`` at the start state x0 (None if stateless)."""
    return get_plant(kind).init(params, x0)


def plant_advance(kind: str, params, pstate, x, u, dt: float):
    """One control interval: (x+, pstate+)."""
    return get_plant(kind).advance(params, pstate, x, u, dt)


def peak_torque(kind: str, pstate):
    """(6,) peak |joint torque| during the last step [N m]; NaN without a torque model."""
    return get_plant(kind).peak_torque(pstate)


def plant_step(kind: str, params, x, u, dt: float):
    """x+ of a stateless plant (kept for callers of the original interface)."""
    plant = get_plant(kind)
    if not plant.stateless:
        raise ValueError(f"plant {kind!r} has internal state: use plant_init/plant_advance")
    return plant.advance(params, None, x, u, dt)[0]
