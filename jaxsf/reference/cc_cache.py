"""A C compiler cache for CasADi's jit: ``python cc_cache.py CC ARGS...``.

CasADi's ``shell`` compiler writes the generated C source of a solver's
functions and calls ``<compiler> <flags> -c <source> -o <object>``; with
this module as the compiler, an object compiled before from the same source
and flags is copied from the cache instead of compiled again (a FATROP
build at N = 50 compiles for minutes; the cached build takes seconds).
Other calls (no ``-c``) run the compiler unchanged.

The cache key is the SHA-256 of the compiler command, its flags and the
source text; the cache folder is ``JAXSF_CC_CACHE`` (default
``~/.cache/jaxsf/cc``).  Entries are written atomically, so concurrent
builds never read half an object.  With ``JAXSF_CC_CACHE_LOG`` set to a
file, each compile appends a line "hit|miss <key> <source>" to it.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile


def cache_dir() -> str:
    return os.environ.get("JAXSF_CC_CACHE", os.path.expanduser("~/.cache/jaxsf/cc"))


def compiler_command(cc: str = "gcc") -> str:
    """The ``jit_options["compiler"]`` string that compiles through this cache
    (this file run as a script: the package, which imports CasADi, is not
    loaded for every compile)."""
    return f"{sys.executable} {os.path.abspath(__file__)} {cc}"


def _key(argv, src: str) -> str:
    h = hashlib.sha256()
    h.update("\0".join(a for a in argv if a != src).encode())
    with open(src, "rb") as f:
        h.update(f.read())
    return h.hexdigest()


def main(argv) -> int:
    if "-c" not in argv or "-o" not in argv:
        return subprocess.call(argv)
    out = argv[argv.index("-o") + 1]
    srcs = [a for a in argv if a.endswith((".c", ".cpp"))]
    if len(srcs) != 1:
        return subprocess.call(argv)
    rest = [a for a in argv if a != out]
    key = _key(rest, srcs[0])
    d = cache_dir()
    hit = os.path.join(d, key + ".o")
    if os.environ.get("JAXSF_CC_CACHE_LOG"):
        with open(os.environ["JAXSF_CC_CACHE_LOG"], "a") as f:
            f.write(f"{'hit' if os.path.exists(hit) else 'miss'} {key[:12]} {srcs[0]}\n")
    if os.path.exists(hit):
        shutil.copyfile(hit, out)
        return 0
    rc = subprocess.call(argv)
    if rc == 0:
        os.makedirs(d, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp_")
        os.close(fd)
        shutil.copyfile(out, tmp)
        os.replace(tmp, hit)
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
