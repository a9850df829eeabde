"""Stage 1 (paper Alg. 2, OptimizePosition): pattern search on the entry parameter ``k``.

One step tries ``k - dk`` and ``k + dk``; each probe runs a whole Stage 2 search from
its start orientation.  Both probes, with their nested Stage 2 and Stage 3 work, are
traceable pieces here (:func:`start_probes`: the probes' IK discovery,
:func:`probes_step`: one iteration of their Stage 2), which :mod:`jaxseq._batch` vmaps
over problems and jits; a single run is a batch of one.  Stage 3 runs the probes of a
step together, natively batched over them.  The decision after a step is host Python
(:func:`decide`): accept the better probe as soon as one beats the current cost, else
halve ``dk``; when the probes' costs stop changing (or ``dk`` falls below ``dk_min``)
roll back to the entry point we started from.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._configuration import optimize_configuration
from ._entry_points import EntryPoints, Neighbours, ProblemArrays, neighbours, replace_entry
from ._objective import IMPROVE_RTOL, improves
from ._orientation import OrientationResult, OrientationSettings, OrientationState, orientation_init, orientation_step


class PositionSettings(NamedTuple):
    """Static hyper-parameters of Stage 1."""

    dk0: float = 0.25  # initial step, a fraction of the contour, in (0, 1]
    dk_min: float = 1e-4  # give up below this step
    # "no changes in cost_k-dk, cost_k+dk between iterations", relative to the current cost
    # (at least 1): changes below the rounding tolerance of a gain are no changes
    stall_rtol: float = IMPROVE_RTOL


class Probes(NamedTuple):
    """The two Stage-1 probes ``k - dk`` and ``k + dk`` (leading axis 2)."""

    k: jax.Array  # (2,)
    result: OrientationResult  # choice (2, ...), abc (2, 3), iterations (2,)


def probe_setup(objective, prob: ProblemArrays, eps: EntryPoints, i):
    """What both probes of entry point ``i`` share: ``(nbrs, window (3, 2) rad)``.  Traceable;
    computed once per Stage-1 step, outside Stage 2's loop.  ``objective``: an
    :class:`~jaxseq._objective.Objective` or its :class:`~jaxseq._objective.ObjectiveArrays`."""
    return neighbours(prob, eps, i, objective.pair_cost(prob)), prob.tasks.window[i]


def start_angles(window, abc, middle_start):
    """Stage 2's start ``(3,)`` rad: the middle of ``window (3, 2)`` where ``middle_start``
    (``OrientationSettings.start == "middle"``, a bool, traced or not), else the current ``abc (3,)``."""
    return jnp.where(middle_start, 0.5 * (window[:, 0] + window[:, 1]), abc)


def _stage3(robot, ik_config, objective, prob: ProblemArrays, nbrs: Neighbours, i):
    """``stage3(k, abc, warm) -> Choice`` of entry point ``i``, batched over the probes as
    :func:`optimize_configuration`."""
    pair = objective.pair_cost(prob)
    return lambda k, abc, warm: optimize_configuration(robot, ik_config, pair, prob, nbrs, i, k, abc, warm)


def start_probes(robot, ik_config, objective, middle_start, prob: ProblemArrays, eps: EntryPoints, i, dk):
    """The two probes ``k_i -+ dk`` before their Stage 2: ``(ks (2,), OrientationState (2, ...))``,
    from the start angles of :func:`start_angles`.

    The start orientation gets a full IK discovery (k moved, the branches may differ):
    the expensive part of a Stage-1 step.  Traceable; ``i``, ``dk`` traced.
    """
    nbrs, window = probe_setup(objective, prob, eps, i)
    abc0 = start_angles(window, eps.abc[i], middle_start)
    ks = jnp.mod(eps.k[i] + jnp.stack([-dk, dk]), 1.0)
    choice = _stage3(robot, ik_config, objective, prob, nbrs, i)(ks, jnp.broadcast_to(abc0, (2, 3)), None)
    return ks, jax.vmap(orientation_init, in_axes=(0, None, None))(choice, abc0, window)


def probes_step(robot, ik_config, objective, orientation: OrientationSettings, prob: ProblemArrays,
                nbrs: Neighbours, window, i, ks, state: OrientationState) -> OrientationState:
    """One Stage-2 iteration of both probes ``ks (2,)`` (``state (2, ...)``; ``nbrs``,
    ``window`` from :func:`probe_setup`): their twelve Stage-3 probes in one batched call.
    Traceable; :mod:`jaxseq._batch` iterates it with
    :func:`jaxseq._orientation.orientation_run`, the loop outside its ``vmap`` over problems."""
    stage3 = _stage3(robot, ik_config, objective, prob, nbrs, i)
    return orientation_step(lambda abc, warm: stage3(ks[:, None], abc, warm), state, window, orientation)


def accept_probe(eps: EntryPoints, i, probes: Probes, j) -> EntryPoints:
    """``eps`` with entry point ``i`` replaced by probe ``j`` (0: ``k - dk``, 1: ``k + dk``);
    ``i``, ``j`` traced.  Traceable; vmapped over problems by :mod:`jaxseq._batch`."""
    ch, abc = probes.result.choice, probes.result.abc
    return replace_entry(eps, i, probes.k[j], abc[j], ch.q[j], ch.p[j], ch.branches[j], ch.branch_valid[j])


ACCEPT, ROLLBACK, CONTINUE = "accept", "rollback", "continue"


def probe_evaluations(iterations) -> int:
    """Stage-3 probes behind one Stage-1 step: two starts plus six per Stage-2 iteration."""
    return int(2 + 6 * iterations.sum())


def decide(costs, cost_cur: float, last, dk: float, settings: PositionSettings):
    """One decision of Alg. 2 after the probes ``k -+ dk`` cost ``costs`` (2 floats).

    Returns ``(action, j, dk, last)``: ``ACCEPT`` probe ``j`` (it :func:`improves` on
    ``cost_cur``), ``ROLLBACK`` (the probes' costs stopped changing, or ``dk`` fell below
    ``dk_min``: the entry point stays), or ``CONTINUE`` with the halved ``dk``,
    remembering these costs as ``last`` for the stall test.  ``j``: the better probe,
    ``k + dk`` only if it improves on ``k - dk`` (near-ties go to ``k - dk``, as in
    :func:`jaxseq._objective.best_index`).  Every problem, alone or in a batch, decides
    here (:func:`jaxseq._batch.run_batch`).
    """
    costs = [float(c) for c in costs]
    j = 1 if improves(costs[1], costs[0]) else 0
    if improves(costs[j], cost_cur):
        return ACCEPT, j, dk, last
    dk *= 0.5
    scale = settings.stall_rtol * max(abs(cost_cur), 1.0)
    stalled = last is not None and all(abs(a - b) <= scale or (a == b) for a, b in zip(costs, last))
    if stalled or dk < settings.dk_min:
        return ROLLBACK, j, dk, last
    return CONTINUE, j, dk, costs
