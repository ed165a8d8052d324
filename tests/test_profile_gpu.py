"""sims.profile_gpu's trace aggregation (the GPU profile figures of issue 5's
note come from it): exact sums on a synthetic Chrome trace, and a real
jax.profiler trace of this jax version parsed without error, its host
events found."""
import gzip
import json

import pytest

from sims.profile_gpu import aggregate_trace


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
    import glob

    import jax
    import jax.numpy as jnp

    f = jax.jit(lambda x: jnp.sin(x) @ x)
    x = jnp.ones((64, 64))
    f(x).block_until_ready()
    with jax.profiler.trace(str(tmp_path), create_perfetto_trace=True):
        for _ in range(3):
            f(x).block_until_ready()
    files = glob.glob(str(tmp_path / "**" / "*.trace.json.gz"), recursive=True)
    assert files, "jax.profiler wrote no perfetto trace"
    agg = aggregate_trace(files[0], device_tag="/host:")
    assert agg["device_events"] > 0 and agg["device_busy_us"] > 0.0
    assert sum(c for _, _, c, _ in agg["threads"]) >= agg["device_events"]
