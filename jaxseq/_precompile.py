"""The rubber band's kernels compiled by a helper process while the run computes its start.

A fresh process on an instance whose kernels the store (:mod:`jaxseq._aot`) lacks spends a
large part of its first minute tracing and compiling the rubber band's batched kernels
(:func:`jaxseq._batch.compile_batch`), and it only gets there after the initial solution
(and the jaxseq pipeline's grid DP).  Those kernels' shapes depend on the instance's sizes
only, never on the start, so :func:`template` makes stand-in arrays of them at once, and a
helper process (:class:`Helper`) compiles and stores the kernels on the machine's other core
while the run computes its start.  The run then loads each kernel, or waits for the one the
helper is compiling (the store's compile lock, :func:`jaxseq._aot._compile_lock`), or, when it
gets to a kernel before the helper, compiles it itself while the helper waits: nothing is
compiled twice, and the executables are the ones the run would have compiled.

A process, not a thread: tracing holds Python's lock (about half of this work on the CPU), and
a thread inside an XLA compilation can be neither stopped nor left behind when the run ends
early (an error, Ctrl-C: the interpreter crashes or waits at exit), a process can
(:meth:`Helper.close`).  The helper runs at a lower CPU priority (:data:`NICE`), so it takes the
cycles the run leaves idle (its tracing, on one core, leaves the other one) and all of them
once the run waits for it.  No helper is started when the store already holds every kernel
(:func:`stored`: a warm cache), when the store is off (``JAXSEQ_CACHE_DIR=""`` or
``JAXSEQ_AOT=0``), in a multi-process run, or with ``JAXSEQ_PRECOMPILE=0``.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import pickle
import signal
import subprocess
import sys
import tempfile
from typing import Optional

import jax
import numpy as np

from . import _aot
from ._arrays import problem_arrays
from ._batch import compile_batch
from ._buckets import bucket, device_array, pad_problem
from ._configuration import base_config
from ._entry_points import EntryPoints


def template(robot, problem, rba, collision=None):
    """``(prob, eps)``: arrays of the shapes, dtypes and kinds the rubber band of ``problem``
    runs on (:func:`jaxseq.optimize`: the start's, padded to the task bucket), their values
    stand-ins: the tasks in index order, zero entry points.  ``collision``: as ``optimize``'s
    (None or disabled: no check)."""
    n = problem.n_tasks
    coll = collision if collision is not None and collision.enabled else None
    prob = problem_arrays(problem, robot, np.arange(n), coll)
    dtype = prob.tasks.coeffs.dtype
    k_base = base_config(rba.ik).max_branches
    zeros = lambda *shape, dt=dtype: device_array(np.zeros(shape, dt))  # noqa: E731
    eps = EntryPoints(zeros(n), zeros(n, 3), zeros(n, 6), zeros(n, 3), zeros(n, k_base, 6),
                      zeros(n, k_base, dt=bool))
    return pad_problem(prob, eps, bucket(n), int(prob.tasks.coeffs.shape[1]))


def compile_rubber_band(robot, rba, prob, eps) -> float:
    """Compile (or load) the rubber band's kernels for the single run on ``(prob, eps)``
    (:func:`template`'s) on the default device; the seconds spent (:func:`compile_batch`'s)."""
    return compile_batch(robot, rba, [prob], [eps], devices=jax.devices()[:1])


def stored(robot, rba, prob, eps) -> bool:
    """Whether the store holds every kernel of :func:`compile_rubber_band`: True after
    loading them all into this process (it then compiles nothing), False at the first one
    it lacks, before compiling anything."""
    try:
        with _aot.stored_only():
            compile_rubber_band(robot, rba, prob, eps)
    except _aot.NotStored:
        return False
    return True


class Helper:
    """A helper process compiling ``problem``'s rubber band into the store (module text);
    :meth:`start` makes one, :meth:`close` ends it.  A context manager."""

    def __init__(self, proc: subprocess.Popen, path: str):
        self.proc, self.path = proc, path

    @staticmethod
    def possible(rba) -> bool:
        """Whether a helper could serve a run of ``rba`` here: the store on, one process,
        iterations to run, ``JAXSEQ_PRECOMPILE`` not ``0``."""
        return (os.environ.get("JAXSEQ_PRECOMPILE", "1") != "0" and rba.max_iterations > 0
                and _aot.store_dir() is not None and jax.process_count() == 1)

    @classmethod
    def start(cls, robot, problem, rba, collision=None) -> Optional["Helper"]:
        """A running helper, or None where none is needed (every kernel stored: they are
        loaded into this process now) or possible (:meth:`possible`)."""
        if not cls.possible(rba):
            return None
        prob, eps = template(robot, problem, rba, collision)
        if stored(robot, rba, prob, eps):
            return None
        # the settings the stored keys hold (jaxseq._aot.environment) and the cache folder
        config = {k: getattr(jax.config, k) for k in _aot._CONFIG + _CACHE_CONFIG}
        host = jax.tree.map(np.asarray, (prob, eps))
        fd, path = tempfile.mkstemp(prefix="jaxseq_precompile_", suffix=".pkl")
        with os.fdopen(fd, "wb") as f:
            pickle.dump((config, str(_aot.store_dir()), robot, rba, host), f)
        env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "3"}
        proc = subprocess.Popen([sys.executable, "-m", "jaxseq._precompile", path], env=env,
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return cls(proc, path)

    def close(self) -> None:
        """End the helper and remove its arguments' file.  SIGTERM first: in Python code it
        stops at once (an entry it was writing is removed whole,
        :meth:`jaxseq._aot.AotJit._compile_and_store`); inside XLA, where the signal waits for
        the compilation to end, SIGKILL after :data:`CLOSE_WAIT_S` (its lock goes with it)."""
        try:
            if self.proc.poll() is None:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout=CLOSE_WAIT_S)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
        finally:
            try:
                os.unlink(self.path)
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


CLOSE_WAIT_S = 1.0  # Helper.close: from SIGTERM to SIGKILL

# The helper's niceness (``JAXSEQ_PRECOMPILE_NICE``, 0: the run's).  Against a busy process
# of niceness 0 on its core it gets about a tenth of that core; on an idle core all of it.
NICE = 10

_CACHE_CONFIG = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                 "jax_persistent_cache_min_entry_size_bytes")


def _main(path: str) -> int:
    """The helper process: the parent's settings, then :func:`compile_rubber_band`."""
    # SIGTERM (Helper.close) ends it as an exception, so that `finally` blocks run; Ctrl-C
    # at the terminal reaches it too, and it ends the same way
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    # a lower CPU priority: the run's own work goes first (XLA compiles on several threads, so
    # at times the run alone keeps both cores of a small machine busy) and the helper takes
    # what is idle, which is everything once the run waits for it (NICE, docs/usage.md)
    nice = int(os.environ.get("JAXSEQ_PRECOMPILE_NICE", str(NICE)))
    if nice:
        with contextlib.suppress(AttributeError, OSError):
            os.nice(nice)
    with open(path, "rb") as f:
        config, store, robot, rba, host = pickle.load(f)
    for k, v in config.items():
        jax.config.update(k, v)
    _aot._STORE[:] = [pathlib.Path(store)]  # the parent's store, wherever it is
    # device arrays, as the run's (their stored keys are the same as host values', jaxseq._aot._aval)
    prob, eps = jax.tree.map(device_array, host)
    compile_rubber_band(robot, rba, prob, eps)
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1]))
