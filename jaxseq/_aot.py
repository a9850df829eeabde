"""Compiled kernels stored ahead of time, so that a fresh process neither traces nor compiles them.

The persistent compile cache (:mod:`jaxseq.app._cache`) serves XLA's compilation, but a fresh
process still traces and lowers every kernel before it can ask the cache, and for the
Stage-1 step (Stage 2 and 3 with the IK and collision kernels inlined) that tracing costs
far more than the cache load.  :func:`jit` is ``jax.jit`` plus a store of serialized
executables (``jax.experimental.serialize_executable``) keyed by what is known *before*
tracing: this module's :func:`environment` (jax, jaxlib and the libraries a trace reads,
their versions; the backend and its devices; the jax settings that change a trace; the
hash of every library source file, `jaxseq/app` aside), the function's name, its static arguments' values
(:func:`fingerprint`) and the shapes, dtypes and devices of its array arguments.  Any
change to the code, a static setting or a shape gives another key, so an entry can only
be loaded by the code that wrote it.

A call with a key the process has seen runs the loaded executable directly (one
dictionary look-up more than ``jax.jit``); a new key loads it from
``<compile cache dir>/aot/<key>.bin``, or else traces and compiles it, loads its serialized
form back and runs that, and only then writes it there (an executable XLA:CPU loaded from the
persistent compile cache serializes without its functions, so this compilation bypasses
that cache).  The store is on wherever jax's persistent cache is
(:func:`jaxseq.app._cache.setup_compile_cache`); ``JAXSEQ_AOT=0`` turns it off.  It serves
a sharded call too (a sweep over several devices; the key holds the mesh and the partition
spec) and every process of a multi-process run (the key holds the process index: each
process loads what it wrote).  That matters there: jax's persistent cache is written by
process 0 only, and the other processes' keys differ (their own devices), so without the
store every process but the first compiled every kernel in every run.  A deserialized
executable runs XLA's compiled code only: what jax's lowering would have set up in the
process first is done here (:func:`_prepare_process`: LAPACK's
function table, without which a stored linear solve crashed the fresh process that ran it),
and an executable that calls any other host library (a custom call outside
:data:`_KNOWN_CALLS`) is not stored.  Calls
inside another trace, with arguments spread over devices other than by a mesh, or whose
executable cannot be serialized go to the plain ``jax.jit``; results are the same
executable's either way.  A kernel may carry its own XLA options on the CPU (``cpu_options``,
part of its key): the rubber band's batched kernels, ``ik_solve`` and the exact DP's per-start
kernel compile with the elemental emitters (:data:`ELEMENTAL_EMITTERS`).
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import hashlib
import inspect
import os
import pathlib
import pickle
import re
import sys
import tempfile
import threading
import time
from typing import Any, Callable, Optional

import jax
import numpy as np

_FORMAT = 1  # bump when the entry layout changes
_LIBRARIES = ("jax", "jaxlib", "numpy", "mujoco", "mujoco-mjx", "optax")
_CONFIG = ("jax_enable_x64", "jax_numpy_dtype_promotion", "jax_default_matmul_precision",
           "jax_default_prng_impl", "jax_threefry_partitionable", "jax_numpy_rank_promotion")
_stats = {"memo": 0, "loaded": 0, "stored": 0, "plain": 0}


def stats() -> dict:
    """This process's counts: calls served from memory, entries loaded, entries written,
    calls that went to the plain ``jax.jit``."""
    return dict(_stats)


# XLA:CPU options of a kernel that compiles with the elemental emitters instead of the MLIR
# fusion emitters (this jaxlib's default): ``jit(..., cpu_options=ELEMENTAL_EMITTERS)``.  The
# rubber band's batched kernels and the IK compiled in 0.6-0.75x the time with them and ran as fast,
# the exact DP's per-start kernel in 0.67x and ran ~20 % slower, but the grid DP's row kernel ran 4x
# slower, so it is each kernel's choice, measured (docs/benchmarks.md, "The elemental emitters").
ELEMENTAL_EMITTERS = (("xla_cpu_use_fusion_emitters", False),)


@functools.lru_cache(maxsize=None)
def _on_this_backend(cpu_options: tuple) -> dict:
    """``cpu_options`` as ``compiler_options`` on the CPU backend if this jaxlib knows them (one
    tiny compilation tells, the first time a kernel with them compiles); none elsewhere."""
    if not cpu_options or jax.default_backend() != "cpu":
        return {}
    opts = dict(cpu_options)
    try:
        jax.jit(lambda x: x + 1, compiler_options=opts).lower(np.float32(0)).compile()
    except Exception:  # an older jaxlib without them: its default emitters
        return {}
    return opts


@functools.lru_cache(maxsize=1)
def _source_hash() -> str:
    """Hash of every file of the library (sources and assets).  The application package
    ``jaxseq/app`` is left out: no kernel imports it (``tests/test_api.py`` checks that), so
    no trace reads it, and an edit there keeps every stored executable."""
    root = pathlib.Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.relative_to(root).parts[0] == "app":
            continue
        if p.is_file() and p.suffix in (".py", ".xml", ".stl", ".obj", ".json", ".toml") and "__pycache__" not in p.parts:
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next((ln for ln in f if ln.startswith(("flags", "Features"))), "")
    except OSError:
        return ""


@functools.lru_cache(maxsize=1)
def environment() -> str:
    """Everything outside a kernel's own arguments that its executable depends on."""
    from importlib import metadata

    versions = []
    for lib in _LIBRARIES:
        try:
            versions.append((lib, metadata.version(lib)))
        except metadata.PackageNotFoundError:
            versions.append((lib, None))
    dev = jax.devices()[0]
    # the topology too (process count and index, this process's devices): a multi-process
    # executable is loaded by the process that wrote it only, in a run of the same shape
    topology = (jax.device_count(), jax.process_count(), jax.process_index(), [d.id for d in jax.local_devices()])
    parts = (_FORMAT, sys.version, versions, dev.platform, dev.client.platform_version, dev.device_kind,
             topology, [(k, str(getattr(jax.config, k, None))) for k in _CONFIG],
             os.environ.get("XLA_FLAGS", ""), _cpu_flags(), _source_hash())
    return hashlib.sha256(repr(parts).encode()).hexdigest()


def fingerprint(x) -> str:
    """A value's text for the key: equal for equal static arguments across processes.
    Raises TypeError for values without one (then the call is not stored)."""
    key = getattr(x, "_key", None)  # jaxseq.Robot: its value (model file hash and limits)
    if key is not None and type(x).__name__ == "Robot":
        return "Robot" + fingerprint(key)
    if x is None or isinstance(x, (bool, int, float, str, bytes)):
        return repr(x)
    if isinstance(x, np.ndarray):
        return f"nd{x.dtype}{x.shape}" + hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()
    if isinstance(x, np.generic):
        return repr(x.item()) + str(x.dtype)
    if isinstance(x, tuple):  # NamedTuple settings: their type and fields
        name = type(x).__qualname__ if hasattr(x, "_fields") else "tuple"
        return name + "(" + ",".join(fingerprint(v) for v in x) + ")"
    if isinstance(x, frozenset):
        return "frozenset(" + ",".join(sorted(fingerprint(v) for v in x)) + ")"
    import dataclasses

    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return type(x).__qualname__ + "(" + ",".join(
            f"{f.name}={fingerprint(getattr(x, f.name))}" for f in dataclasses.fields(x)) + ")"
    raise TypeError(f"no fingerprint for {type(x).__qualname__}")


_STORE: list = []  # [folder or None], settled on the first kernel call (as jax settles its cache)


def store_dir() -> Optional[pathlib.Path]:
    """The folder of stored executables, None while the store is off: ``aot/`` in jax's
    persistent cache folder, read on the first call of a kernel (:func:`reset` reads again)."""
    if not _STORE:
        d = jax.config.jax_compilation_cache_dir
        on = d and os.environ.get("JAXSEQ_AOT", "1") != "0"
        _STORE.append(pathlib.Path(d) / "aot" if on else None)
    return _STORE[0]


def reset() -> None:
    """Forget the store folder and every executable this process has loaded."""
    _STORE.clear()
    for f in _ALL:
        f._memo.clear()


def _aval(x):
    """``(shape, dtype, weak_type, placement)`` of one argument for the stored key: None for a
    host value or an array on the default device (where jax puts host values: one executable
    serves both, :func:`_devices`), else its device id, or for an array spread over several
    devices its sharding (mesh device ids, axis names, partition spec)."""
    if isinstance(x, jax.Array):
        if not hasattr(x, "weak_type"):  # a typed PRNG key: its calling convention is jax's own
            raise _Plain
        devs = x.sharding.device_set
        if len(devs) == 1:
            dev = next(iter(devs))
            return (x.shape, x.dtype, x.weak_type, None if dev == jax.local_devices()[0] else dev.id)
        mesh = getattr(x.sharding, "mesh", None)
        if mesh is None:  # a sharding other than a mesh's: the plain jax.jit
            raise _Plain
        return (x.shape, x.dtype, x.weak_type,
                ([d.id for d in mesh.devices.flat], mesh.devices.shape, mesh.axis_names, str(x.sharding.spec)))
    a = jax.api_util.shaped_abstractify(x)
    return (a.shape, a.dtype, a.weak_type, None)


def _devices(leaves) -> list:
    """The devices an executable of these arguments runs on, in its device-assignment order:
    the mesh of the first argument spread over several devices, else the device of the
    first one-device array, else the default device.  A deserialized executable must
    be given them: the default is every device of the backend, all processes' in a
    multi-process run, which a one-device executable refuses."""
    single = None
    for x in leaves:
        if isinstance(x, jax.Array):
            mesh = getattr(x.sharding, "mesh", None)
            if len(x.sharding.device_set) > 1 and mesh is not None:
                return list(mesh.devices.flat)
            if single is None and len(x.sharding.device_set) == 1:
                single = next(iter(x.sharding.device_set))
    return [single if single is not None else jax.local_devices()[0]]


_ARRAY: list = []  # the concrete jax.Array type, found on the first call (not at import: no backend yet)


def _signature(leaves) -> tuple:
    """What the in-process memo tells calls apart by: per leaf its abstract value (shape,
    dtype, weak type); raises :class:`_Plain` for a tracer.  Placement needs no entry (it
    would double this look-up's cost): an array spread over a mesh has another abstract
    value than a one-device array of its shape (jax's aval carries the mesh), and an
    executable refuses committed arguments placed elsewhere (``ValueError``, see
    :meth:`AotJit.__call__`); tests/test_startup.py checks a sharded call."""
    if not _ARRAY:
        _ARRAY.append(type(jax.device_put(np.zeros((), np.float32))))  # device_put: no kernel
    array = _ARRAY[0]
    out = []
    for x in leaves:
        if type(x) is array:
            out.append(x.aval)
        elif isinstance(x, jax.core.Tracer):
            raise _Plain
        else:
            out.append(jax.api_util.shaped_abstractify(x))
    return tuple(out)


class _Plain(Exception):
    """This call goes to the plain ``jax.jit``."""


class NotStored(Exception):
    """Under :func:`stored_only`: a kernel call whose executable the store lacks."""


class Busy(Exception):
    """Under :func:`skip_busy`: a kernel call whose executable another process is compiling."""


_STORED_ONLY = contextvars.ContextVar("jaxseq_aot_stored_only", default=False)
_SKIP_BUSY = contextvars.ContextVar("jaxseq_aot_skip_busy", default=False)

# Held while an entry is written: a thread that ends the process at once (os._exit, the
# precompile helper's) takes it first, so that no partial temporary file is left in the store.
WRITING = threading.Lock()


@contextlib.contextmanager
def stored_only():
    """Kernel calls inside the block load their executables from the store (or find them in
    this process) and raise :class:`NotStored` instead of compiling one the store lacks:
    whether some work would compile can be asked at the cost of a load, not a compilation
    (:func:`jaxseq._precompile.stored`)."""
    token = _STORED_ONLY.set(True)
    try:
        yield
    finally:
        _STORED_ONLY.reset(token)


@contextlib.contextmanager
def skip_busy():
    """Kernel calls inside the block raise :class:`Busy`, instead of waiting, for a key that
    neither this process nor the store holds and that another process is compiling (its
    :func:`_compile_lock` held): a caller with several kernels to compile does the others first
    and comes back for these (:func:`jaxseq._batch.compile_batch`), so that a run and its
    precompile helper compile on both cores instead of one waiting for the other."""
    token = _SKIP_BUSY.set(True)
    try:
        yield
    finally:
        _SKIP_BUSY.reset(token)


def call_all(calls, skip: bool = True) -> list:
    """The results of ``calls`` (thunks of kernel calls), each called once: under
    :func:`skip_busy` first, then those that raised :class:`Busy`, which now wait for the other
    process's entry (or compile).  ``skip=False``: one after the other, in order, as a
    multi-process batch must launch its kernels (the same order in every process)."""
    if not skip:
        return [call() for call in calls]
    out, busy = {}, []
    with skip_busy():
        for n, call in enumerate(calls):
            try:
                out[n] = call()
            except Busy:
                busy.append(n)
    token = _SKIP_BUSY.set(False)  # the second pass waits, even inside an outer skip_busy
    try:
        for n in busy:
            out[n] = calls[n]()
    finally:
        _SKIP_BUSY.reset(token)
    return [out[n] for n in range(len(calls))]


_ALL: list = []  # every AotJit, for reset()
_NO_KEY = object()  # memo value of calls that go to the plain jax.jit


class AotJit:
    """``jax.jit(fun, static_argnames=...)`` with the executable store of this module."""

    def __init__(self, fun: Callable, static_argnames=(), static_argnums=(), cpu_options: tuple = ()):
        self._fun = fun
        self._cpu_options = tuple(cpu_options)
        self._sig = inspect.signature(fun)
        names = list(self._sig.parameters)
        static = set(static_argnames if not isinstance(static_argnames, str) else (static_argnames,))
        static |= {names[i] for i in ((static_argnums,) if isinstance(static_argnums, int) else static_argnums)}
        self._static = frozenset(static)
        self._static_pos = frozenset(i for i, n in enumerate(names) if n in static)
        self._jit = jax.jit(fun, static_argnames=tuple(sorted(static)))
        self._top = None  # the same with this kernel's compiler options, made at its first use (_plain)
        self._name = f"{fun.__module__}.{fun.__qualname__}"
        self._memo: dict = {}
        _ALL.append(self)
        functools.update_wrapper(self, fun)

    def _options(self) -> dict:
        """This kernel's ``compiler_options`` (:func:`_on_this_backend`)."""
        return _on_this_backend(self._cpu_options)

    def _plain(self, *args, **kwargs):
        """The plain ``jax.jit`` of a call the store does not serve: with :meth:`_options` at the
        top level; inside another trace without (jax refuses options on a nested jit, and the
        outer kernel is compiled with its own)."""
        if not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kwargs))):
            if _STORED_ONLY.get():  # a top-level call the store does not serve compiles
                raise NotStored(f"{self._name}: not served by the store")
            if self._top is None:
                self._top = jax.jit(self._fun, static_argnames=tuple(sorted(self._static)),
                                    compiler_options=self._options())
            try:
                return self._top(*args, **kwargs)
            except ValueError as e:  # concrete arguments, but inside another trace all the same
                if "compiler_options" not in str(e):
                    raise
        return self._jit(*args, **kwargs)

    # what jax.jit offers that callers here use
    def lower(self, *args, **kwargs):
        return self._jit.lower(*args, **kwargs)

    def trace(self, *args, **kwargs):
        return self._jit.trace(*args, **kwargs)

    def _cache_size(self) -> int:
        return self._jit._cache_size() + (self._top._cache_size() if self._top is not None else 0) + len(self._memo)

    def clear_cache(self) -> None:
        self._memo.clear()
        self._jit.clear_cache()
        if self._top is not None:
            self._top.clear_cache()

    def __get__(self, obj, objtype=None):  # a plain function in a class body stays unbound
        return self

    def __call__(self, *args, **kwargs):
        if store_dir() is None:
            return self._plain(*args, **kwargs)
        sp = self._static_pos
        try:
            pos = tuple(a for i, a in enumerate(args) if i not in sp)
            if kwargs:
                kw = {k: v for k, v in kwargs.items() if k not in self._static}
                skw = tuple(sorted((k, v) for k, v in kwargs.items() if k in self._static))
            else:
                kw, skw = kwargs, ()
            leaves, tree = jax.tree.flatten((pos, kw))
            memo_key = (len(args), tuple(a for i, a in enumerate(args) if i in sp), skw, tree, _signature(leaves))
            compiled = self._memo.get(memo_key)
            if compiled is _NO_KEY:
                _stats["plain"] += 1
                return self._plain(*args, **kwargs)
            if compiled is not None:
                _stats["memo"] += 1
                try:
                    return compiled(*pos, **kw)
                except ValueError:  # arguments placed elsewhere (sharded, another device): refused before running
                    _stats["plain"] += 1
                    return self._plain(*args, **kwargs)
        except (_Plain, TypeError):  # a tracer, an unhashable static argument
            _stats["plain"] += 1
            return self._plain(*args, **kwargs)
        try:
            bound = self._sig.bind(*args, **kwargs)
            key = self._key(bound)
        except (_Plain, TypeError):  # spread over devices, a static argument without a fingerprint
            self._memo[memo_key] = _NO_KEY
            _stats["plain"] += 1
            return self._plain(*args, **kwargs)
        path = store_dir() / f"{key}.bin"
        if _STORED_ONLY.get():
            loaded = self._load(path, pos, kw, _devices(leaves))
            if loaded is None:
                raise NotStored(f"{self._name}: not in the store")
            compiled, out = loaded
        else:
            compiled, out = self._first_call(path, bound, pos, kw, _devices(leaves))
        self._memo[memo_key] = compiled
        return out

    def _signature_parts(self, bound) -> tuple:
        """``(static, tree, avals)`` of a bound call: the static arguments' ``(name,
        fingerprint)``, the array arguments' tree and their :func:`_aval` (shape, dtype
        name, weak type, placement), what the stored key and the compile log are made of."""
        static = [(n, fingerprint(v)) for n, v in bound.arguments.items() if n in self._static]
        pos = tuple(v for i, v in enumerate(bound.args) if i not in self._static_pos)
        kw = {n: v for n, v in bound.kwargs.items() if n not in self._static}
        leaves, tree = jax.tree.flatten((pos, kw))
        return static, tree, [(s, str(d), w, dev) for s, d, w, dev in map(_aval, leaves)]

    def _key(self, bound) -> str:
        """The stored entry's name: a hash of everything the executable depends on."""
        static, tree, avals = self._signature_parts(bound)
        parts = (environment(), self._name, self._cpu_options, static, str(tree), avals)
        return hashlib.sha256(repr(parts).encode()).hexdigest()

    def _first_call(self, path: pathlib.Path, bound, pos, kw, devices):
        """``(executable, its output)`` for a key new to this process: the stored entry at
        ``path``, else a fresh compilation, stored only once its serialized form has been
        loaded back and has run this call (so a stored entry is always a whole one).  While
        another process compiles the same key, this one waits for that entry instead of
        compiling it too, or under :func:`skip_busy` raises :class:`Busy` (:func:`_compile_lock`;
        the empty ``<key>.lock`` files stay in the store)."""
        loaded = self._load(path, pos, kw, devices)
        if loaded is not None:
            return loaded
        with _compile_lock(path, skip=_SKIP_BUSY.get()) as mine:
            if not mine:  # another process compiled this key meanwhile: its entry, if it stored one
                loaded = self._load(path, pos, kw, devices)
                if loaded is not None:
                    return loaded
            return self._compile_and_store(path, bound, pos, kw, devices)

    def _load(self, path: pathlib.Path, pos, kw, devices):
        """``(executable, its output)`` from the stored entry at ``path``; None without one."""
        from jax.experimental import serialize_executable as se

        if not path.is_file():
            return None
        try:
            _prepare_process()
            with open(path, "rb") as f:
                name, blob, in_tree, out_tree = pickle.load(f)
            if name == self._name:
                compiled = se.deserialize_and_load(blob, in_tree, out_tree, execution_devices=devices)
                out = compiled(*pos, **kw)
                _stats["loaded"] += 1
                return compiled, out
        except Exception:  # a torn or foreign entry: compiled again and replaced
            pass
        return None

    def _compile_and_store(self, path: pathlib.Path, bound, pos, kw, devices):
        from jax.experimental import serialize_executable as se

        t0 = time.perf_counter()
        lowered = self._jit.lower(*bound.args, **bound.kwargs)
        t1 = time.perf_counter()
        compiled = _fresh_compile(lowered, self._options())
        _log_compile(self, bound, t1 - t0, time.perf_counter() - t1, path.stem)
        if not _storable(lowered):
            return compiled, compiled(*pos, **kw)
        try:
            blob, in_tree, out_tree = se.serialize(compiled)
            loaded = se.deserialize_and_load(blob, in_tree, out_tree, execution_devices=devices)
            out = loaded(*pos, **kw)
        except Exception:  # not serializable, or its reload does not run: this process only
            return compiled, compiled(*pos, **kw)
        tmp = None
        try:
            with WRITING:
                path.parent.mkdir(parents=True, exist_ok=True)
                fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp_")
                with os.fdopen(fd, "wb") as f:
                    pickle.dump((self._name, blob, in_tree, out_tree), f)
                os.replace(tmp, path)  # atomic: a concurrent reader sees the whole entry or none
                tmp = None
            _stats["stored"] += 1
        except OSError:
            pass
        finally:  # an error, or Ctrl-C, while writing
            if tmp is not None:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
        return loaded, out



# A process that finds another compiling the same key waits for its entry instead of compiling it
# too (the suite's two workers, two `jaxseq` commands started together), at most this long (the
# longest compilation measured here is ~60 s); then it compiles on its own.
LOCK_WAIT_S = 900.0
_LOCK_POLL_S = 0.1


@contextlib.contextmanager
def _compile_lock(path: pathlib.Path, skip: bool = False):
    """Yields True while this process holds the lock of ``path``'s key (an exclusive ``flock`` of
    ``<key>.lock``: the kernel releases it when its process ends, however it ends), so it compiles
    and stores the key; False when the entry is there (another process stored it while this one
    waited: load it) or no lock could be had in :data:`LOCK_WAIT_S` (compile on its own).
    ``skip``: raise :class:`Busy` instead of waiting when another process holds it and its entry
    is not there.  Without ``fcntl`` or a writable store: True at once, no lock.  A kernel whose
    executable cannot be stored is compiled by each waiter after the holder, one after the other."""
    try:
        import fcntl

        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path.with_suffix(".lock"), os.O_RDWR | os.O_CREAT, 0o644)
    except (ImportError, OSError):
        yield True
        return
    try:
        t0 = time.monotonic()
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if path.is_file() or time.monotonic() - t0 > LOCK_WAIT_S:
                    yield False
                    return
                if skip:
                    raise Busy(f"{path.stem[:16]}: another process is compiling it")
                time.sleep(_LOCK_POLL_S)
            except OSError:  # a file system without locks
                yield True
                return
        try:
            yield not path.is_file()  # stored by the holder just before this process got the lock
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def _log_compile(f: "AotJit", bound, lower_s: float, compile_s: float, key: str) -> None:
    """One JSON line per fresh compilation in the file ``JAXSEQ_AOT_LOG`` names (unset: none):
    the kernel, its static arguments' fingerprints (cut to 120 characters), its array
    arguments' shapes and dtypes, the stored key (two lines with one key: a compilation done
    twice), the seconds of tracing + lowering and of XLA, and the test
    that asked for it (pytest's ``PYTEST_CURRENT_TEST``, inherited by a test's subprocesses).  It is
    how a census of a run's (or the test suite's) distinct kernels is taken; see
    docs/benchmarks.md, "A census of the cold suite"."""
    path = os.environ.get("JAXSEQ_AOT_LOG")
    if not path:
        return
    import json

    static, _, avals = f._signature_parts(bound)
    line = json.dumps({"name": f._name, "static": {n: fp[:120] for n, fp in static},
                       "avals": [f"{d}{list(s)}" for s, d, _, _ in avals], "key": key[:16], "pid": os.getpid(),
                       "test": os.environ.get("PYTEST_CURRENT_TEST", "").split(" ")[0],
                       "lower_s": round(lower_s, 3), "compile_s": round(compile_s, 3)})
    with open(path, "a") as fh:  # one short write per line: lines of concurrent processes stay whole
        fh.write(line + "\n")


# Custom calls a stored executable may make: LAPACK's (its table is filled by _prepare_process)
# and the partitioner's annotations (no code behind them).  Any other target is a host library
# whose set-up this module does not know, so such an executable stays in its own process.
_KNOWN_CALLS = re.compile(r"lapack_\w+|Sharding|SPMDFullToShardShape|SPMDShardToFullShape")
# every custom call of the module text, in its pretty form (`custom_call @target(`, a quoted
# `@"target"` too) or its generic form (`"stablehlo.custom_call"(`, no name read: refused)
_CUSTOM_CALL = re.compile(r'custom_call"?\s*(?:\(|@("[^"]*"|[^\s(]+))')


def _storable(lowered) -> bool:
    """Whether a fresh process can run this executable after :func:`_prepare_process`:
    every custom call is a known one (a call whose target is not read is not)."""
    return all(t and _KNOWN_CALLS.fullmatch(t) for t in _CUSTOM_CALL.findall(lowered.as_text()))


@functools.lru_cache(maxsize=1)
def _prepare_process() -> None:
    """What a deserialized executable needs of the process that runs it: jaxlib fills LAPACK's
    function table when it first *lowers* a linear-algebra op, and a stored executable skips
    lowering, so its first solve called a null pointer (SIGSEGV; ``jax.export`` does the same
    set-up before it runs a deserialized module).  Lowering one tiny solve fills the table."""
    import jax.numpy as jnp

    a = jax.ShapeDtypeStruct((2, 2), jnp.float32)
    # for the CPU whatever the default backend: only the CPU lowering fills the table
    jax.jit(jnp.linalg.solve).trace(a, jax.ShapeDtypeStruct((2,), jnp.float32)).lower(lowering_platforms=("cpu",))


def _fresh_compile(lowered, options: dict):
    """``lowered.compile(options)`` by XLA itself, never from the persistent cache: an
    executable loaded from that cache serializes without its compiled functions on XLA:CPU
    (its reload fails to run), a freshly compiled one whole."""
    from jax._src import compilation_cache as cc

    was = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    cc.reset_cache()
    try:
        return lowered.compile(options)
    finally:
        jax.config.update("jax_enable_compilation_cache", was)
        cc.reset_cache()


def jit(fun: Optional[Callable] = None, *, static_argnames=(), static_argnums=(), cpu_options: tuple = ()) -> Any:
    """``jax.jit`` with the executable store; use as ``@jit`` or
    ``@functools.partial(jit, static_argnames=(...))``.  ``cpu_options``: XLA options of this
    kernel on the CPU backend, ``((name, value), ...)`` (e.g. :data:`ELEMENTAL_EMITTERS`)."""
    if fun is None:
        return functools.partial(jit, static_argnames=static_argnames, static_argnums=static_argnums,
                                 cpu_options=cpu_options)
    return AotJit(fun, static_argnames, static_argnums, cpu_options)
