"""sims.closed_loop_states.SteppedLoop, the closed loop stepped from Python,
against the jitted closed loop it is built from (jaxsf.simulation)."""
import dataclasses

import jax
import numpy as np
import pytest

import jaxsf
from jaxsf import simulation as sim
from jaxsf.config import replica_offset
from jaxsf.surfaces import make_bspline, surface_frame
from sims.closed_loop_states import SteppedLoop, closed_loop_cost, stack

STEPS = 50


@pytest.fixture(scope="module")
def loops():
    """Surface 3, N = 5, the three models through one "mixed" static: the
    jitted closed loop (replicas 0..2) and the stepped loop (replica 0)."""
    cfg = jaxsf.default_config()
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, duration=0.5, follow_start=0.2))
    static = sim.LoopStatic("mixed", 5, cfg)
    sp, fr = make_bspline(3, cfg.surface), surface_frame(cfg.surface)
    loop = jax.jit(lambda r: sim.closed_loop(static, r, STEPS)[1])
    out = {}
    for m in ("quadratic", "rbfn", "ground_truth"):
        runs = [sim.make_run(sp, fr, cfg, 5, seed=3, model=m, q0_offset=replica_offset(3, r)) for r in range(3)]
        scanned = [jax.tree.map(np.asarray, loop(r)) for r in runs]
        stepped = SteppedLoop(static, runs[0]).run_steps(STEPS, warmup=False)
        out[m] = (scanned, stepped)
    return cfg, out


@pytest.mark.parametrize("model", ["quadratic", "rbfn", "ground_truth"])
def test_stepped_loop_follows_the_jitted_loop(loops, model):
    """50 steps: the stepped loop's states, inputs and J equal the jitted
    loop's to 1e-9 (quadratic, ground truth).  The RBFN's estimator
    amplifies the rounding difference of the separately compiled parts, so
    there the stepped loop must lie within the distance of the farther of
    two SPEC replicas (start q_0 + d_r, |d_r| ~ 1e-9 rad) of the jitted
    loop.  Every step's recorded OCP is the one the loop solved: its
    measured state is the previous step's state."""
    cfg, out = loops
    scanned, stepped = out[model]
    ref = scanned[0]
    log = stack(stepped, "log")
    dx = np.max(np.abs(log.x - ref.x))
    du = np.max(np.abs(log.u - ref.u))
    dJ = abs(closed_loop_cost(stepped) - float(np.sum(ref.cost)))
    if model == "rbfn":
        rx = max(np.max(np.abs(r.x - ref.x)) for r in scanned[1:])
        ru = max(np.max(np.abs(r.u - ref.u)) for r in scanned[1:])
        rJ = max(abs(float(np.sum(r.cost)) - float(np.sum(ref.cost))) for r in scanned[1:])
        assert dx <= rx and du <= ru and dJ <= rJ, (dx, rx, du, ru, dJ, rJ)
    else:
        assert dx <= 1e-9 and du <= 1e-9 and dJ <= 1e-9 * float(np.sum(ref.cost)), (dx, du, dJ)
    x0 = stack(stepped, "data").x0
    np.testing.assert_array_equal(x0[1:], log.x[:-1])
    assert all(r.status == 0 for r in stepped) and all(r.solve_s > 0 for r in stepped)
    assert np.max(np.abs(log.u)) <= cfg.robot.u_max


def test_stepped_loop_refuses_a_timed_or_differentiable_static():
    cfg = jaxsf.default_config()
    run = sim.make_run(make_bspline(0, cfg.surface), surface_frame(cfg.surface), cfg, 2)
    for kw in ({"timed": True}, {"differentiable": True}):
        with pytest.raises(ValueError, match="timed=False"):
            SteppedLoop(sim.LoopStatic("quadratic", 2, cfg, **kw), run)
