"""Helpers shared by the benchmark scripts: timing, machine description, table output."""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

# The project's XLA flags before JAX starts, and MJX imported with its Warp probe quiet.
import mjxpend.env  # noqa: F401

REPO = Path(__file__).resolve().parent.parent


def parse_ints(text: str) -> list[int]:
    """Comma-separated positive integers, e.g. ``1,16,64``."""
    values = [int(v) for v in text.split(",") if v.strip()]
    if not values or any(v <= 0 for v in values):
        raise ValueError(f"expected comma-separated positive integers, got {text!r}")
    return values


def cpu_model() -> str:
    """CPU model name from /proc/cpuinfo (falls back to ``platform.processor``)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def machine_info() -> dict[str, Any]:
    """Everything needed to interpret the numbers: CPU, cores, load, library versions."""
    import jax

    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = os.cpu_count() or 0
    return {
        "cpu_model": cpu_model(),
        "nproc": affinity,
        "cpu_count": os.cpu_count(),
        "loadavg": list(os.getloadavg()),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": _version("jaxlib"),
        "mujoco": _version("mujoco"),
        "mujoco_mjx": _version("mujoco-mjx"),
        "numpy": _version("numpy"),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "jax_platforms": os.environ.get("JAX_PLATFORMS", ""),
        "jax_devices": [str(d) for d in jax.devices()],
        "jax_compilation_cache_enabled": bool(jax.config.jax_enable_compilation_cache),
        "jax_compilation_cache_dir": jax.config.jax_compilation_cache_dir,
    }


def set_persistent_cache(cache_dir: str | None) -> None:
    """Enable the JAX persistent compilation cache in ``cache_dir``, or disable it (None)."""
    import jax

    # Disabling is explicit so a cache configured by the environment (or by a future
    # default in mjxpend) cannot turn measured compile times into cache hits.

    jax.config.update("jax_enable_compilation_cache", cache_dir is not None)
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    if cache_dir is not None:
        # Cache every program, however quick to compile, so the warm run compiles nothing.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def paired_rounds(
    calls: dict[Any, Callable[[], Any]], rounds: int, warm: bool = True
) -> tuple[dict[Any, list[float]], dict[Any, list[Any]]]:
    """(wall seconds, return values) of each call, every call once per round, in turn.

    With ``warm`` one untimed round first (its values are kept). Each round meets every
    program under the same host conditions, so a ratio of two calls' seconds within one
    round is their speed ratio, whatever the load did between rounds.
    """
    values: dict[Any, list[Any]] = {name: [] for name in calls}
    if warm:
        for name, call in calls.items():
            values[name].append(call())
    times: dict[Any, list[float]] = {name: [] for name in calls}
    for _ in range(rounds):
        for name, call in calls.items():
            t0 = time.perf_counter()
            values[name].append(call())
            times[name].append(time.perf_counter() - t0)
    return times, values


def time_calls(fn: Callable[[], Any], repeats: int) -> list[float]:
    """Wall seconds of ``repeats`` calls of blocking ``fn`` after one untimed warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def median(values: Sequence[float]) -> float:
    """Median of a non-empty sequence."""
    return float(statistics.median(values))


def write_json(path: str | Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` as indented JSON, creating parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2) + "\n")


def fmt(value: float | None, digits: int = 0) -> str:
    """Number with thousands separators for tables; ``-`` for missing."""
    if value is None:
        return "-"
    return f"{value:,.{digits}f}"


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def machine_md(info: dict[str, Any]) -> str:
    """Markdown bullet list describing the machine."""
    keys = ("cpu_model", "nproc", "loadavg", "jax", "jaxlib", "mujoco", "mujoco_mjx", "xla_flags")
    return "\n".join(f"- {k}: `{info.get(k)}`" for k in keys)
