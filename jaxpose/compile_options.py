"""XLA compile options that jaxpose's jitted entry points use (`jit`), CPU only.

XLA CPU (jaxlib 0.10) hands convolutions to its YNNPACK library fusions by default; on the 2-core
x86 CPU measured (bench/NOTES.md, issue 18) those ran this project's convolutions 1.3-2.5x
slower than XLA's Eigen convolutions (MARN's pose-block conv, 3 x 3 stride 2, 272 -> 128 at
256 x 256: 220 against 88 ms; the full model with 2 iterations 1,376 against 995 ms per frame).
`CPU_OPTIONS` keeps YNNPACK for dot products, where it is fast, and leaves convolutions to
Eigen. Same arithmetic up to float32 rounding (tests/test_compile_options.py).

`compiler_options()` is that dict on a CPU backend whose XLA knows the option (probed once by
compiling a scalar function; an XLA without it gets {}), else {}. It is {} too when the
environment sets `XLA_FLAGS` with this option (the user's choice wins) or
`JAXPOSE_CPU_COMPILER_OPTIONS=0`. Code that calls jaxpose inside its own `jax.jit` compiles
with its own options: pass `compiler_options=jaxpose.compiler_options()` there for the same
speed.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from typing import Any

import jax

__all__ = ["CPU_OPTIONS", "compiler_options", "jit"]

CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}
ENV_SWITCH = "JAXPOSE_CPU_COMPILER_OPTIONS"


@functools.cache
def compiler_options() -> dict[str, Any]:
    """The options jaxpose compiles with on this process's default backend (see module doc)."""
    if os.environ.get(ENV_SWITCH, "1") == "0" or jax.default_backend() != "cpu":
        return {}
    if any(name in os.environ.get("XLA_FLAGS", "") for name in CPU_OPTIONS):
        return {}
    try:
        jax.jit(lambda x: x + 1, compiler_options=CPU_OPTIONS).lower(1.0).compile()
    except Exception:  # an XLA without the option: compile as XLA does by default
        return {}
    return dict(CPU_OPTIONS)


def jit(fn: Callable, **kwargs) -> Callable:
    """`jax.jit(fn, **kwargs)` that compiles with `compiler_options()` (merged under the
    caller's own) when called at top level; called inside another trace (the caller's own
    `jax.jit`, `vmap`, `grad`), where JAX accepts no compile options, it is the plain jit.
    `.lower(...)` lowers the top-level version."""
    options = compiler_options() | kwargs.pop("compiler_options", {})
    top = jax.jit(fn, compiler_options=options or None, **kwargs)
    if not options:
        return top
    nested = jax.jit(fn, **kwargs)

    @functools.wraps(fn)
    def call(*args, **kw):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kw))):
            return nested(*args, **kw)
        try:
            return top(*args, **kw)
        except ValueError as e:  # under a trace that none of the arguments shows
            if "compiler_options" not in str(e):
                raise
            return nested(*args, **kw)

    call.lower = top.lower
    return call
