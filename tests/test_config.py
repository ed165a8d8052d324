"""Configuration: the scenario's defaults and validation."""
import dataclasses
import math
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxsf.config import (EstimatorConfig, ExperimentConfig, MPCConfig, RobotConfig, SimConfig, SurfaceConfig,
                          SweepConfig, TaskConfig, ToolConfig, default_config, default_sweep)


def test_defaults_equal_spec():
    c = default_config()
    r = c.robot
    assert r.d == (0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922)
    assert r.a == (0.0, -0.612, -0.5723, 0.0, 0.0, 0.0)
    assert r.alpha == (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
    assert (r.q_min, r.q_max, r.qd_max, r.u_max) == (-2 * math.pi, 2 * math.pi, 1.0, 1.0)
    assert r.masses == (7.1, 12.7, 4.27, 2.0, 2.0, 0.365)
    assert r.torque_limits == (330.0, 330.0, 150.0, 56.0, 56.0, 56.0)
    assert r.q_seed == (-0.66, -2.30, -1.38, -1.03, 1.57, 0.91)
    t = c.tool
    assert t.task_offset == 0.20
    assert t.beam_x == pytest.approx(tuple(-0.05 + 0.025 * i for i in range(5)), abs=1e-15)
    assert (t.beam_y, t.beam_z, t.laser_range, t.noise_sigma) == (0.05, -0.10, 0.40, 0.0)
    assert t.n_beams == 5
    s = c.surface
    assert (s.h, s.x0, s.y0, s.nx, s.ny, s.amplitude) == (0.2, 0.1, -1.2, 8, 13, 0.05)
    assert s.frame_rotation == (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    assert s.frame_translation == (0.0, 0.0, 0.0)
    k = c.task
    assert (k.weights, k.lam, k.x_ref, k.v_ref) == ((25.0, 5.0, 5.0, 25.0, 1.0), 1e-9, 0.7, 0.25)
    m = c.mpc
    assert (m.horizon, m.dt, m.tol, m.obj_scale) == (20, 0.01, 1e-9, 1e4)
    e = c.estimator
    assert (e.buffer_len, e.n_rbf, e.mu_quad, e.mu_rbf, e.max_iter, e.eps_init) == (100, 5, 1e-5, 0.1, 10, 10.0)
    assert e.model in ("quadratic", "rbfn", "ground_truth")
    sim = c.sim
    assert (sim.duration, sim.dt, sim.start_xy, sim.n_steps) == (6.0, 0.01, (0.7, -0.75), 600)
    w = default_sweep()
    assert w.seeds == tuple(range(10))
    assert set(w.models) == {"quadratic", "rbfn", "ground_truth"} and len(w.models) == 3
    assert w.horizons == (1, 2, 5, 10, 15, 20, 30, 40, 50)
    assert len(w.seeds) * len(w.models) * len(w.horizons) == 270


@pytest.mark.parametrize("cls, kwargs, field", [
    (MPCConfig, dict(dt=-0.01), "dt"),
    (SimConfig, dict(dt=-0.01), "dt"),
    (MPCConfig, dict(dt=0.0), "dt"),
    (RobotConfig, dict(q_min=1.0, q_max=-1.0), "q_min"),
    (EstimatorConfig, dict(eps_min=60.0), "eps_init"),
    (MPCConfig, dict(horizon=0), "horizon"),
    (MPCConfig, dict(horizon=-3), "horizon"),
    (MPCConfig, dict(kkt_solver="lu"), "kkt_solver"),
    (MPCConfig, dict(num_warps=3), "num_warps"),
    (MPCConfig, dict(num_warps=2.0), "num_warps"),
    (MPCConfig, dict(ls_batch=0), "ls_batch"),
    (MPCConfig, dict(max_ls=4, ls_batch=5), "ls_batch"),
    (SweepConfig, dict(horizons=(1, 0)), "horizons"),
    (TaskConfig, dict(weights=(25.0, float("nan"), 5.0, 25.0, 1.0)), "weights"),
    (TaskConfig, dict(lam=float("nan")), "lam"),
    (EstimatorConfig, dict(model="cubic"), "model"),
    (SweepConfig, dict(models=("rbfn", "spline")), "models"),
    (RobotConfig, dict(d=(0.1, 0.2)), "d"),
    (RobotConfig, dict(masses=(1.0,) * 7), "masses"),
    (TaskConfig, dict(weights=(1.0, 2.0)), "weights"),
    (SimConfig, dict(start_xy=(0.7,)), "start_xy"),
    (SurfaceConfig, dict(frame_translation=(0.0, 0.0)), "frame_translation"),
    (SurfaceConfig, dict(frame_rotation=(1.0, 0, 0, 0, 1.0, 0, 0, 0, -1.0)), "frame_rotation"),  # det -1
    (SurfaceConfig, dict(frame_rotation=(2.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0)), "frame_rotation"),  # not orthonormal
    (SurfaceConfig, dict(frame_rotation=(1.0,) * 9), "frame_rotation"),
    (RobotConfig, dict(qd_max=0.0), "qd_max"),
    (RobotConfig, dict(u_max=-1.0), "u_max"),
    (ToolConfig, dict(laser_range=-0.4), "laser_range"),
    (ToolConfig, dict(noise_sigma=-1e-3), "noise_sigma"),
    (ToolConfig, dict(beam_x=()), "beam_x"),
    (SurfaceConfig, dict(nx=0), "nx"),
    (SurfaceConfig, dict(h=float("inf")), "h"),
    (SimConfig, dict(duration=0.015), "duration"),
    # regressions found by the hypothesis test below
    (RobotConfig, dict(u_max=10**400), "u_max"),
    (RobotConfig, dict(d=(10**400,) * 6), "d"),
    (SweepConfig, dict(seeds=5), "seeds"),
    (SimConfig, dict(dt=5e-324), "duration"),
])
def test_bad_values_raise_naming_field(cls, kwargs, field):
    with pytest.raises(ValueError, match=field):
        cls(**kwargs)


# Out-of-range values and the message each validator prints: the field, its
# allowed range or set, and the value given (jaxsf.config's _positive,
# _int_in and the checks written out in the classes).
RANGE_CASES = [
    (RobotConfig, dict(qd_max=0.0), "qd_max must be in (0, inf], got 0.0"),
    (RobotConfig, dict(masses=(7.1, 12.7, 4.27, 2.0, 2.0, -0.365)), "masses[5] must be in (0, inf], got -0.365"),
    (RobotConfig, dict(torque_limits=(330.0, 0.0, 150.0, 56.0, 56.0, 56.0)),
     "torque_limits[1] must be in (0, inf], got 0.0"),
    (RobotConfig, dict(q_min=7.0), f"q_min must be < q_max, got [7.0, {2 * math.pi}]"),
    (ToolConfig, dict(laser_range=10.5), "laser_range must be in (0, 10.0], got 10.5"),
    (ToolConfig, dict(noise_sigma=-1e-3), "noise_sigma must be in [0, 1.0], got -0.001"),
    (SurfaceConfig, dict(h=0.0), "h must be in (0, 10.0], got 0.0"),
    (SurfaceConfig, dict(nx=1001), "nx must be an integer in [1, 1000], got 1001"),
    (SurfaceConfig, dict(ny=2.0), "ny must be an integer in [1, 1000], got 2.0"),
    (SurfaceConfig, dict(amplitude=1.5), "amplitude must be in [0, 1.0], got 1.5"),
    (TaskConfig, dict(weights=(25.0, 5.0, 5.0, 25.0, -1.0)), "weights[4] must be in [0, 1000000000000.0], got -1.0"),
    (TaskConfig, dict(lam=2e6), "lam must be in [0, 1000000.0], got 2000000.0"),
    (MPCConfig, dict(horizon=0), "horizon must be an integer in [1, 10000], got 0"),
    (MPCConfig, dict(tol=0.0), "tol must be in (0, 1.0], got 0.0"),
    (MPCConfig, dict(max_ls=61), "max_ls must be an integer in [1, 60], got 61"),
    (MPCConfig, dict(max_ls=4, ls_batch=5), "ls_batch must be an integer in [1, 4], got 5"),
    (MPCConfig, dict(num_warps=3), "num_warps must be one of (1, 2, 4, 8), got 3"),
    (MPCConfig, dict(mu_cold=1e4), "mu_cold must be in (0, 1000.0], got 10000.0"),
    (MPCConfig, dict(kkt_solver="lu"), "kkt_solver must be one of ('riccati', 'fused'), got 'lu'"),
    (EstimatorConfig, dict(buffer_len=0), "buffer_len must be an integer in [1, 100000], got 0"),
    (EstimatorConfig, dict(eps_init=60.0), "eps_init must be in [eps_min, eps_max] = [1.0, 50.0], got 60.0"),
    (EstimatorConfig, dict(gate_floor=-0.1), "gate_floor must be in [0, 10.0], got -0.1"),
    (SimConfig, dict(duration=4000.0), "duration must be in (0, 3600.0], got 4000.0"),
    (SimConfig, dict(follow_start=6.0), "follow_start must be in [0, duration=6.0) s, got 6.0"),
    (SweepConfig, dict(replicas=1001), "replicas must be an integer in [0, 1000], got 1001"),
    (SweepConfig, dict(horizons=(1, 0)), "horizons[1] must be an integer in [1, 10000], got 0"),
    (SweepConfig, dict(seeds=(0, -1)), f"seeds[1] must be an integer in [0, {2**63 - 1}], got -1"),
]


@pytest.mark.parametrize("cls,kwargs,message", RANGE_CASES,
                         ids=[f"{c.__name__}-{'-'.join(kw)}" for c, kw, _ in RANGE_CASES])
def test_out_of_range_message_names_field_and_range(cls, kwargs, message):
    with pytest.raises(ValueError, match="^" + re.escape(message) + "$"):
        cls(**kwargs)


def test_experiment_checks_types_and_dt():
    with pytest.raises(ValueError, match="robot"):
        ExperimentConfig(robot="ur10")
    with pytest.raises(ValueError, match="dt"):
        ExperimentConfig(mpc=MPCConfig(dt=0.02))
    c = default_config().replace(mpc=MPCConfig(horizon=5))
    assert c.mpc.horizon == 5 and hash(c) == hash(default_config().replace(mpc=MPCConfig(horizon=5)))


def test_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        default_config().mpc.horizon = 3


_GARBAGE = st.one_of(
    st.none(), st.booleans(), st.integers(), st.integers(min_value=-10**400, max_value=10**400),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=5), st.binary(max_size=4),
    st.complex_numbers(), st.lists(st.one_of(st.floats(), st.integers(), st.text(max_size=2)), max_size=12),
    st.tuples(st.floats(-10, 10), st.floats(-10, 10)), st.just(()), st.dictionaries(st.text(max_size=2), st.integers(),
                                                                                      max_size=2),
)
_CLASSES = [RobotConfig, ToolConfig, SurfaceConfig, TaskConfig, MPCConfig, EstimatorConfig, SimConfig, SweepConfig]


@settings(max_examples=400, deadline=None)
@given(st.data())
def test_garbage_raises_valueerror_or_constructs(data):
    cls = data.draw(st.sampled_from(_CLASSES))
    names = [f.name for f in dataclasses.fields(cls)]
    chosen = data.draw(st.lists(st.sampled_from(names), min_size=1, max_size=3, unique=True))
    kwargs = {n: data.draw(_GARBAGE) for n in chosen}
    try:
        obj = cls(**kwargs)
    except ValueError as exc:
        # The message names a field that was set (a cross-field check names
        # both fields, e.g. "q_min must be < q_max", "eps_init must be in
        # [eps_min, eps_max]", "duration must be a positive multiple of dt").
        assert re.search(r"\b(" + "|".join(chosen) + r")\b", str(exc)), (kwargs, str(exc))
        return
    # Constructed: it must be hashable (static jit argument) and equal to a copy.
    assert hash(obj) == hash(dataclasses.replace(obj))


def _after_setup(setup="gpu=False", **env):
    """(XLA_FLAGS before and after ``import jaxsf``, XLA_FLAGS after
    ``jaxsf.runtime.setup(<setup>)``, x64 before and after it) in a fresh
    interpreter with the environment ``env``."""
    import os
    import subprocess
    import sys

    e = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXSF_KEEP_XLA_FLAGS",
                                                           "XLA_PYTHON_CLIENT_PREALLOCATE")}
    e.update(env)
    code = ("import os; f0 = os.environ.get('XLA_FLAGS'); import jaxsf, jax; f1 = os.environ.get('XLA_FLAGS'); "
            "x0 = jax.config.read('jax_enable_x64'); "
            f"jaxsf.runtime.setup({setup}); "
            "print(repr((f0, f1, os.environ.get('XLA_FLAGS'), x0, jax.config.read('jax_enable_x64'), "
            "os.environ.get('XLA_PYTHON_CLIENT_PREALLOCATE'))))")
    out = subprocess.run([sys.executable, "-c", code], env=e, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return eval(out.stdout.strip().splitlines()[-1])


def test_import_changes_nothing_and_setup_applies_the_settings():
    """``import jaxsf`` leaves XLA_FLAGS and x64 alone; ``runtime.setup``
    enables x64 and adds --xla_cpu_experimental_ynn_fusion_type= and
    --xla_cpu_use_fusion_emitters=false on a jaxlib known to have them,
    keeps other flags, leaves a flag alone that XLA_FLAGS already sets
    (adding the other), and leaves XLA_FLAGS alone when JAXSF_KEEP_XLA_FLAGS
    is set; ``gpu`` adds the command-buffer flag and turns preallocation
    off unless the user set it; ``cpu_devices`` and ``single_thread`` add
    theirs."""
    from importlib import metadata

    from jaxsf.runtime import CPU_FLAGS_JAXLIB

    known = tuple(int(v) for v in metadata.version("jaxlib").split(".")[:2]) in CPU_FLAGS_JAXLIB
    ynn, emit = "--xla_cpu_experimental_ynn_fusion_type=", "--xla_cpu_use_fusion_emitters=false"
    cpu = f"{ynn} {emit}" if known else None
    f0, f1, f2, x0, x1, pre = _after_setup()
    assert (f0, f1, x0) == (None, None, False) and (f2, x1, pre) == (cpu, True, None)
    mine = "--xla_cpu_enable_fast_math=false"
    assert _after_setup(XLA_FLAGS=mine)[2] == mine + (f" {cpu}" if known else "")
    mine = "--xla_cpu_experimental_ynn_fusion_type=LIBRARY_FUSION_TYPE_DOT"
    assert _after_setup(XLA_FLAGS=mine)[2] == (f"{mine} {emit}" if known else mine)
    assert _after_setup(JAXSF_KEEP_XLA_FLAGS="1")[2] is None
    _, _, f2, _, _, pre = _after_setup("gpu=True, cpu_devices=3, single_thread=True")
    assert f2.split()[-3:] == ["--xla_force_host_platform_device_count=3", "--xla_cpu_multi_thread_eigen=false",
                               "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"] and pre == "false"
    assert _after_setup("gpu=True", XLA_PYTHON_CLIENT_PREALLOCATE="true")[5] == "true"
    assert _after_setup("gpu=True", XLA_FLAGS="--xla_gpu_enable_command_buffer=")[2].count("command_buffer") == 1


def test_a_computation_without_float64_is_refused():
    """Without runtime.setup (x64 off) the loop and the solver refuse to
    start, naming what to call."""
    import subprocess
    import sys

    code = ("import jaxsf; from jaxsf.loop import closed_loop as sim; from jaxsf.surface import spline as surfaces; "
            "cfg = jaxsf.default_config(); "
            "r = sim.make_run(surfaces.make_bspline(0), surfaces.surface_frame(cfg.surface), cfg, 2); "
            "sim.loop_init(sim.LoopStatic('quadratic', 2, cfg), r)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode != 0 and "jaxsf.runtime.setup()" in out.stderr, out.stderr[-2000:]
