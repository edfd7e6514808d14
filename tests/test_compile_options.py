"""jaxpose.compile_options: the CPU option changes where convolutions run, not what they give."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose import compile_options


@pytest.fixture
def fresh_options():
    compile_options.compiler_options.cache_clear()
    yield compile_options.compiler_options
    compile_options.compiler_options.cache_clear()


def _net(x, ws):
    """Three convs as MARN's and PPN's layers have them (3 x 3 stride 2, 3 x 3, 1 x 1)."""
    dn = ("NHWC", "HWIO", "NHWC")
    for w, s in zip(ws, (2, 1, 1), strict=True):
        p = (w.shape[0] - 1) // 2
        x = jax.nn.relu(jax.lax.conv_general_dilated(x, w, (s, s), ((p, p), (p, p)),
                                                     dimension_numbers=dn))  # fmt: skip
    return jnp.sum(x**2)


def _ynn_convolutions(hlo_text: str) -> int:
    """How many computations that YNN library fusions call hold a convolution."""
    called = re.findall(r"calls=%([\w.-]+).*__ynn_fusion", hlo_text)
    bodies, name = {}, None
    for line in hlo_text.splitlines():
        head = re.match(r"^(?:ENTRY )?%(\S+) .*\{$", line.rstrip())
        if head:
            name = head.group(1)
            bodies[name] = ""
        elif name is not None:
            bodies[name] += line + "\n"
    return sum("convolution(" in bodies.get(c, "") for c in called)


def _case():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 32, 32, 24)).astype(np.float32)
    shapes = ((3, 3, 24, 16), (3, 3, 16, 16), (1, 1, 16, 8))
    return x, [rng.normal(size=s).astype(np.float32) * 0.2 for s in shapes]


def test_cpu_option_moves_convolutions_out_of_library_fusions_with_the_same_values():
    if jax.default_backend() != "cpu" or not compile_options.compiler_options():
        pytest.skip("the option is for XLA CPU builds that know it")
    x, ws = _case()
    f = jax.value_and_grad(_net, argnums=1)
    default, ours = jax.jit(f), compile_options.jit(f)
    assert _ynn_convolutions(ours.lower(x, ws).compile().as_text()) == 0
    if _ynn_convolutions(default.lower(x, ws).compile().as_text()) == 0:
        pytest.skip("this XLA keeps convolutions out of YNN fusions by default: nothing to move")
    (v0, g0), (v1, g1) = default(x, ws), ours(x, ws)
    np.testing.assert_allclose(v1, v0, rtol=1e-5)
    for a, b in zip(g1, g0, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * float(np.abs(b).max()))


def test_user_flags_and_switch_turn_the_option_off(fresh_options, monkeypatch):
    name = next(iter(compile_options.CPU_OPTIONS))
    monkeypatch.setenv("XLA_FLAGS", f"--{name}=individual_dot")
    assert fresh_options() == {}
    monkeypatch.delenv("XLA_FLAGS")
    fresh_options.cache_clear()
    monkeypatch.setenv(compile_options.ENV_SWITCH, "0")
    assert fresh_options() == {}
    # jit merges the caller's own options over (here: no) defaults
    f = compile_options.jit(lambda a: a * 2, compiler_options={})
    assert float(f(jnp.float32(2))) == 4.0


def test_jitted_entry_points_work_inside_the_callers_own_traces():
    """JAX takes compile options on top-level jits only: inside the caller's jit, vmap or
    grad (e.g. around `make_estimator`'s function) the wrapper is the plain jit."""
    x, ws = _case()
    f = compile_options.jit(_net)
    want = float(jax.jit(_net)(x, ws))
    assert float(jax.jit(lambda x: f(x, ws))(x)) == pytest.approx(want, rel=1e-5)
    assert float(jax.jit(lambda: f(jnp.asarray(x), ws))()) == pytest.approx(want, rel=1e-5)
    per_image = jax.vmap(lambda xi: f(xi[None], ws))(x)
    assert float(per_image.sum()) == pytest.approx(want, rel=1e-5)
    g = jax.grad(lambda x: f(x, ws))(x)
    np.testing.assert_allclose(g, jax.grad(_net)(x, ws), rtol=1e-4, atol=1e-4 * np.abs(g).max())
    assert f.lower(x, ws).compile() is not None
