"""The claim rules on constructed records, J and J_follow against an
independent numpy recomputation, replicas, and the in-program clock."""
import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.experimental import io_callback

import jaxsf
from jaxsf.config import replica_offset
from jaxsf.loop import clock, closed_loop as sim
from jaxsf.mpc import tasks
from jaxsf.report import claims
from jaxsf.surface.spline import make_bspline, surface_frame
from jaxsf import sweep as sw
from tests import np_model

SEEDS = tuple(range(10))


def _records(ratio_of, horizons=(5, 10), models=("quadratic", "rbfn", "ground_truth"), replicas=1):
    """Records whose J and J_follow are 1e-3 * ratio_of(model, N, seed, replica)."""
    return [{"model": m, "horizon": n, "seed": s, "replica": r, "J": 1e-3 * ratio_of(m, n, s, r),
             "J_follow": 1e-4 * ratio_of(m, n, s, r), "status_counts": [600, 0, 0, 0], "fallbacks": 0,
             "max_abs_u": 1.0, "max_abs_qd": 0.5}
            for m in models for n in horizons for s in SEEDS for r in range(replicas)]


def _row(rows, claim, metric, model=None):
    (r,) = [r for r in rows if r["claim"] == claim and r["metric"] == metric and r.get("model") == model]
    return r


def test_bootstrap_interval_is_the_percentile_bootstrap_of_the_median():
    """bootstrap_median: the median and the 2.5/97.5 percentiles of 10,000
    medians of resamples drawn by default_rng(0) (a loop written out here),
    deterministic; on 40 values (finer than the 10 surfaces' discrete
    medians) the same interval as scipy's percentile bootstrap to the
    resampling error (5 % of the interval's width)."""
    from scipy import stats

    v = np.random.default_rng(5).lognormal(0.0, 0.3, 10)
    med, lo, hi = claims.bootstrap_median(v)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, v.size, size=(10_000, v.size))
    meds = np.array([np.median(v[i]) for i in idx])
    assert med == np.median(v)
    assert (lo, hi) == tuple(np.percentile(meds, [2.5, 97.5]))
    assert claims.bootstrap_median(v) == (med, lo, hi)
    w = np.random.default_rng(6).lognormal(0.0, 0.3, 40)
    _, lo, hi = claims.bootstrap_median(w)
    ref = stats.bootstrap((w,), np.median, n_resamples=10_000, method="percentile", rng=1).confidence_interval
    assert abs(ref.low - lo) < 0.05 * (hi - lo) and abs(ref.high - hi) < 0.05 * (hi - lo)
    with pytest.raises(ValueError, match="non-empty"):
        claims.bootstrap_median([])


def test_claim1_holds_reversed_undecided_per_horizon():
    """RBFN 20 % lower on every surface at N = 5, 20 % higher at N = 10, and
    lower on half the surfaces, higher on the other half at N = 20: holds,
    reversed and undecided, on J and on J_follow alike."""
    def ratio(m, n, s, r):
        if m != "rbfn":
            return 1.0 + 0.1 * s
        f = {5: 0.8, 10: 1.2, 20: 0.8 if s % 2 else 1.25}[n]
        return f * (1.0 + 0.1 * s) * (1.0 + 0.01 * np.sin(s))

    rows = claims.judge(_records(ratio, horizons=(5, 10, 20)))
    for metric in ("J", "J_follow"):
        r = _row(rows, 1, metric)
        assert (r["holds"], r["reversed"], r["undecided"]) == ([5], [10], [20])
        assert r["verdict"] == "MIXED"
        e5 = r["per_horizon"][0]
        assert e5["hi"] < 1 and e5["lo"] <= e5["median"] <= e5["hi"] and e5["n_surfaces"] == 10


def test_claim2_needs_both_ratios_below_one():
    """Ground truth below both models: holds; below the quadratic but above
    the RBFN on every surface: reversed."""
    def ratio(m, n, s, r):
        base = 1.0 + s
        if m == "ground_truth":
            return 0.5 * base if n == 5 else 0.9 * base
        return base if m == "quadratic" else (base if n == 5 else 0.8 * base)

    r = _row(claims.judge(_records(ratio)), 2, "J")
    assert r["holds"] == [5] and r["reversed"] == [10]
    assert r["per_horizon"][1]["gt_over_quad"]["verdict"] == "holds"
    assert r["per_horizon"][1]["gt_over_rbfn"]["verdict"] == "reversed"


def test_claim3_a_rise_inside_the_interval_does_not_count():
    """J(40)/J(30) with a median of 1.0027 but surfaces scattered by +-5 %
    is undecided, not a rise; a rise by 10 % on every surface is one; the
    drop from N = 1 to 15 exceeding the drop from 15 to 50 is diminishing
    returns."""
    level = {1: 10.0, 15: 3.0, 30: 2.0, 40: 2.0, 50: 1.8}
    scatter = np.array([-0.05, 0.05, -0.04, 0.04, -0.03, 0.03, 0.0054, 0.0054, -0.01, 0.01])

    def ratio(m, n, s, r):
        f = level[n] * (1.0 + 0.1 * s)
        if n == 40:
            f *= 1.0 + scatter[s]
        if m == "quadratic" and n == 50:
            f = level[40] * (1.0 + 0.1 * s) * 1.1
        return f

    rs = _records(ratio, horizons=(1, 15, 30, 40, 50), models=("rbfn", "quadratic"))
    rows = claims.judge(rs)
    rb = _row(rows, 3, "J", "rbfn")
    step = [s for s in rb["steps"] if s["step"] == "30->40"][0]
    assert step["median"] > 1.0 and step["verdict"] == "undecided"
    assert rb["rises"] == [] and "30->40" in rb["flat"]
    assert rb["diminishing"]["verdict"] == "holds" and rb["verdict"] == "HOLDS"
    qu = _row(rows, 3, "J", "quadratic")
    assert qu["rises"] == ["40->50"] and qu["verdict"] == "DOES NOT HOLD"
    # a plain comparison of medians would call 30 -> 40 a rise
    med = {n: np.median([r["J"] for r in rs if r["model"] == "rbfn" and r["horizon"] == n]) for n in (30, 40)}
    assert med[40] > med[30]


def test_replicas_are_pooled_by_their_median_before_the_ratios():
    """Three replicas per surface, one an outlier: the claim follows the
    replicas' median (RBFN 10 % lower), not replica 0 (higher)."""
    def ratio(m, n, s, r):
        if m != "rbfn":
            return 1.0
        return 3.0 if r == 0 else 0.9

    r = _row(claims.judge(_records(ratio, replicas=3)), 1, "J")
    assert r["holds"] == [5, 10]
    spread = claims.replica_spread(_records(ratio, replicas=3))
    rb = [x for x in spread if x["model"] == "rbfn" and x["metric"] == "J"][0]
    assert rb["replicas"] == 3 and rb["n_surfaces"] == 10
    assert rb["median"] == pytest.approx(3.0 / 0.9 - 1.0) and rb["within_tol"] == pytest.approx(2 / 3)
    assert claims.replica_spread(_records(ratio, replicas=1)) == []


def test_claims_4_and_5_and_the_table():
    rec = {"model": "rbfn", "horizon": 5, "seed": 0, "J": 1.0, "J_follow": 0.5, "status_counts": [10, 0, 0, 0],
           "max_abs_u": 1.0, "max_abs_qd": 0.5, "fallbacks": 0, "mpc_ms": [1.0, 2.0, 3.0], "est_ms": [0.1, 0.2, 0.3]}
    rows = claims.judge([rec, dict(rec, seed=1, mpc_ms=[2.0, 12.0, 20.0])],
                        claims.timing_from_records([rec, dict(rec, seed=1, mpc_ms=[2.0, 12.0, 20.0])], "m"))
    c4, c5 = rows[-2], rows[-1]
    assert c4["verdict"] == "HOLDS" and c4["solves"] == 20
    assert c5["verdict"] == "DOES NOT HOLD" and c5["worst_mpc_p95_ms"] == 12.0
    assert c5["worst_estimator_p95_ms"] == 0.2
    bad = claims.judge([dict(rec, max_abs_u=1.0 + 1e-9)])[-2]
    assert bad["verdict"] == "DOES NOT HOLD"
    assert claims.judge([dict(rec, status_counts=[9, 1, 0, 0])])[-2]["verdict"] == "DOES NOT HOLD"
    t = claims.timing_from_records([rec])
    assert t["mpc"]["rbfn"][5] == {"median_ms": 1.0, "p95_ms": 2.0, "max_ms": 3.0, "runs": 1}
    assert claims.timing_from_records([dict(rec, mpc_ms=[None] * 3)]) is None
    assert claims.judge([dict(rec, mpc_ms=[None] * 3)])[-1]["verdict"] == "n/a"
    text = claims.table(claims.judge(_records(lambda m, n, s, r: (1.0 + s) / n, horizons=(1, 15, 50))))
    assert "n/a" not in "\n".join(text.splitlines()[:-2])  # only claim 5 (untimed records) lacks data
    json.dumps(rows)  # claims.json is plain JSON


def test_timed_stage_contains_its_work_and_starts_after_its_inputs():
    """clock.timed: the values are fn's to the bit; a stage that sleeps
    20 ms measures at least that; an input that takes 60 ms to produce is
    not counted (the first clock read waits for it)."""
    def sleepy(seconds):
        def f(x):
            time.sleep(seconds)
            return x
        return lambda x: io_callback(f, jax.ShapeDtypeStruct(x.shape, x.dtype), x)

    @jax.jit
    def prog(x):
        slow_input = sleepy(0.06)(x)
        out, t = clock.timed(lambda y: jnp.sin(sleepy(0.02)(y)) * 2.0, slow_input)
        return out, t

    x = jnp.linspace(0.0, 1.0, 7)
    out, t = prog(x)
    np.testing.assert_array_equal(out, jnp.sin(x) * 2.0)
    assert 0.02 <= float(t) < 0.06


@pytest.fixture(scope="module")
def logged_sweep(tmp_path_factory):
    """A mixed sweep of all three models at N = 5 on surface 4, 0.8 s per
    run, J_follow from 0.4 s, with one replica, run by run (timed)."""
    out = str(tmp_path_factory.mktemp("logged"))
    cfg = jaxsf.default_config()
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, duration=0.8, follow_start=0.4))
    sweep = jaxsf.SweepConfig(seeds=(4,), horizons=(5,), replicas=1)
    res = sw.run_sweep(sweep, cfg, out, chunk_steps=40, progress=False, vmap=False)
    return cfg, out, res


def test_J_and_J_follow_recomputed_from_the_logged_states(logged_sweep):
    """Each record's J and J_follow equal the numpy recomputation from its
    trace's states and inputs against the true surface (tests/np_model.py,
    not the loop's own cost) to 1e-12 relative; J_follow starts at step 40
    (t = 0.4 s)."""
    cfg, out, res = logged_sweep
    C = np_model.coefficients(4)
    assert cfg.sim.follow_step == 40 and len(res.records) == 6
    for rec in res.records:
        key = sw.RunKey(rec["seed"], rec["model"], rec["horizon"], rec["replica"])
        with np.load(os.path.join(out, "runs", key.name + ".npz")) as z:
            costs = np_model.stage_costs(z["x"], z["u"], C)
        assert len(costs) == 80
        assert rec["J"] == pytest.approx(costs.sum(), rel=1e-12, abs=0)
        assert rec["J_follow"] == pytest.approx(costs[40:].sum(), rel=1e-12, abs=0)


def test_replica_records_and_step_times(logged_sweep):
    """Replica 1 starts elsewhere (its J differs from replica 0's, slightly),
    replica 0's record is the run of a sweep without replicas to the bit, and
    every run carries positive per-step solve and estimator times."""
    cfg, out, res = logged_sweep
    by = {(r["model"], r["replica"]): r for r in res.records}
    for m in ("quadratic", "rbfn", "ground_truth"):
        j0, j1 = by[(m, 0)]["J"], by[(m, 1)]["J"]
        assert j0 != j1 and abs(j1 / j0 - 1.0) < 1e-3
        med, p95, mx = by[(m, 0)]["mpc_ms"]
        assert 0.0 < med <= p95 <= mx
        assert by[(m, 0)]["est_ms"][0] > 0.0
    assert os.path.exists(os.path.join(out, "runs", "rbfn_N05_s4_r1.json"))
    one = sw.run_sweep(jaxsf.SweepConfig(seeds=(4,), horizons=(5,), models=("ground_truth", "rbfn", "quadratic")),
                       cfg, out + "_plain", chunk_steps=40, progress=False, vmap=False)
    for r in one.records:
        assert r["J"] == by[(r["model"], 0)]["J"] and r["J_follow"] == by[(r["model"], 0)]["J_follow"]


def test_a_replica_starts_from_q0_plus_its_offset():
    """loop_init with q0_offset d: the start joint angles are those without
    it plus d (to the rounding of the sum, 1 ulp of q), at rest; d_r is
    the scenario's draw and replica 0 has none, starting where
    tasks.start_state does (equal to rounding: the IK compiled inside
    loop_init and alone fuses differently on some CPUs, 1-2 ulp)."""
    cfg = jaxsf.default_config()
    sp, fr = make_bspline(2, cfg.surface), surface_frame(cfg.surface)
    d = replica_offset(2, 3)
    np.testing.assert_array_equal(d, np.random.default_rng(2003).normal(0, 1e-9, 6))
    assert not replica_offset(2, 0).any()
    st = sim.LoopStatic("quadratic", 2, cfg)
    init = jax.jit(lambda r: sim.loop_init(st, r))
    s = init(sim.make_run(sp, fr, cfg, 2, q0_offset=d))
    s0 = init(sim.make_run(sp, fr, cfg, 2, q0_offset=np.zeros(6)))
    np.testing.assert_allclose(np.asarray(s.x[:6] - s0.x[:6]), d, rtol=0, atol=1e-15)
    assert np.all(np.abs(d) > 1e-12) and not np.asarray(s.x[6:]).any()
    x0, _ = jax.jit(lambda: tasks.start_state(sp, fr, cfg))()
    np.testing.assert_allclose(np.asarray(s0.x), np.asarray(x0), rtol=0, atol=1e-14)


def test_markdown_table_has_one_row_per_claim_and_the_horizon_lists():
    def ratio(m, n, s, r):
        return (0.8 if m == "rbfn" else 1.0) * (1.0 + s) / n

    rows = claims.judge(_records(ratio, horizons=(1, 15, 50)))
    md = claims.markdown(rows).splitlines()
    assert len(md) == 2 + len(rows)
    c1 = [line for line in md if line.startswith("| 1.") and "| J |" in line][0]
    assert c1.split("|")[3].strip() == "HOLDS" and c1.split("|")[4].strip() == "1,15,50"
    assert all(line.count("|") == 7 for line in md)
