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
    task: int  # tour position optimised in this iteration (-1 for the initial row)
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
        return RBAState(eps, row.objective, 0, row.objective, time.perf_counter(), (row,), 0, Status.RUNNING)

    def step(self, robot, prob: ProblemArrays, state: RBAState, step_fn: Optional[Callable] = None) -> RBAState:
        """One iteration: Stage 1 on tour position ``iteration mod n``."""
        n = int(state.eps.k.shape[0])
        i = state.iteration % n
        out = optimize_position(step_fn or self.step_fn(robot), prob, state.eps, i, state.cost, self.position)
        it = state.iteration + 1
        wall = time.perf_counter() - state.t_start
        row = self._row(prob, out.eps, it, i, wall, out.improved)
        if out.improved and not row.objective < state.cost:
            # Stage 1 saw a gain below the rounding of the tour sum: keep the old tour,
            # so the cost of record (an exact recomputation) never increases
            out = out._replace(eps=state.eps, improved=False)
            row = self._row(prob, state.eps, it, i, wall, False)
        cost = row.objective
        sweep_start = state.sweep_start_cost
        status = state.status
        if it % n == 0:
            if self.rel_tol > 0 and sweep_start - cost <= self.rel_tol * abs(sweep_start):
                status = Status.CONVERGED
            sweep_start = cost
        return state._replace(eps=out.eps, cost=cost, iteration=it, sweep_start_cost=sweep_start,
                              history=state.history + (row,), evaluations=state.evaluations + out.evaluations,
                              status=status, removed=state.removed + out.removed)

    def terminate(self, state: RBAState) -> Status:
        if state.status is not Status.RUNNING:
            return state.status
        if state.iteration >= self.max_iterations:
            return Status.MAX_ITERATIONS
        if time.perf_counter() - state.t_start >= self.max_time_s:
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
