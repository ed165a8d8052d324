"""The CLI's backend-dependent defaults (sims.common): which KKT solver "auto" picks."""
import pytest


@pytest.mark.parametrize("backend, kind, want", [("cpu", "cpu", "riccati"), ("gpu", "NVIDIA H100 80GB HBM3", "fused"),
                                                  ("gpu", "AMD Instinct MI300X", "condensed")])
def test_auto_kkt_solver_follows_the_backend(monkeypatch, backend, kind, want):
    import types

    import jax

    from sims.common import kkt_solver

    monkeypatch.setattr(jax, "default_backend", lambda: backend)
    monkeypatch.setattr(jax, "devices", lambda *a: [types.SimpleNamespace(device_kind=kind)])
    assert kkt_solver("auto") == want
    assert kkt_solver("condensed") == "condensed"  # an explicit choice is kept



def test_solver_options_reach_the_config():
    import argparse

    from jaxsf.config import default_config
    from sims.common import add_solver_options, apply_solver_options

    p = argparse.ArgumentParser()
    add_solver_options(p)
    cfg = apply_solver_options(default_config(), p.parse_args(["--ls-batch", "5", "--kkt-solver", "condensed"]))
    assert (cfg.mpc.ls_batch, cfg.mpc.kkt_solver, cfg.mpc.num_warps) == (5, "condensed", 2)
    with pytest.raises(ValueError, match="ls_batch"):
        apply_solver_options(default_config(), p.parse_args(["--ls-batch", "13"]))
