"""Test-session settings.

JAX's persistent compilation cache is pointed at one new folder per test
session, shared by the xdist workers (they inherit its path from the
controller's environment) and removed at the end.  A program that several
tests compile again with the same HLO (the sweep's batch-of-one program of
each run, the same closed loop jitted anew in a loop) is then compiled once
per session.  The executable loaded from the cache is the one XLA compiled
for the first test, so results do not change; compilation is skipped.
``JAXSF_TEST_COMPILE_CACHE=0`` turns it off: every program compiled anew.
"""
from __future__ import annotations

import os
import shutil
import tempfile

from jaxsf import runtime

_ENV = "JAXSF_TEST_XLA_CACHE_DIR"
_ENABLED = os.environ.get("JAXSF_TEST_COMPILE_CACHE", "1") != "0"
# The process that creates the folder (pytest's controller, or the only
# process without xdist) owns it; xdist's workers find it in the environment.
_OWNER = _ENABLED and _ENV not in os.environ
if _OWNER:
    os.environ[_ENV] = tempfile.mkdtemp(prefix="jaxsf-test-xla-cache-")
# The process-wide settings of the command-line tools (float64, the XLA:CPU
# flags), the compilation cache where enabled.
runtime.setup(gpu=False, compile_cache=os.environ[_ENV] if _ENABLED else None)


def pytest_unconfigure(config):
    if _OWNER:
        shutil.rmtree(os.environ.pop(_ENV), ignore_errors=True)
