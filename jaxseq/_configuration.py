"""Stage 3 (paper Alg. 4, OptimizeConfiguration): the IK branch of a probe.

For a probe ``(k, a, b, c)`` of entry point ``i``: its goal pose, every IK solution of
it (warm-started from known branches, or full discovery), and the solution with the
least cost to the two neighbouring configurations (near-ties by :func:`choose_solution`).  With ``IKConfig.warm_outside`` (the
default) the known branches include those outside the joint limits, tracked through a
wider box (``_ik._tracking_static``): a branch out of limits at the best probe so far comes
back at a probe where it is in them, as the closed form's would (without it, and with 3 warm iterations, Stage-2 probes
missed closed-form branches: ``scripts/bench_ik.py --probes-only``, docs/benchmarks.md).  Exhaustive over the whole set,
2pi variants included when enabled.  Unreachable probes cost ``inf``.

With ``prob.collision`` set, a joint vector that collides (:mod:`jaxseq._collision`) is
invalid before the argmin.  The ``+-2pi`` variants of A1/A4/A6 have the same geometry as
their base branch, so clearance is computed on the ``K_base`` base branches only and
the verdict broadcast to the variants.  A probe whose every solution collides costs
``inf``, like an unreachable one.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _ik, _metrics
from ._collision import robot_collision_free
from ._entry_points import Neighbours, ProblemArrays
from ._goal import entry_goal
from ._objective import improves


class Choice(NamedTuple):
    """The best configuration of one probe (add leading axes when batched)."""

    cost: jax.Array  # () whole-tour objective with this probe; inf if unreachable
    q: jax.Array  # (6,) rad
    p: jax.Array  # (3,) m, flange position of the goal
    branches: jax.Array  # (K_base, 6) base IK solutions: the warm start for the next probes
    branch_valid: jax.Array  # (K_base,) converged (outside the limits too, with IKConfig.warm_outside)
    n_solutions: jax.Array  # () int, valid joint vectors the choice was made from
    n_removed: jax.Array  # () int, joint vectors (variants included) the collision check removed


def zero_choice(ik_config: "_ik.IKConfig", dtype, batch: tuple = ()) -> Choice:
    """A :class:`Choice` of zeros (NumPy) with the shapes and dtypes that
    :func:`optimize_configuration` returns for probes of shape ``batch`` in ``dtype``: the
    batched kernels' state before their first start, made on the host without tracing Stage 3
    (``tests/test_rubber_band.py`` checks it against the trace).  ``int`` counts are jax's
    default integer (``jnp.sum`` of a mask)."""
    count = jax.dtypes.canonicalize_dtype(np.int64)
    K = ik_config.max_branches
    z = lambda shape, dt=dtype: np.zeros(batch + shape, dt)  # noqa: E731
    return Choice(z(()), z((6,)), z((3,)), z((K, 6)), z((K,), bool), z((), count), z((), count))


def base_config(ik_config: "_ik.IKConfig") -> "_ik.IKConfig":
    """The IK settings that return base branches only (variants are added here)."""
    return ik_config._replace(include_2pi=False)


def probe_goal(prob: ProblemArrays, i, k, abc):
    """Goal flange pose ``(p (*b, 3), R (*b, 3, 3))`` of tasks ``i`` at ``k`` with angles
    ``abc (*b, 3)`` rad: node frame and goal in one fused kernel."""
    return entry_goal(prob.tasks, i, k, abc[..., 0], abc[..., 1], abc[..., 2], prob.tool_length)


def optimize_configuration(robot, ik_config, pair_cost, prob: ProblemArrays, nbrs: Neighbours,
                           i, k, abc, warm=None) -> Choice:
    """Stage 3 for the probes ``(k (*b), abc (*b, 3) rad)`` of entry point ``i`` (``k``
    broadcast against ``abc``'s leading axes; one probe: ``*b = ()``), every field of the
    returned :class:`Choice` with leading ``(*b)``.  ``warm = (branches (*w, K_base, 6),
    valid (*w, K_base))`` with ``*w`` broadcast to ``*b`` (a warm start the probes share), or
    None.

    Probes are independent: a probe's choice is the one it gets alone.  Natively batched
    rather than vmapped over probes, because each ``vmap`` level re-batches every inner
    kernel when the batched kernels of :mod:`jaxseq._batch` are traced.  Pure and
    traceable; ``robot``/``ik_config`` static, ``pair_cost`` a closure from
    :meth:`jaxseq._objective.Objective.pair_cost`.
    """
    p_goal, R_goal = probe_goal(prob, i, k, abc)
    batch = p_goal.shape[:-1]
    base_cfg = base_config(ik_config)
    outside = ik_config.warm_outside
    if warm is None:
        base = _ik.ik_solve(robot, p_goal, R_goal, base_cfg, outside=outside)
    else:
        q_warm, v_warm = (jnp.broadcast_to(w, batch + w.shape[w.ndim - n:]) for w, n in zip(warm, (2, 1)))
        base = _ik.ik_refine(robot, p_goal, R_goal, q_warm, v_warm,
                             base_cfg._replace(refine_iters=ik_config.warm_iters), outside=outside,
                             early_stop=ik_config.warm_early_stop)
    # the tracked set may hold branches outside the limits (IKConfig.warm_outside): they stay in
    # the warm start, the choice is among the usable ones
    usable = base.valid & _ik.in_limits(robot, base.q) if outside else base.valid
    q_all, valid, n_removed = candidate_set(robot, ik_config, prob.collision, base.q, usable)
    p_cand = p_goal[..., None, :]  # (*b, 1, 3): one goal for the M joint vectors of a probe
    edge = pair_cost(nbrs.q_prev, q_all, nbrs.p_prev, p_cand) + pair_cost(q_all, nbrs.q_next, p_cand, nbrs.p_next)
    edge = jnp.where(valid, edge, jnp.inf)
    j = choose_solution(nbrs.others + edge, q_all, nbrs.q_prev, nbrs.q_next)
    return Choice(
        cost=nbrs.others + jnp.take_along_axis(edge, j[..., None], axis=-1)[..., 0],
        q=jnp.take_along_axis(q_all, j[..., None, None], axis=-2)[..., 0, :],
        p=p_goal,
        branches=base.q,
        branch_valid=base.valid,
        n_solutions=jnp.sum(valid, axis=-1),
        n_removed=n_removed,
    )


def choose_solution(cost, q, q_prev, q_next):
    """Index ``(*b)`` of Stage 3's choice among ``M`` joint vectors ``q (*b, M, 6)`` rad with
    whole-tour costs ``cost (*b, M)`` (``inf``: invalid), ``q_prev``, ``q_next`` ``(6,)`` or
    ``(*b, 1, 6)``: among those within :data:`IMPROVE_RTOL` of the least
    (the best does not :func:`improves` on them), the least C-space detour ``|q - q_prev| +
    |q_next - q|``, then the first.  Why: with the time metric whole sets of branches tie (a move
    lasts as long as its slowest joint; T-space ties every branch of a pose), and a plain argmin
    would give the tie to the IK solver's slot order, which differs between solvers (the closed
    form of :mod:`jaxseq.reference`) and which float32 rounding reorders.  For the pure C-space
    metric the rule is the argmin.  Traceable."""
    best = jnp.min(cost, axis=-1, keepdims=True)
    near = jnp.isfinite(cost) & ~improves(best, cost)
    cspace = lambda a, b: _metrics.pair_cost("cspace", a, b, None, None, None, None)  # noqa: E731
    detour = cspace(q_prev, q) + cspace(q, q_next)
    return jnp.argmin(jnp.where(near, detour, jnp.inf), axis=-1)


def candidate_slots(robot, ik_config) -> int:
    """``M``: the joint vectors per pose of :func:`candidate_set` on the base IK's
    ``max_branches`` branches (times every ``+-2 pi`` variant slot with ``include_2pi``)."""
    return ik_config.max_branches * (_ik.variant_slots(robot) if ik_config.include_2pi else 1)


def candidate_set(robot, ik_config, collision, q_base, valid_base):
    """Every joint vector Stage 3 chooses from: ``(q (*b, M, 6), valid (*b, M), n_removed
    (*b,))`` for base branches ``q_base (*b, K_base, 6)``; ``valid`` excludes vectors that
    collide under ``collision`` (``ProblemArrays.collision``; None: no check), ``n_removed``
    counts them (variants included)."""
    free = valid_base
    if collision is not None:
        free = valid_base & robot_collision_free(robot, q_base, collision)
    if ik_config.include_2pi:
        # exhaustive over every in-limit variant; no compaction (a sort) is needed for an argmin
        q_all, valid = _ik.enumerate_2pi_variants(robot, q_base, free)
        unchecked = _ik.enumerate_2pi_variants(robot, q_base, valid_base)[1] if collision is not None else valid
    else:
        q_all, valid, unchecked = q_base, free, valid_base
    return q_all, valid, jnp.sum(unchecked, axis=-1) - jnp.sum(valid, axis=-1)
