"""A :class:`~jaxseq.Problem` as the traced arrays the kernels take (:class:`ProblemArrays`)."""

from __future__ import annotations

from typing import Optional

import jax.numpy as jnp
import numpy as np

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
                           jnp.asarray(settings.margin_m, dtype), jnp.asarray(settings.self_check))


def problem_arrays(problem: Problem, robot, order, collision: Optional[CollisionSettings] = None) -> ProblemArrays:
    """The problem's tasks permuted into tour ``order`` ``(n,)``, as traced arrays.
    ``collision``: the validity check's settings (None: no check)."""
    tasks = take_tasks(problem.tasks, np.asarray(order))
    dtype = tasks.coeffs.dtype
    if problem.home is None:
        home_q, home_p = jnp.zeros(6, dtype), jnp.zeros(3, dtype)
    else:
        home_q = jnp.asarray(problem.home, dtype)
        home_p = fk(robot, home_q)[0]
    return ProblemArrays(
        tasks=tasks,
        tool_length=jnp.asarray(problem.tool_length, dtype),
        home_q=home_q,
        home_p=home_p,
        has_home=jnp.asarray(problem.home is not None),
        v_max=jnp.asarray(robot.v_max, dtype),
        a_max=jnp.asarray(robot.a_max, dtype),
        n_tasks=jnp.asarray(len(order), jnp.int32),
        collision=None if collision is None else collision_arrays(problem, collision, dtype),
    )
