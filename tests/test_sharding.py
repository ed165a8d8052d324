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
cfg = jaxsf.default_config()
cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, duration=0.05, follow_start=0.02))
sweep = jaxsf.SweepConfig(seeds=(0, 1, 2), models=("ground_truth",), horizons=(1, 2))
res = sw.run_sweep(sweep, cfg, sys.argv[1], chunk_steps=5, progress=False)
print(json.dumps({"devices": len(jax.devices()), "records": res.records}))
"""


def _run(n_dev, out):
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={n_dev}"
    env["JAX_PLATFORMS"] = "cpu"
    p = subprocess.run([sys.executable, "-c", SCRIPT, str(out)], env=env, capture_output=True, text=True,
                       timeout=1500)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def one_device(tmp_path_factory):
    return _run(1, tmp_path_factory.mktemp("one"))


@pytest.mark.xfail(reason="known defect: per-device batches are smaller than the one-device batch and XLA:CPU "
                          "round-off depends on the batch size, so records differ in the last bits; see issue 10",
                   strict=False)
@pytest.mark.parametrize("n_dev", [2, pytest.param(4, marks=pytest.mark.slow)])
def test_sharded_sweep_identical_to_one_device(tmp_path, n_dev, one_device):
    one = one_device
    many = _run(n_dev, tmp_path / "many")
    assert one["devices"] == 1 and many["devices"] == n_dev
    # 6 runs over n_dev devices: the batch is padded to a multiple of n_dev,
    # each device runs its own solver loops; results must agree bit for bit.
    assert many["records"] == one["records"]
