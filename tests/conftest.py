"""Tests run in float64 with strict dtype promotion: precision is the point here."""

import os

import pytest

# The files that take longest, longest first: pytest-xdist (pyproject.toml's addopts: 2
# workers, one file at a time each) hands out files in collection order, so these start
# early and the many short files fill the other worker instead of trailing behind them.
# The first four lead the default run on an empty cache, the next four the `-m slow` run.
# Files that need the same kernels are kept from starting together, where one worker waited
# for the other's compilation with a core idle: test_layered_dp.py (none of the pipelines'
# kernels) starts beside test_cli.py and test_sweep.py after it (it needs test_cli.py's first
# kernels, the initial solution's), and test_pipelines.py comes well before test_polish.py
# (whose polish runs the kernels of test_pipelines.py's jaxseq run).
LONGEST_FIRST = ("test_cli.py", "test_layered_dp.py", "test_sweep.py", "test_pipelines.py", "test_precompile.py",
                 "test_fidelity.py", "test_distributed.py", "test_batch_float32.py", "test_polish.py",
                 "test_rubber_band.py", "test_api.py")


@pytest.fixture(scope="session")
def robot():
    import jaxseq

    return jaxseq.load_robot()


def pytest_configure(config):
    """x64 and strict promotion on; every compiled kernel goes to the persistent cache
    (``JAXSEQ_CACHE_DIR``, default ``~/.cache/jaxseq/xla``), as in the ``jaxseq`` command: a
    second run of the suite loads its executables instead of compiling them, and within a run
    a process (an xdist worker, a float32 subprocess) loads what another one compiled.
    ``JAXSEQ_CACHE_DIR=""`` turns it off."""
    # no helper process per `jaxseq run` (jaxseq._precompile): the suite's two workers keep both
    # cores busy, so a helper would only add its import; tests/test_precompile.py turns it on
    os.environ.setdefault("JAXSEQ_PRECOMPILE", "0")
    if _xdist_controller(config):
        return  # it runs no test: without jax's import (~2 s) it starts its workers sooner
    import jax

    from jaxseq.app._cache import setup_compile_cache

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_numpy_dtype_promotion", "strict")
    setup_compile_cache()
    if os.environ.get("JAXSEQ_TEST_COMPILE_LOG"):
        _log_compilations(os.environ["JAXSEQ_TEST_COMPILE_LOG"])


def _xdist_controller(config) -> bool:
    """This process hands the tests to pytest-xdist's workers (the condition xdist's own
    ``pytest_configure`` distributes on, which runs after this conftest's)."""
    opt = config.getoption
    distributed = opt("dist", "no") != "no" and bool(opt("tx", None)) and not opt("collectonly")
    return distributed and not hasattr(config, "workerinput")


def _log_compilations(path: str) -> None:
    """``JAXSEQ_TEST_COMPILE_LOG=<file>``: one JSON line per compilation step of this process
    (jax's ``/jax/core/compile/*`` events: tracing, lowering, XLA), with the function and the
    test; every compilation, where ``JAXSEQ_AOT_LOG`` logs the stored kernels' only: plain
    ``jax.jit`` of a test, an eager operation's first call per shape (docs/benchmarks.md,
    "The quick tier at four minutes")."""
    import json

    from jax import monitoring

    def listener(event, duration, **kw):
        if event.startswith("/jax/core/compile/"):
            line = json.dumps({"event": event.rsplit("/", 1)[-1], "fun": kw.get("fun_name"), "s": round(duration, 4),
                               "test": os.environ.get("PYTEST_CURRENT_TEST", "").split(" ")[0], "pid": os.getpid()})
            with open(path, "a") as fh:  # one short write per line: the workers' lines stay whole
                fh.write(line + "\n")

    monitoring.register_event_duration_secs_listener(listener)


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order
