"""Alg. 1 (RBA main loop): the rubber-band sweep over the tasks, a plain Python loop.

``for i in 1..n``, repeated until a stopping rule holds, improves one entry point at
a time (Stage 1 → 2 → 3) while the others stay fixed.  One *iteration* is one task,
as in the paper's Fig. 4.  The loop is Python on purpose: a user can stop it, log,
checkpoint and watch it; all the work inside an iteration is jit-compiled and reused
across tasks and iterations.

The optimiser is a frozen object of hyper-parameters (:class:`RubberBand`) with a
separate state (:class:`RBAState`): ``init / step / terminate``, and ``run`` for all.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import time
from typing import Callable, NamedTuple, Optional

import jax

from . import _ik
from ._entry_points import EntryPoints, ProblemArrays, tour_cost
from ._objective import Objective, tour_metrics
from ._orientation import OrientationSettings
from ._position import PositionSettings, optimize_position, position_probes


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


@functools.partial(jax.jit, static_argnames=("objective",))
def _costs(objective, prob, eps):
    return (tour_cost(prob, eps, objective.pair_cost(prob)), *tour_metrics(prob, eps))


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

    def step_fn(self, robot) -> Callable:
        """The jitted Stage-1 step ``(prob, eps, i, dk) -> Probes`` shared by every task."""
        return functools.partial(position_probes, robot, self.ik, self.objective, self.orientation)

    def _row(self, prob, eps, iteration, task, wall, improved) -> HistoryRow:
        c = [float(x) for x in _costs(self.objective, prob, eps)]
        return HistoryRow(iteration, task, c[0], c[1], c[2], c[3], wall, improved)

    def init(self, prob: ProblemArrays, eps: EntryPoints) -> RBAState:
        row = self._row(prob, eps, 0, -1, 0.0, False)
        return self.init_from_row(eps, row, time.perf_counter())

    @staticmethod
    def init_from_row(eps, row: HistoryRow, t_start: float) -> RBAState:
        """The state before the first iteration, whose exact costs are ``row``."""
        return RBAState(eps, row.objective, 0, row.objective, t_start, (row,), 0, Status.RUNNING)

    def advance(self, state: RBAState, n: int, i: int, eps_new, costs_new, improved: bool,
                evaluations: int, wall: float, removed: int = 0) -> RBAState:
        """Book one finished iteration on task ``i`` of ``n``: the rule of record.

        ``eps_new`` is Stage 1's result, ``costs_new`` its exact recomputed
        ``(objective, tspace, cspace, time)`` (only read when ``improved``).  An
        accepted step whose exact cost is not strictly lower is reverted: Stage 1 saw a
        gain below the rounding of the tour sum, and the cost of record never rises.
        The new state's last history row tells whether ``eps_new`` was kept
        (``improved``).  Shared by :meth:`step` and :func:`jaxseq._batch.run_batch`
        (which passes ``eps=None`` and keeps the entry points stacked itself).
        ``evaluations`` / ``removed``: Stage-3 probes and colliding joint vectors of it.
        """
        it = state.iteration + 1
        if improved and self.objective.temperature > 0:
            # a lower surrogate cost must not buy a higher exact one
            improved = (self.objective.exact_value(*(float(x) for x in costs_new[1:4]))
                        <= self.objective.exact_value(*state.history[-1][3:6]))
        if improved and float(costs_new[0]) < state.cost:
            c = [float(x) for x in costs_new]
            row = HistoryRow(it, i, c[0], c[1], c[2], c[3], wall, True)
            eps = eps_new
        else:  # the old tour: its exact costs are the last row's
            row = state.history[-1]._replace(iteration=it, task=i, wall_s=wall, improved=False)
            eps = state.eps
        cost = row.objective
        sweep_start = state.sweep_start_cost
        status = state.status
        if it % n == 0:
            if self.rel_tol > 0 and sweep_start - cost <= self.rel_tol * abs(sweep_start):
                status = Status.CONVERGED
            sweep_start = cost
        return state._replace(eps=eps, cost=cost, iteration=it, sweep_start_cost=sweep_start,
                              history=state.history + (row,), evaluations=state.evaluations + evaluations,
                              status=status, removed=state.removed + removed)

    def step(self, robot, prob: ProblemArrays, state: RBAState, step_fn: Optional[Callable] = None) -> RBAState:
        """One iteration: Stage 1 on tour position ``iteration mod n``."""
        n = int(prob.n_tasks)
        i = state.iteration % n
        out = optimize_position(step_fn or self.step_fn(robot), prob, state.eps, i, state.cost, self.position)
        wall = time.perf_counter() - state.t_start
        costs = _costs(self.objective, prob, out.eps) if out.improved else None
        return self.advance(state, n, i, out.eps, costs, out.improved, out.evaluations, wall, out.removed)

    def terminate(self, state: RBAState, now: Optional[float] = None) -> Status:
        if state.status is not Status.RUNNING:
            return state.status
        if state.iteration >= self.max_iterations:
            return Status.MAX_ITERATIONS
        if (time.perf_counter() if now is None else now) - state.t_start >= self.max_time_s:
            return Status.TIME_LIMIT
        return Status.RUNNING

    def run(self, robot, prob: ProblemArrays, eps: EntryPoints, callback: Optional[Callable] = None,
            step_fn: Optional[Callable] = None) -> RBAState:
        """Iterate until a stopping rule holds.  Ctrl-C returns the best state so far.

        ``callback(state)`` runs once on the initial state and after every iteration.

        ``step_fn``: the Stage-1 step, e.g. from
        :func:`jaxseq._position.compiled_position_probes`; default :meth:`step_fn`.
        """
        state = self.init(prob, eps)
        step_fn = step_fn or self.step_fn(robot)
        if callback is not None:
            callback(state)  # iteration 0: the initial solution
        try:
            while (status := self.terminate(state)) is Status.RUNNING:
                state = self.step(robot, prob, state, step_fn)
                if callback is not None:
                    callback(state)
        except KeyboardInterrupt:
            status = Status.INTERRUPTED
        return state._replace(status=status)
