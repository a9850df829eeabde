"""The objective: which metric the optimiser minimises, as a pair cost between tour nodes.

A newcomer swaps the metric here and nowhere else: every stage calls
``objective.pair_cost(prob)`` and sums what it returns over moves.

Two optional terms change what the searches see, never what is reported:

* ``cspace_weight`` w: every move costs ``metric + w * cspace``, a tie-breaker for
  ``time`` (a move's time is its slowest joint's, so most probes leave it unchanged);
* ``temperature`` T > 0 (``time`` only): the max over joints becomes the smooth
  log-sum-exp ``T log sum_j exp(t_j / T)`` (s), an upper bound within ``T log 6`` of the
  exact time.  The gradient polish (:mod:`jaxseq._polish`) needs it; the rubber band
  may use it for its inner searches.

The reported metrics (:func:`tour_metrics`) are always the exact, unweighted ones, and
:meth:`Objective.exact` is the objective with the surrogate switched off.  With a
surrogate the rubber band's cost of record (its history's ``objective``) is the
surrogate's, and a step is kept only if it also leaves the exact objective
(:meth:`Objective.exact_value`) no higher; the polish accepts on the exact objective.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _aot, _metrics


# A step must lower the cost by more than this fraction of it to count as a gain (Stage 1's
# accept, Stage 2's move, the exact recheck of record, the stall test).  Why: float32
# rounds a tour sum of m moves by up to m/2 ulp (2^-23 ~ 1.2e-7) of the total, and the
# probe's cost (``others + edge``) is summed in another order than the exact recheck;
# with the time metric many probes tie exactly (a move lasts as long as its slowest
# joint), so a threshold at zero lets that rounding, which differs between kernel
# shapes, decide.  1e-5 is ~84 ulp: above the rounding of tours up to ~150 moves, and
# far below a gain worth moving for (10 us on a 1 s tour).  The same in float64.
IMPROVE_RTOL = 1e-5


def improves(new, old):
    """``new`` beats ``old`` by more than :data:`IMPROVE_RTOL` of ``old`` (costs are >= 0;
    ``old = inf`` is beaten by any finite ``new``).  Floats or arrays, traceable."""
    return new < old * (1.0 - IMPROVE_RTOL)


def best_index(costs):
    """The best of ``costs (m,)`` (m static), near-equal ones in index order: scanning in
    order, a cost replaces the incumbent only if it :func:`improves` on it.  So rounding
    cannot reorder probes whose costs tie to within :data:`IMPROVE_RTOL`.  Traceable."""
    j, best = jnp.zeros((), jnp.int32), costs[0]
    for idx in range(1, costs.shape[0]):
        better = improves(costs[idx], best)
        j, best = jnp.where(better, idx, j), jnp.where(better, costs[idx], best)
    return j


class Objective(NamedTuple):
    """Static (hashable) description of the minimised cost.

    ``metric`` is one of ``tspace`` (m), ``cspace`` (rad) or ``time`` (s);
    ``cspace_weight`` (s/rad for time) and ``temperature`` (s) as in the module docstring.
    """

    metric: str = "time"
    cspace_weight: float = 0.0
    temperature: float = 0.0

    def exact(self) -> "Objective":
        """The same objective without the smooth surrogate."""
        return self._replace(temperature=0.0)

    def smooth(self, temperature: float) -> "Objective":
        """The same objective with the log-sum-exp surrogate at ``temperature`` (s)."""
        return self._replace(temperature=float(temperature))

    def exact_value(self, tspace: float, cspace: float, time: float) -> float:
        """The exact objective of a tour from its exact metrics (m, rad, s)."""
        return {"tspace": tspace, "cspace": cspace, "time": time}[self.metric] + self.cspace_weight * cspace

    def describe(self) -> str:
        """``'time + 0.01 x cspace (log-sum-exp, T = 0.005 s)'``: the printed name of the objective."""
        s = self.metric
        if self.cspace_weight:
            s += f" + {self.cspace_weight:g} x cspace"
        if self.temperature and self.metric == "time":
            s += f" (log-sum-exp, T = {self.temperature:g} s)"
        return s

    def check(self) -> "Objective":
        """Raise a one-line ``ValueError`` for an unknown metric or a negative weight or
        temperature; return self."""
        if self.metric not in _metrics.METRICS:
            raise ValueError(f"metric: expected one of {_metrics.METRICS}, got {self.metric!r}")
        if not (self.temperature >= 0 and self.cspace_weight >= 0):
            raise ValueError("objective: cspace_weight and temperature must be >= 0, "
                             f"got {self.cspace_weight!r}, {self.temperature!r}")
        return self

    def pair_cost(self, prob):
        """``f(q_from, q_to, p_from, p_to) -> (*b)`` with the problem's speed limits."""
        metric, w, temp = self.check()
        smooth = temp > 0

        def f(q_from, q_to, p_from, p_to):
            if smooth and metric == "time":
                c = smooth_move_time(q_from, q_to, prob.v_max, prob.a_max, temp)
            elif smooth:
                c = _smooth_norm(p_to - p_from if metric == "tspace" else q_to - q_from)
            else:
                c = _metrics.pair_cost(metric, q_from, q_to, p_from, p_to, prob.v_max, prob.a_max)
            if w:
                dc = (_smooth_norm(q_to - q_from) if smooth else
                      _metrics.pair_cost("cspace", q_from, q_to, p_from, p_to, prob.v_max, prob.a_max))
                c = c + w * dc
            return c

        return f

    def arrays(self, dtype, shape=()) -> "ObjectiveArrays":
        """This objective as :class:`ObjectiveArrays` of ``shape`` (NumPy; ``dtype`` the
        problems' float dtype), the form the rubber band's batched kernels take."""
        self.check()  # a bad metric or weight fails here, on the host
        return ObjectiveArrays(np.full(shape, _metrics.METRICS.index(self.metric), np.int32),
                               np.full(shape, self.cspace_weight, dtype), np.full(shape, self.temperature, dtype),
                               smooth=self.temperature > 0)

    def static_pair_cost(self, v_max, a_max) -> "StaticPairCost":
        """Like :meth:`pair_cost` with the speed limits baked in, as a callable that hashes
        and compares by value ``(objective, limits)``: functions that take the cost as a
        static jit argument (the layered DP) then trace once per value, not per call."""
        v = tuple(float(x) for x in np.asarray(v_max).ravel())
        a = tuple(float(x) for x in np.asarray(a_max).ravel())
        return StaticPairCost(self, v, a)


@functools.partial(jax.tree_util.register_dataclass, data_fields=["metric", "cspace_weight", "temperature"],
                   meta_fields=["smooth"])
@dataclasses.dataclass(frozen=True)
class ObjectiveArrays:
    """An :class:`Objective` as traced arrays ``(*b)`` (:meth:`Objective.arrays`): the form the
    rubber band's batched kernels take, so that one compilation serves every metric and
    tie-breaker weight (each row of a batch its own), where a static objective compiled once
    each.  ``smooth`` (the surrogate on, ``temperature > 0``) stays static: the log-sum-exp costs
    a third of the rubber band's run when it is computed for every pair.

    :meth:`pair_cost` computes every metric's cost with the expressions of
    :meth:`Objective.pair_cost` and selects the row's with ``jnp.where``, which rounds nothing.
    So the values are the static form's up to the fma contractions XLA:CPU chooses for each
    program (an ulp; ``tests/test_metrics.py``), which every decision's
    :data:`IMPROVE_RTOL` absorbs.  Values only: the gradient polish differentiates the static form.
    """

    metric: jax.Array  # (*b) int32, index into _metrics.METRICS
    cspace_weight: jax.Array  # (*b) as Objective's
    temperature: jax.Array  # (*b) s; read only when smooth
    smooth: bool = False

    def pair_cost(self, prob):
        """``f(q_from, q_to, p_from, p_to) -> (*b)``, as :meth:`Objective.pair_cost`."""
        metric, w, temp = self.metric, self.cspace_weight, self.temperature

        def f(q_from, q_to, p_from, p_to):
            if self.smooth:
                costs = {"tspace": _smooth_norm(p_to - p_from), "cspace": _smooth_norm(q_to - q_from),
                         "time": smooth_move_time(q_from, q_to, prob.v_max, prob.a_max, temp)}
            else:
                costs = {m: _metrics.pair_cost(m, q_from, q_to, p_from, p_to, prob.v_max, prob.a_max)
                         for m in _metrics.METRICS}
            c = costs[_metrics.METRICS[-1]]
            for j in range(len(_metrics.METRICS) - 2, -1, -1):
                c = jnp.where(metric == j, costs[_metrics.METRICS[j]], c)
            dc = costs["cspace"]
            # a zero weight adds an exact 0.0 (0 * 0), as the static form adds nothing (0 * inf
            # would be nan); ``c + w * dc`` itself as there, where XLA:CPU may contract it to an fma
            return c + w * jnp.where(w > 0, dc, 0.0)

        return f


# a norm whose gradient stays finite at 0 (coincident nodes); 1e-9 rad/m is far below
# every tolerance, so the value differs from the exact norm by < 1e-9
_NORM_EPS = 1e-9


def _smooth_norm(x):
    return jnp.sqrt(_metrics.sum_squares(x) + _NORM_EPS**2) - _NORM_EPS


def smooth_move_time(q_from, q_to, v_max, a_max, temperature: float):
    """Log-sum-exp surrogate ``(*b)`` s of :func:`jaxseq._metrics.move_time`.

    ``T log sum_j exp(t_j / T)`` over the six per-joint times ``t_j`` (s): smooth in the
    joint angles wherever the joints move, ``>= max_j t_j`` and ``<= max_j t_j + T log 6``.
    """
    t = _metrics.joint_move_time(q_to - q_from, v_max, a_max)
    return temperature * jax.nn.logsumexp(t / temperature, axis=-1)


def tour_metrics(prob, eps):
    """All three exact metrics of the tour: ``(tspace m, cspace rad, time s)``, each ``()``."""
    from ._entry_points import tour_cost  # local: _entry_points is a leaf module

    return tuple(tour_cost(prob, eps, Objective(m).pair_cost(prob)) for m in _metrics.METRICS)


def exact_costs(objective, prob, eps):
    """Exact ``(objective, tspace, cspace, time)`` of one tour, each ``()``: the costs of
    record.  ``objective``: an :class:`Objective` or its :class:`ObjectiveArrays`.  Traceable."""
    from ._entry_points import tour_cost

    return (tour_cost(prob, eps, objective.pair_cost(prob)), *tour_metrics(prob, eps))


# The jitted tour costs every host loop calls (the one home: the global DP's fallback, the
# polish's accept, the start's metrics of record).  Called from the host, they run on the
# task bucket (padded tasks weigh zero and add exact zeros, so the values are the unpadded
# tour's), so that a stored executable serves every task count of a bucket.
@functools.partial(_aot.jit, static_argnames=("objective",))
def _tour_objective(objective: Objective, prob, eps) -> jax.Array:
    from ._entry_points import tour_cost

    return tour_cost(prob, eps, objective.pair_cost(prob))


@_aot.jit
def _exact_metrics(prob, eps):
    return tour_metrics(prob, eps)


def _on_bucket(prob, eps):
    from ._buckets import on_task_bucket

    return (prob, eps) if isinstance(eps.q, jax.core.Tracer) else on_task_bucket(prob, eps)


def tour_objective(objective: Objective, prob, eps) -> jax.Array:
    """``()``: the tour's cost under ``objective`` (its pair cost, surrogate included), jitted."""
    return _tour_objective(objective, *_on_bucket(prob, eps))


def exact_metrics(prob, eps):
    """:func:`tour_metrics`, jitted: ``(tspace, cspace, time)``, each ``()``."""
    return _exact_metrics(*_on_bucket(prob, eps))


class _Limits(NamedTuple):
    v_max: np.ndarray
    a_max: np.ndarray


class StaticPairCost(NamedTuple):
    """``objective``'s pair cost ``(q_from, q_to, p_from, p_to) -> (...)`` under fixed limits
    ``v_max`` (rad/s) and ``a_max`` (rad/s^2), six floats each; a NamedTuple, so it hashes
    and compares by value and is a valid static jit argument."""

    objective: Objective
    v_max: tuple
    a_max: tuple

    def __call__(self, q_from, q_to, p_from, p_to):
        f = self.objective.pair_cost(_Limits(np.asarray(self.v_max), np.asarray(self.a_max)))
        return f(q_from, q_to, p_from, p_to)
