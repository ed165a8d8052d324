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


@pytest.mark.parametrize("backend, value, want", [("cpu", "auto", 1), ("gpu", "auto", 12), ("gpu", "3", 3),
                                                  ("cpu", 7, 7)])
def test_auto_ls_batch_follows_the_backend(monkeypatch, backend, value, want):
    import jax

    from sims.common import ls_batch

    monkeypatch.setattr(jax, "default_backend", lambda: backend)
    assert ls_batch(value, 12) == want


def test_ls_batch_option_rejects_a_non_integer():
    from sims.common import ls_batch

    with pytest.raises(ValueError, match="ls_batch"):
        ls_batch("many", 12)
