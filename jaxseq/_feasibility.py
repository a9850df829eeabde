"""Is every task feasible anywhere in its window, and where?  The one reachability check.

A joint vector is *feasible* for a goal when it reaches it (IK within the tolerances of
:class:`jaxseq._ik.IKConfig`), lies inside the joint ranges, and, with the run's collision
check on, keeps its margin (:func:`jaxseq._collision.robot_collision_free`, the Stage-3 rule).

:func:`task_feasibility` looks at ``n_k`` evenly spaced k of every task:

1. with the window-middle orientation (the paper's start): one IK call over every task's
   middle goals;
2. for the tasks whose middle is feasible at no k at all: over a grid of their window
   (:data:`WINDOW_GRID`: 7 a x 3 b x 2 c values, ends included, plus the middle, at the
   same k), one batched IK call over every ``(k, a, b, c)`` of those tasks
   (:func:`jaxseq._global._solve_all`, the grid start's compiled IK), and at each k the
   feasible grid orientation nearest to the middle (Euclidean in degrees over a, b, c).

A task with no feasible joint vector at any of these goals is refused with a one-line
:class:`~jaxseq._problem.ProblemError` naming the task and why (:func:`why_infeasible`):
*out of reach* (no arm pose reaches the goals at all, by the closed form of
:class:`jaxseq.reference.ClosedFormIK`), *joint ranges* (the closed form reaches them, but only
outside the ranges: the nearest axis value is named), or *collision* (in-range solutions, every
one colliding: the pair nearest to contact of the least-colliding one, by MuJoCo's distances,
:func:`jaxseq._scene.closest_pair`).

:func:`check_home` validates the instance's ``home`` like a written entry point (ranges; collision by
MuJoCo's distances).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple, Optional

import jax.numpy as jnp
import numpy as np

from . import _aot, _ik
from ._buckets import on_task_rows
from ._collision import CollisionArrays, robot_collision_free
from ._configuration import base_config
from ._contour import Tasks, take_tasks, window_middle, window_middle_host
from ._global import GridSettings, _grid, _grid_goals, _solve_all
from ._goal import entry_goal
from ._problem import Problem, ProblemError

# the orientation grid of a task whose window middle is feasible nowhere: 20 deg steps of a
# over the paper's [30, 150], b at both ends and the middle, c at both ends (the middle added)
WINDOW_GRID = GridSettings(n_a=7, n_b=3, n_c=2)
_MAX_COLLISION_PROBES = 32  # colliding joint vectors measured by MuJoCo to name the pair
_MAX_CLOSED_FORM_POSES = 512  # goals re-solved by the closed form to tell reach from ranges
AXES = ("A1", "A2", "A3", "A4", "A5", "A6")


class Feasibility(NamedTuple):
    """Where every task is feasible, at ``k (S,)`` (task order, host arrays).

    ``middle (n, S)``: the window middle is feasible at k; ``feasible (n, S)``: some
    orientation is (the middle, or one of the window grid); ``abc (n, S, 3)`` rad: the
    feasible orientation nearest to the middle at k (the middle where it is feasible; NaN
    where none is).  ``middle_q (n, S, K, 6)`` rad, ``middle_valid (n, S, K)`` (in range)
    and ``middle_free (n, S, K)`` (and collision-free): the middle goals' IK solutions.
    """

    k: np.ndarray
    middle: np.ndarray
    feasible: np.ndarray
    abc: np.ndarray
    middle_q: np.ndarray
    middle_valid: np.ndarray
    middle_free: np.ndarray


def middle_goals(problem: Problem, n_k: int = 64):
    """Flange goals at ``n_k`` evenly spaced k of every task, window-middle orientation.

    Returns ``(p_world_flange (n_tasks, n_k, 3), R_world_flange (n_tasks, n_k, 3, 3))``.
    """
    tool = problem.tool_length  # the goals run on the task bucket (jaxseq._buckets), row by row
    return on_task_rows(lambda tasks: _middle_goals(tasks, tool, n_k), problem.n_tasks, problem.tasks)


@functools.partial(_aot.jit, static_argnames=("n_k",))
def _middle_goals(tasks: Tasks, tool_length, n_k: int):
    k = jnp.arange(n_k, dtype=tasks.coeffs.dtype) / n_k
    ti = jnp.arange(tasks.n_tasks)[:, None]
    abc = window_middle(tasks)[:, None, :]  # (n_tasks, 1, 3)
    return entry_goal(tasks, ti, k[None, :], abc[..., 0], abc[..., 1], abc[..., 2], tool_length)


@functools.partial(_aot.jit, static_argnames=("robot",))
def free_of_collision(robot, q, coll):
    """``(*b)`` bool: ``q (*b, 6)`` rad keeps the margin of ``coll`` (the Stage-3 rule), jitted."""
    return robot_collision_free(robot, q, coll)


@functools.lru_cache(maxsize=8)
def _closed_form(robot):
    from .reference import ClosedFormIK

    return ClosedFormIK.from_robot(robot)


def _arc_excess(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple:
    """How far angles ``x (..., 6)`` rad lie outside ``[lo, hi]`` on the circle: ``(excess
    (..., 6) rad, >= 0, the nearest-to-range value of x (..., 6) rad)``."""
    two_pi = 2 * np.pi
    above = np.mod(x - hi, two_pi)  # distance past the upper end
    below = np.mod(lo - x, two_pi)  # distance short of the lower end
    inside = np.mod(x - lo, two_pi) <= hi - lo
    excess = np.where(inside, 0.0, np.minimum(above, below))
    value = np.where(inside, lo + np.mod(x - lo, two_pi), np.where(above <= below, hi + above, lo - below))
    return excess, value


def why_infeasible(robot, problem: Problem, collision, p, R, q, valid) -> str:
    """Why no joint vector is feasible at goals ``p (m, 3)`` m, ``R (m, 3, 3)`` whose IK
    solutions are ``q (m, K, 6)`` rad with ``valid (m, K)`` (reached, in range): one phrase.

    ``collision``: the run's :class:`~jaxseq.CollisionSettings` (None: no check).
    """
    q, valid = np.asarray(q, np.float64), np.asarray(valid, bool)
    if valid.any():
        from ._scene import closest_pair, min_clearances

        cand = q[valid]
        cand = cand[np.linspace(0, len(cand) - 1, min(len(cand), _MAX_COLLISION_PROBES)).astype(int)]
        best = cand[int(np.argmax(min_clearances(robot, problem.environment, cand, collision.self_check)))]
        dist, g1, g2 = closest_pair(robot, problem.environment, best, collision.self_check)
        return (f"collision: every in-range IK solution collides (least colliding: {g1} vs {g2} at "
                f"{dist:.3f} m, margin {collision.margin_m:g} m)")
    cf = _closed_form(robot)
    p, R = np.asarray(p, np.float64), np.asarray(R, np.float64)
    pick = np.linspace(0, len(p) - 1, min(len(p), _MAX_CLOSED_FORM_POSES)).astype(int)
    sols = [cf.base_solutions(p[i], R[i]) for i in pick]
    sols = np.concatenate([s for s in sols if len(s)] or [np.zeros((0, 6))])
    if not len(sols):
        return "out of reach: no arm pose reaches any of these goals"
    excess, value = _arc_excess(sols, robot.q_lower, robot.q_upper)
    if np.any(np.all(excess == 0.0, axis=-1)):  # the closed form has an in-range solution DLS missed
        return "IK found no solution in range, though the closed form has one (an IK miss)"
    s = int(np.argmin(excess.sum(-1)))
    j = int(np.argmax(excess[s]))
    return (f"joint ranges: every IK solution leaves them (nearest: {AXES[j]} = {math.degrees(value[s, j]):.1f} "
            f"deg, range [{math.degrees(robot.q_lower[j]):g}, {math.degrees(robot.q_upper[j]):g}] deg)")


def _window_search(robot, problem: Problem, ik_config, collision, coll_arrays, todo: np.ndarray, mid: np.ndarray,
                   n_k: int, ik_chunk: int) -> list:
    """For each task of ``todo`` (its window middle feasible at no k): ``(task, feasible (n_k,),
    abc (n_k, 3) rad)``, the orientation of its window grid nearest to the middle ``mid[task]``
    at each k (NaN where none is feasible); a one-line :class:`ProblemError` for a task
    feasible nowhere."""
    if not todo.size:
        return []
    dtype = problem.tasks.coeffs.dtype
    windows = np.asarray(problem.tasks.window, np.float64)[todo]
    grid = WINDOW_GRID._replace(n_k=n_k, ik_chunk=ik_chunk)
    kg, ag, ok = _grid(windows, grid, np.zeros(todo.size), mid[todo], 0)
    pg, Rg = _grid_goals(take_tasks(problem.tasks, todo), jnp.asarray(problem.tool_length, dtype),
                         jnp.asarray(kg, dtype), jnp.asarray(ag, dtype))
    pg, Rg = np.asarray(pg).reshape(-1, 3), np.asarray(Rg).reshape(-1, 3, 3)
    base_q, base_valid, _, cand_valid = _solve_all(robot, ik_config, pg, Rg, ik_chunk, coll_arrays)
    m, G = kg.shape
    good_all = cand_valid.reshape(m, G, -1).any(-1) & ok
    out = []
    for j, t in enumerate(todo):
        # task j's real goals come first, k-major (every orientation at k[0], then at k[1], ...)
        # at the k of the middle stage
        O = int(ok[j].sum()) // n_k
        good, aj = good_all[j, : n_k * O].reshape(n_k, O), ag[j, : n_k * O].reshape(n_k, O, 3)
        if not good.any():
            why = why_infeasible(robot, problem, collision, pg.reshape(m, G, 3)[j], Rg.reshape(m, G, 3, 3)[j],
                                 base_q.reshape(m, G, -1, 6)[j], base_valid.reshape(m, G, -1)[j])
            raise ProblemError(
                f"{problem.path}: tasks[{t}] ({problem.task_names[t]!r}): no feasible configuration anywhere "
                f"in its window ({n_k} evenly spaced k x {O} orientations): {why}")
        dist = np.linalg.norm(np.degrees(aj - mid[t]), axis=-1)
        best = np.argmin(np.where(good, dist, np.inf), axis=-1)  # (n_k,)
        feasible_t = good.any(-1)
        out.append((t, feasible_t, np.where(feasible_t[:, None], aj[np.arange(n_k), best], np.nan)))
    return out


def task_feasibility(robot, problem: Problem, ik_config: Optional[_ik.IKConfig] = None, collision=None,
                     coll_arrays: Optional[CollisionArrays] = None, n_k: int = 64,
                     ik_chunk: int = GridSettings().ik_chunk) -> Feasibility:
    """Feasibility of every task at ``n_k`` evenly spaced k (module docstring); raises a
    one-line :class:`ProblemError` for a task feasible nowhere.

    ``collision``: the run's :class:`~jaxseq.CollisionSettings` (None or disabled:
    no collision check), ``coll_arrays`` its traced arrays when the caller has built them
    (:func:`jaxseq.collision_arrays`).  ``ik_config``: the run's IK settings (the
    window grid shares the grid start's compiled IK, chunks of ``ik_chunk`` poses).
    """
    if ik_config is None:
        ik_config = _ik.IKConfig()
    if collision is not None and not collision.enabled:
        collision = None
    dtype = problem.tasks.coeffs.dtype
    if collision is not None and coll_arrays is None:
        from ._arrays import collision_arrays

        coll_arrays = collision_arrays(problem, collision, dtype)
    k = np.arange(n_k) / n_k
    p, R = middle_goals(problem, n_k)  # (n, n_k, 3), (n, n_k, 3, 3)
    # the IK and collision batches run on the task count rounded up to a bucket, so that
    # instances of other sizes share their executables (jaxseq._buckets)
    n = problem.n_tasks
    sols = on_task_rows(lambda p, R: _ik.ik_solve(robot, p, R, base_config(ik_config)), n, p, R)
    valid = np.asarray(sols.valid)
    free = valid if collision is None else valid & np.asarray(on_task_rows(
        lambda q: free_of_collision(robot, q, coll_arrays), n, sols.q))
    middle = free.any(-1)
    mid = window_middle_host(problem.tasks).astype(np.float64)
    abc = np.where(middle[..., None], mid[:, None, :], np.nan)
    feasible = middle.copy()
    for t, feasible_t, abc_t in _window_search(robot, problem, ik_config, collision, coll_arrays,
                                               np.flatnonzero(~middle.any(1)), mid, n_k, ik_chunk):
        feasible[t], abc[t] = feasible_t, abc_t
    return Feasibility(k, middle, feasible, abc, np.asarray(sols.q), valid, free)


def middle_reason(robot, problem: Problem, collision, feas: Feasibility, task: int, s: int) -> str:
    """Why the window middle of ``task`` is infeasible at its ``s``-th sample k (one phrase)."""
    if collision is not None and not collision.enabled:
        collision = None
    p, R = middle_goals(problem, feas.k.size)
    return why_infeasible(robot, problem, collision, np.asarray(p)[task, s:s + 1], np.asarray(R)[task, s:s + 1],
                          feas.middle_q[task, s:s + 1], feas.middle_valid[task, s:s + 1])


def check_home(robot, problem: Problem, collision=None) -> None:
    """Refuse, in one line naming it, a ``home`` outside the joint ranges or (collision check
    on: ``collision`` enabled) one closer than the margin to the cell or to itself.  The
    distances are MuJoCo's C ones on the real geometry (the reference written results are
    validated by; the run's kernel judges entry points more conservatively, a mesh by its
    stand-in box): for one configuration that costs microseconds, where the jitted check would
    compile a kernel of its own (seconds, on every run with an empty cache)."""
    if problem.home is None:
        return
    home = np.asarray(problem.home, np.float64)
    out = np.flatnonzero((home < robot.q_lower) | (home > robot.q_upper))
    if out.size:
        j = out[0]
        raise ProblemError(
            f"{problem.path}: home[{j}] ({AXES[j]}) = {home[j]:g} rad ({math.degrees(home[j]):.1f} deg) is outside "
            f"its range [{math.degrees(robot.q_lower[j]):g}, {math.degrees(robot.q_upper[j]):g}] deg")
    if collision is None or not collision.enabled:
        return
    from ._scene import closest_pair

    dist, g1, g2 = closest_pair(robot, problem.environment, home, collision.self_check)
    if dist < collision.margin_m:
        raise ProblemError(f"{problem.path}: home collides: {g1} vs {g2} at {dist:.3f} m "
                           f"(margin {collision.margin_m:g} m)")
