"""XLA CPU flags that every entry point needs before JAX initialises.

Some batched MJX runs on this CPU deadlocked (all threads waiting) without them;
see docs/physics.md for the measurement. Imported first by ``mjxpend``.
"""

import os

HANG_FLAGS: tuple[str, ...] = (
    "--xla_cpu_enable_concurrency_optimized_scheduler=false",
    "--xla_cpu_experimental_ynn_fusion_type=",
    "--xla_cpu_use_xnnpack=false",
)


def apply() -> None:
    """Append the hang-avoiding flags to ``XLA_FLAGS`` unless the user set them."""
    if os.environ.get("MJXPEND_NO_XLA_FLAGS"):
        return
    current = os.environ.get("XLA_FLAGS", "")
    extra = [f for f in HANG_FLAGS if f.split("=")[0] not in current]
    os.environ["XLA_FLAGS"] = " ".join([current, *extra]).strip()
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    # A persistent compilation cache turns the 10-15 s MJX compile into a load on reruns.
    cache = os.path.join(os.path.expanduser("~"), ".cache", "mjxpend", "jax")
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", cache)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")


apply()
