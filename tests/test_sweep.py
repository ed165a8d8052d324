"""The closed loop and the sweep: batch = single runs, limits, resume, bad files."""
import dataclasses
import json
import os

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hst

import jaxsf
from jaxsf.loop import closed_loop as sim
from jaxsf.surface.spline import make_bspline, surface_frame
from jaxsf import sweep as sw
from tests import drift


def _cfg(duration):
    cfg = jaxsf.default_config()
    return cfg.replace(sim=dataclasses.replace(cfg.sim, duration=duration, follow_start=duration / 2))


def test_plan_layouts():
    """The vmapped layout: one program of every run, padded to the largest
    horizon; run by run: the horizon buckets.  Several models share their
    programs (kind "mixed"), one model keeps its own kind and estimator."""
    cfg = jaxsf.default_config()
    sweep = jaxsf.SweepConfig(seeds=(0, 1), models=("rbfn", "quadratic"), horizons=(1, 5, 20))
    (pad,) = sw.plan(sweep, cfg, True)
    assert pad.static.kind == "mixed" and pad.static.horizon == 20 and len(pad.keys) == 12
    (one,) = sw.plan(dataclasses.replace(sweep, models=("rbfn",)), cfg, True)
    assert one.static.kind == "rbfn" and one.static.cfg.estimator.model == "rbfn" and len(one.keys) == 6
    bkt = sw.plan(jaxsf.default_sweep(), cfg, False)
    assert [(g.static.kind, g.static.horizon, tuple(sorted({k.horizon for k in g.keys}))) for g in bkt] == [
        ("mixed", 5, (1, 2, 5)), ("mixed", 20, (10, 15, 20)), ("mixed", 30, (30,)), ("mixed", 40, (40,)),
        ("mixed", 50, (50,))]
    assert sum(len(g.keys) for g in bkt) == 270
    # a bucket pads to its largest unfinished horizon
    part = sw.plan(jaxsf.SweepConfig(seeds=(0,), models=("quadratic",), horizons=(1, 2, 5)), cfg, False,
                   exclude=[sw.RunKey(0, "quadratic", 5)])
    assert [(g.static.horizon, len(g.keys)) for g in part] == [(2, 2)]
    assert sw.horizon_buckets((50, 3, 7, 21, 5), False) == [(3, 5), (7,), (21,), (50,)]
    assert sw.horizon_buckets((2, 1), True) == [(1, 2)]
    excl = sw.plan(sweep, cfg, True, exclude=[sw.RunKey(0, "rbfn", 1)])
    assert len(excl[0].keys) == 11


def _replica_keys(key, n):
    return [sw.RunKey(key.seed, key.model, key.horizon, r) for r in range(n + 1)]


@pytest.mark.parametrize("model", ["rbfn", "quadratic", "ground_truth"])
def test_batched_sweep_equals_single_runs(model):
    """The vmapped program (the GPU layout, vmap), 50-step closed loops,
    1 surface, 2 horizons: each run of the batch equals the run computed
    alone (a batch of one, a separate compilation) to the tolerance the
    round-off allows; limits hold at every step.

    The tolerance: the two compilations round differently (XLA:CPU emits
    the batched dots and reductions of the RBFN fit and of the solve
    otherwise than the unbatched ones, ~1e-15 relative), and the loop
    amplifies that as it amplifies a perturbation of its start, so the batch
    must stay within the drift of two replicas (docs/scenario.md) of the run alone
    (tests/drift.py), in the states (the inputs move along the OCP's flat
    directions, docs/scenario.md, "Conditioning").  For the ground truth and
    the quadratic, which do not amplify, also x to 1e-9 and J to 1e-9
    relative over all 50 steps.  A wrong batched program (a mixed-up run, a mask that does not
    act) misses these bounds by orders of magnitude."""
    cfg = _cfg(0.5)
    sweep = jaxsf.SweepConfig(seeds=(3,), models=(model,), horizons=(2, 5))
    (group,) = sw.plan(sweep, cfg, True)
    runs = sw.build_runs(group, cfg, n_pad_to=1)
    states = sw.make_init((group,), True)((runs,))
    _, (logs,) = sw.make_advance((group,), 50, True)((runs,), states)
    for i, key in enumerate(group.keys):
        alone = []
        for k in _replica_keys(key, 2):
            one = sw.Group(group.static, (k,))
            r1 = sw.build_runs(one, cfg, n_pad_to=1)
            _, (log1,) = sw.make_advance((one,), 50, True)((r1,), sw.make_init((one,), True)((r1,)))
            alone.append(jax.tree.map(lambda a: np.asarray(a[0]), log1))
        ref, reps = alone[0], alone[1:]
        ok, steps = drift.within_replicas(np.asarray(logs.x[i]), ref.x, [r.x for r in reps])
        assert ok, (key, steps)
        if model != "rbfn":
            assert np.max(np.abs(np.asarray(logs.x[i]) - ref.x)) <= 1e-9
            j_batch, j_ref = float(np.sum(logs.cost[i])), float(np.sum(ref.cost))
            assert abs(j_batch - j_ref) <= 1e-9 * j_ref
    u = np.asarray(logs.u)
    qd = np.asarray(logs.x)[..., 6:]
    assert np.all(np.isfinite(u)) and np.max(np.abs(u)) <= cfg.robot.u_max
    assert np.max(np.abs(qd)) <= cfg.robot.qd_max
    assert np.all(np.asarray(logs.mpc_status) == 0)
    # The two horizons give different closed loops (the mask really acts).
    assert np.max(np.abs(np.asarray(logs.u[0]) - np.asarray(logs.u[1]))) > 1e-6


@pytest.mark.parametrize("model", ["rbfn", "quadratic", "ground_truth"])
def test_mapped_sweep_equals_single_runs(model):
    """Run by run (lax.map), 50-step closed loops, 2 surfaces, 2
    horizons: the one-call batch equals each run computed alone

    * through the same compiled program (its batch filled with copies of
      itself): x and u to 1e-9 (measured: bitwise), so no run depends on the
      others;
    * by a separately compiled batch of one: x to 1e-9, over 50 steps for
      the quadratic and the ground truth and over the first 15 for the RBFN
      (with two XLA:CPU threads the two compilations differ in rounding,
      2.8e-17 at step 18 for seed 3, N = 5; the OCP's nearly flat
      directions move u by up to 2e-8 from step ~40 while x stays within
      1e-12 for the quadratic, and the RBFN's LM fit amplifies the
      difference to 7e-5 in x by step 50);
    * by the plain jitted closed loop (start state and loop in one jit): x to
      1e-9 over 50 steps for the quadratic and the ground truth and over the
      first 15 for the RBFN (measured: bitwise to step 20; then the LM fit
      amplifies the rounding difference ~10x per step, 7e-5 by step 50 for
      seed 3, N = 5; equal by chance under XLA:CPU's MLIR emitters, see
      jaxsf/__init__.py);

    and limits hold at every step."""
    cfg = _cfg(0.5)
    sweep = jaxsf.SweepConfig(seeds=(3, 4), models=(model,), horizons=(2, 5))
    (group,) = sw.plan(sweep, cfg, True)
    runs = sw.build_runs(group, cfg, n_pad_to=1)
    advance, init = sw.make_advance((group,), 50, False), sw.make_init((group,), False)
    _, (logs,) = advance((runs,), init((runs,)))
    single = jax.jit(lambda r: sim.closed_loop(group.static, r, 50)[1])
    frame = surface_frame(cfg.surface)
    steps = 15 if model == "rbfn" else 50
    for i, key in enumerate(group.keys):
        one = sw.Group(group.static, (key,))
        same = sw.build_runs(one, cfg, n_pad_to=len(group.keys))  # the run repeated: the batch's shapes
        _, (log0,) = advance((same,), init((same,)))
        r1 = sw.build_runs(one, cfg, n_pad_to=1)
        _, (log1,) = sw.make_advance((one,), 50, False)((r1,), sw.make_init((one,), False)((r1,)))
        log2 = single(sim.make_run(make_bspline(key.seed, cfg.surface), frame, cfg, key.horizon, seed=key.seed))
        np.testing.assert_allclose(np.asarray(logs.x[i]), np.asarray(log0.x[0]), rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(logs.u[i]), np.asarray(log0.u[0]), rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(logs.x[i])[:steps], np.asarray(log1.x[0])[:steps], rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(logs.x[i])[:steps], np.asarray(log2.x)[:steps], rtol=0, atol=1e-9)
    u, qd = np.asarray(logs.u), np.asarray(logs.x)[..., 6:]
    assert np.all(np.isfinite(u)) and np.max(np.abs(u)) <= cfg.robot.u_max
    assert np.max(np.abs(qd)) <= cfg.robot.qd_max
    assert np.all(np.asarray(logs.mpc_status) == 0)


def test_mixed_sweep_equals_single_runs():
    """The CPU default program: all three models in one "mixed" batch (the
    model as data, lax.switch), run by run, 50-step closed loops, 1 surface, 2
    horizons.  Every run equals the same run computed alone (through the
    same program, its batch filled with copies of itself: x and u; by the
    plain jitted mixed closed loop: x, the RBFN over its first 15 steps; see
    test_mapped_sweep_equals_single_runs) to 1e-9; limits hold.  Against
    the per-model programs: ground truth and quadratic equal to 1e-9 over
    the 50 steps (measured 1.4e-13 and 0), the RBFN over its first 15 steps
    to 1e-12 (measured: bitwise equal to step 18; from there the LM fit
    amplifies the rounding difference of its code compiled inside a
    conditional ~10x per step, 6.5e-4 in x by step 50, as between any two
    programs of the RBFN loop, see test_batched_sweep_equals_unbatched_program)."""
    cfg = _cfg(0.5)
    sweep = jaxsf.SweepConfig(seeds=(3,), models=("quadratic", "rbfn", "ground_truth"), horizons=(2, 5))
    (group,) = sw.plan(sweep, cfg, True)
    assert group.static.kind == "mixed" and len(group.keys) == 6
    runs = sw.build_runs(group, cfg, n_pad_to=1)
    advance, init = sw.make_advance((group,), 50, False), sw.make_init((group,), False)
    _, (logs,) = advance((runs,), init((runs,)))
    single = jax.jit(lambda r: sim.closed_loop(group.static, r, 50)[1])
    frame = surface_frame(cfg.surface)
    for i, key in enumerate(group.keys):
        one = sw.Group(group.static, (key,))
        same = sw.build_runs(one, cfg, n_pad_to=len(group.keys))  # the run repeated, same program
        _, (log0,) = advance((same,), init((same,)))
        spline = make_bspline(key.seed, cfg.surface)
        log2 = single(sim.make_run(spline, frame, cfg, key.horizon, seed=key.seed, model=key.model))
        np.testing.assert_allclose(np.asarray(logs.x[i]), np.asarray(log0.x[0]), rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(logs.u[i]), np.asarray(log0.u[0]), rtol=0, atol=1e-9)
        n_cmp = 15 if key.model == "rbfn" else 50  # as in test_mapped_sweep_equals_single_runs
        np.testing.assert_allclose(np.asarray(logs.x[i])[:n_cmp], np.asarray(log2.x)[:n_cmp], rtol=0, atol=1e-9)
        own = sim.LoopStatic(key.model, group.static.horizon, cfg)
        log3 = jax.jit(lambda r: sim.closed_loop(own, r, 50)[1])(
            sim.make_run(spline, frame, cfg, key.horizon, seed=key.seed))
        steps, tol = (15, 1e-12) if key.model == "rbfn" else (50, 1e-9)
        np.testing.assert_allclose(np.asarray(logs.x[i])[:steps], np.asarray(log3.x)[:steps], rtol=0, atol=tol)
    u, qd = np.asarray(logs.u), np.asarray(logs.x)[..., 6:]
    assert np.all(np.isfinite(u)) and np.max(np.abs(u)) <= cfg.robot.u_max
    assert np.max(np.abs(qd)) <= cfg.robot.qd_max
    assert np.all(np.asarray(logs.mpc_status) == 0)
    # the three models give three different closed loops (the index really switches)
    by_model = {k.model: np.asarray(logs.u[i]) for i, k in enumerate(group.keys) if k.horizon == 5}
    assert min(np.max(np.abs(by_model[a] - by_model[b])) for a, b in
               (("quadratic", "rbfn"), ("rbfn", "ground_truth"), ("quadratic", "ground_truth"))) > 1e-6


def test_plan_and_tasks_mixed():
    """Several models: one group (and one worker task) per horizon bucket
    holding every model's runs; a mixed loop without a model index is
    refused."""
    cfg = jaxsf.default_config()
    sweep = jaxsf.default_sweep()
    groups = sw.plan(sweep, cfg, False)
    assert [(g.static.kind, g.static.horizon, len(g.keys)) for g in groups] == [
        ("mixed", 5, 90), ("mixed", 20, 90), ("mixed", 30, 30), ("mixed", 40, 30), ("mixed", 50, 30)]
    assert sorted(k for g in groups for k in g.keys) == sorted(sw.all_keys(sweep))
    tasks = sw.sweep_tasks(sweep, False)
    assert sorted(sw.task_name(t) for t in tasks) == ["mixed_N1-2-5", "mixed_N10-15-20", "mixed_N30", "mixed_N40",
                                                        "mixed_N50"]
    assert all(t.models == sweep.models for t in tasks)
    runs = sw.build_runs(groups[2], cfg, n_pad_to=1)
    assert np.asarray(runs.model).tolist() == [jaxsf.surface.models.kind_index(k.model) for k in groups[2].keys]
    bad = sim.make_run(make_bspline(0, cfg.surface), surface_frame(cfg.surface), cfg, 5)
    with pytest.raises(ValueError, match="RunParams.model"):
        sim.loop_init(groups[0].static, bad)
    with pytest.raises(ValueError, match="vmap"):
        sw.run_sweep(jaxsf.SweepConfig(seeds=(0,), models=("quadratic",), horizons=(1,)), cfg, "/nonexistent",
                     vmap="yes")


@pytest.mark.parametrize("model,n,n_pad", [("ground_truth", 1, 5), ("rbfn", 2, 5)])
def test_padded_closed_loop_equals_unpadded(model, n, n_pad):
    """A run of horizon n in a program padded to n_pad stages (both
    layouts pad) is the n-stage closed loop: 50 steps equal to 1e-10 in x
    and 1e-8 in u, with the same solver iterations.  A warm start taken from
    a padding stage instead of the last active one (solver.shift) misses
    these bounds by orders of magnitude."""
    cfg = jaxsf.default_config()
    spline, frame = make_bspline(0, cfg.surface), surface_frame(cfg.surface)
    run = sim.make_run(spline, frame, cfg, n, seed=0)
    logs = [jax.jit(lambda r, h=h: sim.closed_loop(sim.LoopStatic(model, h, cfg), r, 50)[1])(run)
            for h in (n, n_pad)]
    a, b = logs
    np.testing.assert_allclose(np.asarray(b.x), np.asarray(a.x), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(b.u), np.asarray(a.u), rtol=0, atol=1e-8)
    np.testing.assert_array_equal(np.asarray(b.mpc_iterations), np.asarray(a.mpc_iterations))
    assert np.all(np.asarray(b.mpc_status) == 0)


def test_sweep_tasks_cover_every_run_once_longest_first():
    sweep = jaxsf.default_sweep()
    for vmap, n_tasks in ((True, 1), (False, 5)):
        tasks = sw.sweep_tasks(sweep, vmap)
        assert len(tasks) == n_tasks and len({sw.task_name(t) for t in tasks}) == n_tasks
        keys = [k for t in tasks for k in sw.all_keys(t)]
        assert sorted(keys) == sorted(sw.all_keys(sweep))  # each run exactly once
        assert sw.sweep_tasks(sweep, vmap) == tasks  # deterministic
    # longest first: the N = 50 program leads, the N <= 5 bucket comes last
    tasks = sw.sweep_tasks(sweep, False)
    assert tasks[0].horizons == (50,) and tasks[-1].horizons == (1, 2, 5), [t.horizons for t in tasks]
    one = sw.sweep_tasks(dataclasses.replace(sweep, models=("quadratic",)), False)
    assert [sw.task_name(t) for t in one][-1] == "quadratic_N1-2-5"



@pytest.mark.slow
@pytest.mark.parametrize("model", ["quadratic", "ground_truth"])
def test_batched_sweep_equals_unbatched_program(model):
    """The vmapped sweep against the plain (unbatched) jitted closed loop, a
    different XLA program: equal to 1e-9 over 30 steps.  (The RBFN is left out:
    its fit takes discrete accept/re-seed decisions, and round-off differences
    between the two programs flip one after ~15 steps, docs/scenario.md, "Sensitivity".)"""
    cfg = _cfg(0.3)
    sweep = jaxsf.SweepConfig(seeds=(3,), models=(model,), horizons=(2, 5))
    (group,) = sw.plan(sweep, cfg, True)
    runs = sw.build_runs(group, cfg, n_pad_to=1)
    _, (logs,) = sw.make_advance((group,), 30)((runs,), sw.make_init((group,), True)((runs,)))
    single = jax.jit(lambda r: sim.closed_loop(group.static, r, 30)[1])
    frame = surface_frame(cfg.surface)
    for i, key in enumerate(group.keys):
        log1 = single(sim.make_run(make_bspline(key.seed, cfg.surface), frame, cfg, key.horizon, seed=key.seed))
        np.testing.assert_allclose(np.asarray(logs.x[i]), np.asarray(log1.x), rtol=0, atol=1e-9)


def test_resume_recomputes_only_what_is_missing(tmp_path):
    """An interrupted sweep (stopped after 1 of 2 chunks) resumes from its
    checkpoint: it restores 5 steps, computes 1 chunk, and its records equal
    an uninterrupted sweep's (the wall-time fields aside); a rerun computes
    nothing; a truncated and a malformed record are reported and only those
    two runs recomputed."""
    cfg = _cfg(0.1)
    sweep = jaxsf.SweepConfig(seeds=(0, 1), models=("ground_truth",), horizons=(1, 2))
    ref = sw.run_sweep(sweep, cfg, str(tmp_path / "ref"), chunk_steps=5, progress=False)
    assert (ref.computed, ref.resumed_from, ref.chunks) == (4, 0, 2)
    out = str(tmp_path / "run")
    part = sw.run_sweep(sweep, cfg, out, chunk_steps=5, progress=False, max_chunks=1)
    assert (part.computed, part.chunks) == (0, 1) and os.path.exists(os.path.join(out, "checkpoint.npz"))
    rest = sw.run_sweep(sweep, cfg, out, chunk_steps=5, progress=False)
    assert (rest.computed, rest.resumed_from, rest.chunks) == (4, 5, 1)
    assert not os.path.exists(os.path.join(out, "checkpoint.npz"))
    again = sw.run_sweep(sweep, cfg, out, chunk_steps=5, progress=False)
    assert (again.computed, again.chunks) == (0, 0)
    strip = lambda recs: [sw.without_timing(r) for r in recs]  # noqa: E731
    assert strip(rest.records) == strip(ref.records) == strip(again.records)
    # A truncated or malformed record is reported and recomputed, never used.
    key = sw.RunKey(1, "ground_truth", 2)
    path = os.path.join(out, "runs", key.name + ".json")
    with open(path, "r+b") as f:
        f.truncate(17)
    with open(os.path.join(out, "runs", sw.RunKey(0, "ground_truth", 1).name + ".json"), "w") as f:
        json.dump({"seed": 0, "J": "nan"}, f)
    fixed = sw.run_sweep(sweep, cfg, out, chunk_steps=5, progress=False)
    assert (fixed.computed, fixed.chunks) == (2, 2)
    assert len(fixed.problems) == 2 and all("recomputing" in p for p in fixed.problems)
    # Run by run (lax.map), so a batch of 2 computes each run as the batch of 4 did.
    by_key = {(r["seed"], r["horizon"]): sw.without_timing(r) for r in ref.records}
    for r in fixed.records:
        assert sw.without_timing(r) == by_key[(r["seed"], r["horizon"])]


def test_death_while_writing_a_checkpoint_then_resume(tmp_path, monkeypatch):
    """The process dies (as under kill -9) inside the atomic write of its
    second checkpoint, after the temporary file is written and before it
    replaces the first: the folder holds the first checkpoint and a stray
    temporary file.  The rerun resumes from the first checkpoint (5 steps),
    ignores the stray file, and gives the records of an uninterrupted sweep."""
    cfg = _cfg(0.15)
    sweep = jaxsf.SweepConfig(seeds=(0,), models=("ground_truth",), horizons=(1, 2))
    ref = sw.run_sweep(sweep, cfg, str(tmp_path / "ref"), chunk_steps=5, progress=False)
    out = str(tmp_path / "run")

    class Killed(BaseException):
        pass

    real_replace, seen = os.replace, []

    def dying_replace(src, dst):
        if dst.endswith("checkpoint.npz"):
            seen.append(dst)
            if len(seen) == 2:
                raise Killed  # the temporary file is on disk, the rename never happens
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", dying_replace)
    monkeypatch.setattr(os, "unlink", lambda p: None)  # a killed process cleans nothing up
    with pytest.raises(Killed):
        sw.run_sweep(sweep, cfg, out, chunk_steps=5, progress=False)
    monkeypatch.undo()
    stray = [f for f in os.listdir(out) if f.startswith(".tmp_")]
    assert stray and sw.peek_checkpoint(os.path.join(out, "checkpoint.npz"))["steps_done"] == 5
    res = sw.run_sweep(sweep, cfg, out, chunk_steps=5, progress=False)
    assert (res.computed, res.resumed_from, res.chunks) == (2, 5, 2) and not res.problems
    assert [sw.without_timing(r) for r in res.records] == [sw.without_timing(r) for r in ref.records]


def test_host_summaries_equal_per_run_summaries_and_chunk_times(tmp_path):
    """summarize_on_host (one vmapped CPU call over a batch's logs) gives
    every run's simulation.summarize to 1e-14 relative (the batched reductions
    may sum in another order: 1 ulp seen in an RMS), counts exactly;
    build_runs' batch is device arrays with each run's horizon; run_sweep
    reports one wall time per chunk after the first."""
    cfg = _cfg(0.15)
    sweep = jaxsf.SweepConfig(seeds=(0, 2), models=("quadratic",), horizons=(1, 3))
    (group,) = sw.plan(sweep, cfg, True)
    runs = sw.build_runs(group, cfg, n_pad_to=1)
    assert all(isinstance(x, jax.Array) for x in jax.tree.leaves(runs))
    np.testing.assert_array_equal(np.asarray(runs.horizon), [k.horizon for k in group.keys])
    _, (logs,) = sw.make_advance((group,), 15, False)((runs,), sw.make_init((group,), False)((runs,)))
    logs = jax.tree.map(np.asarray, logs)
    batch = sw.summarize_on_host(logs, cfg.sim.follow_step)
    for i in range(len(group.keys)):
        one = sim.summarize(jax.tree.map(lambda a: a[i], logs), cfg.sim.follow_step)
        for f in one._fields:
            want = np.asarray(getattr(one, f))
            if want.dtype.kind == "f":
                np.testing.assert_allclose(getattr(batch, f)[i], want, rtol=1e-14, atol=0, err_msg=f)
            else:
                np.testing.assert_array_equal(getattr(batch, f)[i], want, err_msg=f)
    res = sw.run_sweep(sweep, cfg, str(tmp_path), chunk_steps=5, progress=False)
    assert len(res.chunk_s) == cfg.sim.n_steps // 5 - 1 and all(t > 0 for t in res.chunk_s)


def test_validate_record_rejects_garbage():
    with pytest.raises(ValueError):
        sw.validate_record([1, 2])
    with pytest.raises(ValueError, match="lacks field"):
        sw.validate_record({"seed": 0})
    good = {"seed": 0, "model": "rbfn", "horizon": 1, "replica": 0, "fingerprint": "x", "J": 1.0, "J_follow": 0.5,
            "rms_e": [0.0] * 5, "max_abs_u": 0.0, "max_abs_qd": 0.0, "max_abs_q": 0.0, "status_counts": [1, 0, 0, 0],
            "fallbacks": 0, "mean_iterations": 1.0, "max_iterations": 1, "max_kkt": 0.0, "peak_torque": [0.0] * 6,
            "mpc_ms": [1.0, 2.0, 3.0], "est_ms": [None] * 3}
    assert sw.validate_record(dict(good)) == good
    for bad in ({"J": float("nan")}, {"J": -1.0}, {"J": True}, {"J_follow": -1.0}, {"replica": -1},
                {"rms_e": [0.0]}, {"status_counts": "x"}, {"mpc_ms": [1.0, 2.0]}, {"est_ms": ["a"] * 3}):
        with pytest.raises(ValueError):
            sw.validate_record({**good, **bad})


def test_sweep_reads_fatrop_times_from_the_json_bench_mpc_writes(tmp_path):
    """`sims.sweep --bench` takes the file `sims.bench_mpc --out` writes (its
    'latency' rows) for FATROP's line in Fig. 6; a file without latency rows
    is a ValueError naming them."""
    from sims.sweep import load_fatrop

    rows = [{"model": "rbfn", "N": 10, "fatrop_median_ms": 2.0}, {"model": "rbfn", "N": 20, "fatrop_median_ms": 4.0}]
    p = tmp_path / "bench_mpc.json"
    p.write_text(json.dumps({"machine": {"processor": "x86_64"}, "latency": rows}))
    assert load_fatrop(str(p)) == {"rbfn": {10: {"median_ms": 2.0}, 20: {"median_ms": 4.0}}}
    assert load_fatrop(None) is None
    bad = tmp_path / "other.json"
    bad.write_text(json.dumps({"latency": "x"}))
    with pytest.raises(ValueError, match="latency"):
        load_fatrop(str(bad))
    bad.write_text(json.dumps({"latency": [{"model": "rbfn"}]}))
    with pytest.raises(ValueError, match="fatrop_median_ms"):
        load_fatrop(str(bad))


@settings(max_examples=60, deadline=None)
@given(ncpu=hst.integers(1, 64), n=hst.integers(1, 70), offset=hst.integers(0, 8))
def test_worker_cpus_partition_the_cores(ncpu, n, offset):
    """worker_cpus: with at most as many workers as cores, the groups are
    disjoint, cover every core and differ in size by at most one; with more
    workers each gets one core, round robin; bad indices are a ValueError."""
    from sims.workers import worker_cpus

    cpus = set(range(offset, offset + ncpu))
    groups = [worker_cpus(i, n, cpus) for i in range(n)]
    if n <= ncpu:
        assert set().union(*groups) == cpus and sum(len(g) for g in groups) == ncpu
        assert max(map(len, groups)) - min(map(len, groups)) <= 1
    else:
        assert all(len(g) == 1 for g in groups) and set().union(*groups) == cpus
    with pytest.raises(ValueError, match="worker index"):
        worker_cpus(n, n, cpus)



def test_atomic_writes_are_readable_like_any_new_file(tmp_path):
    """A result written atomically gets the permissions of a file opened
    the ordinary way (0666 less the umask), not mkstemp's 0600."""
    import stat

    sw.atomic_write_json(str(tmp_path / "a.json"), {"x": 1})
    with open(tmp_path / "b.json", "w") as f:
        f.write("{}")
    mode = lambda p: stat.S_IMODE(os.stat(p).st_mode)  # noqa: E731
    assert mode(tmp_path / "a.json") == mode(tmp_path / "b.json")
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 1}


def test_gpu_program_with_the_fused_kernels_equals_the_xla_one():
    """The GPU sweep's program (vmapped, every model in one mixed program,
    padded horizons, ls_batch 4) with kkt_solver="fused" (the Riccati and
    task kernels, in Pallas' interpreter here) against the same program
    with XLA's recursion and derivatives: 20-step closed loops of every
    model agree to 1e-10 in the states and in J (measured: ~2e-16; the loop
    has not yet amplified round-off), the same iterations, every solve converged."""
    cfg = _cfg(0.2)
    sweep = jaxsf.SweepConfig(seeds=(3,), models=tuple(jaxsf.config.MODEL_KINDS), horizons=(2, 5))
    logs = []
    for kkt in ("riccati", "fused"):
        c = cfg.replace(mpc=dataclasses.replace(cfg.mpc, kkt_solver=kkt, ls_batch=4))
        (group,) = sw.plan(sweep, c, True)
        assert group.static.kind == "mixed"
        runs = sw.build_runs(group, c, n_pad_to=1)
        _, (log,) = sw.make_advance((group,), 20, True)((runs,), sw.make_init((group,), True)((runs,)))
        logs.append(jax.tree.map(np.asarray, log))
    xla, fused = logs
    assert np.max(np.abs(fused.x - xla.x)) <= 1e-10
    J_x, J_f = xla.cost.sum(axis=1), fused.cost.sum(axis=1)
    assert np.all(np.abs(J_f - J_x) <= 1e-10 * J_x)
    np.testing.assert_array_equal(fused.mpc_iterations, xla.mpc_iterations)
    assert np.all(fused.mpc_status == 0) and np.all(xla.mpc_status == 0)
