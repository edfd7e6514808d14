"""Test-wide JAX settings: catch silent broadcasting and keep runs deterministic on CPU."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

import pytest  # noqa: E402

TINY_HW = (96, 128)  # synthetic test images: small, so pipeline tests stay fast on 2 cores
# the tiny test dataset, as `synthetic.ensure_dataset` arguments (and as config overrides)
TINY_DATA = dict(num_scenes=1, images_per_scene=4, num_test_scenes=1, max_objects=2, seed=0)


@pytest.fixture(scope="session")
def tiny_dataset_root(tmp_path_factory):
    """A tiny built-in synthetic BOP dataset (1 train scene x 4 images, 1 test scene), 96 x 128."""
    from jaxpose.data import synthetic

    root = tmp_path_factory.mktemp("data") / "synthetic_tiny"
    synthetic.ensure_dataset(
        root,
        **TINY_DATA,
        height=TINY_HW[0],
        width=TINY_HW[1],
        progress=False,
    )
    return root


def pytest_configure(config):
    """Share compiled programs between this process and the training subprocesses of the tests
    (kill / resume runs compile the same step): JAX's persistent compilation cache."""
    import tempfile

    cache = os.environ.setdefault(
        "JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "jaxpose-test-jax-cache")
    )
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
