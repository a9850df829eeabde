"""A finished run: :class:`Result`, the one record ``jaxseq run``, ``optimize`` and a sweep's cells return."""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from ._entry_points import EntryPoints, ProblemArrays
from ._objective import Objective
from ._problem import Problem
from ._rubber_band import RBAState, Status
from ._settings import CollisionSettings


@dataclasses.dataclass
class Result:
    """A finished run.  Entry points are in tour order; ``order[i]`` is the task index."""

    problem: Problem
    objective: Objective
    order: np.ndarray  # (n,) task indices in tour order
    prob: ProblemArrays  # tour order
    initial_eps: EntryPoints
    final_eps: EntryPoints
    initial: dict  # {tspace, cspace, time}
    final: dict
    history: tuple
    status: Status
    iterations: int
    wall_time_s: float  # the rubber band's loop, compile excluded
    compile_time_s: float  # the Stage-1 step's XLA compilation
    init_time_s: float  # CIH + IK + DP of the initial solution, compile included
    evaluations: int  # Stage-3 probes evaluated
    pipeline: str = "paper"
    polish: tuple = ()  # jaxseq._polish.PolishInfo of every polish round
    polish_time_s: float = 0.0  # wall of the polish rounds, compile excluded (also in wall_time_s)
    paper_initial: Optional[dict] = None  # jaxseq pipeline: metrics of the paper's initial solution
    collision: CollisionSettings = CollisionSettings()
    removed_initial: int = 0  # colliding joint vectors the initial DP's check removed (variants included)
    removed_stage3: int = 0  # colliding joint vectors removed over every Stage-3 probe
    start_deviations: tuple = ()  # StartDeviation: tasks the paper start moved off the window middle
    engine: str = "jax"  # the rubber band's: "jax", or "reference" (jaxseq run --reference)
    rba_iterations: int = 0  # iterations of the rubber band itself; ``iterations`` adds the polish sweeps'
    phases: tuple = ()  # ((name, s), ...): jaxseq._phases wall-clock phases of this run, one clock

    @classmethod
    def of_run(cls, problem: Problem, objective: Objective, order, prob: ProblemArrays, initial_eps: EntryPoints,
               state: RBAState, **info) -> "Result":
        """The result of a rubber-band run whose final :class:`RBAState` is ``state`` (its
        ``eps`` the final entry points, its history from the initial solution on): the one
        place where a run becomes a :class:`Result`, for ``jaxseq run`` and a sweep's cells.
        ``info``: the remaining fields (pipeline, times, polish, collision, counts)."""
        hist = state.history
        return cls(problem=problem, objective=objective, order=np.asarray(order), prob=prob,
                   initial_eps=initial_eps, final_eps=state.eps, initial=_metrics_dict(hist[0]),
                   final=_metrics_dict(hist[-1]), history=hist, status=state.status, iterations=state.iteration,
                   wall_time_s=hist[-1].wall_s, evaluations=state.evaluations, removed_stage3=state.removed,
                   **{"compile_time_s": 0.0, "init_time_s": 0.0, **info})

    @property
    def task_names(self) -> list:
        return [self.problem.task_names[t] for t in self.order]


def _metrics_dict(row) -> dict:
    return {"tspace": row.tspace, "cspace": row.cspace, "time": row.time}
