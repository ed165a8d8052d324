"""The main command, ``python -m sims.sweep``, with its defaults: all three
models in one mixed program per horizon bucket, worker processes on a CPU,
the claims judged and timed by the sweep itself."""
import csv
import json
import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _sweep(out, *extra, timeout=1500):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXSF_WORKER_CPUS")}
    env.update(JAX_PLATFORMS="cpu", JAXSF_JAX_CACHE_DIR="")
    return subprocess.run([sys.executable, "-m", "sims.sweep", "--out", str(out), "--no-progress", *extra], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def small_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli")
    p = _sweep(out, "--seeds", "0", "1", "--horizons", "1", "2", "5", "--duration", "0.4", "--follow-start", "0.2")
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return out, p.stdout


def test_default_program_writes_every_output(small_sweep):
    """2 surfaces x 3 models x 3 horizons through the CLI's default program:
    18 records with J and J_follow, claims.json with claims 1-4 for both
    metrics and a timed claim 5, the figures, and the printed table with no
    claim left without data."""
    out, stdout = small_sweep
    with open(os.path.join(out, "results.csv")) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 18 and {r["model"] for r in rows} == {"quadratic", "rbfn", "ground_truth"}
    assert all(0.0 < float(r["J_follow"]) < float(r["J"]) for r in rows)
    with open(os.path.join(out, "claims.json")) as f:
        c = json.load(f)
    got = {(r["claim"], r["metric"]) for r in c["claims"]}
    assert {(1, "J"), (1, "J_follow"), (2, "J"), (2, "J_follow"), (3, "J"), (3, "J_follow"), (4, None),
            (5, None)} <= got
    c5 = c["claims"][-1]
    assert c5["verdict"] in ("HOLDS", "DOES NOT HOLD") and c5["worst_mpc_p95_ms"] > 0
    assert set(c["timing"]["mpc"]) == {"quadratic", "rbfn", "ground_truth"}
    for f in ("fig4.png", "fig5.png", "fig6.png", "results.json"):
        assert os.path.getsize(os.path.join(out, f)) > 0
    table = stdout[stdout.index("1. RBFN"):]
    assert "n/a" not in table and "HOLDS" in table
    assert "computed 18 runs" in stdout


def test_rerun_loads_the_runs_and_prints_the_same_claims(small_sweep):
    """The same command again computes nothing and judges the same claims."""
    out, stdout = small_sweep
    p = _sweep(out, "--seeds", "0", "1", "--horizons", "1", "2", "5", "--duration", "0.4", "--follow-start", "0.2")
    assert p.returncode == 0, p.stderr[-3000:]
    assert "computed 0 runs" in p.stdout
    table = lambda s: s[s.index("1. RBFN"):s.index("total")]  # noqa: E731
    assert table(p.stdout) == table(stdout)


@pytest.mark.parametrize("argv, field", [(["--chunk", "0"], "--chunk"), (["--replicas", "-1"], "--replicas"),
                                         (["--follow-start", "9", "--duration", "1"], "follow_start"),
                                         (["--bench", "/nonexistent.json"], "--bench")])
def test_bad_options_are_refused_before_any_work(tmp_path, argv, field):
    """Each bad option ends the command with exit 2 and a message naming the
    option and what it allows, before a worker starts or a file is written."""
    p = _sweep(tmp_path / "out", *argv, timeout=300)
    assert p.returncode == 2, p.stdout[-2000:] + p.stderr[-2000:]
    assert field in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "out").exists()
