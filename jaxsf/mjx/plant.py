"""MJX plants of the closed loop: the rigid-body UR10 of :mod:`jaxsf.mjx.scene`.

Both plants step the MJX model (DH geometry, UR link masses, gravity, one
torque motor per joint) with ``n_sub`` semi-implicit Euler substeps of
h = dt / n_sub per control interval, MuJoCo's own ``euler`` integrator:

    qd <- qd + h qdd,   q <- q + h qd    (the new qd),

and a motion controller evaluated at every substep.  The controller's
reference q_ref, qd_ref is the applied u (eq. 7) integrated at the substep
rate by the same semi-implicit Euler, carried in the plant state
(:class:`MjxPlantState`) so that x stays (q, qd) as measured: a perfect
controller has zero tracking error, and the PD acts on the dynamic error
only, not on the integrator's lead over the exact ZOH below.

``"mjx_ideal"`` realises eq. 7 through the dynamics: the torque is the
computed torque tau = M(q) u + c(q, qd) (Coriolis, centrifugal and gravity
from MJX's RNE), unlimited, so MJX's forward dynamics returns qdd = u to
rounding.  It differs from the exact ZOH plant only by the integrator: with
qdd = u constant over the interval, from the same (q, qd),

    qd+ = qd + dt u (exact),   q+ = q + dt qd + dt^2 u (n+1)/(2n),

i.e. q+ leads the ZOH q+ by dt^2 u / (2 n_sub) (1e-5 u rad per step with
the default n_sub = 5); over an open-loop run the lead is h/2 (qd_k - qd_0),
at most h = 2e-3 rad for |qd| <= 1 rad/s.

``"mjx_dynamic"`` (beyond the paper) tracks the reference with

    feedforward "reference" (default): tau = ID(q_ref, qd_ref, u)
        + diag(M(q_ref)) (kp (q_ref - q) + kd (qd_ref - qd)),
    feedforward "measured": tau = M(q) (u + kp (q_ref - q) + kd (qd_ref - qd))
        + c(q, qd)  (textbook computed torque; one dynamics pass per substep
        instead of two),

ID the MJX inverse dynamics, then clips tau to +-torque_limits (docs/scenario.md: 330,
330, 150, 56, 56, 56 N m) and applies it through the motors.  kp [1/s^2]
and kd [1/s] are per joint; scaled by the joint inertia they are torque
gains, so one natural frequency fits every joint.  With the "reference"
law the error dynamics are e'' = -M(q)^-1 diag(M(q_ref)) (kp e + kd e'),
whose gain eigenvalues reach ~2.9 on the UR10 (start pose), so explicit
stability of the damping term needs 2.9 kd h < 2 (omega <= ~170 rad/s at
h = 2 ms with zeta = 1).  The peak |tau| over the
substeps of each step and the number of substeps that clipped are logged in
the plant state.

Static choices: the actuators' own ctrlrange clamp is off and the clip is
done here so that the limit is a traced parameter (inf disables it);
constraints are disabled because the MPC keeps q far inside the +-2 pi
joint ranges and the task is contactless (MJX would otherwise run its
constraint solver every substep); Euler's implicit damping is disabled
because the joints have no damping (it would refactor M every substep).

Importing this module registers ``"mjx_ideal"`` and ``"mjx_dynamic"`` (default
:class:`~jaxsf.config.RobotConfig`, ``n_sub`` = 5) in :mod:`jaxsf.robot.plants`;
:func:`register_mjx_plant` registers variants.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxsf.config import RobotConfig, ToolConfig
from jaxsf.mjx import scene as mjx_scene
from jaxsf.robot import plants

DEFAULT_N_SUB = 5  # h = 2 ms for dt = 10 ms, MuJoCo's default timestep
DEFAULT_OMEGA = 50.0  # rad/s, closed-loop natural frequency of the joint PD
DEFAULT_ZETA = 1.0  # critical damping
MODES = ("ideal", "dynamic")
FEEDFORWARDS = ("reference", "measured")


class MjxPlantParams(NamedTuple):
    """Traced parameters of the dynamic plant (all (6,)).

    kp [1/s^2], kd [1/s]: PD gains per joint, in acceleration units (module
    docstring); torque_limits [N m]: actuator limits, inf for none.
    """

    kp: jnp.ndarray
    kd: jnp.ndarray
    torque_limits: jnp.ndarray


class MjxPlantState(NamedTuple):
    """Internal state of an MJX plant.

    q_ref, qd_ref: (6,) the controller's reference at the step boundary;
    tau_peak: (6,) peak |applied torque| per joint over the last step [N m];
    n_clipped: () substeps of the last step in which some joint torque clipped.
    """

    q_ref: jnp.ndarray
    qd_ref: jnp.ndarray
    tau_peak: jnp.ndarray
    n_clipped: jnp.ndarray


def default_params(robot: RobotConfig = RobotConfig(), omega: float = DEFAULT_OMEGA,
                   zeta: float = DEFAULT_ZETA, torque_limits=None) -> MjxPlantParams:
    """kp = omega^2, kd = 2 zeta omega on every joint; torque limits of
    ``robot`` unless given (``np.inf`` for unlimited)."""
    lim = robot.torque_limits if torque_limits is None else torque_limits
    return MjxPlantParams(jnp.full(6, omega ** 2), jnp.full(6, 2.0 * zeta * omega),
                          jnp.broadcast_to(jnp.asarray(lim, dtype=jnp.float64), (6,)))


@functools.lru_cache(maxsize=None)
def plant_model(robot: RobotConfig = RobotConfig(), timestep: float = 0.002):
    """(MjModel, mjx.Model) of the plant: the UR10 with motors and gravity,
    Euler integrator at ``timestep`` [s], actuator clamp, constraints and
    Euler damping off (module docstring)."""
    m = mjx_scene.load_model(mjx_scene.robot_mjcf(robot, ToolConfig(), timestep=timestep))
    m.actuator_ctrllimited[:] = 0
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT | mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    assert np.all(m.dof_damping == 0) and np.all(m.dof_armature == 0)
    # Concrete arrays even when first called inside a trace (the cache outlives it).
    with jax.ensure_compile_time_eval():
        return m, mjx_scene.mjx_module().put_model(m)


def mass_matrix(robot: RobotConfig, q) -> np.ndarray:
    """Joint-space inertia M(q) (6, 6) of the plant model (C MuJoCo)."""
    m, _ = plant_model(robot)
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(q, dtype=np.float64)
    mujoco.mj_forward(m, d)
    M = np.zeros((6, 6))
    mujoco.mj_fullM(m, d, M)
    return M


def inverse_dynamics(robot: RobotConfig, q, qd, qdd):
    """tau (6,) = M(q) qdd + c(q, qd) by ``mjx.inverse`` (gravity included)."""
    mjx = mjx_scene.mjx_module()
    _, mx = plant_model(robot)
    d = mjx.make_data(mx).replace(qpos=q, qvel=qd, qacc=qdd)
    return mjx.inverse(mx, d).qfrc_inverse


def make_plant(mode: str, robot: RobotConfig = RobotConfig(), n_sub: int = DEFAULT_N_SUB,
               feedforward: str = "reference"):
    """(advance, init, peak_torque) of an MJX plant for :func:`plants.register_plant`.

    advance(params, pstate, x, u, dt) -> (x+, pstate+); params: None for
    "ideal" (ignored) or :class:`MjxPlantParams` for "dynamic" (None: the
    :func:`default_params` of ``robot``).  Pure, jittable and vmappable.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if feedforward not in FEEDFORWARDS:
        raise ValueError(f"feedforward must be one of {FEEDFORWARDS}, got {feedforward!r}")
    if not (isinstance(n_sub, int) and n_sub >= 1):
        raise ValueError(f"n_sub must be an int >= 1, got {n_sub!r}")
    mjx = mjx_scene.mjx_module()

    def torque(mx, d, q, qd, q_ref, qd_ref, u, p):
        """Commanded torque from the measured state's Data ``d`` (positions and
        velocities computed)."""
        if mode == "ideal":
            return mjx.mul_m(mx, d, u) + d.qfrc_bias - d.qfrc_passive
        e, ed = q_ref - q, qd_ref - qd
        if feedforward == "measured":
            return mjx.mul_m(mx, d, u + p.kp * e + p.kd * ed) + d.qfrc_bias - d.qfrc_passive
        dr = mjx.inverse(mx, mjx.make_data(mx).replace(qpos=q_ref, qvel=qd_ref, qacc=u))
        return dr.qfrc_inverse + jnp.diagonal(mjx.full_m(mx, dr)) * (p.kp * e + p.kd * ed)

    def advance(params, pstate: MjxPlantState, x, u, dt: float):
        h = dt / n_sub
        _, mx = plant_model(robot, h)
        p = default_params(robot) if params is None else params
        lim = jnp.full(6, jnp.inf) if mode == "ideal" else p.torque_limits

        def substep(carry, _):
            q, qd, q_ref, qd_ref, peak, n_clip = carry
            d = mjx.make_data(mx).replace(qpos=q, qvel=qd)
            # mjx.forward split around the controller, so that M(q) and c(q, qd)
            # come from the same pass as the forward dynamics.
            d = mjx.fwd_velocity(mx, mjx.fwd_position(mx, d))
            tau_cmd = torque(mx, d, q, qd, q_ref, qd_ref, u, p)
            tau = jnp.clip(tau_cmd, -lim, lim)
            d = mjx.fwd_acceleration(mx, mjx.fwd_actuation(mx, d.replace(ctrl=tau)))
            d = mjx.euler(mx, d.replace(qacc=d.qacc_smooth))  # no constraints: qacc = qacc_smooth
            qd_ref = qd_ref + h * u  # the reference by the plant's own integrator
            q_ref = q_ref + h * qd_ref
            return (d.qpos, d.qvel, q_ref, qd_ref, jnp.maximum(peak, jnp.abs(tau)),
                    n_clip + jnp.any(tau != tau_cmd).astype(jnp.int32)), None

        init = (x[:6], x[6:], pstate.q_ref, pstate.qd_ref, jnp.zeros(6, x.dtype), jnp.asarray(0, jnp.int32))
        (q, qd, q_ref, qd_ref, peak, n_clip), _ = jax.lax.scan(substep, init, None, length=n_sub)
        return jnp.concatenate([q, qd]), MjxPlantState(q_ref, qd_ref, peak, n_clip)

    def init(params, x0):
        del params
        return MjxPlantState(x0[:6], x0[6:], jnp.zeros(6, x0.dtype), jnp.asarray(0, jnp.int32))

    def peak_torque(pstate: MjxPlantState):
        return pstate.tau_peak

    return advance, init, peak_torque


def register_mjx_plant(kind: str, mode: str, robot: RobotConfig = RobotConfig(),
                       n_sub: int = DEFAULT_N_SUB, feedforward: str = "reference") -> str:
    """Register an MJX plant variant under ``kind`` (a LoopStatic.plant name); returns kind."""
    plants.register_plant(kind, *make_plant(mode, robot, n_sub, feedforward))
    return kind


register_mjx_plant("mjx_ideal", "ideal")
register_mjx_plant("mjx_dynamic", "dynamic")
