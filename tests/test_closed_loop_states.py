"""sims.closed_loop_states.SteppedLoop, the closed loop stepped from Python,
against the jitted closed loop it is built from (jaxsf.loop.closed_loop)."""
import dataclasses

import jax
import numpy as np
import pytest

import jaxsf
from jaxsf.config import replica_offset
from jaxsf.loop import closed_loop as sim
from jaxsf.surface.spline import make_bspline, surface_frame
from sims.closed_loop_states import SteppedLoop, closed_loop_cost, stack
from tests import drift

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
    """50 steps: the stepped loop (three separately compiled parts) against
    the jitted loop, within the drift that two replicas (docs/scenario.md) of the jitted
    loop show (tests/drift.py), in the states, for every model.  Where the
    loop does not amplify (quadratic, ground truth) also x to 1e-9 and J to
    1e-9 relative over all 50 steps.  The inputs are not compared: the OCP
    is nearly flat in u (docs/scenario.md, "Conditioning"), and rounding
    moves its solution along the flat directions by ~1e-8 whatever the
    states do.  Every step's recorded
    OCP is the one the loop solved: its measured state is the previous
    step's state."""
    cfg, out = loops
    scanned, stepped = out[model]
    ref = scanned[0]
    log = stack(stepped, "log")
    ok, steps = drift.within_replicas(log.x, ref.x, [r.x for r in scanned[1:]])
    assert ok, steps
    if model != "rbfn":
        dx = np.max(np.abs(log.x - ref.x))
        dJ = abs(closed_loop_cost(stepped) - float(np.sum(ref.cost)))
        assert dx <= 1e-9 and dJ <= 1e-9 * float(np.sum(ref.cost)), (dx, dJ)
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
