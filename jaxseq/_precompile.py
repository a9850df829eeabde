"""The rubber band's kernels compiled by a helper process while the run computes its start.

A fresh process on an instance whose kernels the store (:mod:`jaxseq._aot`) lacks spends a
large part of its first minute tracing and compiling the rubber band's batched kernels
(:func:`jaxseq._batch.compile_batch`), and it only gets there after the initial solution
(and the jaxseq pipeline's grid DP).  Those kernels' shapes depend on the instance's sizes
only, never on the start, so :func:`template` makes stand-in arrays of them at once, and a
helper process (:class:`Helper`) compiles and stores the kernels while the run computes its
start.  The run then loads each kernel the helper has stored, compiles those the helper has
not begun while the helper compiles its current one (both skip a kernel whose compile lock,
:func:`jaxseq._aot._compile_lock`, the other holds: :func:`jaxseq._aot.skip_busy`), and last
waits for that one: a kernel the store can hold is compiled once (one the store cannot hold
would be compiled by both; the rubber band has none on the CPU), the two cores compile at once,
and the executables are the ones the run would have compiled.

A process, not a thread: tracing holds Python's lock (about half of this work on the CPU), and
a thread inside an XLA compilation can be neither stopped nor left behind when the run ends
early (an error, Ctrl-C: the interpreter crashes or waits at exit), a process can
(:meth:`Helper.close`).  The helper runs at a lower CPU priority (:data:`NICE`), so it takes the
cycles the run leaves idle (XLA compiles on several threads, the run's tracing on one) and all
of them once the run waits for it.  No helper is started when the store already holds every
kernel (:func:`stored`: a warm cache), when the store is off (``JAXSEQ_CACHE_DIR=""`` or
``JAXSEQ_AOT=0``), off the CPU backend, in a multi-process run, or with ``JAXSEQ_PRECOMPILE=0``.
"""

from __future__ import annotations

import os
import pathlib
import pickle
import subprocess
import sys
import threading
from typing import Optional

import jax
import numpy as np

from . import _aot
from ._arrays import problem_arrays
from ._batch import compile_batch
from ._buckets import device_array, pad_to_bucket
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
    return pad_to_bucket(prob, eps)


def compile_rubber_band(robot, rba, prob, eps) -> float:
    """Compile (or load) the rubber band's kernels for the single run on ``(prob, eps)``
    (:func:`template`'s, or the run's own: :func:`jaxseq.optimize` calls this too) on the
    default device; the seconds spent (:func:`compile_batch`'s)."""
    return compile_batch(robot, rba, [prob], [eps], devices=jax.devices()[:1])


def stored(robot, rba, prob, eps) -> bool:
    """Whether the store holds every kernel of :func:`compile_rubber_band`: True after
    loading (and running, on the stand-ins) them all in this process, which then compiles
    nothing; False at the first one it lacks, before compiling anything."""
    try:
        with _aot.stored_only():
            compile_rubber_band(robot, rba, prob, eps)
    except _aot.NotStored:
        return False
    return True


class Helper:
    """A helper process compiling a run's rubber band into the store (module text);
    :meth:`start` makes one, :meth:`close` ends it.  A context manager.

    Its arguments go down its stdin, which stays open: the helper ends the moment it reads the
    end of it, whether :meth:`close` closed it or this process died (killed, out of memory), so
    no helper outlives its run."""

    def __init__(self, proc: subprocess.Popen):
        self.proc = proc

    @staticmethod
    def possible(rba) -> bool:
        """Whether a helper could serve a run of ``rba`` here: the store on, the CPU backend
        (an accelerator's memory is not for two processes), one process, iterations to run,
        ``JAXSEQ_PRECOMPILE`` not ``0``."""
        return (os.environ.get("JAXSEQ_PRECOMPILE", "1") != "0" and rba.max_iterations > 0
                and _aot.store_dir() is not None and jax.process_count() == 1 and jax.default_backend() == "cpu")

    @classmethod
    def start(cls, robot, problem, rba, collision=None) -> Optional["Helper"]:
        """A running helper, or None where none is needed (every kernel stored: they are
        loaded into this process now), possible (:meth:`possible`) or could be started (the
        run then compiles on its own: the helper is only ever a speed-up)."""
        if not cls.possible(rba):
            return None
        prob, eps = template(robot, problem, rba, collision)
        if stored(robot, rba, prob, eps):
            return None
        # the settings the stored keys hold (jaxseq._aot.environment) and the cache folder
        config = {k: getattr(jax.config, k) for k in _aot._CONFIG + _CACHE_CONFIG}
        nice = os.environ.get("JAXSEQ_PRECOMPILE_NICE", str(NICE))
        nice = int(nice) if nice.strip().lstrip("-").isdigit() else NICE  # a speed-up's knob: never an error
        # this jaxseq, wherever it was imported from; niced before anything is imported (the
        # import is seconds of CPU, and threads keep the niceness of the one that made them)
        root = str(pathlib.Path(__file__).resolve().parents[1])
        env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "3",
               "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
        # the arguments are read first, so that this process's write of them (more than a pipe's
        # buffer) does not wait for the helper's import
        code = (f"import os, sys; os.nice({nice}) if {nice} else None; n = int.from_bytes(sys.stdin.buffer.read(8), "
                f"'little'); args = sys.stdin.buffer.read(n); from jaxseq._precompile import _main; _main(args)")
        proc = None
        try:
            payload = pickle.dumps((config, str(_aot.store_dir()), robot, rba, jax.tree.map(np.asarray, (prob, eps))))
            proc = subprocess.Popen([sys.executable, "-c", code], env=env, stdin=subprocess.PIPE,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            proc.stdin.write(len(payload).to_bytes(8, "little") + payload)
            proc.stdin.flush()
        except Exception:  # no helper (a pickling or start failure, a helper dead at once): the run compiles
            if proc is not None:
                proc.kill()
                proc.wait()
            return None
        return cls(proc)

    def close(self) -> None:
        """End the helper: close its stdin, on which it ends at once (after an entry it is
        writing, :data:`jaxseq._aot.WRITING`), and reap it; killed if it has not ended in
        :data:`CLOSE_WAIT_S`."""
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=CLOSE_WAIT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


CLOSE_WAIT_S = 5.0  # Helper.close: from the end of its stdin to SIGKILL (it ends in milliseconds)

# The helper's niceness (``JAXSEQ_PRECOMPILE_NICE``, 0: the run's).  Against a busy process
# of niceness 0 on its core it gets about a tenth of that core; on an idle core all of it.
NICE = 10

_CACHE_CONFIG = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                 "jax_persistent_cache_min_entry_size_bytes")


def _end_with_stdin() -> None:
    """Block on stdin until its end (the run closed it or died), then end the process at once,
    even inside XLA, but never halfway through writing an entry."""
    sys.stdin.buffer.read()
    with _aot.WRITING:
        os._exit(0)


def _main(args: bytes) -> None:
    """The helper process, with :meth:`Helper.start`'s pickled ``args``: the parent's settings
    and store, then :func:`compile_rubber_band`; it ends when that is done or at the end of
    its stdin, whichever comes first."""
    config, store, robot, rba, host = pickle.loads(args)
    ender = threading.Thread(target=_end_with_stdin, daemon=True)
    ender.start()
    for k, v in config.items():
        jax.config.update(k, v)
    _aot._STORE[:] = [pathlib.Path(store)]  # the parent's store, wherever it is
    # device arrays, as the run's (their stored keys are the same as host values', jaxseq._aot._aval)
    prob, eps = jax.tree.map(device_array, host)
    compile_rubber_band(robot, rba, prob, eps)
    with _aot.WRITING:  # done, every entry written; os._exit: no interpreter shutdown beside the thread
        os._exit(0)
