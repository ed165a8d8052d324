"""The reference solvers the tests compare jaxsf against: CasADi with its
FATROP and IPOPT plugins (docs/scenario.md, "Convergence" names FATROP as the paper's
solver, and the JAX solver is checked against IPOPT).

:func:`require_casadi` is called at module level by the test files that need
them.  Where the environment variable ``CI`` is ``true`` (or ``1``) a missing
solver is a failure: CI installs the ``test`` extra, so a missing solver there
is a broken environment, and a skipped reference comparison would let a wrong
solver pass unnoticed.  Elsewhere (a checkout without the extra) the module
is skipped with a reason that says what is missing, visible under ``-rs``.
"""
from __future__ import annotations

import importlib
import os
import sys

import pytest

CI_VALUES = ("true", "1")


def in_ci() -> bool:
    """True where ``CI`` says so, as CI services set it (``true``; ``1`` also)."""
    return os.environ.get("CI", "").strip().lower() in CI_VALUES


def _missing(what: str, caller: str) -> None:
    msg = f"reference solver unavailable: {what}; needed by {caller}"
    if in_ci():
        pytest.fail(f"{msg} (CI={os.environ.get('CI')!r}: a missing reference solver is a failure)",
                    pytrace=False)
    pytest.skip(f"{msg} (set CI=true to make this a failure)", allow_module_level=True)


def require_casadi(*plugins: str):
    """The ``casadi`` module, with the nlpsol ``plugins`` (e.g. "fatrop",
    "ipopt") loadable; otherwise fail under CI, skip elsewhere (module doc)."""
    caller = sys._getframe(1).f_globals.get("__name__", "?")  # named in the reason: -rs lists it per module
    try:
        ca = importlib.import_module("casadi")
    except ImportError as exc:
        _missing(f"cannot import casadi ({exc})", caller)
    absent = [p for p in plugins if not ca.has_nlpsol(p)]
    if absent:
        _missing(f"casadi {ca.__version__} has no nlpsol plugin {', '.join(absent)}", caller)
    return ca
