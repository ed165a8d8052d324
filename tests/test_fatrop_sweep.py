"""sims.fatrop_sweep: the closed loop with FATROP as the MPC solver.

* A short FATROP closed loop (ground truth, N = 5, 20 steps, surface 0)
  follows the JAX closed loop of the same run (jaxsf.loop.closed_loop.closed_loop)
  in states, task errors and J, to the tolerances justified below;
* the run store resumes: a second call computes nothing and returns the
  same records.

About 1 minute on a 2-core CPU (most of it compiling the JAX closed loop).
"""
import numpy as np
import pytest

from tests.refsolvers import require_casadi

require_casadi("fatrop")

import jax  # noqa: E402

from jaxsf.loop import closed_loop as sim  # noqa: E402
from jaxsf.mpc import solver  # noqa: E402
from jaxsf.config import ExperimentConfig  # noqa: E402
from jaxsf.surface.spline import make_bspline, surface_frame  # noqa: E402
from jaxsf.sweep import RunKey, RunStore, config_fingerprint  # noqa: E402
from sims import fatrop_sweep as fs  # noqa: E402

KEY = RunKey(0, "ground_truth", 5)
STEPS = 20

# Tolerances.  Both solvers stop at KKT 1e-9 on the 1e4-scaled objective,
# but the OCP is nearly flat in u (lambda = 1e-9; docs/scenario.md, "Conditioning"):
# converged solutions agree in objective to ~1e-8 relative yet differ in u_0
# by up to a few 1e-3 rad/s^2 (measured on this run: 3.6e-3 at steps 8-13,
# where the orientation errors are largest).  So inputs are not compared.  An
# input difference du moves qd by dt du and q by dt^2/2 du per step; the
# feedback then closes the gap (measured: max |dqd| 2.6e-5 rad/s, max |dq|
# 1.8e-7 rad, max |de| 1.8e-7).  The state bounds allow u_0 differences of
# ~1e-2 rad/s^2 (3x the measured) for the few steps they persist: qd 1e-4
# rad/s, q 1e-6 rad, task errors 1e-6 (m, or rad-like).  J changes only to
# second order along the flat directions: measured relative difference 6.9e-10,
# tolerance 1e-8 (the per-step MPC objectives themselves agree only to ~1e-8,
# measured 9.7e-9, so a tighter J bound would test luck, not the loop).
TOL_Q, TOL_QD, TOL_E, TOL_J_REL = 1e-6, 1e-4, 1e-6, 1e-8


@pytest.fixture(scope="module")
def cfg():
    return ExperimentConfig()


@pytest.fixture(scope="module")
def jax_log(cfg):
    static = fs.loop_static(KEY, cfg)
    run = sim.make_run(make_bspline(KEY.seed, cfg.surface), surface_frame(cfg.surface), cfg, KEY.horizon,
                       seed=KEY.seed)
    _, log = jax.jit(lambda r: sim.closed_loop(static, r, STEPS))(run)
    return jax.tree.map(np.asarray, log)


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory, cfg):
    out = str(tmp_path_factory.mktemp("fatrop_sweep"))
    res = fs.run_sweep([KEY], out, cfg, STEPS, progress=False)
    assert res.computed == 1 and res.problems == []
    return out, res


def test_fatrop_loop_follows_jax_loop(cfg, jax_log, store_dir):
    out, res = store_dir
    rec = res.records[0]
    log = RunStore(out, fs.fingerprint(cfg, STEPS)).load_trace(KEY)
    assert log is not None and log.x.shape == (STEPS, 12)
    # every solve converged on both sides; no fallback
    assert rec["fatrop_failures"] == 0 and rec["fallbacks"] == 0 and rec["failures"] == []
    assert np.all(log.mpc_status == solver.SolveStatus.CONVERGED)
    assert np.all(jax_log.mpc_status == solver.SolveStatus.CONVERGED)
    assert rec["max_kkt"] <= cfg.mpc.tol
    dx = np.abs(log.x - jax_log.x)
    assert dx[:, :6].max() <= TOL_Q, dx[:, :6].max()
    assert dx[:, 6:].max() <= TOL_QD, dx[:, 6:].max()
    assert np.abs(log.e - jax_log.e).max() <= TOL_E
    J_jax = float(np.sum(jax_log.cost))
    assert abs(rec["J"] - J_jax) <= TOL_J_REL * J_jax, (rec["J"], J_jax)
    assert rec["J"] == pytest.approx(float(np.sum(log.cost)), rel=1e-12)
    # limits (docs/scenario.md, "What is measured per run")
    assert rec["max_abs_u"] <= cfg.robot.u_max and rec["max_abs_qd"] <= cfg.robot.qd_max
    assert rec["n_steps"] == STEPS and rec["fatrop_ms_median"] > 0 and rec["wall_s"] > 0


def test_rerun_computes_nothing(cfg, store_dir):
    out, first = store_dir
    again = fs.run_sweep([KEY], out, cfg, STEPS, progress=False)
    assert again.computed == 0 and again.problems == []
    assert again.records == first.records
    # another step count is another configuration: not reused
    assert RunStore(out, fs.fingerprint(cfg, STEPS + 1)).load(KEY) is None


def test_compare_ratio(cfg, store_dir):
    _, res = store_dir
    rec = res.records[0]
    jax_rec = dict(rec, J=2.0 * rec["J"], fallbacks=0, status_counts=[STEPS, 0, 0, 0],
                   fingerprint=config_fingerprint(cfg, fs.PLANT))
    fake = {"meta": {"n_steps": STEPS}, "runs": [jax_rec]}
    cmp = fs.compare(res.records, fake, cfg)
    assert cmp["rows"][0]["ratio"] == pytest.approx(0.5)
    assert cmp["per_model"]["ground_truth"]["median"] == pytest.approx(0.5)
    assert cmp["missing"] == [] and cmp["notes"] == []
    assert "J_fatrop / J_jax" in fs.compare_table(cmp)


def test_fingerprint_ignores_the_jax_solver_speed_settings():
    """FATROP runs do not depend on MPCConfig.kkt_solver / num_warps, so stored
    FATROP runs stay valid when those change; any other setting counts."""
    import dataclasses

    cfg = ExperimentConfig()
    fast = cfg.replace(mpc=dataclasses.replace(cfg.mpc, num_warps=4, kkt_solver="fused"))
    assert fs.fingerprint(fast, STEPS) == fs.fingerprint(cfg, STEPS)
    other = cfg.replace(mpc=dataclasses.replace(cfg.mpc, tol=1e-8))
    assert fs.fingerprint(other, STEPS) != fs.fingerprint(cfg, STEPS)
