"""``jaxseq run CONFIG --reference``: the paper pipeline's initial solution, then
:mod:`jaxseq.reference` (sequential NumPy, closed-form IK) as the rubber band.

The start is the JAX run's (:func:`jaxseq._pipeline.start`: CIH + 2-opt, window middles,
the layered DP, with the config's collision check), so the two engines can be compared
from the same entry points; the loop is the reference's with the same settings
(:meth:`jaxseq.reference.ReferenceSettings.from_rubber_band`), the same validity rule
(:class:`jaxseq.reference.ClearanceRule`: the collision model's pairs, MuJoCo's C
distances) and the same stopping rules.  The result is a :class:`jaxseq.Result`
with ``engine = "reference"``, written by the same report code.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import numpy as np

from .. import reference
from ._config import ConfigError  # --reference refuses in the CLI's one-line form
from .._ik import IKConfig
from .._pipeline import start
from .._result import Result
from .._settings import CollisionSettings, OptimizerSettings
from .._phases import Phases
from .._rubber_band import RubberBand, Status


def refusal(settings: OptimizerSettings, ik_config: IKConfig) -> Optional[str]:
    """Why the reference cannot run these settings (one line), or None."""
    if settings.pipeline != "paper":
        return (f"pipeline {settings.pipeline!r} (grid-DP start, gradient polish) is not implemented by "
                "jaxseq.reference; set [optimizer] pipeline = \"paper\"")
    if settings.polish:
        return "optimizer.polish = true: the gradient polish is not implemented by jaxseq.reference"
    if settings.surrogate_temperature > 0:
        return "optimizer.surrogate_temperature > 0: the log-sum-exp time is not implemented by jaxseq.reference"
    if ik_config.max_branches < IKConfig().max_branches:
        # the closed form returns every branch; a cap on them is the DLS solver's alone
        return f"ik.max_branches = {ik_config.max_branches}: jaxseq.reference keeps every IK branch"
    return None


class _Progress(NamedTuple):
    """What the CLI's progress callback reads of a :class:`jaxseq.RBAState`."""

    iteration: int
    history: tuple


def optimize_reference(problem, *, robot, rba: RubberBand, settings: OptimizerSettings,
                       collision: CollisionSettings, ik_config: IKConfig,
                       callback: Optional[Callable] = None, phases=None) -> Result:
    """The paper pipeline's start, then :func:`jaxseq.reference.reference_run` (raises
    :class:`ConfigError` with :func:`refusal`'s line for what it does not implement).
    ``callback(state)`` gets ``state.iteration`` and ``state.history[-1]`` like
    :meth:`jaxseq.RubberBand.run`'s; ``phases``: a :class:`jaxseq._phases.Phases`, as for
    :func:`jaxseq.optimize`."""
    why = refusal(settings, ik_config)
    if why:
        raise ConfigError(f"--reference: {why}")
    phases = phases if phases is not None else Phases()
    first_phase = len(phases.parts)
    st = start(robot, problem, rba, settings, collision, phases)
    valid = None
    if collision.enabled:
        valid = reference.ClearanceRule(robot, problem.environment, collision.margin_m, collision.self_check)
    cb = None if callback is None else (lambda row: callback(_Progress(row.iteration, (row,))))
    with phases("rubber band", "(jaxseq.reference: NumPy, closed-form IK, one probe at a time)"):
        run = reference.reference_run(
            robot, problem, st.order, st.eps0, rba.objective.metric, rba.max_iterations,
            settings=reference.ReferenceSettings.from_rubber_band(rba), max_time_s=rba.max_time_s,
            rel_tol=rba.rel_tol, callback=cb, valid=valid)
    metrics = lambda r: {"tspace": r.tspace, "cspace": r.cspace, "time": r.time}
    return Result(
        problem=problem, objective=rba.objective, order=np.asarray(st.order), prob=st.prob,
        initial_eps=st.eps0, final_eps=run.eps,
        initial=metrics(run.history[0]), final=metrics(run.history[-1]), history=run.history,
        status=Status(run.status), iterations=len(run.history) - 1,
        wall_time_s=run.wall_s, compile_time_s=0.0, init_time_s=st.seconds,
        evaluations=run.evaluations, pipeline=settings.pipeline, collision=collision,
        removed_initial=st.removed,
        # checked in cost order up to the first valid one: the colliding vectors it met, not all
        removed_stage3=run.rejected, engine="reference", start_deviations=st.deviations,
        rba_iterations=len(run.history) - 1, phases=tuple(phases.parts[first_phase:]),
    )
