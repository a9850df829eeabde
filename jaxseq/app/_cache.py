"""The persistent XLA compile cache: ``~/.cache/jaxseq/xla``, or ``JAXSEQ_CACHE_DIR``
(empty: no persistent cache).

Every executable is cached, however small or quick to compile: a fresh process otherwise
recompiles the dozens of one-op kernels that eager NumPy-style code on jax arrays
(validation, reports) dispatches, and each costs a compile of tens of ms.  With
:mod:`jaxseq._buckets` the cache serves instances of sizes it has not seen.  Its ``aot/``
folder is the store of whole executables of :mod:`jaxseq._aot` (the jitted kernels,
loaded without tracing).
"""

from __future__ import annotations

import os
import pathlib
from typing import Optional


def cache_dir() -> Optional[pathlib.Path]:
    """The cache folder this process uses, None when disabled (``JAXSEQ_CACHE_DIR=""``)."""
    d = os.environ.get("JAXSEQ_CACHE_DIR", str(pathlib.Path.home() / ".cache" / "jaxseq" / "xla"))
    return pathlib.Path(d) if d else None


def setup_compile_cache(path=None) -> Optional[pathlib.Path]:
    """Point JAX's persistent compilation cache at ``path`` (default :func:`cache_dir`)."""
    import jax

    path = cache_dir() if path is None else pathlib.Path(path)
    if path is not None:
        jax.config.update("jax_compilation_cache_dir", str(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
