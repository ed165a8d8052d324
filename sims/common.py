"""Command-line options shared by the sims scripts (solver speed settings)."""
from __future__ import annotations

import dataclasses
import os

KKT_CHOICES = ("auto", "riccati", "condensed", "fused")


def use_all_cpu_cores() -> None:
    """One XLA CPU device per core, so that a CPU sweep's runs are split over
    every core (:mod:`jaxsf.sweep` shards over ``jax.devices()``; XLA:CPU
    otherwise runs a program on one device).  Must run before jax is
    imported; no effect on GPU backends, which stay the default."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={os.cpu_count() or 1}".strip()


def add_solver_options(p) -> None:
    """--unroll and --kkt-solver (MPCConfig speed settings; results agree to round-off)."""
    p.add_argument("--unroll", type=int, default=None,
                   help="Riccati stages per scan iteration (MPCConfig.unroll, default 1; speed only)")
    p.add_argument("--kkt-solver", default="auto", choices=KKT_CHOICES,
                   help="barrier-QP linear solver: riccati (CPU), condensed (dense Cholesky, GPU), fused "
                        "(Riccati recursion as one Pallas kernel per problem, GPU); "
                        "auto: fused on an NVIDIA GPU, condensed on another GPU, riccati otherwise")
    p.add_argument("--num-warps", type=int, default=None,
                   help="Triton warps per problem of the fused kernel (MPCConfig.num_warps, default 2; speed only)")
    p.add_argument("--ls-batch", type=int, default=None,
                   help="Armijo trials evaluated side by side per line-search iteration (MPCConfig.ls_batch, "
                        "1..max_ls, default 1; speed only, the same results to the bit)")


def kkt_solver(name: str) -> str:
    """Resolve "auto" for the default JAX backend: "fused" on an NVIDIA GPU
    (one NVIDIA H200, the sweep's one program, session 9: 68.0 s computed
    from an empty cache, 56.0 s warm, against 82.9 / 105.4 s and 74.0 s with
    "condensed" on that card in session 7; docs/results/h200_session9),
    "condensed" on another GPU (the Triton kernel is untested there),
    "riccati" otherwise."""
    if name != "auto":
        return name
    import jax

    if jax.default_backend() != "gpu":
        return "riccati"
    return "fused" if "nvidia" in jax.devices()[0].device_kind.lower() else "condensed"


def apply_solver_options(cfg, args):
    """cfg with the MPC speed settings of ``args`` (validated by MPCConfig)."""
    kw = {"kkt_solver": kkt_solver(args.kkt_solver)}
    for f in ("unroll", "num_warps", "ls_batch"):
        if getattr(args, f, None) is not None:
            kw[f] = getattr(args, f)
    return cfg.replace(mpc=dataclasses.replace(cfg.mpc, **kw))
