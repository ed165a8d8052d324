"""The test tooling and the command-line tools' process environment.

* tests.refsolvers.require_casadi: a missing CasADi (or a missing FATROP /
  IPOPT plugin) fails under ``CI=true`` and skips elsewhere with a reason that
  names what is missing; checked in-process on the helper, and end to end by
  running pytest on the three reference-solver test files in a subprocess in
  which ``import casadi`` fails (``sys.modules["casadi"] = None``).
* sims.bench_mpc / sims.fatrop_sweep: importing them leaves ``os.environ``
  as it was (their single-thread ``XLA_FLAGS`` would otherwise reach every
  later subprocess of the importing process), and their entry points
  (``python -m``) set the flags before JAX initialises its backend.

Each subprocess starts Python with jax: about 20 s in all on a shared CPU.
"""
import os
import re
import subprocess
import sys
import types

import pytest

from tests import refsolvers

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REF_FILES = ["tests/test_solver.py", "tests/test_reference.py", "tests/test_fatrop_sweep.py"]


def _python(code, **env):
    e = {k: v for k, v in os.environ.items() if k != "CI"}
    e["PYTHONPATH"] = REPO + os.pathsep + e.get("PYTHONPATH", "")
    e.update(env)
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, env=e, capture_output=True, text=True,
                          timeout=300)


# ---------------------------------------------------------------- tests.refsolvers

def _outcome(*plugins):
    """The outcome exception require_casadi raises (pytest's Failed and
    Skipped are BaseExceptions: caught here so that a skip where a failure
    is expected fails this test instead of skipping it)."""
    with pytest.raises(BaseException) as info:
        refsolvers.require_casadi(*plugins)
    return info.value


def _assert_outcome(exc, kind, pattern):
    assert type(exc) is kind, (type(exc), str(exc))
    assert re.search(pattern, str(exc)), str(exc)


@pytest.mark.parametrize("ci", ["true", "TRUE", "1"])
def test_missing_casadi_fails_under_ci(monkeypatch, ci):
    monkeypatch.setenv("CI", ci)
    monkeypatch.setitem(sys.modules, "casadi", None)  # import casadi -> ImportError
    _assert_outcome(_outcome("fatrop"), pytest.fail.Exception, "reference solver unavailable: cannot import casadi")


@pytest.mark.parametrize("ci", [None, "", "false", "0"])
def test_missing_casadi_skips_with_a_reason_elsewhere(monkeypatch, ci):
    if ci is None:
        monkeypatch.delenv("CI", raising=False)
    else:
        monkeypatch.setenv("CI", ci)
    monkeypatch.setitem(sys.modules, "casadi", None)
    _assert_outcome(_outcome("fatrop"), pytest.skip.Exception,
                    r"cannot import casadi .*needed by tests\.test_tools_env \(set CI=true to make this a failure\)")


def test_missing_plugin_is_named(monkeypatch):
    fake = types.SimpleNamespace(__version__="0.0", has_nlpsol=lambda name: name == "ipopt")
    monkeypatch.setitem(sys.modules, "casadi", fake)
    monkeypatch.setenv("CI", "true")
    assert refsolvers.require_casadi("ipopt") is fake
    _assert_outcome(_outcome("ipopt", "fatrop"), pytest.fail.Exception, "casadi 0.0 has no nlpsol plugin fatrop;")
    monkeypatch.delenv("CI")
    _assert_outcome(_outcome("fatrop"), pytest.skip.Exception, "casadi 0.0 has no nlpsol plugin fatrop;")


_PYTEST_WITHOUT_CASADI = (
    "import sys; sys.modules['casadi'] = None; import pytest; "
    "sys.exit(pytest.main(['-q', '-rs', '-p', 'no:cacheprovider', '-p', 'no:xdist', *sys.argv[1:]]))")


def _pytest_without_casadi(**env):
    code = _PYTEST_WITHOUT_CASADI.replace("*sys.argv[1:]", ", ".join(repr(f) for f in REF_FILES))
    return _python(code, **env)


def test_reference_test_files_fail_under_ci_without_casadi():
    """The three files that compare against CasADi, collected with casadi
    unimportable: under CI=true each is a collection error (exit status 2:
    interrupted) naming the missing solver, and nothing passes or skips."""
    p = _pytest_without_casadi(CI="true")
    out = p.stdout + p.stderr
    assert p.returncode == 2, out
    assert "3 errors" in out and "skipped" not in out and "passed" not in out, out
    assert out.count("reference solver unavailable: cannot import casadi") >= 3, out


def test_reference_test_files_skip_with_a_reason_without_ci():
    """Without CI: each file is skipped at module level (exit status 5: no
    tests collected, nothing failed), and -rs prints the reason, which names
    the file that needed the solver."""
    p = _pytest_without_casadi()
    out = p.stdout + p.stderr
    assert p.returncode == 5, out
    assert "3 skipped" in out and "errors" not in out and "failed" not in out, out
    for name in ("test_solver", "test_reference", "test_fatrop_sweep"):
        assert f"cannot import casadi (import of casadi halted; None in sys.modules); needed by tests.{name}" in out, out


# ---------------------------------------------------------------- XLA_FLAGS of the timing tools

def test_importing_the_timing_tools_leaves_the_environment_unchanged():
    """Importing the timing tools (and jaxsf) changes no environment
    variable and initialises no backend."""
    code = ("import os; before = dict(os.environ); import jaxsf; from jax._src import xla_bridge as xb; "
            "import sims.bench_mpc, sims.fatrop_sweep, sims.sweep; after = dict(os.environ); "
            "assert after == before, {k: (before.get(k), after.get(k)) for k in set(before) | set(after) "
            "if before.get(k) != after.get(k)}; assert not xb.backends_are_initialized(); print('ok')")
    p = _python(code)
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stdout + p.stderr


@pytest.mark.parametrize("module", ["sims.bench_mpc", "sims.fatrop_sweep"])
def test_entry_point_sets_single_thread_flags_before_the_backend(module):
    """``python -m module --help`` (runpy, as ``-m`` runs it): the entry point
    appends the single-thread flag (jaxsf.runtime) to XLA_FLAGS before
    anything initialises JAX's backend, keeps the user's flags in front, and
    XLA accepts them (a computation then runs); once the backend runs,
    setup adds nothing."""
    code = (f"import os, runpy, sys; sys.argv = ['{module}', '--help']\n"
            "from jax._src import xla_bridge as xb\n"
            f"try:\n    runpy.run_module('{module}', run_name='__main__', alter_sys=True)\n"
            "except SystemExit:\n    pass\n"
            "from jaxsf import runtime\n"
            "assert not xb.backends_are_initialized()\n"
            "flags = os.environ['XLA_FLAGS']\n"
            "assert flags.startswith('--xla_dump_disable_metadata=true '), flags\n"
            "assert flags.count('--xla_cpu_multi_thread_eigen=false') == 1, flags\n"
            "import jax.numpy as jnp; assert float(jnp.ones(3).sum()) == 3.0\n"
            "assert runtime.setup(single_thread=True) is False and os.environ['XLA_FLAGS'] == flags\n"
            "print('ok')")
    p = _python(code, XLA_FLAGS="--xla_dump_disable_metadata=true")
    assert p.returncode == 0 and p.stdout.strip().endswith("ok"), p.stdout + p.stderr
