"""The CLI's backend-dependent defaults (sims.common): which KKT solver "auto" picks."""
import pytest


@pytest.mark.parametrize("backend, kind, want", [("cpu", "cpu", "riccati"), ("gpu", "NVIDIA H100 80GB HBM3", "fused"),
                                                  ("gpu", "AMD Instinct MI300X", "riccati")])
def test_auto_kkt_solver_follows_the_backend(monkeypatch, backend, kind, want):
    import types

    import jax

    from sims.common import kkt_solver

    monkeypatch.setattr(jax, "default_backend", lambda: backend)
    monkeypatch.setattr(jax, "devices", lambda *a: [types.SimpleNamespace(device_kind=kind)])
    assert kkt_solver("auto") == want
    assert kkt_solver("fused") == "fused"  # an explicit choice is kept



def test_solver_options_reach_the_config():
    import argparse

    from jaxsf.config import default_config
    from sims.common import add_solver_options, apply_solver_options

    p = argparse.ArgumentParser()
    add_solver_options(p)
    cfg = apply_solver_options(default_config(), p.parse_args(["--ls-batch", "5", "--kkt-solver", "fused"]))
    assert (cfg.mpc.ls_batch, cfg.mpc.kkt_solver, cfg.mpc.num_warps) == (5, "fused", 2)
    with pytest.raises(ValueError, match="ls_batch"):
        apply_solver_options(default_config(), p.parse_args(["--ls-batch", "13"]))


@pytest.mark.parametrize("backend, given, want", [("cpu", None, 1), ("gpu", None, 4), ("gpu", 2, 2), ("cpu", 12, 12)])
def test_ls_batch_default_follows_the_backend(monkeypatch, backend, given, want):
    """--ls-batch left out: 4 on a GPU, MPCConfig's 1 elsewhere; a given value is kept."""
    import argparse

    import jax

    from jaxsf.config import default_config
    from sims.common import add_solver_options, apply_solver_options

    monkeypatch.setattr(jax, "default_backend", lambda: backend)
    p = argparse.ArgumentParser()
    add_solver_options(p)
    argv = ["--kkt-solver", "riccati"] + ([] if given is None else ["--ls-batch", str(given)])
    assert apply_solver_options(default_config(), p.parse_args(argv)).mpc.ls_batch == want
