"""Tests run in float64 with strict dtype promotion: precision is the point here."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture(scope="session")
def robot():
    import jaxseq

    return jaxseq.load_robot()


def pytest_configure(config):
    """Every compiled kernel goes to the persistent cache (``JAXSEQ_CACHE_DIR``, default
    ``~/.cache/jaxseq/xla``), as in the ``jaxseq`` command: a second run of the suite loads
    its executables instead of compiling them.  ``JAXSEQ_CACHE_DIR=""`` turns it off."""
    from jaxseq.app._cache import setup_compile_cache

    setup_compile_cache()
