"""What the benchmarks share: the name of the device they ran on, compiling and timing calls."""

from __future__ import annotations

import dataclasses
import os
import platform
import resource
import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

import jax
import numpy as np


def device_name(cpu_count: Literal["devices", "cores"] = "devices") -> str:
    """JAX's first device: its kind on GPU; on CPU the processor and JAX's device count, or the
    machine's cores for benches bound by host threads (Warp kernels, loader workers)."""
    d = jax.devices()[0]
    if d.platform != "cpu":
        return getattr(d, "device_kind", d.platform)
    cpu = platform.processor() or platform.machine()
    if cpu_count == "cores":
        return f"cpu ({cpu}, {os.cpu_count()} cores)"
    return f"cpu ({cpu}, {jax.local_device_count()} device)"


def compile_with_flops(fn: Callable, args: Sequence[Any]) -> tuple[Callable, float, float | None]:
    """jit(fn) compiled for `args`: (compiled, compile seconds, XLA's FLOPs or None where the
    backend gives no cost analysis; a multiply-add counts 2, a loop body once)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    flops = None
    try:
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, list | tuple) else cost
        flops = float(cost.get("flops", 0.0)) or None
    except Exception:  # cost analysis is best effort on some backends
        pass
    return compiled, compile_s, flops


@dataclasses.dataclass(frozen=True)
class Timings:
    """Seconds of each timed call, (repeats,) float64: wall clock and the process's CPU time
    (user + system, all threads), the latter read outside the wall-clock window."""

    wall_s: np.ndarray
    cpu_s: np.ndarray

    def summary(self) -> dict[str, float]:
        """Median and spread (10th / 90th percentile) of the wall times, seconds."""
        return {
            "median_s": float(np.median(self.wall_s)),
            "p10_s": float(np.percentile(self.wall_s, 10)),
            "p90_s": float(np.percentile(self.wall_s, 90)),
        }


def time_calls(
    fn: Callable,
    args: Sequence[Any],
    repeats: int,
    warmup: int = 0,
    sync: Callable[[Any], Any] = jax.block_until_ready,
) -> Timings:
    """`repeats` timed calls fn(*args) after `warmup` untimed ones; each call's window ends
    when sync(result) returns (default: JAX's results are ready)."""
    for _ in range(warmup):
        sync(fn(*args))
    walls, cpus = [], []
    for _ in range(repeats):
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter()
        sync(fn(*args))
        walls.append(time.perf_counter() - t0)
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        cpus.append(r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime)
    return Timings(np.asarray(walls), np.asarray(cpus))
