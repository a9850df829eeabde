"""Global initialiser: the exact best closed tour over a grid of entry points (the ``jaxseq`` pipeline).

For a FIXED task order (the tour order of ``prob``), every task gets a grid of candidate
entry points ``(k, a, b, c)`` inside its window, every grid goal is solved for ALL its IK
solutions (base branches, plus every in-limit 2pi variant when ``ik_config.include_2pi``),
and the exact cheapest closed tour that picks one joint vector per task is found by
:func:`jaxseq._layered_dp.cyclic_layered_dp` under the objective's pair cost.

Grid of one task (round 0), :class:`GridSettings`:

* ``n_k`` values of k, evenly spaced over the whole contour, anchored at the paper
  initial's k of that task (so the paper's entry point is a grid k);
* orientations: the product of ``n_a``, ``n_b``, ``n_c`` evenly spaced values of each
  angle over its window range, end points included (1 value, the middle, for a
  zero-width range), plus the window middle itself when the product misses it (an even
  count): with the defaults 3 x 3 x 2 that is 18 + 1 = 19 orientations; plus the paper
  initial's orientation of that task where it is not the middle (a task whose middle is
  infeasible), so the paper's initial goal (paper k and orientation) is a grid
  goal;
* nodes: every valid IK solution of every grid goal, features ``(q (6), p_flange (3))``.
  Unreachable goals and out-of-limit variants are dropped before the DP: each layer's
  valid nodes are packed to the front of a node axis of every IK slot of the grid (goals
  per task on a :func:`jaxseq._buckets.geometric_bucket`, times the IK slots per goal),
  and the DP's loops stop at a layer's last valid node.  So the DP's work scales with
  valid nodes only, and its shapes follow the settings, not the instance: one compiled
  kernel serves every instance of a task bucket.

``coarse_to_fine`` extra rounds re-grid around each task's chosen node: k spacing and
angle spacing halve every round, the angle values are shifted (not clipped) to stay
inside the window, and the chosen ``(k, a, b, c)`` itself is a goal of the new grid, so
a round can only keep or lower the cost; the best round's tour is kept.

Finally the tour is compared with ``eps_paper`` under the same objective and the cheaper
one is returned (never worse than the paper's initial solution).

All grid goals of a round go through ONE jitted IK function, called on fixed-size chunks
of ``GridSettings.ik_chunk`` poses (the last chunk padded), so one compilation serves
every problem and round.

Its cost on test B (goals, nodes per task, IK and DP times): docs/benchmarks.md, "Grid DP".
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple, Optional

import jax.numpy as jnp
import numpy as np

from . import _aot, _ik
from ._buckets import device_array, geometric_bucket, on_task_rows
from ._configuration import base_config, candidate_set, candidate_slots
from ._contour import window_middle_host
from ._entry_points import EntryPoints, ProblemArrays
from ._goal import entry_goal
from ._initial import FeatureCost
from ._layered_dp import cyclic_layered_dp, warm_prune_kernels
from ._objective import Objective, tour_objective

_SAME_ANGLE = 1e-6  # rad: orientations this close are one grid goal (float32 rounding of an angle)


class GridSettings(NamedTuple):
    """Static settings of the global initialiser (module docstring)."""

    n_k: int = 24  # k values per task (whole contour in round 0)
    n_a: int = 3  # polar-angle values over the window range
    n_b: int = 3  # azimuth values
    n_c: int = 2  # roll values
    coarse_to_fine: int = 0  # refinement rounds after the first, each halving the spacings
    ik_chunk: int = 2048  # poses per jitted IK call (fixed: one compilation for every problem)
    method: str = "auto"  # cyclic_layered_dp method

    def check(self) -> "GridSettings":
        """Raise a one-line ``ValueError`` naming the first bad field; return self."""
        for name in ("n_k", "n_a", "n_b", "n_c", "ik_chunk"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"grid.{name}: expected an integer >= 1, got {v!r}")
        c = self.coarse_to_fine
        if not isinstance(c, int) or isinstance(c, bool) or c < 0:
            raise ValueError(f"grid.coarse_to_fine: expected an integer >= 0, got {c!r}")
        if self.method not in ("auto", "all_starts", "prune"):
            raise ValueError(f"grid.method: expected 'auto', 'all_starts' or 'prune', got {self.method!r}")
        return self


class GlobalInfo(NamedTuple):
    """What the initialiser did (host values, for logs and benchmarks)."""

    source: str  # "grid" or "paper": which tour was returned
    cost: float  # objective of the returned tour
    paper_cost: float  # objective of eps_paper
    round_costs: tuple  # DP optimum of every round (grid cost)
    goals_per_task: int  # grid goals per task (last round)
    nodes_per_task: np.ndarray  # (n,) valid joint vectors per task (last round)
    ik_s: float  # IK of every round's grid, wall seconds
    dp_s: float  # layered DP of every round, wall seconds


# ------------------------------------------------------------------------------------ grid


def _angle_values(lo: float, hi: float, n: int, centre: Optional[float], scale: float):
    """Values of one angle inside ``[lo, hi]`` (rad).

    Round 0 (``centre`` None): ``n`` evenly spaced values, ends included, 1 value (the
    middle) for a zero-width range.  Later rounds: ``n`` values spaced ``scale`` times the
    round-0 spacing around ``centre``, shifted to fit the range; ``centre`` is added.
    """
    w = hi - lo
    if w <= 0 or n == 1:
        base = np.array([0.5 * (lo + hi)])
        return base if centre is None else np.unique(np.concatenate([base, [centre]]))
    if centre is None:
        return np.linspace(lo, hi, n)
    step = scale * w / (n - 1)
    span = step * (n - 1)
    mid = float(np.clip(centre, lo + 0.5 * span, hi - 0.5 * span))
    vals = mid + (np.arange(n) - 0.5 * (n - 1)) * step
    return np.unique(np.concatenate([np.clip(vals, lo, hi), [centre]]))


def _task_grid(window: np.ndarray, n_k: int, n_abc, k_centre: float, abc_centre, r: int):
    """k values ``(n_k,)`` and orientations ``(O, 3)`` of one task in round ``r``."""
    if r == 0:
        ks = np.mod(k_centre + np.arange(n_k) / n_k, 1.0)
        vals = [_angle_values(window[d, 0], window[d, 1], n_abc[d], None, 1.0) for d in range(3)]
        orient = np.stack(np.meshgrid(*vals, indexing="ij"), -1).reshape(-1, 3)
        mid = 0.5 * (window[:, 0] + window[:, 1])
        # the middle, and the paper start's orientation where it left the middle (it is
        # feasible, so every task keeps at least one feasible grid goal; the same as a grid value or the
        # middle, within float32 rounding of the paper start's angles)
        for extra, tol in ((mid, 1e-12), (np.asarray(abc_centre, np.float64), _SAME_ANGLE)):
            if not np.any(np.all(np.abs(orient - extra) <= tol, axis=1)):
                orient = np.concatenate([orient, extra[None]], axis=0)
        return ks, orient
    dk = 0.5**r / n_k
    ks = np.mod(k_centre + (np.arange(n_k) - n_k // 2) * dk, 1.0)  # k_centre at j = n_k // 2
    vals = [_angle_values(window[d, 0], window[d, 1], n_abc[d], abc_centre[d], 0.5**r) for d in range(3)]
    orient = np.stack(np.meshgrid(*vals, indexing="ij"), -1).reshape(-1, 3)
    return ks, orient


def _grid(windows: np.ndarray, grid: GridSettings, k_centre, abc_centre, r: int):
    """Every task's goals: ``k (n, G)``, ``abc (n, G, 3)``, ``goal_valid (n, G)`` (False on
    padding; ``G`` a :func:`jaxseq._buckets.geometric_bucket`)."""
    n = windows.shape[0]
    n_abc = (grid.n_a, grid.n_b, grid.n_c)
    per = [_task_grid(windows[t], grid.n_k, n_abc, k_centre[t], abc_centre[t], r) for t in range(n)]
    # goals per task on a geometric bucket: the goal kernel's and the DP's shapes follow
    # the settings, not the instance's windows (jaxseq._buckets)
    G = geometric_bucket(max(ks.size * o.shape[0] for ks, o in per))
    k = np.zeros((n, G))
    abc = np.zeros((n, G, 3))
    ok = np.zeros((n, G), bool)
    for t, (ks, o) in enumerate(per):
        kk = np.repeat(ks, o.shape[0])
        aa = np.tile(o, (ks.size, 1))
        m = kk.size
        k[t, :m], abc[t, :m], ok[t, :m] = kk, aa, True
        k[t, m:], abc[t, m:] = kk[0], aa[0]  # padding repeats a real goal (finite, masked off)
    return k, abc, ok


# -------------------------------------------------------------------------------------- IK


@_aot.jit
def _grid_goals(tasks, tool_length, k, abc):
    """Goals ``(p (n, G, 3), R (n, G, 3, 3))`` of every task's grid ``k (n, G)``, ``abc (n, G, 3)``."""
    ti = jnp.broadcast_to(jnp.arange(k.shape[0], dtype=jnp.int32)[:, None], k.shape)
    return entry_goal(tasks, ti, k, abc[..., 0], abc[..., 1], abc[..., 2], tool_length)


@functools.partial(_aot.jit, static_argnames=("robot", "ik_config"))
def _solve_chunk(robot, ik_config, p, R, collision=None):
    """Base IK of a chunk of poses ``(C, 3)``, ``(C, 3, 3)`` and all their joint vectors.

    Returns ``(base_q (C, Kb, 6), base_valid (C, Kb), q (C, M, 6), valid (C, M))`` with
    ``M = 8 Kb`` slots (every 2pi variant) when ``ik_config.include_2pi``, else ``Kb``;
    ``valid`` is false for joint vectors that collide under ``collision``
    (``ProblemArrays.collision``, the Stage-3 rule of :func:`candidate_set`).
    """
    base = _ik.ik_solve(robot, p, R, base_config(ik_config))
    q, valid, _ = candidate_set(robot, ik_config, collision, base.q, base.valid)
    return base.q, base.valid, q, valid


def _solve_all(robot, ik_config, p, R, chunk: int, collision=None):
    """:func:`_solve_chunk` over ``p (B, 3)``, ``R (B, 3, 3)`` in fixed-size chunks (NumPy out)."""
    B = p.shape[0]
    p, R = np.asarray(p), np.asarray(R)  # chunks cut on the host: an eager gather compiles per size
    outs = []
    for lo in range(0, B, chunk):
        idx = np.arange(lo, lo + chunk)
        idx = np.where(idx < B, idx, lo)  # pad the last chunk with its first pose
        o = _solve_chunk(robot, ik_config, device_array(p[idx]), device_array(R[idx]), collision)
        outs.append([np.asarray(x)[: min(chunk, B - lo)] for x in o])
    return [np.concatenate([o[j] for o in outs], axis=0) for j in range(4)]


# ------------------------------------------------------------------------------------- DP


class _Round(NamedTuple):
    cost: float
    eps: EntryPoints
    nodes: np.ndarray  # (n,) valid joint vectors per task
    goals: int
    ik_s: float
    dp_s: float


def _one_round(robot, prob, ik_config, objective, grid, k_centre, abc_centre, r: int) -> _Round:
    windows = np.asarray(prob.tasks.window, np.float64)
    n = windows.shape[0]
    dtype = prob.tasks.coeffs.dtype
    k, abc, goal_ok = _grid(windows, grid, k_centre, abc_centre, r)
    G = k.shape[1]
    t0 = time.perf_counter()
    # the goals on the task bucket (row by row, jaxseq._buckets), the IK in fixed-size chunks
    p_goal, R_goal = (np.asarray(x) for x in on_task_rows(
        lambda t, k, abc: _grid_goals(t, prob.tool_length, k, abc), n, prob.tasks, np.asarray(k, dtype),
        np.asarray(abc, dtype)))
    # IK of the real goals only; a padded goal has no valid joint vector
    real = np.flatnonzero(goal_ok.reshape(-1))
    solved = _solve_all(robot, ik_config, p_goal.reshape(-1, 3)[real], R_goal.reshape(-1, 3, 3)[real],
                        grid.ik_chunk, prob.collision)
    base_q, base_valid, q, valid = (np.zeros((n * G, *x.shape[1:]), x.dtype) for x in solved)
    for full, part in zip((base_q, base_valid, q, valid), solved):
        full[real] = part
    ik_s = time.perf_counter() - t0
    M = q.shape[1]
    q = q.reshape(n, G * M, 6)
    valid = valid.reshape(n, G * M)
    counts = valid.sum(axis=1)
    for t in np.flatnonzero(counts == 0):
        raise ValueError(f"global initialiser: task {int(t)} (tour position): no grid goal is reachable")
    # pack each layer's valid joint vectors to the front: the DP's loops stop at a layer's
    # last valid node, so its node axis can be every slot of the grid (a shape fixed by the
    # settings and G's bucket, not by the instance's IK solution counts)
    K = G * M
    node = np.zeros((n, K), np.int64)
    node_ok = np.zeros((n, K), bool)
    for t in range(n):
        idx = np.flatnonzero(valid[t])
        node[t, : idx.size], node[t, idx.size :] = idx, idx[0]
        node_ok[t, : idx.size] = True
    goal_of = node // M  # (n, K) goal index of every node
    rows = np.arange(n)[:, None]
    feats = np.concatenate([q[rows, node], p_goal[rows, goal_of]], axis=-1)  # (n, K, 9)
    pair = objective.static_pair_cost(prob.v_max, prob.a_max)
    home = None
    if bool(prob.has_home):
        home = jnp.concatenate([prob.home_q, prob.home_p]).astype(dtype)
    t0 = time.perf_counter()
    res = cyclic_layered_dp(device_array(feats, dtype), node_ok, FeatureCost(pair), home=home,
                            method=grid.method)
    choice = np.asarray(res.choice)
    dp_s = time.perf_counter() - t0
    t = np.arange(n)
    g = goal_of[t, choice]
    eps = EntryPoints(
        k=device_array(k[t, g], dtype),
        abc=device_array(abc[t, g], dtype),
        q=device_array(feats[t, choice, :6], dtype),
        p=device_array(p_goal[t, g], dtype),
        branches=device_array(base_q.reshape(n, G, -1, 6)[t, g], dtype),
        branch_valid=device_array(base_valid.reshape(n, G, -1)[t, g]),
    )
    return _Round(float(res.cost), eps, counts, int(goal_ok.sum(axis=1).max()), ik_s, dp_s)


def warm_grid_dp(robot, prob: ProblemArrays, objective: Objective, ik_config: _ik.IKConfig,
                 grid: GridSettings = GridSettings()) -> None:
    """Compile (and store) the grid DP's kernels for ``prob``'s task bucket and the node axis
    of round 0's grid, those a run needs only where its forward bound pass does not settle
    the tour included (:func:`jaxseq._layered_dp.warm_prune_kernels`; ``jaxseq warmup``)."""
    pair = FeatureCost(objective.static_pair_cost(prob.v_max, prob.a_max))
    warm_prune_kernels(pair, prob.tasks.window.shape[0], _node_axis(robot, prob, ik_config, grid), 9,
                       np.dtype(prob.tasks.coeffs.dtype))


def _node_axis(robot, prob: ProblemArrays, ik_config: _ik.IKConfig, grid: GridSettings) -> int:
    """The node axis ``K = G * M`` of round 0's DP, derived without solving the grid: goals
    per task ``G`` (:func:`_grid`'s bucket) times the IK slots per goal ``M``
    (:func:`jaxseq._configuration.candidate_slots`, the width of :func:`_solve_chunk`'s
    candidate set; tests/test_global.py checks the axis against a real round's)."""
    windows = np.asarray(prob.tasks.window, np.float64)
    mid = window_middle_host(prob.tasks).astype(np.float64)
    G = _grid(windows, grid.check(), np.zeros(windows.shape[0]), mid, 0)[0].shape[1]
    return G * candidate_slots(robot, ik_config)


def global_initial_solution(robot, prob: ProblemArrays, eps_paper: EntryPoints, objective: Objective,
                            ik_config: _ik.IKConfig, grid: GridSettings = GridSettings(),
                            return_info: bool = False):
    """The best closed tour over the entry-point grid, for the fixed tour order of ``prob``.

    Args:
      robot: :class:`jaxseq.Robot` (static).
      prob: the problem in tour order (:func:`jaxseq.problem_arrays`).
      eps_paper: the paper's initial entry points ``(n, ...)`` (anchor of the k grid, and
        the fallback: the result is never worse than it under ``objective``).
      objective: minimised cost (its pair cost drives the DP).
      ik_config: IK settings; ``include_2pi`` adds every in-limit 2pi variant as nodes.
      grid: :class:`GridSettings`.
      return_info: also return a :class:`GlobalInfo`.

    Returns:
      :class:`EntryPoints` in tour order (``branches`` = the base IK set of each chosen
      goal), or ``(eps, info)`` with ``return_info``.
    """
    grid = grid.check()
    n = int(prob.tasks.coeffs.shape[0])
    if eps_paper.k.shape != (n,):
        raise ValueError(f"global initialiser: eps_paper has {eps_paper.k.shape[0]} entry points for {n} tasks")
    k_centre = np.asarray(eps_paper.k, np.float64)
    abc_centre = np.asarray(eps_paper.abc, np.float64)
    rounds = []
    best = None
    for r in range(grid.coarse_to_fine + 1):
        rd = _one_round(robot, prob, ik_config, objective, grid, k_centre, abc_centre, r)
        rounds.append(rd)
        if best is None or rd.cost < best.cost:
            best = rd
        k_centre = np.asarray(best.eps.k, np.float64)
        abc_centre = np.asarray(best.eps.abc, np.float64)
    cost = float(tour_objective(objective, prob, best.eps))
    paper_cost = float(tour_objective(objective, prob, eps_paper))
    if cost <= paper_cost:
        eps, source, out_cost = best.eps, "grid", cost
    else:
        eps, source, out_cost = eps_paper, "paper", paper_cost
    if not return_info:
        return eps
    info = GlobalInfo(source, out_cost, paper_cost, tuple(rd.cost for rd in rounds), best.goals,
                      best.nodes, sum(rd.ik_s for rd in rounds), sum(rd.dp_s for rd in rounds))
    return eps, info
