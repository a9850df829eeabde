"""The optimiser's state: one entry point per task, in tour order, and the problem as arrays.

Both are pytrees of arrays, so the jitted stages take them as traced arguments and a
research sweep can stack many problems along a leading axis.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class ProblemArrays(NamedTuple):
    """A problem in tour order, as traced arrays.  Angles rad, lengths m.

    ``tasks`` is the contour pytree of :mod:`jaxseq._contour` (task ``i`` is the i-th
    of the tour).  ``home_q``/``home_p`` are only read where ``has_home`` is true.

    ``n_tasks`` (traced) is the number of real tasks: a batch of problems stacks
    instances of different sizes by padding each to a common ``n`` (tasks
    ``n_tasks..n-1`` repeat the last real one, see :mod:`jaxseq._batch`); moves to
    and from padded tasks weigh zero and the tour closes at task ``n_tasks - 1``.
    ``collision``: :class:`jaxseq._collision.CollisionArrays` (environment padded to a
    fixed geom count, margin, self flag; traced, so problems stack), or None for no
    collision check (a different pytree structure: its own compilation).
    """

    tasks: object  # jaxseq._contour.Tasks
    tool_length: jax.Array  # ()
    home_q: jax.Array  # (6,)
    home_p: jax.Array  # (3,) flange position at home
    has_home: jax.Array  # () bool
    v_max: jax.Array  # (6,) rad/s
    a_max: jax.Array  # (6,) rad/s^2
    n_tasks: jax.Array  # () int32, real tasks (<= the arrays' n)
    collision: object = None  # jaxseq._collision.CollisionArrays | None


class EntryPoints(NamedTuple):
    """``EP_i = (T_i, k, a, b, c, conf)`` for every task of the tour, plus its IK branches.

    ``branches`` are the base IK solutions (no 2pi variants) of the entry point's goal:
    the warm start for probes near it.
    """

    k: jax.Array  # (n,) contour parameter in [0, 1)
    abc: jax.Array  # (n, 3) rad: polar angle a, azimuth b, roll c
    q: jax.Array  # (n, 6) rad: the chosen configuration
    p: jax.Array  # (n, 3) m: flange position of the goal (what tspace measures)
    branches: jax.Array  # (n, K_base, 6) rad
    branch_valid: jax.Array  # (n, K_base) bool


def replace_entry(eps: EntryPoints, i, k, abc, q, p, branches, branch_valid) -> EntryPoints:
    """``eps`` with entry point ``i`` replaced (functional update)."""
    return EntryPoints(
        eps.k.at[i].set(k),
        eps.abc.at[i].set(abc),
        eps.q.at[i].set(q),
        eps.p.at[i].set(p),
        eps.branches.at[i].set(branches),
        eps.branch_valid.at[i].set(branch_valid),
    )


class Neighbours(NamedTuple):
    """What Stage 3 needs of the rest of the tour when entry point ``i`` moves."""

    q_prev: jax.Array  # (6,)
    p_prev: jax.Array  # (3,)
    q_next: jax.Array  # (6,)
    p_next: jax.Array  # (3,)
    others: jax.Array  # () cost of every move that does not touch entry point i


def ordered_sum(x):
    """``x (*b, m)`` summed over its last axis strictly left to right (m static).

    ``jnp.sum`` lets XLA reassociate, and its vectorised CPU reduction groups terms by
    the array's shape: the rounding then depends on the batch a row is in and on
    padding.  Element-wise adds in a fixed order round the same for every row whatever
    its mates, and the zeros of padded tasks add exactly nothing wherever they sit."""
    out = x[..., 0]
    for j in range(1, x.shape[-1]):
        out = out + x[..., j]
    return out


def tour_nodes(prob: ProblemArrays, eps: EntryPoints):
    """Joint vectors ``(n + 1, 6)`` and flange positions ``(n + 1, 3)``: node 0 is home,
    node ``i + 1`` is entry point ``i``.  Home is always in the arrays so that shapes
    never depend on data; :func:`move_list` gives it zero weight when there is none."""
    q = jnp.concatenate([prob.home_q[None], eps.q], axis=0)
    p = jnp.concatenate([prob.home_p[None], eps.p], axis=0)
    return q, p


def move_list(prob: ProblemArrays, n: int):
    """Every move of the tour as node-index pairs into :func:`tour_nodes`, with weights.

    ``n`` (static) is the arrays' task count, ``m = prob.n_tasks`` (traced) the real
    one.  Returns ``(src, dst, w)``, each ``(n + 2,)``: home->EP_0, EP_j->EP_{j+1}
    (j < n-1), EP_{m-1}->home, and the closing EP_{m-1}->EP_0.  The two home moves
    weigh 1 when the problem has a home, the closing move when it has not; the moves
    EP_j->EP_{j+1} with ``j + 1 >= m`` (into padding) weigh 0.
    """
    nodes = jnp.arange(1, n + 1, dtype=jnp.int32)
    m = jnp.asarray(prob.n_tasks, jnp.int32)
    src = jnp.concatenate([jnp.array([0], jnp.int32), nodes[:-1], jnp.stack([m, m])])
    dst = jnp.concatenate([jnp.array([1], jnp.int32), nodes[1:], jnp.array([0, 1], jnp.int32)])
    h = prob.has_home.astype(prob.tool_length.dtype)
    inner = (nodes[1:] <= m).astype(h.dtype)  # move EP_j -> EP_{j+1} is real iff j + 1 < m
    w = jnp.concatenate([h[None], inner, h[None], (1 - h)[None]])
    return src, dst, w


def move_costs(prob: ProblemArrays, eps: EntryPoints, pair_cost):
    """``(cost (n + 2,), weight (n + 2,), src, dst)`` of every move under ``pair_cost``.

    ``pair_cost(q_from, q_to, p_from, p_to) -> (*b)`` is element-wise over a batch.
    """
    q, p = tour_nodes(prob, eps)
    src, dst, w = move_list(prob, eps.q.shape[0])
    return pair_cost(q[src], q[dst], p[src], p[dst]), w, src, dst


def tour_cost(prob: ProblemArrays, eps: EntryPoints, pair_cost) -> jax.Array:
    """Cost of the whole closed tour under ``pair_cost``."""
    c, w, _, _ = move_costs(prob, eps, pair_cost)
    return ordered_sum(w * c)


def neighbours(prob: ProblemArrays, eps: EntryPoints, i, pair_cost) -> Neighbours:
    """The configurations before and after entry point ``i`` in the tour, and the cost
    of every move that does not touch it (summed, not subtracted, so exact).
    ``i < prob.n_tasks``: a padded task has no place in the tour."""
    m = jnp.asarray(prob.n_tasks, jnp.int32)
    q, p = tour_nodes(prob, eps)
    i = jnp.asarray(i, jnp.int32)
    node = i + 1
    first, last = i == 0, i == m - 1
    prev = jnp.where(first, jnp.where(prob.has_home, 0, m), node - 1)
    nxt = jnp.where(last, jnp.where(prob.has_home, 0, 1), node + 1)
    c, w, src, dst = move_costs(prob, eps, pair_cost)
    untouched = (src != node) & (dst != node)
    others = ordered_sum(jnp.where(untouched, w * c, 0.0))
    return Neighbours(q[prev], p[prev], q[nxt], p[nxt], others)
