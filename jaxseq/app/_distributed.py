"""One sweep over several processes (``jax.distributed``): who builds which rows, and how
the processes keep their Python loops in lock-step.

``jaxseq sweep CONFIG`` runs unchanged in every process of a job.  With
``JAXSEQ_COORDINATOR=host:port JAXSEQ_NUM_PROCESSES=N JAXSEQ_PROCESS_ID=i`` (or inside a
SLURM step or an Open MPI job of more than one task, whose environment
``jax.distributed.initialize()`` reads itself) :func:`initialize_from_env` joins the
processes before JAX starts; ``JAXSEQ_DISTRIBUTED_TIMEOUT_S`` (default
:data:`DEFAULT_TIMEOUT_S`) bounds how long a process waits for the others to join and
after how long of silence a process counts as dead.  On CPU the cross-process
collectives are gloo's (``jax_cpu_collectives_implementation``).

The scheme (:func:`team` gives the calling process's :class:`Team`; one process alone
gets :class:`Solo`, which changes nothing of the single-process path):

* Rows: a batch of ``G`` cells is padded to ``P_pad`` rows, a multiple of the device
  count of every process together, and sharded over ONE mesh of those devices
  (process-major).  Process ``q`` owns the rows its devices hold (:meth:`Team.layout`):
  it loads those cells' problems, computes their starts and validates their results;
  padding rows (at the end, as on one process) copy one of its own problems.
* Host data (starts, checkpoint, problem sizes, result rows) travel as pickles over
  ``jax.experimental.multihost_utils`` (:meth:`Team.gather`, :meth:`Team.broadcast`).
* The rubber band's driver (:class:`jaxseq._batch.Driver`) runs in every process on the
  same host data: every device result it reads (probe costs, done flags, exact costs,
  the entry points of a snapshot) is gathered fully replicated in one collective
  (:class:`_Sync`), which carries process 0's clock too, so time limits and checkpoint
  intervals are decided alike everywhere.  Every process therefore takes the same
  branch and calls the same collectives in the same order.
* Process 0 alone claims the output folder, reads and writes ``checkpoint.pkl`` and
  writes the outputs; a checkpoint records the process count, and a rerun over another
  count is refused (:func:`jaxseq.app._sweep._load_checkpoint`).
* A process that dies makes the next collective of the others fail at once (gloo: the
  connection is closed), and :class:`PeerLost` says so in one line; the command then
  leaves without waiting for the dead process (exit 3).  Process 0 hosts jax's
  coordination service: when it dies, the service's agent in every other process ends
  that process itself (jax's message, SIGABRT) within about a second, before the failed
  collective can say so.  A process silent for the timeout is declared dead by the
  coordination service, which ends the others.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import pickle
import sys
import time
from typing import Callable, Optional

import numpy as np

ENV_COORDINATOR = "JAXSEQ_COORDINATOR"
ENV_NUM_PROCESSES = "JAXSEQ_NUM_PROCESSES"
ENV_PROCESS_ID = "JAXSEQ_PROCESS_ID"
ENV_TIMEOUT = "JAXSEQ_DISTRIBUTED_TIMEOUT_S"
DEFAULT_TIMEOUT_S = 120  # s: joining, and silence before a process counts as dead
EXIT_PEER_LOST = 3
# what a collective's failure says when a peer is gone (gloo: closed connection; the coordination service)
_LOST = ("gloo", "connection", "unavailable", "deadline", "heartbeat", "peer")


class DistributedError(RuntimeError):
    """A multi-process setting or join that cannot work; one line."""


class PeerLost(DistributedError):
    """Another process of the sweep died or stopped answering; one line."""


def _cluster_tasks(environ) -> int:
    """Tasks of the SLURM step or Open MPI job this process runs in (1 outside one)."""
    for key in ("SLURM_STEP_NUM_TASKS", "OMPI_COMM_WORLD_SIZE"):
        try:
            return int(environ.get(key, ""))
        except ValueError:
            continue
    return 1


def _settings(environ) -> Optional[dict]:
    """``jax.distributed.initialize`` arguments the environment asks for, None for one process."""
    keys = (ENV_COORDINATOR, ENV_NUM_PROCESSES, ENV_PROCESS_ID)
    given = [k for k in keys if environ.get(k)]
    if given and len(given) < 3:
        missing = ", ".join(k for k in keys if k not in given)
        raise DistributedError(f"{', '.join(given)} set without {missing}: the three go together")
    if given:
        try:
            n, i = int(environ[ENV_NUM_PROCESSES]), int(environ[ENV_PROCESS_ID])
        except ValueError:
            raise DistributedError(f"{ENV_NUM_PROCESSES}={environ[ENV_NUM_PROCESSES]!r}, "
                                   f"{ENV_PROCESS_ID}={environ[ENV_PROCESS_ID]!r}: expected integers") from None
        if n < 1 or not 0 <= i < n:
            raise DistributedError(f"{ENV_PROCESS_ID}={i}: must be in [0, {ENV_NUM_PROCESSES}={n})")
        if n == 1:
            return None
        return dict(coordinator_address=environ[ENV_COORDINATOR], num_processes=n, process_id=i)
    return {} if _cluster_tasks(environ) > 1 else None


def initialize_from_env(environ=None) -> bool:
    """Join the other processes (``jax.distributed.initialize``) when the environment
    names several (module docstring); True if it did.  Call before anything starts JAX."""
    environ = os.environ if environ is None else environ
    kwargs = _settings(environ)
    if kwargs is None:
        return False
    try:
        timeout = int(environ.get(ENV_TIMEOUT, DEFAULT_TIMEOUT_S))
    except ValueError:
        raise DistributedError(f"{ENV_TIMEOUT}={environ[ENV_TIMEOUT]!r}: expected whole seconds") from None
    import jax

    if jax.distributed.is_initialized():
        return True
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(**kwargs, initialization_timeout=timeout, heartbeat_timeout_seconds=timeout)
    except Exception as e:  # noqa: BLE001 - jax raises several types; the first line says why
        where = kwargs.get("coordinator_address", "the cluster's environment")
        raise DistributedError(f"joining the sweep's processes via {where} failed: {_first_line(e)}") from None
    return True


def _first_line(e: BaseException, limit: int = 300) -> str:
    text = str(e).strip().splitlines()
    return (text[0] if text else type(e).__name__)[:limit]


@dataclasses.dataclass(frozen=True)
class Rows:
    """This process's share of a batch of ``n`` cells: ``mine`` (row = the cell's place in
    the batch, all real); ``make_driver`` for :func:`jaxseq._batch.run_batch` (None: the
    single-process default)."""

    n: int
    mine: tuple
    make_driver: Optional[Callable] = None


class Solo:
    """The one process of a sweep: everything is local."""

    index = 0
    count = 1
    main = True

    def same(self, value, what: str) -> None:
        pass

    def agree(self, fn: Callable):
        return fn()

    def gather(self, obj) -> list:
        return [obj]

    def layout(self, n: int, devices=None, pad: Optional[Callable] = None) -> Rows:
        return Rows(n, tuple(range(n)))


@contextlib.contextmanager
def _stdout_to_stderr():
    """File descriptor 1 onto 2: gloo greets each connection on stdout, the command's table."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


class Team(Solo):
    """This process among ``count`` (``jax.process_index()`` is ``index``)."""

    _connected = False  # gloo's connections are opened by the first collective

    def __init__(self):
        import jax

        self.index, self.count = jax.process_index(), jax.process_count()
        self.main = self.index == 0

    def _collective(self, fn: Callable):
        try:
            if Team._connected:
                return fn()
            with _stdout_to_stderr():
                out = fn()
            Team._connected = True
            return out
        except Exception as e:  # noqa: BLE001 - a dead peer surfaces as XLA's runtime error
            if any(w in str(e).lower() for w in _LOST):
                raise PeerLost(f"process {self.index} of {self.count}: lost contact with another process of "
                               f"the sweep ({_first_line(e, 160)}); stopping. Its last checkpoint stands: run "
                               f"the same command over {self.count} processes to resume") from None
            raise

    def gather(self, obj) -> list:
        """``obj`` (picklable) of every process, by process index; a collective."""
        from jax.experimental import multihost_utils as mu

        data = np.frombuffer(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL), np.uint8)
        sizes = self._collective(lambda: mu.process_allgather(np.array([data.size], np.int32)))
        buf = np.zeros(int(sizes.max()), np.uint8)
        buf[:data.size] = data
        parts = self._collective(lambda: mu.process_allgather(buf))
        return [pickle.loads(parts[q, :int(sizes[q, 0])].tobytes()) for q in range(self.count)]

    def broadcast(self, obj):
        """Process 0's ``obj`` in every process (the others pass anything); a collective."""
        return self.gather(obj if self.main else None)[0]

    def same(self, value, what: str) -> None:
        """Refuse processes that disagree on ``value`` (say, the sweep's fingerprint)."""
        values = self.gather(value)
        odd = [q for q, v in enumerate(values) if v != values[0]]
        if odd:
            from ._config import ConfigError

            raise ConfigError(f"processes {', '.join(map(str, odd))} of {self.count} run another {what} "
                              "than process 0; start every process with the same command and files")

    def agree(self, fn: Callable):
        """``fn()`` on process 0 only; its result, or its one-line error (re-raised as the
        same class where that is a jaxseq error), in every process."""
        from ._config import ConfigError
        from ._outdir import OutputError

        out, error = None, None
        if self.main:
            try:
                out = ("ok", fn())
            except (ConfigError, OutputError) as e:
                out, error = ("error", type(e).__name__, str(e)), e
        out = self.broadcast(out)
        if out[0] == "ok":
            return out[1]
        if error is not None:
            raise error
        raise {"ConfigError": ConfigError, "OutputError": OutputError}[out[1]](out[2])

    def layout(self, n: int, devices=None, pad: Optional[Callable] = None) -> Rows:
        """The rows of a batch of ``n`` cells this process holds, over ``devices`` (default
        every process's).  ``pad()``: ``(ProblemArrays, EntryPoints)`` of one cell, for
        padding rows of a process that holds no real row."""
        mesh_devices, P_pad, rows = _rows(n, devices)
        mine = tuple(r for r in rows if r < n)

        def make_driver(robot, rba, probs, eps0, _devices, stage2_chunk):
            return _driver(self, robot, rba, probs, eps0, stage2_chunk, n, mesh_devices, P_pad, rows, pad)

        return Rows(n, mine, make_driver)


def team():
    """The calling process's :class:`Team`, or :class:`Solo` when it runs alone."""
    import jax

    if not jax.distributed.is_initialized() or jax.process_count() == 1:
        return Solo()
    return Team()


def _rows(n: int, devices):
    """``(mesh devices, P_pad, rows this process holds)`` of a batch of ``n`` cells: rows
    padded to a multiple of the device count, devices ordered process-major so that each
    process holds one contiguous block."""
    import jax

    from .._batch import _mesh

    devs = sorted(jax.devices() if devices is None else devices, key=lambda d: (d.process_index, d.id))
    P_pad = -(-n // len(devs)) * len(devs)
    per = P_pad // len(devs)
    rows = [r for j, d in enumerate(devs) if d.process_index == jax.process_index() for r in range(j * per, (j + 1) * per)]
    _mesh(devs)  # one mesh for them (raises on a bad device list)
    return devs, P_pad, rows


class _Sync:
    """Reads device trees into every process alike, in ONE collective per read that also
    carries process 0's clock (seconds since its :class:`_Sync` began)."""

    def __init__(self, team: Team, mesh):
        import jax
        from jax.sharding import NamedSharding, PartitionSpec

        self.team = team
        self.rows = NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))
        self.replicated = NamedSharding(mesh, PartitionSpec())
        self._gather = jax.jit(lambda tree: tree, out_shardings=self.replicated)
        self._t_base = time.perf_counter()
        self.now = 0.0  # the same in every process until the first read

    def put(self, tree):
        """A host tree (every process holds all ``P_pad`` rows, the same) sharded over the rows."""
        return self._place(tree, self.rows)

    def index(self, idx):
        """A gather index, replicated on every device."""
        return self._place(idx, self.replicated)

    @staticmethod
    def _place(tree, sharding):
        import jax

        def one(x):
            if isinstance(x, jax.Array) and not x.is_fully_addressable:  # a kernel's output over the mesh
                return jax.jit(lambda a: a, out_shardings=sharding)(x)
            x = np.asarray(x)
            return jax.make_array_from_callback(x.shape, sharding, lambda i: x[i])

        return jax.tree.map(one, tree)

    def _clock_array(self):
        t = time.perf_counter() - self._t_base
        whole = int(t)
        # int32 (seconds, microseconds): exact without float64 on the devices
        host = np.array([[whole, int((t - whole) * 1e6)]], np.int32)
        n = len(self.rows.device_set)
        return self._place(np.repeat(host, n, axis=0), self.rows)

    def get(self, tree):
        out, clock = self.team._collective(lambda: self._gather((tree, self._clock_array())))
        import jax

        s, us = np.asarray(clock.addressable_data(0))[0]  # row 0: a device of process 0
        self.now = float(s) + 1e-6 * float(us)
        return jax.tree.map(lambda x: np.asarray(x.addressable_data(0)), out)

    def clock(self) -> float:
        return self.now


def _driver(team: Team, robot, rba, probs, eps0, stage2_chunk: int, n: int, devices, P_pad: int, rows: list,
            pad: Optional[Callable]):
    """:meth:`jaxseq._batch.Driver.create` for this process's rows ``rows`` of ``P_pad``
    (``probs``/``eps0``: its real ones, in row order): the global stack's padded sizes and
    task counts are gathered, the local stack becomes this process's shards of the batch."""
    import jax
    import jax.numpy as jnp

    from .._batch import Driver, _kernels, _mesh, row_settings, stack_problems, stack_sizes

    local = [(p, jax.tree.map(jnp.asarray, e)) for p, e in zip(probs, eps0)]
    if not local:  # every row of this process pads: copy a cell of the batch
        local = [pad()]
    shared = team.gather((stack_sizes([p for p, _ in local]), [int(p.n_tasks) for p in probs]))
    sizes = tuple(max(s[0][k] for s in shared) for k in range(4))
    n_real = tuple(x for s in shared for x in s[1])
    if len(n_real) != n:
        raise RuntimeError(f"multi-process batch: {len(n_real)} problems over the processes, expected {n}")
    local += [local[0]] * (len(rows) - len(local))
    prob_l, eps_l = stack_problems([p for p, _ in local], [e for _, e in local], 1, sizes)
    sync = _Sync(team, _mesh(devices))
    r0 = rows[0]

    def shard(x):
        x = np.asarray(x)

        def rows_of(i):
            lo, hi, _ = i[0].indices(P_pad)
            return x[lo - r0:hi - r0]

        return jax.make_array_from_callback((P_pad,) + x.shape[1:], sync.rows, rows_of)

    prob_b, eps_b = jax.tree.map(shard, (prob_l, eps_l))
    start, advance = _kernels(robot, rba, stage2_chunk)
    settings = sync.put(row_settings(rba, P_pad, eps_b.k.dtype))
    drv = Driver(robot, rba, prob_b, settings, n_real, sync.put, (P_pad,), start, advance, get=sync.get, index=sync.index,
                 clock=sync.clock, multi_process=True)
    return drv, eps_b
