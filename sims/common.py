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


def gpu_command_buffers() -> None:
    """Let XLA:GPU run while loops and conditionals inside CUDA-graph command
    buffers, so a loop trip no longer returns to the host for its condition
    (the solver's interior-point and line-search loops, the estimator's
    Levenberg-Marquardt loop).  One H100, session 12, the sweep's program
    (``sims.profile_gpu loop --models mixed``): 1.778 against 1.869 ms per
    interior-point iteration (docs/results/h100_session12).  Must run before jax starts its
    backend; kept out if XLA_FLAGS already sets the option; XLA:CPU
    ignores it."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_gpu_enable_command_buffer" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL".strip()


def gpu_memory_on_demand() -> None:
    """Let XLA:GPU allocate device memory as needed instead of reserving 75 %
    of the card when the backend starts: the sweep peaks at about 0.2 GiB, and
    the reservation costs start-up time.  One H100, session 18, the same code
    and warm cache: the 270-run sweep computed in 26.5-26.8 s with it off
    against 27.5-27.9 s with it on (docs/results/h100_session18/call6).  Must run before jax starts its backend;
    kept out if XLA_PYTHON_CLIENT_PREALLOCATE is already set; XLA:CPU ignores
    it."""
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


def add_solver_options(p) -> None:
    """--unroll and --kkt-solver (MPCConfig speed settings; results agree to round-off)."""
    from jaxsf.config import RICCATI_LAYOUTS  # here, not at import: callers set XLA_FLAGS before jax starts
    p.add_argument("--unroll", type=int, default=None,
                   help="Riccati stages per scan iteration (MPCConfig.unroll, default 1; speed only)")
    p.add_argument("--kkt-solver", default="auto", choices=KKT_CHOICES,
                   help="barrier-QP linear solver: riccati (CPU), condensed (dense Cholesky, GPU), fused "
                        "(Riccati recursion as one Pallas kernel per problem, GPU); "
                        "auto: fused on an NVIDIA GPU, condensed on another GPU, riccati otherwise")
    p.add_argument("--num-warps", type=int, default=None,
                   help="Triton warps per problem of the fused kernel (MPCConfig.num_warps, default 2; speed only)")
    p.add_argument("--riccati-layout", default=None, choices=RICCATI_LAYOUTS,
                   help="data layout of the fused kernel (MPCConfig.riccati_layout, default blocked, 12 %% "
                        "faster per step than dense on one H100; speed and round-off only)")
    p.add_argument("--ls-batch", type=int, default=None,
                   help="Armijo trials evaluated side by side per line-search iteration (MPCConfig.ls_batch, "
                        "1..max_ls; default: 4 on a GPU, 1 otherwise; speed only: the same step, bit-equal on a CPU; "
                        "on a GPU the batched trials may round differently)")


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


def ls_batch(value):
    """Resolve the --ls-batch default (None) for the default JAX backend: 4
    on a GPU (one H100, session 12, the sweep's program: 1.776 ms per
    interior-point iteration against 1.869 with 1 and 2.379 with 12;
    docs/results/h100_session12),
    else None (MPCConfig's 1: on the 2-core CPU 4 and 12 were 9 % and 32 %
    slower per step)."""
    if value is not None:
        return value
    import jax

    return 4 if jax.default_backend() == "gpu" else None


def apply_solver_options(cfg, args):
    """cfg with the MPC speed settings of ``args`` (validated by MPCConfig)."""
    kw = {"kkt_solver": kkt_solver(args.kkt_solver)}
    picked = {"unroll": getattr(args, "unroll", None), "num_warps": getattr(args, "num_warps", None),
              "riccati_layout": getattr(args, "riccati_layout", None),
              "ls_batch": ls_batch(getattr(args, "ls_batch", None))}
    kw.update({f: v for f, v in picked.items() if v is not None})
    return cfg.replace(mpc=dataclasses.replace(cfg.mpc, **kw))
