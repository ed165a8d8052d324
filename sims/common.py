"""Command-line options shared by the sims scripts (solver speed settings, the tuning's devices)."""
from __future__ import annotations

import dataclasses

KKT_CHOICES = ("auto", "riccati", "fused")


def add_solver_options(p) -> None:
    """--kkt-solver, --num-warps and --ls-batch (MPCConfig speed settings; results agree to round-off)."""
    p.add_argument("--kkt-solver", default="auto", choices=KKT_CHOICES,
                   help="barrier-QP linear solver: riccati (lax.scan over the stages) or fused (the recursion as "
                        "one Pallas/Triton kernel per problem); auto: fused on an NVIDIA GPU, riccati otherwise")
    p.add_argument("--num-warps", type=int, default=None,
                   help="Triton warps per problem of the fused kernel (MPCConfig.num_warps, default 2; speed only)")
    p.add_argument("--ls-batch", type=int, default=None,
                   help="Armijo trials evaluated side by side per line-search iteration (MPCConfig.ls_batch, "
                        "1..max_ls; default: 4 on a GPU, 1 otherwise; speed only: the same step, bit-equal on a CPU; "
                        "on a GPU the batched trials may round differently)")


def kkt_solver(name: str) -> str:
    """Resolve "auto" for the default JAX backend: "fused" on an NVIDIA GPU
    (docs/benchmarks.md), "riccati" otherwise (the Triton kernel is built
    for NVIDIA GPUs only)."""
    if name != "auto":
        return name
    import jax

    if jax.default_backend() == "gpu" and "nvidia" in jax.devices()[0].device_kind.lower():
        return "fused"
    return "riccati"


def ls_batch(value):
    """Resolve the --ls-batch default (None) for the default JAX backend: 4
    on a GPU, where a line-search loop trip costs kernel launches
    (docs/benchmarks.md), else None (MPCConfig's 1, the least work)."""
    if value is not None:
        return value
    import jax

    return 4 if jax.default_backend() == "gpu" else None


def apply_solver_options(cfg, args):
    """cfg with the MPC speed settings of ``args`` (validated by MPCConfig)."""
    kw = {"kkt_solver": kkt_solver(args.kkt_solver)}
    picked = {"num_warps": getattr(args, "num_warps", None), "ls_batch": ls_batch(getattr(args, "ls_batch", None))}
    kw.update({f: v for f, v in picked.items() if v is not None})
    return cfg.replace(mpc=dataclasses.replace(cfg.mpc, **kw))


def add_cpu_devices_option(p) -> None:
    """--cpu-devices K: the tuning's runs on K XLA CPU devices."""
    p.add_argument("--cpu-devices", type=int, default=None, metavar="K",
                   help="run on the host CPU as K devices, each differentiating its share of the surfaces on its own "
                        "core (K must divide the number of training and of held-out surfaces; a run is a long "
                        "sequential loop, which a host's cores run faster than a GPU); default: the default "
                        "backend's devices")


def check_cpu_devices(p, a, *counts) -> None:
    """p.error unless a.cpu_devices is None or an integer >= 1 dividing every count."""
    k = a.cpu_devices
    if k is None:
        return
    if k < 1:
        p.error(f"--cpu-devices must be an integer >= 1, got {k}")
    bad = [c for c in counts if c and c % k]
    if bad:
        p.error(f"--cpu-devices {k} must divide the number of surfaces ({', '.join(str(c) for c in counts if c)})")


def setup_runtime(a, compile_cache: str) -> None:
    """jaxsf.runtime.setup for a tuning tool: the default backend, or with
    --cpu-devices K the host CPU as K single-threaded devices."""
    from jaxsf import runtime

    if a.cpu_devices is None:
        runtime.setup(compile_cache=compile_cache)
    else:
        runtime.setup(compile_cache=compile_cache, cpu_devices=a.cpu_devices, single_thread=True, gpu=False,
                      platform="cpu")


SECTIONS = ("robot", "tool", "surface", "task", "mpc", "estimator", "sim")


def add_set_option(p) -> None:
    """--set SECTION.FIELD=VALUE (repeatable): any configuration field."""
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help=f"set a configuration field, e.g. estimator.lm_scale_floor=1e-3 (sections {', '.join(SECTIONS)};"
                        " VALUE as JSON, else a string; validated like the field's own default)")


def apply_sets(cfg, sets):
    """cfg with each ``SECTION.FIELD=VALUE`` of ``sets`` applied (validated
    by the section's dataclass); ValueError naming the bad part."""
    import json

    for item in sets:
        key, sep, text = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot or section not in SECTIONS:
            raise ValueError(f"--set {item!r}: expected SECTION.FIELD=VALUE with SECTION one of {SECTIONS}")
        sub = getattr(cfg, section)
        fields = [f.name for f in dataclasses.fields(sub)]
        if name not in fields:
            raise ValueError(f"--set {item!r}: {section} has no field {name!r}; its fields are {fields}")
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        if isinstance(value, list):
            value = tuple(value)
        cfg = cfg.replace(**{section: dataclasses.replace(sub, **{name: value})})
    return cfg
