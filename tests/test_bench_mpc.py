"""sims.bench_mpc: jaxsf against FATROP compiled (the default) and run by
CasADi's virtual machine, both on the same closed-loop states in one run."""
import json

from tests.refsolvers import require_casadi

require_casadi("fatrop")


def test_both_fatrop_builds_time_the_same_ocps(tmp_path, monkeypatch):
    """``--fatrop both``: one latency row per (model, N) with the compiled
    build as the primary comparison (fields fatrop_*) and the virtual
    machine's beside it (fatrop_vm_*); both solve the same OCPs to the same
    objective (1e-9 relative of jaxsf's), converge everywhere, and report
    their build times apart from the solve times."""
    from sims import bench_mpc

    monkeypatch.setenv("JAXSF_CC_CACHE", str(tmp_path / "cc"))
    out = tmp_path / "out"
    bench_mpc.main(["--models", "quadratic", "--horizons", "1", "--steps", "3", "--loop-steps", "10",
                    "--repeats", "1", "--rt-budgets", "--batch", "0", "--fatrop", "both", "--out", str(out)])
    (row,) = json.loads((out / "bench_mpc.json").read_text())["latency"]
    assert (row["fatrop_mode"], row["fatrop_vm_mode"]) == ("compiled", "vm")
    for pre in ("fatrop", "fatrop_vm"):
        assert row[f"{pre}_converged"] == row["n_samples"] == 3
        assert row[f"{pre}_build_s"] > 0 and row[f"{pre}_median_ms"] > 0
        assert abs(row[f"obj_rel_diff_jax_minus_{pre}_max"]) <= 1e-9
    assert row["fatrop_iters"] == row["fatrop_vm_iters"]
    assert row["ratio_median_compiled"] == row["jax_median_ms"] / row["fatrop_median_ms"]
