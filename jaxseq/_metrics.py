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


def move_time(q_from, q_to, v_max, a_max):
    """Synchronous PTP time ``(*b)`` s from ``q_from`` to ``q_to`` ``(*b, 6)`` rad.

    ``v_max, a_max``: ``(6,)`` rad/s, rad/s² (or broadcastable to ``(*b, 6)``).
    """
    return jnp.max(joint_move_time(q_to - q_from, v_max, a_max), axis=-1)


def _norm(x):
    return jnp.sqrt(jnp.sum(x * x, axis=-1))


def pair_cost(metric: str, q_from, q_to, p_from, p_to, v_max, a_max):
    """Cost ``(*b)`` of moving ``q_from -> q_to`` ``(*b, 6)``; ``p_*`` the flange positions ``(*b, 3)``.

    ``metric`` is static: one of :data:`METRICS`.  ``p_*`` are only read by
    ``tspace``; ``v_max, a_max`` only by ``time``.
    """
    check_metric(metric)
    if metric == "tspace":
        return _norm(p_to - p_from)
    if metric == "cspace":
        return _norm(q_to - q_from)
    return move_time(q_from, q_to, v_max, a_max)
