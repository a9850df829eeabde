"""A :class:`~jaxseq.Problem` as the traced arrays the kernels take (:class:`ProblemArrays`)."""

from __future__ import annotations

from typing import Optional

import numpy as np

from ._buckets import device_array
from ._collision import CollisionArrays, env_arrays
from ._contour import take_tasks
from ._entry_points import ProblemArrays
from ._kinematics import fk
from ._problem import Problem, kernel_geoms
from ._settings import CollisionSettings


def collision_arrays(problem: Problem, settings: CollisionSettings, dtype) -> Optional[CollisionArrays]:
    """The traced collision check of ``problem`` under ``settings``; None when disabled."""
    if not settings.enabled:
        return None
    return CollisionArrays(env_arrays(kernel_geoms(problem.environment), dtype=dtype),
                           device_array(settings.margin_m, dtype), device_array(settings.self_check))


def problem_arrays(problem: Problem, robot, order, collision: Optional[CollisionSettings] = None) -> ProblemArrays:
    """The problem's tasks permuted into tour ``order`` ``(n,)``, as traced arrays (cast on
    the host, :func:`jaxseq._buckets.device_array`: an eager jnp op compiles, or loads, a
    kernel per process).  ``collision``: the validity check's settings (None: no check)."""
    tasks = take_tasks(problem.tasks, np.asarray(order))
    dtype = tasks.coeffs.dtype
    if problem.home is None:
        home_q, home_p = device_array(np.zeros(6), dtype), device_array(np.zeros(3), dtype)
    else:
        home_q = device_array(problem.home, dtype)
        home_p = fk(robot, home_q)[0]
    return ProblemArrays(
        tasks=tasks,
        tool_length=device_array(problem.tool_length, dtype),
        home_q=home_q,
        home_p=home_p,
        has_home=device_array(problem.home is not None),
        v_max=device_array(robot.v_max, dtype),
        a_max=device_array(robot.a_max, dtype),
        n_tasks=device_array(len(order), np.int32),
        collision=None if collision is None else collision_arrays(problem, collision, dtype),
    )
