"""Alg. 1 (RBA main loop): the rubber-band sweep over the tasks, a plain Python loop.

``for i in 1..n``, repeated until a stopping rule holds, improves one entry point at
a time (Stage 1 → 2 → 3) while the others stay fixed.  One *iteration* is one task,
as in the paper's Fig. 4.  The loop is Python on purpose: a user can stop it, log,
checkpoint and watch it; all the work inside an iteration is jit-compiled and reused
across tasks and iterations.

The optimiser is a frozen object of hyper-parameters (:class:`RubberBand`) with a
separate per-problem state (:class:`RBAState`): ``init_from_row`` (the state before the
first iteration), ``advance`` (book one iteration: the rule of record) and
``terminate`` (the stopping rules).  :meth:`RubberBand.run` drives one problem as a
batch of one through :func:`jaxseq._batch.run_batch`, the one host driver of the
per-problem decisions: a problem ends where it ends whatever batch it is in.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import time
from typing import Callable, NamedTuple, Optional

from . import _ik
from ._entry_points import EntryPoints, ProblemArrays
from ._objective import Objective, improves
from ._orientation import OrientationSettings
from ._position import PositionSettings


class Status(enum.Enum):
    RUNNING = "running"
    MAX_ITERATIONS = "max_iterations"
    TIME_LIMIT = "time_limit"
    CONVERGED = "converged"  # a whole sweep improved less than rel_tol
    INTERRUPTED = "interrupted"  # Ctrl-C: the best solution so far is kept


class HistoryRow(NamedTuple):
    iteration: int  # 0 = the initial solution
    task: int  # tour position optimised in this iteration (-1: the initial row, -2: after a gradient polish)
    objective: float
    tspace: float
    cspace: float
    time: float
    wall_s: float  # since the start of the loop
    improved: bool


class RBAState(NamedTuple):
    eps: EntryPoints
    cost: float  # objective of eps
    iteration: int
    sweep_start_cost: float  # cost at the start of the current sweep over the tasks
    t_start: float
    history: tuple  # of HistoryRow
    evaluations: int  # Stage-3 probes evaluated so far
    status: Status
    removed: int = 0  # colliding candidate joint vectors Stage 3 removed so far


@dataclasses.dataclass(frozen=True)
class RubberBand:
    """Hyper-parameters of the rubber-band optimiser (all static)."""

    objective: Objective = Objective()
    ik: _ik.IKConfig = _ik.IKConfig()
    orientation: OrientationSettings = OrientationSettings()
    position: PositionSettings = PositionSettings()
    max_iterations: int = 100
    max_time_s: float = math.inf
    rel_tol: float = 0.0  # stop when a full sweep improves the cost by less than this fraction

    @staticmethod
    def init_from_row(eps, row: HistoryRow, t_start: float) -> RBAState:
        """The state before the first iteration, whose exact costs are ``row``."""
        return RBAState(eps, row.objective, 0, row.objective, t_start, (row,), 0, Status.RUNNING)

    def advance(self, state: RBAState, n: int, i: int, costs_new, improved: bool, evaluations: int, wall: float,
                removed: int = 0) -> RBAState:
        """Book one finished iteration on task ``i`` of ``n``: the rule of record.

        ``improved``: Stage 1 accepted a probe; ``costs_new``: the exact recomputed
        ``(objective, tspace, cspace, time)`` of the tour with it (only read when
        ``improved``).  An
        accepted step whose exact cost does not :func:`~jaxseq._objective.improves` on
        the cost of record is reverted: Stage 1 saw a gain within the rounding of the
        tour sum, and the cost of record never rises.  The new state's last history row
        tells whether the step was kept (``improved``); the caller keeps the entry points
        (:func:`jaxseq._batch.run_batch` holds them stacked; ``state.eps`` is untouched).
        ``evaluations`` / ``removed``: Stage-3 probes and colliding joint vectors of it.
        """
        it = state.iteration + 1
        if improved and self.objective.temperature > 0:
            # a lower surrogate cost must not buy a higher exact one
            improved = (self.objective.exact_value(*(float(x) for x in costs_new[1:4]))
                        <= self.objective.exact_value(*state.history[-1][3:6]))
        if improved and improves(float(costs_new[0]), state.cost):
            c = [float(x) for x in costs_new]
            row = HistoryRow(it, i, c[0], c[1], c[2], c[3], wall, True)
        else:  # the old tour: its exact costs are the last row's
            row = state.history[-1]._replace(iteration=it, task=i, wall_s=wall, improved=False)
        cost = row.objective
        sweep_start = state.sweep_start_cost
        status = state.status
        if it % n == 0:
            if self.rel_tol > 0 and sweep_start - cost <= self.rel_tol * abs(sweep_start):
                status = Status.CONVERGED
            sweep_start = cost
        return state._replace(cost=cost, iteration=it, sweep_start_cost=sweep_start,
                              history=state.history + (row,), evaluations=state.evaluations + evaluations,
                              status=status, removed=state.removed + removed)

    def terminate(self, state: RBAState, now: Optional[float] = None) -> Status:
        if state.status is not Status.RUNNING:
            return state.status
        if state.iteration >= self.max_iterations:
            return Status.MAX_ITERATIONS
        if (time.perf_counter() if now is None else now) - state.t_start >= self.max_time_s:
            return Status.TIME_LIMIT
        return Status.RUNNING

    def run(self, robot, prob: ProblemArrays, eps: EntryPoints, callback: Optional[Callable] = None) -> RBAState:
        """Iterate until a stopping rule holds.  Ctrl-C returns the best state so far.

        A batch of one (:func:`jaxseq._batch.run_batch`): the decisions, the kernels and
        their shapes per problem are the batch's.  ``callback(state)`` runs once on the
        initial state and after every iteration (``state.eps`` is None there).
        """
        import jax

        from ._batch import run_batch  # _batch builds on this module

        cb = None if callback is None else (lambda states: callback(states[0]))
        # one problem on one device: the batch axis is padded to the device count
        return run_batch(robot, self, [prob], [eps], callback=cb, devices=jax.devices()[:1])[0]
