"""Many problems at once: the rubber band (Alg. 1) over a leading problem axis.

A research sweep (:mod:`jaxseq._sweep`) or a set of restarts runs ``P`` problems that
share their static settings (robot, IK config, objective, Stage-2 settings) and differ
in traced arrays only: windows, tool length, instance, start.  They are stacked along
a leading axis and run by two jitted kernels over them, built from the single-problem
Stage-1 pieces of :mod:`jaxseq._position` under ``jax.vmap`` (Stage 1/2/3 have one
implementation): :func:`batched_start` starts new Stage-1 probes (the IK discovery of
:func:`jaxseq._position.start_probes`) for the problems that need it only, gathered
into a few bucket sizes; :func:`batched_advance` runs at most ``stage2_chunk``
Stage-2 iterations (:func:`jaxseq._position.advance_probes`) of the running problems,
gathered the same way, carrying each one's :class:`jaxseq._orientation.OrientationState`
across calls.  A vmapped ``while_loop`` runs every lane until the slowest is done, so a
short chunk keeps the lanes that finished early from idling for long (they decide and
start their next step in the next call), and the gathering keeps problems that have
stopped off the lanes: a sweep's cells differ in work, and its last ones run alone.

The Python loop decides, for each problem whose two probes are done, with the same
:func:`jaxseq._position.decide` as :func:`jaxseq._position.optimize_position`; problem
``p`` works on its OWN task ``iteration_p mod n_p`` with its own ``dk`` and stall
memory.  A problem that has decided books its iteration with the same
:meth:`jaxseq.RubberBand.advance` (exact recheck, convergence) and, unless
:meth:`jaxseq.RubberBand.terminate` stops it, starts its next iteration in the next
call, without waiting for the others.  So each problem's sequence of tasks, decisions
and results is the one it gets alone through :meth:`jaxseq.RubberBand.run` (up to the
rounding of a batched reduction); problems only drift apart in how many iterations
they have done at a given moment.

Padding: problems with fewer tasks (or spline pieces) are padded by repeating their
last real task; ``ProblemArrays.n_tasks`` keeps the real count, so padded tasks add
exactly zero to every tour cost and are never stepped.  The problem count is padded to
a multiple of the device count with copies of problem 0 that are never active.

Devices: with several ``jax.devices()`` the problem axis is sharded over a 1-D mesh
(``NamedSharding(mesh, PartitionSpec("problems"))``); XLA partitions the vmapped step,
which is embarrassingly parallel over problems.
"""

from __future__ import annotations

import functools
import time
from typing import Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._buckets import repeat_last as _repeat_last
from ._collision import pad_env
from ._entry_points import EntryPoints, ProblemArrays
from ._orientation import OrientationState, orientation_done, orientation_result
from ._position import (ACCEPT, CONTINUE, ROLLBACK, Probes, accept_probe, advance_probes, decide, probe_evaluations,
                        start_probes)
from ._rubber_band import RBAState, RubberBand, Status, _costs

AXIS = "problems"


# ----------------------------------------------------------------------------- stacking

def pad_problem(prob: ProblemArrays, eps: EntryPoints, n: int, n_pieces: int):
    """``(prob, eps)`` padded to ``n`` tasks and ``n_pieces`` spline pieces per task.

    Padded tasks repeat the last real task (finite geometry, a valid entry point);
    ``prob.n_tasks`` stays the real count, which gives them zero weight.  Padded pieces
    repeat the last piece with the padding knot, which the segment search never picks.
    """
    from ._contour import _PAD_KNOT

    t = prob.tasks
    extra = n_pieces - t.coeffs.shape[1]
    if extra > 0:
        t = t._replace(coeffs=_repeat_last(t.coeffs, n_pieces, 1), normals=_repeat_last(t.normals, n_pieces, 1),
                       knots=jnp.concatenate([t.knots, jnp.full((t.knots.shape[0], extra), _PAD_KNOT,
                                                                t.knots.dtype)], axis=1))
    t = jax.tree.map(lambda x: _repeat_last(x, n), t)
    return prob._replace(tasks=t), jax.tree.map(lambda x: _repeat_last(x, n), eps)


def stack_problems(probs: Sequence[ProblemArrays], eps: Sequence[EntryPoints], multiple: int = 1):
    """Pad and stack problems along a new leading axis of length ``P_pad``.

    ``P_pad`` is ``len(probs)`` rounded up to ``multiple`` (the device count); the
    extra rows are copies of problem 0.  Returns ``(prob (P_pad, ...), eps (P_pad, ...))``.
    """
    n = max(int(p.tasks.coeffs.shape[0]) for p in probs)
    pieces = max(int(p.tasks.coeffs.shape[1]) for p in probs)
    padded = [pad_problem(p, e, n, pieces) for p, e in zip(probs, eps)]
    if padded[0][0].collision is not None:  # environments of different sizes: pad to common slot counts
        slots = [max(int(getattr(p.collision.env, f).shape[0]) for p, _ in padded) for f in ("box_p", "cyl_p")]
        padded = [(p._replace(collision=p.collision._replace(env=pad_env(p.collision.env, *slots))), e)
                  for p, e in padded]
    padded += [padded[0]] * (-len(padded) % multiple)
    return jax.tree.map(lambda *xs: jnp.stack(xs), *padded)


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

_STATIC = ("robot", "ik_config", "objective", "orientation")


def _start_one(robot, ik_config, objective, orientation):
    return functools.partial(start_probes, robot, ik_config, objective, orientation)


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


@functools.partial(jax.jit, static_argnames=_STATIC)
def batched_start(robot, ik_config, objective, orientation, prob: ProblemArrays, eps: EntryPoints, idx, i, dk,
                  ks, state: OrientationState):
    """Start a new Stage-1 step (:func:`start_probes`: the IK discovery) of the problems
    ``idx (B,)`` int32 only (see :func:`_rows`); ``i``, ``dk (P,)``; returns
    ``(ks (P, 2), state (P, 2, ...))`` with those rows replaced.  Static as there.

    Gathering the problems that need it keeps the expensive discovery off the lanes
    that are still inside their Stage 2 (``B`` comes from a few bucket sizes)."""
    take, put, _ = _rows(idx, eps.k.shape[0])
    ks_b, state_b = jax.vmap(_start_one(robot, ik_config, objective, orientation))(
        *jax.tree.map(take, (prob, eps, i, dk)))
    return put(ks, ks_b), jax.tree.map(put, state, state_b)


@functools.partial(jax.jit, static_argnames=_STATIC + ("n_iters",))
def batched_advance(robot, ik_config, objective, orientation, n_iters: int, prob: ProblemArrays, eps: EntryPoints,
                    idx, i, ks, state: OrientationState):
    """At most ``n_iters`` (static) more Stage-2 iterations of both probes of the problems
    ``idx (B,)`` int32 only (see :func:`_rows`; :func:`advance_probes`); returns
    ``(state (P, 2, ...) with those rows replaced, done (P, 2) bool)``.

    The vmapped ``while_loop`` runs every gathered lane until the slowest is done or
    ``n_iters``: gathering the running problems keeps the finished ones (a sweep's tail)
    off the lanes, and a short chunk bounds what lanes done early waste on the slowest."""
    take, put, real = _rows(idx, eps.k.shape[0])

    def one(p, e, i, k, s, r):
        # a padding lane enters as done: the batched loop holds it
        s_in = s._replace(it=jnp.where(r, s.it, jnp.maximum(s.it, orientation.max_iters)))
        return advance_probes(robot, ik_config, objective, orientation, p, e, i, k, s_in, n_iters)

    state = jax.tree.map(put, state, jax.vmap(one)(*jax.tree.map(take, (prob, eps, i, ks, state)), real))
    return state, jax.vmap(jax.vmap(lambda x: orientation_done(x, orientation)))(state)


def _buckets(P_pad: int, n_devices: int) -> list:
    """Row counts of the gathered calls (:func:`batched_start`, :func:`batched_advance`):
    all problems, and a quarter and a sixteenth of them where that is at least 4, so a
    few compilations serve every call and a sweep's tail (few problems still running)
    runs on few lanes.  Sharded over several devices: all problems only (a gather
    across devices would move the batch).

    A call's row count can change its compiled reductions' rounding (last ulp); with one
    bucket (up to 15 problems) a problem's results do not depend on which others ran
    with it, so an interrupted and resumed batch ends bit for bit where an
    uninterrupted one ends."""
    if n_devices > 1:
        return [P_pad]
    return sorted({P_pad} | {P_pad // d for d in (4, 16) if P_pad // d >= 4})


def _gather_index(rows, buckets, P_pad: int) -> jax.Array:
    """``rows`` as the ``idx`` of :func:`_rows`: padded with ``P_pad`` to the smallest
    bucket, in place for the full one."""
    b = next(b for b in buckets if b >= len(rows))
    idx = np.full(b, P_pad, np.int32)
    if b == P_pad:
        idx[rows] = rows
    else:
        idx[:len(rows)] = rows
    return jnp.asarray(idx)


def _empty_probes(robot, rba: RubberBand, prob, eps):
    """Zero ``(ks (P, 2), OrientationState (P, 2, ...))`` of the shapes :func:`batched_start` fills."""
    P = eps.k.shape[0]
    shapes = jax.eval_shape(jax.vmap(_start_one(robot, rba.ik, rba.objective, rba.orientation)), prob, eps,
                            jnp.zeros(P, jnp.int32), jnp.zeros(P, eps.k.dtype))
    return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)


@jax.jit
def _accept_masked(eps, i, probes, j, mask):
    """Problems with ``mask`` take probe ``j`` at entry point ``i``; the others keep theirs."""
    def one(e, i, pr, j, m):
        return jax.tree.map(lambda a, b: jnp.where(m, a, b), accept_probe(e, i, pr, j), e)

    return jax.vmap(one)(eps, i, probes, j, mask)


@jax.jit
def _select(mask, new, old):
    def pick(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(pick, new, old)


@functools.partial(jax.jit, static_argnames=("objective",))
def batched_costs(objective, prob, eps):
    """Exact ``(objective, tspace, cspace, time)``, each ``(P,)``, of every problem."""
    return jax.vmap(lambda p, e: _costs(objective, p, e))(prob, eps)


# ----------------------------------------------------------------------------- Alg. 1, batched

STAGE2_CHUNK = 4  # Stage-2 iterations per batched call: 4 measured best of 2, 4, 8 on bench_sweep (README)


def _kernels(robot, rba: RubberBand, stage2_chunk: int):
    static = (robot, rba.ik, rba.objective, rba.orientation)
    return (functools.partial(batched_start, *static),
            functools.partial(batched_advance, *static, stage2_chunk))


def compile_batch(robot, rba: RubberBand, probs: Sequence[ProblemArrays], eps0: Sequence[EntryPoints],
                  devices=None, stage2_chunk: int = STAGE2_CHUNK) -> float:
    """Compile :func:`run_batch`'s kernels for these problems' stacked shapes, apart from
    the run; returns the seconds spent (a warm-up of every kernel and start bucket,
    minus a second, compiled pass).  A later :func:`run_batch` on the same shapes,
    devices and ``stage2_chunk`` then starts compiled."""
    devices = list(jax.devices() if devices is None else devices)
    put = _placer(devices)
    prob_b, eps_b = put(stack_problems(probs, [jax.tree.map(jnp.asarray, e) for e in eps0], len(devices)))
    P = eps_b.k.shape[0]
    start, advance = _kernels(robot, rba, stage2_chunk)
    i = put(jnp.zeros(P, jnp.int32))
    dk = put(jnp.full(P, 0.5, eps_b.k.dtype))
    mask = put(jnp.zeros(P, bool))
    ks, state = put(_empty_probes(robot, rba, prob_b, eps_b))

    def once():
        out = []
        for b in _buckets(P, len(devices)):
            none = jnp.full(b, P, jnp.int32)  # every row padding: compiles the bucket, changes nothing
            out.append(start(prob_b, eps_b, none, i, dk, ks, state))
            out.append(advance(prob_b, eps_b, none, i, ks, state))
        eps = _accept_masked(eps_b, i, Probes(ks, orientation_result(state)), put(jnp.zeros(P, jnp.int32)), mask)
        return jax.block_until_ready((out, batched_costs(rba.objective, prob_b, _select(mask, eps, eps_b))))

    t0 = time.perf_counter()
    once()
    t1 = time.perf_counter()
    once()
    t2 = time.perf_counter()
    return max(0.0, (t1 - t0) - (t2 - t1))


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
              checkpoint_every_s: float = 0.0, stage2_chunk: int = STAGE2_CHUNK) -> list:
    """Run Alg. 1 on every problem at once; returns one final :class:`RBAState` per problem.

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

    Per problem the stopping rules of ``rba`` apply as alone (``max_iterations``,
    ``rel_tol`` -> CONVERGED, ``max_time_s`` counted from the batch's start).  Ctrl-C
    (or a ``KeyboardInterrupt`` from a callback) returns the states of the last
    booked iterations, the running ones marked INTERRUPTED; a resumed run redoes only
    the iterations that were under way (Stage 1 of an iteration depends on the booked
    state only, so they end the same; with 16 problems or more, to the last ulp, see
    :func:`_buckets`).
    """
    devices = list(jax.devices() if devices is None else devices)
    put = _placer(devices)
    P = len(probs)
    if P == 0 or len(eps0) != P:
        raise ValueError(f"run_batch: {P} problems and {len(eps0)} starts")
    n_real = [int(p.n_tasks) for p in probs]
    prob_b, eps_b = put(stack_problems(probs, [jax.tree.map(jnp.asarray, e) for e in eps0], len(devices)))
    start, advance = _kernels(robot, rba, stage2_chunk)

    t0 = time.perf_counter()
    if states is None:
        c = np.asarray(jax.device_get(batched_costs(rba.objective, prob_b, eps_b)), np.float64)  # (4, P_pad)
        from ._rubber_band import HistoryRow

        states = [rba.init_from_row(None, HistoryRow(0, -1, *map(float, c[:, p]), 0.0, False), t0)
                  for p in range(P)]
        t_start = t0
    else:
        t_start = t0 - elapsed_s
        states = [s._replace(eps=None, t_start=t_start) for s in states]

    def snapshot():
        eps_np = jax.device_get(eps_b)
        return BatchSnapshot(tuple(unstack(eps_np, p, n_real[p]) for p in range(P)), tuple(states),
                             time.perf_counter() - t_start)

    last_checkpoint = [-float("inf")]

    def save(force=False):
        now = time.perf_counter()
        if checkpoint is not None and (force or now - last_checkpoint[0] >= checkpoint_every_s):
            checkpoint(snapshot())
            last_checkpoint[0] = now

    def report():
        save()
        if callback is not None:
            callback(tuple(states))

    # Stage 1 of every problem, its Stage 2 carried across batched calls: each call runs
    # at most `stage2_chunk` Stage-2 iterations of the running problems (gathered); a problem
    # whose two probes are done decides (its Stage-1 step is over) and, on CONTINUE or a
    # new iteration, gets its next probes' start (the IK discovery) in a call over the
    # problems that need one only.  So nobody waits for the slowest halving or the
    # slowest Stage 2 (measured on 64 cells of test B: the slowest of 128 Stage-2
    # searches ran 28 iterations per step on average, the mean lane ~7).
    P_pad = int(eps_b.k.shape[0])
    buckets = _buckets(P_pad, len(devices))
    ks_b, st_b = put(_empty_probes(robot, rba, prob_b, eps_b))
    dk = np.full(P_pad, rba.position.dk0, np.float64)
    last = [None] * P_pad
    evals = np.zeros(P_pad, np.int64)
    removed = np.zeros(P_pad, np.int64)  # colliding joint vectors Stage 3 removed in this iteration
    mid = np.zeros(P_pad, bool)  # inside an iteration: Stage 1 has not decided yet
    need_start = np.zeros(P_pad, bool)  # its next Stage-1 probes have not started
    final_status = [None] * P
    try:
        report()
        while True:
            now = time.perf_counter()
            status = [Status.RUNNING if mid[p] else rba.terminate(s, now) for p, s in enumerate(states)]
            states = [s if st is s.status or st is Status.RUNNING else s._replace(status=st)
                      for s, st in zip(states, status)]  # record who has stopped
            active = np.array([st is Status.RUNNING for st in status] + [False] * (P_pad - P))
            if not active.any():
                final_status = status
                break
            need_start |= active & ~mid
            mid |= active
            i = np.array([s.iteration % n for s, n in zip(states, n_real)] + [0] * (P_pad - P), np.int32)
            i_arr = put(jnp.asarray(i))
            if need_start.any():
                ks_b, st_b = start(prob_b, eps_b, _gather_index(np.flatnonzero(need_start), buckets, P_pad), i_arr,
                                   put(jnp.asarray(dk, eps_b.k.dtype)), ks_b, st_b)
                need_start[:] = False
            st_b, done2 = advance(prob_b, eps_b, _gather_index(np.flatnonzero(active), buckets, P_pad), i_arr, ks_b,
                                  st_b)
            done2, costs, iters, n_rem = jax.device_get((done2, st_b.choice.cost, st_b.it, st_b.removed))
            accept = np.zeros(P_pad, bool)
            done = np.zeros(P_pad, bool)
            j_arr = np.zeros(P_pad, np.int32)
            for p in np.flatnonzero(active & done2.all(axis=1)):
                evals[p] += probe_evaluations(iters[p])
                removed[p] += int(n_rem[p].sum())
                action, j, dk[p], last[p] = decide(costs[p], states[p].cost, last[p], dk[p], rba.position)
                accept[p], j_arr[p], done[p] = action == ACCEPT, j, action in (ACCEPT, ROLLBACK)
                need_start[p] = action == CONTINUE
            if not done.any():
                continue
            probes = Probes(ks_b, orientation_result(st_b))
            new_costs = None
            eps_acc = eps_b
            if accept.any():
                eps_acc = _accept_masked(eps_b, i_arr, probes, put(jnp.asarray(j_arr)), put(jnp.asarray(accept)))
                new_costs = np.asarray(jax.device_get(batched_costs(rba.objective, prob_b, eps_acc)), np.float64)
            wall = time.perf_counter() - t_start
            keep = np.zeros(P_pad, bool)
            new_states = list(states)
            for p in np.flatnonzero(done):
                new_states[p] = rba.advance(states[p], n_real[p], int(i[p]), None,
                                            None if new_costs is None else new_costs[:, p], bool(accept[p]),
                                            int(evals[p]), wall, int(removed[p]))
                keep[p] = new_states[p].history[-1].improved
            new_eps = _select(put(jnp.asarray(keep)), eps_acc, eps_b) if keep.any() else eps_b
            states, eps_b = new_states, new_eps  # together: an interrupt leaves both consistent
            dk[done], evals[done], removed[done], mid[done] = rba.position.dk0, 0, 0, False
            for p in np.flatnonzero(done):
                last[p] = None
            report()
        save(force=True)
    except KeyboardInterrupt:
        save(force=True)  # states and eps_b are always assigned together: a consistent picture
        now = time.perf_counter()
        final_status = [Status.INTERRUPTED if rba.terminate(s, now) is Status.RUNNING else rba.terminate(s, now)
                        for s in states]
    eps_np = jax.device_get(eps_b)
    return [s._replace(eps=jax.tree.map(jnp.asarray, unstack(eps_np, p, n_real[p])), status=st)
            for p, (s, st) in enumerate(zip(states, final_status))]
