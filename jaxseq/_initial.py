"""The paper's initial solution (section IV, "Initialization"): :func:`initial_solution`.

Order and Cartesian entry points come from :func:`jaxseq._cih.cih_tour` (CIH + 2-opt on
T-space distances); orientations sit at the window middles; configurations are the exact
cheapest closed tour through the layered graph of every entry point's IK solutions,
:func:`initial_configurations` below (the paper uses Dijkstra; the layered DP of
:mod:`jaxseq._layered_dp` is exact for the closed tour).
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import _aot, _ik
from ._arrays import collision_arrays, problem_arrays
from ._buckets import device_array, on_task_rows
from ._cih import CIHResult, cih_tour
from ._configuration import base_config, probe_goal
from ._contour import positions, window_middle_host
from ._entry_points import EntryPoints, ProblemArrays
from ._layered_dp import DPResult, cyclic_layered_dp
from ._problem import Problem, ProblemError
from ._settings import CollisionSettings

# (q_from (..., 6), q_to (..., 6), p_from (..., 3), p_to (..., 3)) -> (...), element-wise,
# e.g. ``lambda qf, qt, pf, pt: _metrics.pair_cost("time", qf, qt, pf, pt, v_max, a_max)``.
ConfigPairCost = Callable[[jax.Array, jax.Array, jax.Array, jax.Array], jax.Array]


class FeatureCost(NamedTuple):
    """``pair_cost`` on the DP's node features ``x = (q (6) rad, p (3) m)``: ``(x_from (..., 9),
    x_to (..., 9)) -> (...)``.  A NamedTuple, so the DP's jit cache (keyed on this static
    argument) hits for every equal ``pair_cost`` (by value for
    :meth:`jaxseq.Objective.static_pair_cost`, by identity for a plain function)."""

    pair_cost: ConfigPairCost

    def __call__(self, x_from, x_to):
        return self.pair_cost(x_from[..., :6], x_to[..., :6], x_from[..., 6:9], x_to[..., 6:9])


def initial_configurations(
    q_sets,
    valid,
    p_flange,
    pair_cost: ConfigPairCost,
    home=None,
    p_home=None,
    *,
    method: str = "auto",
):
    """Cheapest closed tour of configurations, one IK solution per entry point.

    Args:
      q_sets: (n, K, 6) rad, IK solutions of each entry point (tour order), padded.
      valid: (n, K) bool, real solutions.
      p_flange: (n, 3) m, flange position of each entry point (shared by its solutions).
      pair_cost: element-wise move cost, see ``ConfigPairCost``.
      home: optional (6,) rad home configuration starting and ending the tour.
      p_home: (3,) m, its flange position; required with ``home``.
      method: passed to :func:`jaxseq._layered_dp.cyclic_layered_dp`.

    Returns:
      (choice (n,) int32 index into each task's solutions, cost () of the tour).
    """
    q_sets = jnp.asarray(q_sets)
    p_flange = jnp.asarray(p_flange, q_sets.dtype)
    if q_sets.ndim != 3 or q_sets.shape[-1] != 6:
        raise ValueError(f"initial configurations: q_sets must be (n, K, 6), got {q_sets.shape}")
    n, K, _ = q_sets.shape
    if p_flange.shape != (n, 3):
        raise ValueError(f"initial configurations: p_flange must be {(n, 3)}, got {p_flange.shape}")
    # on the host (device_array): eager ops here would compile once per task count
    feats = device_array(np.concatenate([np.asarray(q_sets), np.broadcast_to(np.asarray(p_flange)[:, None, :], (n, K, 3))],
                                        axis=-1))
    h = None
    if home is not None:
        if p_home is None:
            raise ValueError("initial configurations: home given without p_home")
        h = jnp.concatenate(
            [jnp.asarray(home, q_sets.dtype).reshape(-1), jnp.asarray(p_home, q_sets.dtype).reshape(-1)]
        )
        if h.shape != (9,):
            raise ValueError("initial configurations: home must be (6,) and p_home (3,)")
    res: DPResult = cyclic_layered_dp(feats, valid, FeatureCost(pair_cost), home=h, method=method)
    return res.choice, res.cost


_positions = _aot.jit(positions)  # contour points (n, S, 3) m of tasks (n, 1) at k (1, S)


class StartDeviation(NamedTuple):
    """A task whose paper start leaves the window middle (README): at its CIH entry point
    ``k`` the middle ``middle_deg`` is infeasible (``why``), so the start takes the
    feasible orientation nearest to it, ``abc_deg`` (a, b, c in degrees)."""

    task: str
    k: float
    abc_deg: tuple
    middle_deg: tuple
    why: str

    def describe(self) -> str:
        fmt = lambda v: "(" + ", ".join(f"{x:.1f}" for x in v) + ")"
        return f"task {self.task!r} at k {self.k:.4f}: abc {fmt(self.abc_deg)} deg, not the middle {fmt(self.middle_deg)} ({self.why})"


class InitialSolution(NamedTuple):
    """The paper's initial solution (:func:`initial_solution`), tour order."""

    order: np.ndarray  # (n,) task indices
    prob: ProblemArrays
    eps: EntryPoints
    removed: int  # colliding joint vectors the initial DP's check removed (variants included)
    deviations: tuple  # of StartDeviation, tour order


def initial_solution(robot, problem: Problem, rba, samples: int = 64,
                     collision: Optional[CollisionSettings] = None, ik_chunk: int = 2048) -> InitialSolution:
    """The paper's baseline on the feasible part of every window.

    Order and entry k by CIH + 2-opt over the contour points at ``samples`` evenly spaced k
    where the window middle is feasible (:func:`jaxseq._feasibility.task_feasibility`: in
    range, collision-free under ``collision``); a task whose middle is feasible at no k
    offers CIH the k where some orientation of its window is, and starts at the feasible
    orientation nearest to the middle there (a :class:`StartDeviation`).  Configurations by
    the closed layered DP.  ``rba``: the :class:`~jaxseq.RubberBand` whose IK settings and
    objective the start uses; ``collision``: the validity check (None: none); ``ik_chunk``:
    poses per IK call of the window search.  Raises :class:`~jaxseq.ProblemError` (one
    line) for a task feasible nowhere in its window.
    """
    from ._feasibility import middle_reason, task_feasibility  # _feasibility imports the grid DP, which imports this

    dtype = problem.tasks.coeffs.dtype
    coll = None if collision is None else collision_arrays(problem, collision, dtype)
    feas = task_feasibility(robot, problem, rba.ik, collision, coll, samples, ik_chunk)
    k_row = device_array(feas.k[None, :], dtype)
    pts = np.asarray(on_task_rows(lambda tasks, ti: _positions(tasks, ti, k_row), problem.n_tasks, problem.tasks,
                                  np.arange(problem.n_tasks, dtype=np.int32)[:, None]))
    # CIH sees the k with a feasible middle; only a task without one sees its other feasible k
    cand_ok = np.where(feas.middle.any(1, keepdims=True), feas.middle, feas.feasible)
    idx = [np.flatnonzero(cand_ok[t]) for t in range(problem.n_tasks)]
    cih = cih_tour([pts[t][idx[t]] for t in range(problem.n_tasks)], problem.sequence)
    order = np.asarray(cih.order)
    s = np.array([idx[t][cih.entry_idx[t]] for t in order])
    abc = feas.abc[order, s]
    prob = problem_arrays(problem, robot, order)._replace(collision=coll)  # coll: built once, above
    eps, removed = initial_entry_points(robot, rba.ik, rba.objective, prob, device_array(feas.k[s], dtype),
                                        device_array(abc, dtype), columns=samples)
    mid = np.degrees(window_middle_host(problem.tasks).astype(np.float64))
    deviations = tuple(
        StartDeviation(problem.task_names[t], float(feas.k[si]), tuple(np.degrees(abc[i]).tolist()),
                       tuple(mid[t].tolist()), middle_reason(robot, problem, collision, feas, t, si))
        for i, (t, si) in enumerate(zip(order, s)) if not feas.middle[t, si])
    return InitialSolution(order, prob, eps, removed, deviations)


@_aot.jit
def entry_goals(prob: ProblemArrays, k, abc):
    """Flange goals ``(p (n, 3) m, R (n, 3, 3))`` of entry points ``k (n,)``, ``abc (n, 3)`` rad
    of the tour's tasks, from the fused kernel the stages evaluate."""
    return probe_goal(prob, jnp.arange(k.shape[0], dtype=jnp.int32), k, abc)


def entry_solutions(robot, ik_config, prob: ProblemArrays, k, abc, columns: int = 1):
    """The goals and base IK branches of entry points ``k (n,)`` / ``abc (n, 3)`` rad of the
    tour's tasks: ``(p (n, 3) m, base IKSolutions (n, K_base, ...), free (n, K_base) bool)``;
    ``free``: collision-free under ``prob.collision`` (``base.valid`` without it).

    The batches run on the task bucket (:func:`jaxseq._buckets.on_task_rows`), ``columns``
    poses wide: each goal is repeated along its row and column 0 is read.  With the sample
    count of :func:`jaxseq._feasibility.task_feasibility` they are the shapes of its
    window-middle batches, whose executables then serve these too: on a new instance the
    spare poses cost a fraction of a second, a compilation of each kernel 5-10 s
    (docs/benchmarks.md, "Empty cache").  Every pose's IK and check is its own, whatever
    else is in the batch."""
    from ._feasibility import free_of_collision

    n = int(k.shape[0])
    p, R = on_task_rows(lambda tasks, k, abc: entry_goals(prob._replace(tasks=tasks), k, abc), n, prob.tasks, k, abc)
    wide = lambda x: np.broadcast_to(np.asarray(x)[:, None], (n, columns) + x.shape[1:])  # noqa: E731 (host: no kernel)
    base = on_task_rows(lambda p, R: _ik.ik_solve(robot, p, R, base_config(ik_config)), n, wide(p), wide(R))
    free = np.asarray(base.valid)[:, 0]
    if prob.collision is not None:
        free = free & np.asarray(on_task_rows(lambda q: free_of_collision(robot, q, prob.collision), n, base.q))[:, 0]
    return p, jax.tree.map(lambda x: device_array(np.asarray(x)[:, 0]), base), free


def initial_entry_points(robot, ik_config, objective, prob: ProblemArrays, k, abc, columns: int = 1):
    """Entry points at ``k (n,)`` / ``abc (n, 3)`` rad with the DP's configurations, and the
    number of colliding joint vectors (variants included) the DP was not offered.
    Raises :class:`~jaxseq.ProblemError` for an entry point without a collision-free
    IK solution.  ``columns``: as :func:`entry_solutions`'."""
    n = int(k.shape[0])
    p, base, free = entry_solutions(robot, ik_config, prob, k, abc, columns)
    variants = lambda b: (on_task_rows(lambda b: _ik.add_2pi_variants(robot, b, ik_config.max_solutions), n, b)
                          if ik_config.include_2pi else b)
    # the 2pi variants share their base branch's geometry: the base branches' verdict is theirs
    checked = base if prob.collision is None else base._replace(valid=device_array(free))
    sols = variants(checked)
    removed = 0 if prob.collision is None else int(np.sum(variants(base).valid)) - int(np.sum(sols.valid))
    has_solution = np.asarray(sols.valid).any(axis=-1)  # on the host: an eager op compiles per task count
    if not has_solution.all():
        raise ProblemError(f"initial solution: entry point {int(np.argmin(has_solution))} "
                           "has no collision-free IK solution")
    pair = objective.static_pair_cost(prob.v_max, prob.a_max)
    home = prob.home_q if bool(prob.has_home) else None
    p_home = prob.home_p if home is not None else None
    choice, _ = initial_configurations(sols.q, sols.valid, p, pair, home, p_home)
    q = device_array(np.take_along_axis(np.asarray(sols.q), np.asarray(choice)[:, None, None], axis=1)[:, 0])
    return EntryPoints(k, abc, q, p, base.q, base.valid), removed


__all__ = ["CIHResult", "InitialSolution", "StartDeviation", "cih_tour", "entry_goals", "initial_configurations",
           "entry_solutions", "initial_entry_points", "initial_solution"]
