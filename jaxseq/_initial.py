"""The paper's initial solution (section IV, "Initialization").

Order and Cartesian entry points come from :func:`jaxseq._cih.cih_tour` (CIH + 2-opt on
T-space distances); orientations sit at the window middles (the caller builds the goal
poses); configurations are the exact cheapest closed tour through the layered graph of
every entry point's IK solutions, :func:`initial_configurations` below (the paper uses
Dijkstra; the layered DP of :mod:`jaxseq._layered_dp` is exact for the closed tour).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from ._cih import CIHResult, cih_tour
from ._layered_dp import DPResult, cyclic_layered_dp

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
    feats = jnp.concatenate([q_sets, jnp.broadcast_to(p_flange[:, None, :], (n, K, 3))], axis=-1)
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


__all__ = ["CIHResult", "cih_tour", "initial_configurations"]
