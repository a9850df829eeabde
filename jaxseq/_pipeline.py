"""The rubber band's start for each pipeline (:func:`start`), shared by ``optimize`` and the sweeps.

Pipeline ``paper`` (DESIGN.md §2, the setting of Table I): order and Cartesian entry
points by CIH + 2-opt on T-space over contour points, orientations at the window
middles, configurations by the exact closed layered DP over every IK solution
(:func:`jaxseq._initial.initial_solution`), then Alg. 1-4 on the pure metric.

Pipeline ``jaxseq``: the same order, then the exact best closed tour over a grid of entry
points (:func:`jaxseq._global.global_initial_solution`), the rubber band on the time
objective with a C-space tie-breaker (``cspace_weight``, default 0.01 s/rad in this
pipeline) and the orientation search started at the current orientation, then the joint
gradient polish with batched restarts (:mod:`jaxseq._polish`), alternated with one
rubber-band sweep (Stage 3 may find a better branch at the polished entry points) while
either gains, at most ``polish_rounds`` times (:func:`jaxseq.optimize`).  Keys not set
take the pipeline's defaults (:data:`jaxseq._settings.PIPELINE_DEFAULTS`).
"""

from __future__ import annotations

import time
from typing import NamedTuple, Optional

import jax
import numpy as np

from ._entry_points import EntryPoints, ProblemArrays
from ._initial import initial_solution
from ._objective import exact_metrics
from ._phases import Phases
from ._problem import Problem
from ._rubber_band import RubberBand
from ._settings import CollisionSettings, OptimizerSettings


class Start(NamedTuple):
    """The rubber band's starting point (:func:`start`)."""

    order: np.ndarray  # (n,) task indices in tour order
    prob: ProblemArrays
    eps0: EntryPoints
    seconds: float  # wall time of the whole start, compile included
    paper_initial: Optional[dict]  # exact metrics of the paper's initial solution when the grid DP replaced it
    removed: int  # colliding joint vectors the initial DP's check removed
    deviations: tuple = ()  # StartDeviation of every task the paper start moved off its window middle


def start(robot, problem: Problem, rba: RubberBand, settings: OptimizerSettings,
          collision: Optional[CollisionSettings] = None, phases: Optional[Phases] = None) -> Start:
    """The rubber band's start for ``settings.pipeline`` (``collision``: the validity
    check's settings, None or disabled for none; ``phases``: times the initial solution
    and the grid DP apart, :mod:`jaxseq._phases`)."""
    from ._feasibility import check_home

    phases = phases if phases is not None else Phases()
    t0 = time.perf_counter()
    coll = collision if collision is not None and collision.enabled else None
    check_home(robot, problem, coll)  # before any optimisation: the tour starts and ends there
    with phases("initial solution", "(CIH + 2-opt, IK, DP over configurations; compile included)"):
        init = initial_solution(robot, problem, rba, settings.samples_per_contour, coll, settings.grid_ik_chunk)
        prob, eps0 = init.prob, init.eps
        jax.block_until_ready(eps0)
    paper_metrics = None
    if settings.pipeline == "jaxseq":
        from ._global import global_initial_solution

        g = settings.grid()
        with phases("grid DP", f"(best closed tour over {g.n_k} x {g.n_a} x {g.n_b} x {g.n_c} entry points "
                               "per task; compile included)"):
            paper_metrics = dict(zip(("tspace", "cspace", "time"), (float(x) for x in exact_metrics(prob, eps0))))
            eps0 = global_initial_solution(robot, prob, eps0, rba.objective, rba.ik, g)
            jax.block_until_ready(eps0)
    return Start(init.order, prob, eps0, time.perf_counter() - t0, paper_metrics, init.removed, init.deviations)
