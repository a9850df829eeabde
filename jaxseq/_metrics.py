"""Costs of supporting moves (DESIGN.md §1); a whole tour sums them (:func:`jaxseq._entry_points.tour_cost`).

* ``tspace``: Euclidean distance between consecutive flange positions (m);
* ``cspace``: Euclidean distance between consecutive joint vectors (rad, unweighted);
* ``time``: synchronous rest-to-rest point-to-point move time (s).  Each joint
  follows a trapezoidal velocity profile with its own ``v_max, a_max``; a joint
  that cannot reach ``v_max`` (``d < v²/a``) moves on a triangle,
  ``t = 2 sqrt(d / a)``, else ``t = d / v + v / a``; the move lasts as long as its
  slowest joint.

All functions are element-wise over leading batch axes and jit-able.
"""

from __future__ import annotations

import jax.numpy as jnp

from ._validate import Checker, Spec, raise_value_error

METRICS = ("tspace", "cspace", "time")
METRIC_SPEC = Spec("string", choices=METRICS)  # the one check of a metric's name (config, sweep, Objective)


def check_metric(metric: str, key: str = "metric", fail=raise_value_error) -> str:
    """``metric`` when it names one of :data:`METRICS`, else ``fail(msg)`` naming ``key``."""
    return Checker(fail).value(metric, key, METRIC_SPEC)


def joint_move_time(d, v_max, a_max):
    """Rest-to-rest time ``(*b)`` s of one joint travelling ``|d|`` rad (trapezoid/triangle)."""
    d = jnp.abs(d)
    v_max = jnp.asarray(v_max, d.dtype)
    a_max = jnp.asarray(a_max, d.dtype)
    triangle = d * a_max < v_max * v_max  # peak speed sqrt(d a) stays below v_max
    # sqrt only where it is used and its argument is > 0: the double `where` keeps
    # gradients finite (0, a subgradient of the cusp) at d = 0
    moving = triangle & (d > 0)
    t_tri = 2.0 * jnp.sqrt(jnp.where(moving, d / a_max, 1.0))
    t_trap = d / v_max + v_max / a_max
    return jnp.where(triangle, jnp.where(moving, t_tri, 0.0), t_trap)


def _fold_columns(op, column, m: int):
    """``op(...op(op(column(0), column(1)), column(2))..., column(m - 1))``: a reduction over a
    small last axis written column by column, each ``column(j)`` computed from its own slices.

    Why not ``jnp.max(x, -1)`` / ``jnp.sum``: XLA:CPU turns a reduce over a minor axis of 6
    into a scalar loop per output, in a fusion of its own whose ``(*b)`` result goes through
    memory, and it vectorises an element-wise chain on ``(*b, 6)`` shapes sliced at the end
    badly too; the layered DP evaluates its pair cost on rows of ``K`` destinations about a
    billion times, and at ``K = 8448`` the reduce form cost 18-29 ns a pair against 5 ns column
    by column (docs/benchmarks.md, "Grid DP").  Left to right, the order XLA:CPU's reduce
    takes in a kernel of its own: the same bits there (tests/test_metrics.py); fused into a
    larger kernel a reduce may be reordered, so values there can move by an ulp.  Values
    only: at a tie ``jnp.maximum`` splits the gradient 1/2, 1/4, ... where ``jnp.max``
    shares it equally (both subgradients; nothing differentiates the exact time).
    """
    acc = column(0)
    for j in range(1, m):
        acc = op(acc, column(j))
    return acc


def move_time(q_from, q_to, v_max, a_max):
    """Synchronous PTP time ``(*b)`` s from ``q_from`` to ``q_to`` ``(*b, 6)`` rad.

    ``v_max, a_max``: ``(6,)`` rad/s, rad/s² (or broadcastable to ``(*b, 6)``).
    """
    q_from, q_to = jnp.broadcast_arrays(q_from, q_to)
    m = q_to.shape[-1]
    v_max, a_max = (jnp.broadcast_to(x, jnp.shape(x)[:-1] + (m,)) for x in (v_max, a_max))
    return _fold_columns(jnp.maximum, lambda j: joint_move_time(
        q_to[..., j] - q_from[..., j], v_max[..., j], a_max[..., j]), m)


def sum_squares(x):
    """``sum_j x[..., j]^2`` ``(*b)`` of ``(*b, m)``, column by column (:func:`_fold_columns`)."""
    return _fold_columns(jnp.add, lambda j: x[..., j] * x[..., j], x.shape[-1])


def distance(x_from, x_to):
    """Euclidean distance ``(*b)`` between ``(*b, m)`` points (broadcast), column by column."""
    x_from, x_to = jnp.broadcast_arrays(x_from, x_to)
    return jnp.sqrt(_fold_columns(jnp.add, lambda j: (x_to[..., j] - x_from[..., j]) ** 2, x_to.shape[-1]))


def pair_cost(metric: str, q_from, q_to, p_from, p_to, v_max, a_max):
    """Cost ``(*b)`` of moving ``q_from -> q_to`` ``(*b, 6)``; ``p_*`` the flange positions ``(*b, 3)``.

    ``metric`` is static: one of :data:`METRICS`.  ``p_*`` are only read by
    ``tspace``; ``v_max, a_max`` only by ``time``.
    """
    check_metric(metric)
    if metric == "tspace":
        return distance(p_from, p_to)
    if metric == "cspace":
        return distance(q_from, q_to)
    return move_time(q_from, q_to, v_max, a_max)
