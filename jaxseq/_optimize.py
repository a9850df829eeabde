"""``jaxseq.optimize(problem, config)``: the pipeline's start, then the rubber band, then
(``jaxseq`` pipeline) the polish alternated with rubber-band sweeps.

Orchestration only: the start is :func:`jaxseq._pipeline.start` (the pipelines are
described there), the rubber band :class:`jaxseq.RubberBand` (a batch of one,
:mod:`jaxseq._batch`), the polish :func:`jaxseq.polish`; the run becomes a
:class:`jaxseq.Result` in :meth:`Result.of_run`.
"""

from __future__ import annotations

import contextlib
import dataclasses
from typing import Callable, Optional

from ._buckets import bucket, pad_to_bucket, with_rows
from ._objective import improves
from ._phases import Phases
from ._pipeline import start
from ._precompile import Helper, compile_rubber_band
from ._problem import Problem
from ._result import Result
from ._rubber_band import RBAState, RubberBand, Status
from ._settings import CollisionSettings, OptimizerSettings


def _resolve(config, robot, rba, settings, collision):
    """The run's robot, settings, rubber band and collision settings: those given, else
    ``config``'s (an experiment file, :class:`jaxseq.Config`), else the defaults."""
    if robot is None:
        if config is not None:
            robot = config.load_robot()
        else:
            from ._robot import load_robot

            robot = load_robot()
    if settings is None:
        settings = config.settings() if config is not None else OptimizerSettings()
    if rba is None:
        if config is None:
            raise ValueError("optimize: give a config or an explicit RubberBand")
        rba = config.rubber_band(settings)
    if collision is None:
        collision = config.collision if config is not None else CollisionSettings()
    return robot, settings, rba, collision


def optimize(problem: Problem, config=None, *, robot=None, rba: Optional[RubberBand] = None,
             settings: Optional[OptimizerSettings] = None, callback: Optional[Callable[[RBAState], None]] = None,
             collision: Optional[CollisionSettings] = None, phases: Optional[Phases] = None,
             precompile: bool = False) -> Result:
    """Run the pipeline on ``problem``.

    Hyper-parameters come from ``config`` (a loaded experiment file,
    :func:`jaxseq.load_config`) unless ``rba`` / ``settings`` / ``collision`` are given
    (``collision`` default: ``config.collision``, else :class:`~jaxseq.CollisionSettings`
    defaults).  ``callback(state)`` is called after every iteration of the rubber band
    (not of the sweeps after a polish).  ``phases``: a :class:`~jaxseq._phases.Phases`
    that times (and, when it prints, announces) each phase; the result's
    :attr:`Result.phases` holds them either way.  ``precompile``: a helper process compiles
    the rubber band's kernels while the start is computed, when the store lacks them
    (:mod:`jaxseq._precompile`; ``jaxseq run`` does this).
    """
    phases = phases if phases is not None else Phases()
    first_phase = len(phases.parts)  # a shared Phases (``--compare``) holds the other run's phases too
    robot, settings, rba, collision = _resolve(config, robot, rba, settings, collision)
    iterate = rba.max_iterations > 0
    timed = phases if iterate else lambda *a: contextlib.nullcontext()  # `jaxseq init`: no such phases
    helper = None
    if precompile and Helper.possible(rba):
        with phases("precompile", "(the rubber band's kernels: loaded if stored, else compiled by a helper "
                                  "process meanwhile)"):
            helper = Helper.start(robot, problem, rba, collision)
    compile_time = 0.0
    try:
        st = start(robot, problem, rba, settings, collision, phases)
        order, prob, eps0 = st.order, st.prob, st.eps0
        n = len(order)
        with timed("compile", "(the rubber band's Stage-1 step and metrics; XLA" +
                   ("; waits for the helper's)" if helper is not None else ")")):
            # the rubber band runs on the task count rounded up to a bucket, so its kernels are
            # shared by instances of other sizes (jaxseq._buckets); padded tasks weigh zero
            prob_b, eps0_b = pad_to_bucket(prob, eps0)
            # a single run is a batch of one (RubberBand.run): its kernels compiled outside the timed
            # loop; a kernel the helper is compiling is left for last, then loaded (jaxseq._aot.call_all)
            if iterate:
                compile_time = compile_rubber_band(robot, rba, prob_b, eps0_b)
    finally:
        if helper is not None:
            helper.close()

    with timed("rubber band", _iterations_detail(rba.max_iterations)):
        run_state = rba.run(robot, prob_b, eps0_b, callback=callback)
    final = run_state._replace(eps=with_rows(run_state.eps, n))  # on the host: no kernel per task count
    polish_infos = ()
    if settings.polish and iterate and final.status not in (Status.INTERRUPTED, Status.TIME_LIMIT):
        final, polish_infos = _polish_rounds(robot, rba, settings, prob, prob_b, final, phases)
    return Result.of_run(problem, rba.objective, order, prob, eps0, final, pipeline=settings.pipeline,
                         compile_time_s=compile_time + sum(i.compile_s for i in polish_infos),
                         init_time_s=st.seconds, paper_initial=st.paper_initial, removed_initial=st.removed,
                         collision=collision, polish=polish_infos, polish_time_s=sum(i.wall_s for i in polish_infos),
                         start_deviations=st.deviations, rba_iterations=run_state.iteration,
                         phases=tuple(phases.parts[first_phase:]))


def _polish_rounds(robot, rba: RubberBand, settings: OptimizerSettings, prob, prob_b, state: RBAState,
                   phases: Phases):
    """The polish alternated with one rubber-band sweep, from the rubber band's final
    ``state`` (real tasks only), while either gains, ``settings.polish_rounds`` times at
    most.  Returns the final state (history, counts and status including the sweeps') and
    the :class:`~jaxseq._polish.PolishInfo` of every round."""
    from ._polish import polish

    n = int(state.eps.k.shape[0])
    padded = lambda e: with_rows(e, bucket(n))
    real = lambda e: with_rows(e, n)
    hist, status, iterations = state.history, state.status, state.iteration
    evaluations, eps, removed_stage3 = state.evaluations, state.eps, state.removed
    polish_infos = []
    for _ in range(settings.polish_rounds):
        if hist[-1].wall_s >= rba.max_time_s:  # the stop rule's clock covers the polish rounds too
            status = Status.TIME_LIMIT
            break
        try:
            with phases("polish", f"round {len(polish_infos) + 1} of at most {settings.polish_rounds} "
                                  f"(from cost {hist[-1].objective:.4f})"):
                eps_p, info = polish(robot, prob, eps, rba.objective, rba.ik, settings.polish_settings(),
                                     return_info=True)
        except KeyboardInterrupt:  # as in the sweep: keep the best tour so far
            status = Status.INTERRUPTED
            break
        polish_infos.append(info)
        phases.say(f"polish round {len(polish_infos)}: cost {info.cost_in:.4f} -> {info.cost_out:.4f}"
                   + ("" if info.improved else " (no gain: polish ends)"))
        if not info.improved:
            break
        # the polished tour, then one sweep: Stage 3 may switch branches where polish cannot
        offset = hist[-1].wall_s + info.wall_s
        sweep = dataclasses.replace(rba, max_iterations=n, max_time_s=max(rba.max_time_s - offset, 0.0),
                                    rel_tol=0.0)
        with phases("sweep after polish", f"({n} iterations: Stage 3 may switch IK branches)"):
            sw = sweep.run(robot, prob_b, padded(eps_p))
        phases.say(f"after polish round {len(polish_infos)} and its sweep: cost {sw.cost:.4f}")
        rows = [r._replace(iteration=r.iteration + iterations, wall_s=r.wall_s + offset) for r in sw.history]
        hist = hist + (rows[0]._replace(task=-2, improved=True),) + tuple(rows[1:])
        iterations += sw.iteration
        evaluations += sw.evaluations
        removed_stage3 += sw.removed
        gained = bool(improves(sw.cost, sw.history[0].objective))
        eps = real(sw.eps)
        if sw.status in (Status.INTERRUPTED, Status.TIME_LIMIT):
            status = sw.status
            break
        if not gained:
            break
    final = state._replace(eps=eps, history=hist, status=status, iteration=iterations,
                           evaluations=evaluations, removed=removed_stage3)
    return final, tuple(polish_infos)


def _iterations_detail(max_iterations: int) -> str:
    return f"({max_iterations} iterations at most)" if max_iterations < 10**9 else ""
