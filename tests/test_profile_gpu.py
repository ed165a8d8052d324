"""sims.profile_gpu's trace aggregation (the GPU profile figures come from
it): exact sums on a synthetic Chrome trace, and a real
jax.profiler trace of this jax version parsed without error, its host
events found."""
import gzip
import json

import numpy as np
import pytest

from sims.profile_gpu import aggregate_scopes, aggregate_trace, hlo_scopes


def _trace3(f, x, folder):
    """Trace three calls of f(x) (after a warm-up); the perfetto files written."""
    import glob

    import jax

    f(x).block_until_ready()
    with jax.profiler.trace(str(folder), create_perfetto_trace=True):
        for _ in range(3):
            f(x).block_until_ready()
    return glob.glob(str(folder / "**" / "*.trace.json.gz"), recursive=True)


def _write(path, events):
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": events}, f)


def test_aggregate_trace_sums_by_kernel_and_thread(tmp_path):
    meta = [dict(ph="M", name="process_name", pid=1, args=dict(name="/device:GPU:0")),
            dict(ph="M", name="thread_name", pid=1, tid=7, args=dict(name="Stream #14")),
            dict(ph="M", name="process_name", pid=2, args=dict(name="/host:CPU")),
            dict(ph="M", name="thread_name", pid=2, tid=1, args=dict(name="python"))]
    ev = [dict(ph="X", pid=1, tid=7, name="trsm", ts=0, dur=3.0),
          dict(ph="X", pid=1, tid=7, name="potrf", ts=5, dur=2.5),
          dict(ph="X", pid=1, tid=7, name="trsm", ts=9, dur=4.0),
          dict(ph="X", pid=2, tid=1, name="launch", ts=0, dur=100.0),
          dict(ph="i", pid=1, tid=7, name="instant", ts=3)]  # not a complete event: ignored
    p = tmp_path / "t.trace.json.gz"
    _write(str(p), meta + ev)
    agg = aggregate_trace(str(p))
    assert agg["kernels"] == [("trsm", 2, 7.0), ("potrf", 1, 2.5)]
    assert agg["device_events"] == 3 and agg["device_busy_us"] == pytest.approx(9.5)
    assert agg["threads"][0] == ("/host:CPU", "python", 1, 100.0)
    assert ("/device:GPU:0", "Stream #14", 3, 9.5) in agg["threads"]


def test_aggregate_trace_reads_a_real_jax_trace(tmp_path):
    import jax
    import jax.numpy as jnp

    files = _trace3(jax.jit(lambda x: jnp.sin(x) @ x), jnp.ones((64, 64)), tmp_path)
    assert files, "jax.profiler wrote no perfetto trace"
    agg = aggregate_trace(files[0], device_tag="/host:")
    assert agg["device_events"] > 0 and agg["device_busy_us"] > 0.0
    assert sum(c for _, _, c, _ in agg["threads"]) >= agg["device_events"]


def test_hlo_scopes_reads_the_innermost_sf_scope():
    text = "\n".join([
        '  %fusion.3 = f64[4]{0} fusion(%p), kind=kLoop, calls=%fc, metadata={op_name="jit(f)/sf_mpc/while/body/'
        'sf_ip_qp/mul" stack_frame_id=2}',
        '  ROOT %custom-call.1 = f64[4]{0} custom-call(%a), metadata={op_name="jit(f)/sf_sensor/cholesky"}',
        '  %copy.7 = f64[4]{0} copy(%fusion.3)',
        '  %add.2 = f64[4]{0} add(%a, %b), metadata={op_name="jit(f)/add"}',
    ])
    assert hlo_scopes(text) == {"fusion_3": "sf_ip_qp", "custom_call_1": "sf_sensor", "copy_7": "", "add_2": ""}


def test_aggregate_scopes_matches_device_events_by_hlo_op_then_name(tmp_path):
    meta = [dict(ph="M", name="process_name", pid=1, args=dict(name="/device:GPU:0")),
            dict(ph="M", name="process_name", pid=2, args=dict(name="/host:CPU"))]
    ev = [dict(ph="X", pid=1, tid=1, name="batch_trsm_left_kernel<double>", ts=0, dur=4.0,
               args=dict(hlo_op="custom-call.1")),
          dict(ph="X", pid=1, tid=1, name="fusion_3", ts=5, dur=2.0),
          dict(ph="X", pid=1, tid=1, name="fusion_3", ts=8, dur=1.0),
          dict(ph="X", pid=1, tid=1, name="memcpy", ts=9, dur=0.5),
          dict(ph="X", pid=2, tid=1, name="fusion_3", ts=0, dur=100.0, args=dict(hlo_op="fusion.3")),
          # Kernels of a command buffer may overlap on the device: each counts.
          dict(ph="X", pid=1, tid=2, name="while_1", ts=20, dur=10.0),
          dict(ph="X", pid=1, tid=2, name="fusion_3", ts=21, dur=2.0),
          dict(ph="X", pid=1, tid=2, name="fusion_3", ts=22, dur=3.0)]
    p = tmp_path / "t.trace.json.gz"
    _write(str(p), meta + ev)
    got = aggregate_scopes(str(p), {"fusion_3": "sf_ip_qp", "custom_call_1": "sf_sensor", "while_1": "sf_mpc"})
    # The host event is not counted where the trace has device events.
    assert got == {"sf_sensor": [1, 4.0], "sf_ip_qp": [4, 8.0], "sf_mpc": [1, 10.0], "(unmatched)": [1, 0.5]}


def test_aggregate_scopes_counts_only_leaf_events_of_a_cpu_trace(tmp_path):
    meta = [dict(ph="M", name="process_name", pid=2, args=dict(name="/host:CPU"))]
    # A control-flow thunk spanning two others on its thread: only its children count.
    ev = [dict(ph="X", pid=2, tid=1, name="while", ts=20, dur=10.0, args=dict(hlo_op="while.1")),
          dict(ph="X", pid=2, tid=1, name="f", ts=21, dur=2.0, args=dict(hlo_op="fusion.3")),
          dict(ph="X", pid=2, tid=1, name="f", ts=24, dur=3.0, args=dict(hlo_op="fusion.3")),
          dict(ph="X", pid=2, tid=1, name="f", ts=40, dur=1.0, args=dict(hlo_op="while.1")),
          dict(ph="X", pid=2, tid=3, name="python", ts=0, dur=99.0)]  # no hlo_op: not XLA's
    p = tmp_path / "c.trace.json.gz"
    _write(str(p), meta + ev)
    got = aggregate_scopes(str(p), {"fusion_3": "sf_ip_qp", "while_1": "sf_mpc"})
    assert got == {"sf_ip_qp": [2, 5.0], "sf_mpc": [1, 1.0]}


def test_named_scopes_of_a_real_cpu_trace_sum_by_stage(tmp_path):
    import jax
    import jax.numpy as jnp

    def f(x):
        with jax.named_scope("sf_a"):
            y = jnp.sin(x) @ x
        with jax.named_scope("sf_b"):
            z = jax.lax.fori_loop(0, 3, lambda i, z: jnp.exp(-z) @ x, y)
        return z.sum()

    c = jax.jit(f).lower(jnp.ones((32, 32))).compile()
    scopes = hlo_scopes(c.as_text())
    assert {"sf_a", "sf_b"} <= set(scopes.values())
    got = aggregate_scopes(_trace3(c, jnp.ones((32, 32)), tmp_path)[0], scopes)
    assert got["sf_a"][0] >= 3 and got["sf_b"][0] >= 3 * 3  # each call runs sf_b's loop body 3 times
    assert got.get("(unmatched)", [0])[0] == 0



@pytest.mark.slow
def test_trace_part_prints_every_stage_of_the_run_by_run_program(tmp_path, capsys):
    from sims.profile_gpu import main

    main(["trace", "--models", "quadratic", "--kkt-solver", "riccati", "--run-by-run", "--seeds", "0",
          "--out", str(tmp_path)])
    out = capsys.readouterr().out
    scopes = {line.split()[2] for line in out.splitlines() if line.startswith("trace scope")}
    assert {"sf_sensor", "sf_estimate", "sf_mpc", "sf_plant", "sf_ip_qp", "sf_ip_line_search",
            "sf_ip_riccati", "sf_ip_derivatives", "sf_ip_update"} <= scopes
    assert "iterations (all runs)" in out



def test_tasks_part_compares_the_kernel_with_xla(capsys):
    """The ``tasks`` part (on a small batch, the kernel in Pallas' interpreter)
    prints the kernel's difference from XLA's stage_derivatives, to rounding."""
    import re

    from sims.profile_gpu import tasks_kernel

    tasks_kernel(batch=3, N=5, blocks=(8,), warps=(1,))
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("tasks ")]
    assert [ln.split()[1] for ln in lines] == ["e", "ejs"]
    diffs = [float(d) for ln in lines for d in re.findall(r"rel diff ([0-9.e+-]+)", ln)]
    assert len(diffs) == 2 and max(diffs) < 1e-13


def test_iteration_flops_count_every_stage():
    """The flop counts behind the roofline rates: the stage-wise parts grow
    with the horizon as the stages do (XLA's analysis counts a vmapped
    stage function per stage, and the Riccati recursion is its per-stage
    count times N), the parts add up, and the B-spline's jets cost more
    than the quadratic's."""
    from sims.flops import iteration_flops

    a, b = iteration_flops(N=5, ls_batch=4), iteration_flops(N=10, ls_batch=4)
    assert set(a) == {"ground_truth", "quadratic", "rbfn"}
    for kind in a:
        for part in ("derivatives", "errors", "riccati"):
            assert a[kind][part] > 0 and abs(b[kind][part] / a[kind][part] - 2.0) < 0.02, (kind, part)
        assert a[kind]["total"] == sum(a[kind][p] for p in ("derivatives", "errors", "riccati"))
    assert a["ground_truth"]["derivatives"] > 2 * a["quadratic"]["derivatives"]
    # Five line-search evaluations of the errors: (1 + ls_batch) times one.
    one = iteration_flops(N=5, ls_batch=1)
    assert abs(a["quadratic"]["errors"] / one["quadratic"]["errors"] - 2.5) < 1e-12


def test_sequential_depth_takes_each_steps_slowest_run():
    """Lockstep depth sums each step's largest count; a run alone sums its
    own; a bad shape is refused before any work."""
    from sims.profile_gpu import sequential_depth

    it = np.array([[3, 3, 3], [1, 2, 1], [0, 0, 8]])  # (runs, steps)
    d = sequential_depth(it)
    assert d["lockstep"] == 3 + 3 + 8
    assert d["slowest_run"] == 9 and d["median_run"] == 8
    assert d["ratio"] == pytest.approx(14 / 9)
    with pytest.raises(ValueError, match="iterations"):
        sequential_depth(np.arange(3))
