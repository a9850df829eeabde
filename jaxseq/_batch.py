"""Many problems at once: the rubber band (Alg. 1) over a leading problem axis.

A research sweep (:mod:`jaxseq.app._sweep`) or a set of restarts runs ``P`` problems that
share their static settings (robot, IK config, Stage-2 loop settings) and differ
in traced arrays only: windows, tool length, instance, start.  The objective and Stage 2's
start angles are traced too (:class:`RowSettings`, one row per problem), so that one
compilation of each kernel serves every metric and pipeline.  The problems are stacked along
a leading axis and run by two jitted kernels over them, built from the single-problem
Stage-1 pieces of :mod:`jaxseq._position` under ``jax.vmap`` (Stage 1/2/3 have one
implementation): :func:`batched_start` starts new Stage-1 probes (the IK discovery of
:func:`jaxseq._position.start_probes`) for the problems that need it only, gathered
into a few bucket sizes; :func:`batched_advance` runs at most ``stage2_chunk``
Stage-2 iterations (:func:`jaxseq._position.probes_step`) of the running problems,
gathered the same way, carrying each one's :class:`jaxseq._orientation.OrientationState`
across calls.  A ``while_loop`` runs every lane until the slowest is done, so a
short chunk keeps the lanes that finished early from idling for long (they decide and
start their next step in the next call), and the gathering keeps problems that have
stopped off the lanes: a sweep's cells differ in work, and its last ones run alone.

The host side is ONE driver (:class:`Driver`) of the per-problem decisions, for a
sweep's batch and for a single run alike (:meth:`jaxseq.RubberBand.run` is a batch of
one): each problem whose two probes are done decides with
:func:`jaxseq._position.decide`; problem ``p`` works on its OWN task ``iteration_p mod
n_p`` with its own ``dk`` and stall memory (a :class:`Lane`).  A problem that has
decided books its iteration with :meth:`jaxseq.RubberBand.advance` (exact recheck,
convergence) and, unless :meth:`jaxseq.RubberBand.terminate` stops it, begins its next
iteration in the next call, without waiting for the others.  Nothing reduces across
rows and the tour sums run in a fixed order (:func:`jaxseq._entry_points.ordered_sum`,
so padding adds exact zeros); what is left (short norms, fusions that differ between
compiled row counts) may round a last ulp differently, and every "improves" carries
the tolerance :data:`jaxseq._objective.IMPROVE_RTOL` that such rounding cannot cross:
so each problem's sequence of tasks, decisions and results is the one it gets alone;
problems only drift apart in how many iterations they have done at a given moment.

Padding: every problem is padded to the stack's task count rounded up to a bucket (as a
single run is, :mod:`jaxseq._buckets`), and to its spline-piece count, by repeating its
last real task; ``ProblemArrays.n_tasks`` keeps the real count, so padded tasks add
exactly zero to every tour cost and are never stepped.  The problem count is padded to
a multiple of the device count with copies of problem 0 that are never active.

Devices: with several ``jax.devices()`` the problem axis is sharded over a 1-D mesh
(``NamedSharding(mesh, PartitionSpec("problems"))``); XLA partitions the vmapped step,
which is embarrassingly parallel over problems.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import _aot
from ._buckets import bucket, device_array, pad_problem
from ._collision import pad_env
from ._configuration import zero_choice
from ._entry_points import EntryPoints, ProblemArrays
from ._objective import ObjectiveArrays, exact_costs
from ._phases import compilations, compile_excess
from ._orientation import (STARTS, OrientationSettings, OrientationState, orientation_done, orientation_result,
                           orientation_run)
from ._position import (ACCEPT, CONTINUE, Probes, accept_probe, decide, probe_evaluations, probe_setup, probes_step,
                        start_probes)
from ._rubber_band import HistoryRow, RBAState, RubberBand, Status

AXIS = "problems"


# ----------------------------------------------------------------------------- stacking

def stack_sizes(probs: Sequence[ProblemArrays]) -> tuple:
    """``(tasks, pieces, box slots, cylinder slots)``: the padded sizes of a stack of ``probs``;
    the task count rounded up to a bucket (:func:`jaxseq._buckets.bucket`), as a single run's,
    so that sweeps of instances of other sizes share the kernels."""
    env = [p.collision.env for p in probs if p.collision is not None]
    return (bucket(max(int(p.tasks.coeffs.shape[0]) for p in probs)), max(int(p.tasks.coeffs.shape[1]) for p in probs),
            *(max((int(getattr(e, f).shape[0]) for e in env), default=0) for f in ("box_p", "cyl_p")))


def stack_problems(probs: Sequence[ProblemArrays], eps: Sequence[EntryPoints], multiple: int = 1, sizes=None):
    """Pad and stack problems along a new leading axis of length ``P_pad``.

    ``P_pad`` is ``len(probs)`` rounded up to ``multiple`` (the device count); the
    extra rows are copies of problem 0.  ``sizes``: :func:`stack_sizes` to pad to
    (default those of ``probs``; a process of a multi-process batch passes the
    global ones).  Returns ``(prob (P_pad, ...), eps (P_pad, ...))``.
    """
    n, pieces, *slots = stack_sizes(probs) if sizes is None else sizes
    padded = [pad_problem(p, e, n, pieces) for p, e in zip(probs, eps)]
    if padded[0][0].collision is not None:  # environments of different sizes: pad to common slot counts
        padded = [(p._replace(collision=p.collision._replace(env=pad_env(p.collision.env, *slots))), e)
                  for p, e in padded]
    padded += [padded[0]] * (-len(padded) % multiple)
    return _stack(*padded)


@_aot.jit
def _stack(*trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def unstack(tree, p: int, n: int):
    """Problem ``p``'s rows of a stacked :class:`EntryPoints`, first ``n`` tasks, as NumPy."""
    return jax.tree.map(lambda x: np.asarray(x[p, :n]), tree)


def _mesh(devices):
    from jax.sharding import Mesh

    return Mesh(np.asarray(devices), (AXIS,))


def _placer(devices) -> Callable:
    """``put(tree)``: leading axis sharded over ``devices`` (identity for one device)."""
    if len(devices) <= 1:
        return lambda tree: tree
    from jax.sharding import NamedSharding, PartitionSpec

    sharding = NamedSharding(_mesh(devices), PartitionSpec(AXIS))
    return lambda tree: jax.tree.map(lambda x: jax.device_put(x, sharding), tree)


# ----------------------------------------------------------------------------- jitted pieces

_STATIC = ("robot", "ik_config", "orientation")


class RowSettings(NamedTuple):
    """The run settings the batched kernels take traced, ``(P,)`` rows (one per problem,
    sharded with them): what varies between a sweep's metrics and the two pipelines costs
    no compilation of its own (:class:`jaxseq._objective.ObjectiveArrays`,
    :func:`jaxseq._position.start_angles`)."""

    objective: ObjectiveArrays  # (P,) fields
    middle_start: jax.Array  # (P,) bool: Stage 2 starts from the window's middle, else the current angles


def row_settings(rba: RubberBand, P: int, dtype) -> RowSettings:
    """``rba``'s objective and Stage-2 start for ``P`` rows (NumPy; ``dtype`` the problems')."""
    start = rba.orientation.start
    if start not in STARTS:
        raise ValueError(f"orientation.start: expected one of {STARTS}, got {start!r}")
    return RowSettings(rba.objective.arrays(dtype, (P,)), np.full(P, start == "middle"))


def kernel_orientation(orientation: OrientationSettings) -> OrientationSettings:
    """The static Stage-2 settings the kernels are keyed on: ``start`` is a
    :class:`RowSettings` row there, so both starts share one compilation."""
    return orientation._replace(start=None)


def _rows(idx, P: int):
    """``(take, put, real)`` for the rows ``idx (B,)`` of a ``(P, ...)`` batch, padded
    with ``P``: ``take(x)`` gathers them, ``put(full, part)`` writes ``part`` back into
    the real rows only, ``real (B,)`` marks them.  With ``B == P`` (the full bucket)
    ``idx`` is in place (``idx[p]`` is ``p`` or ``P``): nothing is gathered, so a batch
    sharded over devices stays where it is."""
    real = idx < P
    if idx.shape[0] == P:
        def put(full, part):
            return jnp.where(real.reshape((P,) + (1,) * (full.ndim - 1)), part, full)

        return (lambda x: x), put, real
    return (lambda x: jnp.take(x, idx, axis=0, mode="clip"),
            lambda full, part: full.at[idx].set(part, mode="drop"), real)


@functools.partial(_aot.jit, static_argnames=_STATIC, cpu_options=_aot.ELEMENTAL_EMITTERS)
def batched_start(robot, ik_config, orientation, settings: RowSettings, prob: ProblemArrays, eps: EntryPoints, idx,
                  i, dk, ks, state: OrientationState):
    """Start a new Stage-1 step (:func:`start_probes`: the IK discovery) of the problems
    ``idx (B,)`` int32 only (see :func:`_rows`); ``settings``, ``i``, ``dk (P,)``; returns
    ``(ks (P, 2), state (P, 2, ...))`` with those rows replaced.  ``orientation``: static,
    :func:`kernel_orientation`'s.

    Gathering the problems that need it keeps the expensive discovery off the lanes
    that are still inside their Stage 2 (``B`` comes from a few bucket sizes)."""
    take, put, _ = _rows(idx, eps.k.shape[0])
    ks_b, state_b = jax.vmap(functools.partial(start_probes, robot, ik_config))(
        *jax.tree.map(take, (settings.objective, settings.middle_start, prob, eps, i, dk)))
    return put(ks, ks_b), jax.tree.map(put, state, state_b)


@functools.partial(_aot.jit, static_argnames=_STATIC + ("n_iters",), cpu_options=_aot.ELEMENTAL_EMITTERS)
def batched_advance(robot, ik_config, orientation, n_iters: int, settings: RowSettings, prob: ProblemArrays,
                    eps: EntryPoints, idx, i, ks, state: OrientationState):
    """At most ``n_iters`` (static) more Stage-2 iterations of both probes of the problems
    ``idx (B,)`` int32 only (see :func:`_rows`; :func:`probes_step`) under their rows of
    ``settings`` (``(P,)``); returns ``(state (P, 2, ...) with those rows replaced, done (P, 2)
    bool)``.

    The loop runs every gathered lane until the slowest is done or ``n_iters``: gathering
    the running problems keeps the finished ones (a sweep's tail) off the lanes, and a
    short chunk bounds what lanes done early waste on the slowest.  It is one
    ``while_loop`` over the ``(B, 2)`` states (:func:`orientation_run`) around the step
    vmapped over problems, never a vmapped loop (see there)."""
    take, put, real = _rows(idx, eps.k.shape[0])
    obj_b, prob_b, eps_b, i_b, ks_b, s_b = jax.tree.map(take, (settings.objective, prob, eps, i, ks, state))
    # a padding lane enters as done: the loop holds it
    s_b = s_b._replace(it=jnp.where(real[:, None], s_b.it, jnp.maximum(s_b.it, orientation.max_iters)))
    nbrs, window = jax.vmap(probe_setup)(obj_b, prob_b, eps_b, i_b)
    step = jax.vmap(lambda obj, *args: probes_step(robot, ik_config, obj, orientation, *args))
    s_b = orientation_run(lambda s: step(obj_b, prob_b, nbrs, window, i_b, ks_b, s), s_b, orientation, n_iters)
    state = jax.tree.map(put, state, s_b)
    return state, orientation_done(state, orientation)


def _buckets(P_pad: int, n_devices: int) -> list:
    """Row counts of the gathered calls (:func:`batched_start`, :func:`batched_advance`):
    all problems, and a quarter and a sixteenth of them where that is at least 4, so a
    few compilations serve every call and a sweep's tail (few problems still running)
    runs on few lanes.  Sharded over several devices: all problems only (a gather
    across devices would move the batch).  The bucket a problem runs in may change a
    last ulp of its arithmetic, never its decisions (module docstring)."""
    if n_devices > 1:
        return [P_pad]
    return sorted({P_pad} | {P_pad // d for d in (4, 16) if P_pad // d >= 4})


def _gather_index(rows, buckets, P_pad: int) -> np.ndarray:
    """``rows`` as the ``idx`` of :func:`_rows`: padded with ``P_pad`` to the smallest
    bucket, in place for the full one (NumPy: see :meth:`Driver._padded`)."""
    b = next(b for b in buckets if b >= len(rows))
    idx = np.full(b, P_pad, np.int32)
    if b == P_pad:
        idx[rows] = rows
    else:
        idx[:len(rows)] = rows
    return idx


def _empty_probes(rba: RubberBand, P: int, dtype):
    """Zero ``(ks (P, 2), OrientationState (P, 2, ...))`` of the shapes :func:`batched_start`
    fills, from :func:`jaxseq._configuration.zero_choice`: made on the host, so the first
    round neither traces nor compiles anything for them.  Device arrays, as the kernels'
    own results that later rounds pass."""
    choice = zero_choice(rba.ik, dtype, (P, 2))
    state = OrientationState(choice, np.zeros((P, 2, 3), dtype), np.zeros((P, 2, 3), dtype), np.zeros((P, 2), np.int32),
                             choice.n_removed)
    return jax.tree.map(device_array, (np.zeros((P, 2), dtype), state))


@_aot.jit
def _accept_masked(eps, i, probes, j, mask):
    """Problems with ``mask`` take probe ``j`` at entry point ``i``; the others keep theirs."""
    def one(e, i, pr, j, m):
        return jax.tree.map(lambda a, b: jnp.where(m, a, b), accept_probe(e, i, pr, j), e)

    return jax.vmap(one)(eps, i, probes, j, mask)


@_aot.jit
def _select(mask, new, old):
    def pick(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(pick, new, old)


@_aot.jit
def batched_costs(objective: ObjectiveArrays, prob, eps):
    """:func:`jaxseq._objective.exact_costs` of every problem under its row of ``objective
    (P,)``: four ``(P,)`` arrays."""
    return jax.vmap(exact_costs)(objective, prob, eps)


# ----------------------------------------------------------------------------- Alg. 1: the driver

STAGE2_CHUNK = 4  # Stage-2 iterations per batched call: the best of 2, 4, 8 on bench_sweep (docs/benchmarks.md)


def _kernels(robot, rba: RubberBand, stage2_chunk: int):
    static = (robot, rba.ik, kernel_orientation(rba.orientation))
    return (functools.partial(batched_start, *static),
            functools.partial(batched_advance, *static, stage2_chunk))


class Lane(NamedTuple):
    """One problem's host record between batched calls."""

    state: RBAState  # its booked iterations (``eps`` None: the stacked entry points hold the tour)
    n: int  # real tasks
    dk: float = 0.0  # Stage-1 step of the step under way
    last: Optional[list] = None  # the previous Stage-1 step's probe costs, for the stall test
    evals: int = 0  # Stage-3 probes of the iteration under way
    removed: int = 0  # colliding joint vectors Stage 3 removed in it
    mid: bool = False  # an iteration is under way: Stage 1 has not decided yet
    need_start: bool = False  # its next Stage-1 probes are still to be started (the IK discovery)

    @property
    def task(self) -> int:
        """The tour position this problem's current iteration works on."""
        return self.state.iteration % self.n


class DriverState(NamedTuple):
    """Everything between two batched rounds, replaced as a whole (one assignment): an
    interrupt always leaves ``eps`` and ``lanes`` (the booked picture) consistent."""

    eps: EntryPoints  # (P_pad, n, ...) the booked entry points
    ks: Optional[jax.Array]  # (P_pad, 2) the Stage-1 probes under way (None before the first round)
    probes: Optional[OrientationState]  # (P_pad, 2, ...) their Stage 2
    lanes: tuple  # of Lane, one per real problem
    t_start: float  # perf_counter of the loop's start (earlier by the elapsed time of a resumed run)


@dataclasses.dataclass(frozen=True)
class Driver:
    """The one host driver of Alg. 1: the per-problem decisions (begin, accept, halve, roll
    back, book, stop) around the jitted kernels, for ``P`` problems stacked along a
    leading axis.  A single run (:meth:`RubberBand.run`) is a batch of one.

    Rules (:mod:`jaxseq.reference` mirrors them; :data:`jaxseq._objective.IMPROVE_RTOL`
    is the tolerance of every "improves"):

    * a problem between iterations stops when :meth:`RubberBand.terminate` says so, else
      begins iteration ``it`` on task ``it mod n`` with ``dk = dk0``;
    * a Stage-1 step evaluates ``k -+ dk`` (each with its Stage 2) and decides with
      :func:`jaxseq._position.decide`: accept the better probe (``k + dk`` only if it
      improves on ``k - dk``) if it improves on the cost of record, else halve ``dk``;
      roll back when both probe costs repeat within ``stall_rtol`` or ``dk < dk_min``;
    * an accepted step is booked only if its exact recomputed cost improves on the
      cost of record (:meth:`RubberBand.advance`), else the old tour is kept.

    Hyper-parameters, static shapes and the placed batch (problems, row settings); the state
    is a :class:`DriverState`.
    ``get``, ``index`` and ``clock`` are how it reads device results to the host, places
    a gather index and reads the time: a multi-process batch
    (:mod:`jaxseq.app._distributed`) replaces them so that every process reads the same.
    """

    robot: object
    rba: RubberBand
    prob: ProblemArrays  # (P_pad, ...) stacked
    settings: RowSettings  # (P_pad,) placed as prob
    n_real: tuple  # real tasks per problem
    put: Callable  # places a (P_pad, ...) tree on the devices
    buckets: tuple  # row counts of the gathered calls (_buckets)
    start_kernel: Callable
    advance_kernel: Callable
    get: Callable = jax.device_get  # device tree -> host NumPy tree
    index: Callable = lambda idx: idx  # a gather index of _rows, placed for the kernels
    clock: Callable = lambda: time.perf_counter()  # looked up per call: a test may move the module's clock
    multi_process: bool = False  # rows on several processes: Ctrl-C cannot save (see run_batch)

    @classmethod
    def create(cls, robot, rba: RubberBand, probs: Sequence[ProblemArrays], eps0: Sequence[EntryPoints],
               devices=None, stage2_chunk: int = STAGE2_CHUNK):
        """``(driver, eps (P_pad, ...))`` for these problems and starts, stacked and placed."""
        devices = list(jax.devices() if devices is None else devices)
        if len(probs) == 0 or len(eps0) != len(probs):
            raise ValueError(f"run_batch: {len(probs)} problems and {len(eps0)} starts")
        put = _placer(devices)
        prob_b, eps_b = put(stack_problems(probs, [jax.tree.map(jnp.asarray, e) for e in eps0], len(devices)))
        start, advance = _kernels(robot, rba, stage2_chunk)
        # on the devices once: a NumPy argument would be copied there in every call
        settings = put(jax.tree.map(device_array, row_settings(rba, int(eps_b.k.shape[0]), eps_b.k.dtype)))
        return cls(robot, rba, prob_b, settings, tuple(int(p.n_tasks) for p in probs), put,
                   tuple(_buckets(int(eps_b.k.shape[0]), len(devices))), start, advance), eps_b

    @property
    def P_pad(self) -> int:
        return int(self.prob.n_tasks.shape[0])

    def init(self, eps: EntryPoints, states: Optional[Sequence[RBAState]] = None,
             elapsed_s: float = 0.0) -> DriverState:
        """The state before the first round: each problem's initial exact costs, or the
        booked ``states`` of a snapshot whose loop had run ``elapsed_s``."""
        if states is None:
            c = np.asarray(self.get(batched_costs(self.settings.objective, self.prob, eps)), np.float64)  # (4, P_pad)
            t0 = self.clock()
            states = [self.rba.init_from_row(None, HistoryRow(0, -1, *map(float, c[:, p]), 0.0, False), t0)
                      for p in range(len(self.n_real))]
            t_start = t0
        else:
            t_start = self.clock() - elapsed_s
            states = [s._replace(eps=None, t_start=t_start) for s in states]
        return DriverState(eps, None, None, tuple(Lane(s, n) for s, n in zip(states, self.n_real)), t_start)

    def begin(self, ds: DriverState) -> DriverState:
        """Problems between iterations stop (their status recorded) or begin their next."""
        now = self.clock()
        lanes = []
        for lane in ds.lanes:
            if not lane.mid:
                status = self.rba.terminate(lane.state, now)
                if status is Status.RUNNING:
                    lane = Lane(lane.state, lane.n, self.rba.position.dk0, mid=True, need_start=True)
                elif status is not lane.state.status:
                    lane = lane._replace(state=lane.state._replace(status=status))
            lanes.append(lane)
        return ds._replace(lanes=tuple(lanes))

    @staticmethod
    def running(ds: DriverState) -> bool:
        return any(lane.mid for lane in ds.lanes)

    def _rows(self, lanes, flag: str) -> jax.Array:
        return self.index(_gather_index(np.array([p for p, lane in enumerate(lanes) if getattr(lane, flag)],
                                                 np.int64), self.buckets, self.P_pad))

    def _padded(self, values, fill, dtype):
        """``(P_pad,)`` host values for a kernel.  NumPy, placed by ``put`` only where that
        shards them: an executable takes a NumPy argument in its own call (a few us), where
        ``jnp.asarray`` or ``device_put`` first costs 0.1-0.2 ms, and a single run's
        rubber band makes several such arguments per step, thousands of steps a run."""
        return self.put(np.array(list(values) + [fill] * (self.P_pad - len(values)), dtype))

    def step(self, ds: DriverState) -> tuple:
        """One batched round: start the probes that need it, advance every running
        problem's Stage 2 by at most a chunk, decide for those whose probes are done, and
        book the iterations that ended.  Returns ``(ds, booked)``."""
        lanes = list(ds.lanes)
        i = self._padded([lane.task for lane in lanes], 0, np.int32)
        ks, probes = ds.ks, ds.probes
        if ks is None:  # the first round: arrays of the probes' shapes
            ks, probes = self.put(_empty_probes(self.rba, self.P_pad, ds.eps.k.dtype))
        if any(lane.need_start for lane in lanes):
            dk = self._padded([lane.dk for lane in lanes], self.rba.position.dk0, ds.eps.k.dtype)
            ks, probes = self.start_kernel(self.settings, self.prob, ds.eps, self._rows(lanes, "need_start"), i, dk, ks, probes)
            lanes = [lane._replace(need_start=False) for lane in lanes]
        probes, done2 = self.advance_kernel(self.settings, self.prob, ds.eps, self._rows(lanes, "mid"), i, ks, probes)
        done2, costs, iters, n_rem = self.get((done2, probes.choice.cost, probes.it, probes.removed))
        decided = {}  # problem -> (accepted, probe)
        for p, lane in enumerate(lanes):
            if not (lane.mid and done2[p].all()):
                continue
            action, j, dk, last = decide(costs[p], lane.state.cost, lane.last, lane.dk, self.rba.position)
            lanes[p] = lane._replace(dk=dk, last=last, evals=lane.evals + probe_evaluations(iters[p]),
                                     removed=lane.removed + int(n_rem[p].sum()), need_start=action == CONTINUE)
            if action != CONTINUE:
                decided[p] = (action == ACCEPT, j)
        eps = ds.eps
        if decided:
            eps, lanes = self._book(ds, Probes(ks, orientation_result(probes)), i, lanes, decided)
        return DriverState(eps, ks, probes, tuple(lanes), ds.t_start), bool(decided)

    def _book(self, ds: DriverState, probes: Probes, i, lanes: list, decided: dict):
        """The decided problems' iterations, booked (:meth:`RubberBand.advance`): the
        accepted probes' tours are recomputed exactly and kept if they improve."""
        accept = np.zeros(self.P_pad, bool)
        j = np.zeros(self.P_pad, np.int32)
        for p, (acc, jp) in decided.items():
            accept[p], j[p] = acc, jp
        eps_acc, new_costs = ds.eps, None
        if accept.any():
            eps_acc = _accept_masked(ds.eps, i, probes, self.put(j), self.put(accept))
            new_costs = np.asarray(self.get(batched_costs(self.settings.objective, self.prob, eps_acc)), np.float64)
        wall = self.clock() - ds.t_start
        keep = np.zeros(self.P_pad, bool)
        for p in decided:
            lane = lanes[p]
            state = self.rba.advance(lane.state, lane.n, lane.task, None if new_costs is None else new_costs[:, p],
                                     bool(accept[p]), lane.evals, wall, lane.removed)
            keep[p] = state.history[-1].improved
            lanes[p] = Lane(state, lane.n)
        eps = _select(self.put(keep), eps_acc, ds.eps) if keep.any() else ds.eps
        return eps, lanes

    def snapshot(self, ds: DriverState) -> "BatchSnapshot":
        eps_np = self.get(ds.eps)
        return BatchSnapshot(tuple(unstack(eps_np, p, n) for p, n in enumerate(self.n_real)),
                             tuple(lane.state for lane in ds.lanes), self.clock() - ds.t_start)

    def finish(self, ds: DriverState, interrupted: bool) -> list:
        """The final :class:`RBAState` per problem, its entry points unstacked; problems still
        running when ``interrupted`` are INTERRUPTED."""
        eps_np = self.get(ds.eps)
        now = self.clock()
        out = []
        for p, lane in enumerate(ds.lanes):
            status = self.rba.terminate(lane.state, now)
            if interrupted and status is Status.RUNNING:
                status = Status.INTERRUPTED
            out.append(lane.state._replace(eps=jax.tree.map(device_array, unstack(eps_np, p, lane.n)), status=status))
        return out


def compile_batch(robot, rba: RubberBand, probs: Sequence[ProblemArrays], eps0: Sequence[EntryPoints],
                  devices=None, stage2_chunk: int = STAGE2_CHUNK, make_driver: Optional[Callable] = None) -> float:
    """Compile :func:`run_batch`'s kernels for these problems' stacked shapes, apart from
    the run; returns the seconds spent (a warm-up of every kernel and start bucket,
    minus a second, compiled pass), 0 when everything was compiled already.  A later
    :func:`run_batch` on the same shapes, devices and ``stage2_chunk`` then starts
    compiled.  ``make_driver``: as :func:`run_batch`'s."""
    drv, eps_b = (make_driver or Driver.create)(robot, rba, probs, eps0, devices, stage2_chunk)
    P = drv.P_pad
    # host arguments as the driver's (Driver._padded): the same stored executables
    i = drv.put(np.zeros(P, np.int32))
    dk = drv.put(np.full(P, 0.5, eps_b.k.dtype))
    mask = drv.put(np.zeros(P, bool))
    ks, state = drv.put(_empty_probes(rba, P, eps_b.k.dtype))

    def once():
        calls = []
        for b in drv.buckets:
            none = drv.index(np.full(b, P, np.int32))  # every row padding: compiles the bucket, changes nothing
            calls += [functools.partial(drv.start_kernel, drv.settings, drv.prob, eps_b, none, i, dk, ks, state),
                      functools.partial(drv.advance_kernel, drv.settings, drv.prob, eps_b, none, i, ks, state)]
        # a kernel another process is compiling (the precompile helper) last: this process
        # compiles the others meanwhile, then loads it once it is stored (a multi-process batch
        # keeps its order: its processes launch their sharded kernels in step)
        out = _aot.call_all(calls, skip=not drv.multi_process)
        eps = _accept_masked(eps_b, i, Probes(ks, orientation_result(state)), drv.put(np.zeros(P, np.int32)), mask)
        return jax.block_until_ready((out, batched_costs(drv.settings.objective, drv.prob, _select(mask, eps, eps_b))))

    n_before = compilations()
    t0 = time.perf_counter()
    once()
    t1 = time.perf_counter()
    if compilations() == n_before:
        return 0.0
    once()
    return compile_excess(t1 - t0, time.perf_counter() - t1, compiled=True)


class BatchSnapshot(NamedTuple):
    """A resumable picture of a batch: its booked iterations (picklable).

    ``eps[p]``: problem ``p``'s entry points (NumPy, real tasks only); ``states[p]``:
    its :class:`RBAState` with ``eps=None``; ``elapsed_s``: loop time so far.
    """

    eps: tuple
    states: tuple
    elapsed_s: float


def run_batch(robot, rba: RubberBand, probs: Sequence[ProblemArrays], eps0: Sequence[EntryPoints],
              callback: Optional[Callable] = None, checkpoint: Optional[Callable] = None,
              states: Optional[Sequence[RBAState]] = None, elapsed_s: float = 0.0, devices=None,
              checkpoint_every_s: float = 0.0, stage2_chunk: int = STAGE2_CHUNK,
              make_driver: Optional[Callable] = None) -> list:
    """Run Alg. 1 on every problem at once (:class:`Driver`); returns one final
    :class:`RBAState` per problem.

    ``probs``/``eps0``: one problem (tour order) and its start per entry, any task
    counts.  Static settings come from ``rba`` (one objective, IK config, ... for all).
    ``callback(states)`` runs after the initial evaluation and after every batched
    round in which some problem finished an iteration, with the per-problem states
    (``eps=None``); ``checkpoint(snapshot)`` (a :class:`BatchSnapshot`: booked
    iterations only) runs just before it, at most every ``checkpoint_every_s`` seconds,
    and once more when the batch ends or is interrupted.  To resume, pass a snapshot's
    ``eps`` as ``eps0``, its ``states`` and ``elapsed_s``.  ``devices``: default
    ``jax.devices()``, the problem axis is sharded over them.  ``stage2_chunk``: at most
    this many Stage-2 iterations per batched call (static: one compilation each).
    ``make_driver``: replaces :meth:`Driver.create` (same arguments), for a batch
    whose rows are spread over several processes (:mod:`jaxseq.app._distributed`).

    Per problem the stopping rules of ``rba`` apply as alone (``max_iterations``,
    ``rel_tol`` -> CONVERGED, ``max_time_s`` counted from the batch's start).  Ctrl-C
    (or a ``KeyboardInterrupt`` from a callback) returns the states of the last
    booked iterations, the running ones marked INTERRUPTED; a resumed run redoes only
    the iterations that were under way (Stage 1 of an iteration depends on the booked
    state only, so they end the same).  A multi-process batch re-raises the interrupt
    instead: its last periodic checkpoint is what a rerun resumes from.
    """
    drv, eps_b = (make_driver or Driver.create)(robot, rba, probs, eps0, devices, stage2_chunk)
    ds = drv.init(eps_b, states, elapsed_s)
    last_save = -float("inf")

    def save(force=False):
        nonlocal last_save
        now = drv.clock()
        if checkpoint is not None and (force or now - last_save >= checkpoint_every_s):
            checkpoint(drv.snapshot(ds))
            last_save = now

    def report():
        save()
        if callback is not None:
            callback(tuple(lane.state for lane in ds.lanes))

    interrupted = False
    try:
        report()
        while True:
            ds = drv.begin(ds)
            if not drv.running(ds):
                break
            ds, booked = drv.step(ds)
            if booked:
                report()
        save(force=True)
    except KeyboardInterrupt:  # the one interrupt path, for a single run and a batch
        if drv.multi_process:  # the other processes wait in another collective: the last checkpoint stands
            raise
        interrupted = True
        save(force=True)  # ds is replaced as a whole: a consistent picture of the booked iterations
    return drv.finish(ds, interrupted)
