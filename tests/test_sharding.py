"""The sweep split over several (virtual CPU) devices equals the one-device sweep.

XLA_FLAGS=--xla_force_host_platform_device_count=K must be set before JAX
starts, so each configuration runs in its own interpreter.
"""
import json
import os
import subprocess
import sys

import pytest

SCRIPT = r"""
import dataclasses, json, sys
import jax
import jaxsf
from jaxsf import sweep as sw
jaxsf.runtime.setup(gpu=False)
cfg = jaxsf.default_config()
cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, duration=0.2, follow_start=0.1))
sweep = jaxsf.SweepConfig(seeds=(0, 1, 2), horizons=(1, 2), replicas=int(sys.argv[2]))
res = sw.run_sweep(sweep, cfg, sys.argv[1], chunk_steps=5, progress=False)
print(json.dumps({"devices": len(jax.devices()), "records": res.records}))
"""


def _run(n_dev, out, replicas=0):
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={n_dev}"
    env["JAX_PLATFORMS"] = "cpu"
    p = subprocess.run([sys.executable, "-c", SCRIPT, str(out), str(replicas)], env=env, capture_output=True, text=True,
                       timeout=1500)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def one_device(tmp_path_factory):
    """The one-device sweep with two replicas of every run."""
    return _run(1, tmp_path_factory.mktemp("one"), replicas=2)


@pytest.mark.parametrize("n_dev", [2, pytest.param(4, marks=pytest.mark.slow)])
def test_sharded_sweep_equals_one_device(tmp_path, n_dev, one_device):
    """All three models, 3 surfaces, 2 horizons, 20 steps, split over
    ``n_dev`` devices (the batch padded to a multiple of it, each device
    running its own share run by run) against one device.  Ground truth and
    quadratic: J and J_follow to 1e-9 relative.  RBFN: the split is another
    compilation, whose round-off the estimator amplifies, so its J must lie
    within the spread of two replicas (docs/scenario.md) of the same run (start q_0 + d_r,
    |d_r| ~ 1e-9 rad) around the one-device run: |J_split - J_one| <=
    max_r |J_r - J_one|.  Solver statuses and limits equal exactly."""
    one = one_device
    many = _run(n_dev, tmp_path / "many")
    assert one["devices"] == 1 and many["devices"] == n_dev
    by = {(r["model"], r["horizon"], r["seed"], r["replica"]): r for r in one["records"]}
    assert len(many["records"]) == 18 and len(by) == 54
    for r in many["records"]:
        k = (r["model"], r["horizon"], r["seed"])
        ref = by[k + (0,)]
        assert r["status_counts"] == ref["status_counts"] and r["fallbacks"] == ref["fallbacks"] == 0
        for f in ("J", "J_follow"):
            if r["model"] == "rbfn":
                spread = max(abs(by[k + (i,)][f] - ref[f]) for i in (1, 2))
                assert spread > 0 and abs(r[f] - ref[f]) <= spread, (k, f, r[f], ref[f], spread)
            else:
                assert abs(r[f] - ref[f]) <= 1e-9 * ref[f], (k, f, r[f], ref[f])
