"""Many problems at once: the rubber band (Alg. 1) over a leading problem axis.

A research sweep (:mod:`jaxseq._sweep`) or a set of restarts runs ``P`` problems that
share their static settings (robot, IK config, objective, Stage-2 settings) and differ
in traced arrays only: windows, tool length, instance, start.  They are stacked along
a leading axis and every Stage-1 step of all of them is ONE jitted call: the
single-problem :func:`jaxseq._position.position_probes` under ``jax.vmap``, so Stage
1/2/3 have one implementation.

The Python loop makes one Stage-1 halving round of every running problem per batched
call; problem ``p`` works on its OWN task ``iteration_p mod n_p`` with its own ``dk``
and stall memory, and decides with the same :func:`jaxseq._position.decide` as
:func:`jaxseq._position.optimize_position`.  A problem that has decided books its
iteration with the same :meth:`jaxseq.RubberBand.advance` (exact recheck, convergence)
and, unless :meth:`jaxseq.RubberBand.terminate` stops it, starts its next iteration in
the next call, without waiting for the others' halving.  So each problem's sequence of
tasks, decisions and results is the one it gets alone through
:meth:`jaxseq.RubberBand.run` (up to the rounding of a batched reduction); problems
only drift apart in how many iterations they have done at a given moment.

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

from ._entry_points import EntryPoints, ProblemArrays
from ._position import ACCEPT, ROLLBACK, accept_probe, decide, position_probes, probe_evaluations
from ._rubber_band import RBAState, RubberBand, Status, _costs

AXIS = "problems"


# ----------------------------------------------------------------------------- stacking

def _repeat_last(x, n: int, axis: int = 0):
    """``x`` padded to length ``n`` along ``axis`` by repeating its last slice."""
    extra = n - x.shape[axis]
    if extra <= 0:
        return x
    last = jax.lax.slice_in_dim(x, x.shape[axis] - 1, x.shape[axis], axis=axis)
    return jnp.concatenate([x, jnp.repeat(last, extra, axis=axis)], axis=axis)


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

@functools.partial(jax.jit, static_argnames=("robot", "ik_config", "objective", "orientation"))
def batched_position_probes(robot, ik_config, objective, orientation, prob: ProblemArrays, eps: EntryPoints,
                            i, dk):
    """:func:`position_probes` of every problem: ``prob``/``eps`` ``(P, ...)``, ``i (P,)``
    int32, ``dk (P,)``; returns Probes with a leading ``P``.  Static as there."""
    one = functools.partial(position_probes, robot, ik_config, objective, orientation)
    return jax.vmap(one)(prob, eps, i, dk)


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

def compile_batch(robot, rba: RubberBand, probs: Sequence[ProblemArrays], eps0: Sequence[EntryPoints],
                  devices=None) -> float:
    """Compile :func:`run_batch`'s kernels for these problems' stacked shapes, apart from
    the run; returns the seconds spent (one warm-up step, cost and accept calls, minus a
    second, compiled step).  A later :func:`run_batch` on the same shapes and devices
    then starts compiled."""
    devices = list(jax.devices() if devices is None else devices)
    put = _placer(devices)
    prob_b, eps_b = put(stack_problems(probs, [jax.tree.map(jnp.asarray, e) for e in eps0], len(devices)))
    P = eps_b.k.shape[0]
    step = functools.partial(batched_position_probes, robot, rba.ik, rba.objective, rba.orientation)
    i = put(jnp.zeros(P, jnp.int32))
    dk = put(jnp.full(P, 0.5, eps_b.k.dtype))
    mask = put(jnp.zeros(P, bool))

    def once():
        probes = step(prob_b, eps_b, i, dk)
        eps = _accept_masked(eps_b, i, probes, put(jnp.zeros(P, jnp.int32)), mask)
        return jax.block_until_ready((probes, batched_costs(rba.objective, prob_b, _select(mask, eps, eps_b))))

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
              checkpoint_every_s: float = 0.0) -> list:
    """Run Alg. 1 on every problem at once; returns one final :class:`RBAState` per problem.

    ``probs``/``eps0``: one problem (tour order) and its start per entry, any task
    counts.  Static settings come from ``rba`` (one objective, IK config, ... for all).
    ``callback(states)`` runs after the initial evaluation and after every batched
    round in which some problem finished an iteration, with the per-problem states
    (``eps=None``); ``checkpoint(snapshot)`` (a :class:`BatchSnapshot`: booked
    iterations only) runs just before it, at most every ``checkpoint_every_s`` seconds,
    and once more when the batch ends or is interrupted.  To resume, pass a snapshot's
    ``eps`` as ``eps0``, its ``states`` and ``elapsed_s``.  ``devices``: default
    ``jax.devices()``, the problem axis is sharded over them.

    Per problem the stopping rules of ``rba`` apply as alone (``max_iterations``,
    ``rel_tol`` -> CONVERGED, ``max_time_s`` counted from the batch's start).  Ctrl-C
    (or a ``KeyboardInterrupt`` from a callback) returns the states of the last
    booked iterations, the running ones marked INTERRUPTED; a resumed run redoes only
    the iterations that were under way (Stage 1 of an iteration depends on the booked
    state only, so they end the same).
    """
    devices = list(jax.devices() if devices is None else devices)
    put = _placer(devices)
    P = len(probs)
    if P == 0 or len(eps0) != P:
        raise ValueError(f"run_batch: {P} problems and {len(eps0)} starts")
    n_real = [int(p.n_tasks) for p in probs]
    prob_b, eps_b = put(stack_problems(probs, [jax.tree.map(jnp.asarray, e) for e in eps0], len(devices)))
    step = functools.partial(batched_position_probes, robot, rba.ik, rba.objective, rba.orientation)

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

    # Stage 1 of every problem, one halving round per batched call.  A problem that has
    # decided books its iteration and starts its next one in the next call: nobody
    # waits for the slowest problem's halving (measured on 64 cells of test B: the
    # slowest took 2-4x the mean number of rounds).
    P_pad = int(eps_b.k.shape[0])
    dk = np.full(P_pad, rba.position.dk0, np.float64)
    last = [None] * P_pad
    evals = np.zeros(P_pad, np.int64)
    mid = np.zeros(P_pad, bool)  # inside an iteration: Stage 1 has not decided yet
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
            mid |= active
            i = np.array([s.iteration % n for s, n in zip(states, n_real)] + [0] * (P_pad - P), np.int32)
            i_arr = put(jnp.asarray(i))
            probes = step(prob_b, eps_b, i_arr, put(jnp.asarray(dk, eps_b.k.dtype)))
            costs, iters = jax.device_get((probes.result.choice.cost, probes.result.iterations))
            accept = np.zeros(P_pad, bool)
            done = np.zeros(P_pad, bool)
            j_arr = np.zeros(P_pad, np.int32)
            for p in np.flatnonzero(active):
                evals[p] += probe_evaluations(iters[p])
                action, j, dk[p], last[p] = decide(costs[p], states[p].cost, last[p], dk[p], rba.position)
                accept[p], j_arr[p], done[p] = action == ACCEPT, j, action in (ACCEPT, ROLLBACK)
            if not done.any():
                continue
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
                                            int(evals[p]), wall)
                keep[p] = new_states[p].history[-1].improved
            new_eps = _select(put(jnp.asarray(keep)), eps_acc, eps_b) if keep.any() else eps_b
            states, eps_b = new_states, new_eps  # together: an interrupt leaves both consistent
            dk[done], evals[done], mid[done] = rba.position.dk0, 0, False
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
