"""Exact shortest closed (or home-anchored) path through a layered graph, in JAX.

Layer ``i`` (tour order) holds ``K_i`` candidate nodes (padded to ``K`` with a ``valid``
mask); exactly one node is picked per layer and the cost of a pick is the sum of
``pair_cost`` over consecutive layers, the last layer joining back to the first (a closed
tour) or, with ``home``, ``home -> layer 0 -> ... -> layer n-1 -> home`` (an open path).

``pair_cost(x_from (..., D), x_to (..., D)) -> (...)`` must broadcast element-wise: the
``K_to x K_from`` matrix between two layers is built as one fused element-wise kernel from
``x_from[None, :, :]`` and ``x_to[:, None, :]`` and min-reduced in the same loop, never with
small ``dot``s (those cost ~1 us each on XLA:CPU, DESIGN.md section 3).  Write it as
scalar arithmetic on the ``x[..., d]`` columns.  NaN costs count as +inf.

The cycle is handled exactly, not by fixing the first layer's node:

* ``"all_starts"``: rotate the tour so the layer with the fewest valid nodes comes
  first, then run the forward DP once per start node of that layer, batched over the
  start nodes and scanned over the layers, closing each with the edge back to its own
  start.  Work ``O(K_min * sum_i K_i K_{i+1})`` pair costs.
* ``"prune"`` (exact too, for large layers, e.g. ~3,300 grid nodes per task): one
  forward and one backward pass of the *relaxed* problem (the tour may end at a
  different node of the cut layer than it started from) give, for every node ``v``,
  the cost ``LB(v)`` of the cheapest relaxed tour through it, a lower bound on every
  true tour through ``v``.  A feasible tour (the relaxed optimum, its cut-layer node
  re-chosen, then a few neighbour-wise sweeps) gives an upper bound ``UB``; every node
  with ``LB(v) > UB`` lies on no optimal tour and is dropped.  ``"all_starts"`` then
  runs on the pruned graph, rotated to its smallest pruned layer, taking start nodes
  in order of ``LB`` and stopping once the next start's bound cannot beat the best
  tour.  If ``UB`` equals the relaxed minimum, that tour is optimal and is returned
  after the forward pass alone.  Work ``2 sum_i K_i K_{i+1}`` plus ``all_starts`` on the
  survivors.  Pruning is exact for any real costs; its rounding tolerance assumes the
  tour cost is not a large cancellation of mixed-sign edge costs.
* ``"auto"``: ``"all_starts"`` when the smallest layer has at most ``_AUTO_DIRECT_KMIN``
  nodes or its work is at most ``_AUTO_DIRECT_PAIRS`` pair costs, else ``"prune"``.

Measured on the 2-core CPU (``scripts/bench_dp.py``): a pair cost of the synchronous-PTP
time metric was ~7-10 ns in float64 as a fused broadcast + minor-axis min-reduce; the
one-row passes now fold one source node at a time into a vector minimum
(:func:`_minplus_row`, ~1.8 ns a pair in float32 on one core); ``"prune"`` costs about two fused passes
(each pair cost evaluated twice) plus the survivors' exact stage.  The exact stage runs
many start rows at once, where each layer's cost matrix is built once and min-reduced in
blocks (see :func:`_step`), ~1 ns per pair and start.

With ``home`` the path is open and one forward pass, ``O(sum_i K_i K_{i+1})``, is exact.

The one-row passes work in tiles of ``_DST_TILE`` destinations and stop at the tile of
a layer's last valid node and after the last source with a finite value, so a node axis
padded far past the valid nodes (the grid initialiser's) costs no pair costs.

The host wrapper pads the layer count to its task bucket (:func:`jaxseq._buckets.bucket`)
so that tours of 17-24 tasks share one compilation: the padding layers, after the last,
are copies of it marked not ``real``, and every kernel passes values through them
(``lax.cond``: no work) and leaves them out of tour costs, so the result is the
unpadded graph's for any pair cost.

:func:`layered_dp` is the pure, jit- and vmap-able form (``"all_starts"`` on the padded
shapes, status in the result, no exceptions); :func:`cyclic_layered_dp` is the wrapper
that validates inputs on the host, raises a one-line error naming the empty layer, and
picks the method.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import _aot
from ._buckets import bucket, device_array, geometric_bucket

PairCost = Callable[[jax.Array, jax.Array], jax.Array]

STATUS_OK = 0
STATUS_EMPTY_LAYER = 1  # some layer has no valid node
STATUS_NO_FINITE_TOUR = 2  # every tour has an infinite (or NaN) cost

# "auto" runs all_starts directly below this many (start, pair) evaluations (docs/benchmarks.md)
# or when the smallest layer is this small: a batch of starts costs one matrix build per
# layer (~10 ns a pair) plus ~1 ns a pair per start, two relaxed passes ~20 ns a pair.
_AUTO_DIRECT_PAIRS = 3.0e7
_AUTO_DIRECT_KMIN = 8
# Start nodes per batched call of the exact per-start DP on a (pruned) graph.
_START_CHUNK = 64
# Smallest node-count bucket of a compacted (pruned) graph's layers; the buckets grow
# geometrically (jaxseq._buckets.geometric_bucket), so calls on graphs of similar size
# reuse compilations.
_PAD_BUCKET = 16


class DPResult(NamedTuple):
    """Result of a layered DP.

    choice: (n,) int32, node index picked in each layer (original layer order).
    cost: () float, total tour cost (+inf if infeasible).
    status: () int32, ``STATUS_OK``, ``STATUS_EMPTY_LAYER`` or ``STATUS_NO_FINITE_TOUR``.
    """

    choice: jax.Array
    cost: jax.Array
    status: jax.Array


# ----------------------------------------------------------------------------- kernels


def _sanitize(c: jax.Array) -> jax.Array:
    return jnp.where(jnp.isnan(c), jnp.inf, c)


_BLOCK = 8  # from-nodes per block of the multi-row min-plus


_ROWS = 8  # source nodes per source group and loop iteration of _minplus_row (unrolled)
# Source groups of _minplus_row: each loop iteration folds _ROWS sources of every group into
# a (_GROUPS, tile) running minimum, reduced over the groups at the end.  One group (a
# (tile,) minimum) left XLA:CPU's loop-body fusion too small to split over both cores
# well: 16 groups ran the 20-contour grid DP's row 20-25 % faster in wall time on the
# 2-core CPU, bit for bit the same values (docs/benchmarks.md, "Grid DP").
_GROUPS = 16
# Destinations per tile of _minplus_row: the tiles past a layer's last valid node are
# skipped, so a node axis padded far beyond the valid nodes costs no pair costs.
_DST_TILE = 2048


def _n_used(mask: jax.Array) -> jax.Array:
    """() int32: one past the last True of ``mask (K,)`` (0 if none)."""
    return jnp.max(jnp.where(mask, jnp.arange(mask.shape[0], dtype=jnp.int32) + 1, 0))


def _minplus_row(pair_cost: PairCost, V, x_src, x_dst, forward: bool, valid_dst=None, tile: int = _DST_TILE):
    """``out[j] = min_i V[i] + cost(i, j)`` for ONE row of values: ``V (K_src,)``,
    ``x_src (K_src, D)``, ``x_dst (K_dst, D)``; ``cost = pair_cost(x_src[i], x_dst[j])``
    when ``forward``, else ``pair_cost(x_dst[j], x_src[i])`` (a backward pass).
    ``valid_dst (K_dst,)``: where given, the tiles of ``tile`` destinations (static) past
    the one holding its last True are not computed (their ``out`` is +inf); callers mask
    invalid destinations themselves.

    A loop over source nodes, each one's costs to a tile of destinations an element-wise
    vector kernel folded into a running minimum over the tile.  The obvious form, a
    fused broadcast min-reduced over the source axis, makes XLA:CPU emit a scalar
    reduction loop per output, several times slower; 8 sources per unrolled iteration
    were best of 8, 16, 32, and :data:`_GROUPS` groups of them per iteration give the
    loop body a fusion XLA:CPU splits over the cores (docs/benchmarks.md, "Grid DP";
    the minimum is exact, so the grouping changes no value).  The source loop stops after
    the last source with a finite value and the tile loop after the last valid
    destination (layers packed to the front, as the grid initialiser's are, skip their
    padding on both sides).
    """
    K = x_src.shape[0]
    blk = _ROWS * _GROUPS
    pad = (-K) % blk
    if pad:  # padded sources cost +inf to start from
        V = jnp.pad(V, (0, pad), constant_values=jnp.inf)
        x_src = jnp.pad(x_src, ((0, pad), (0, 0)), mode="edge")
    nb = (K + pad) // blk
    Vb = V.reshape(nb, _GROUPS, _ROWS)
    xb = x_src.reshape(nb, _GROUPS, _ROWS, x_src.shape[-1])
    n_src = (_n_used(V < jnp.inf) + blk - 1) // blk

    def over_sources(x_tile):
        x_dst_g = x_tile[None]  # (1, tile, D)

        def block(b, acc):  # acc (_GROUPS, tile): group g folds sources b * blk + g * _ROWS + r
            for r in range(_ROWS):
                x = xb[b, :, r][:, None, :]  # (_GROUPS, 1, D)
                c = pair_cost(x, x_dst_g) if forward else pair_cost(x_dst_g, x)
                acc = jnp.minimum(acc, Vb[b, :, r][:, None] + _sanitize(c))
            return acc

        acc = jax.lax.fori_loop(0, n_src, block, jnp.full((_GROUPS, x_tile.shape[0]), jnp.inf, V.dtype))
        return jnp.min(acc, axis=0)

    K_dst = x_dst.shape[0]
    if K_dst <= tile:
        return over_sources(x_dst)
    pad_d = (-K_dst) % tile
    if pad_d:
        x_dst = jnp.pad(x_dst, ((0, pad_d), (0, 0)), mode="edge")
    used = K_dst if valid_dst is None else _n_used(valid_dst)
    n_tiles = (used + tile - 1) // tile

    def one_tile(t, out):
        x_tile = jax.lax.dynamic_slice_in_dim(x_dst, t * tile, tile)
        return jax.lax.dynamic_update_slice_in_dim(out, over_sources(x_tile), t * tile, 0)

    out = jax.lax.fori_loop(0, n_tiles, one_tile, jnp.full((K_dst + pad_d,), jnp.inf, V.dtype))
    return out[:K_dst]


def _step(pair_cost: PairCost, V: jax.Array, x_from: jax.Array, x_to: jax.Array, valid_to):
    """One min-plus layer transition for a batch of DP rows.

    V: (S, K_from) costs so far; x_from (K_from, D); x_to (K_to, D); valid_to (K_to,).
    Returns (S, K_to).

    One row (S = 1): the (K_to, K_from) cost matrix is an element-wise broadcast that
    XLA fuses into the min-reduction, so it is never stored.  Several rows: the fused
    form would recompute every cost once per row, so the matrix is built once (an
    optimisation barrier keeps XLA from fusing it back) and reduced in blocks of
    ``_BLOCK`` from-nodes with element-wise minima over (S, K_to), which XLA:CPU
    vectorises, much faster than the fused reduce (docs/benchmarks.md, "Grid DP").
    """
    S = V.shape[0]
    if S == 1:
        Vn = _minplus_row(pair_cost, V[0], x_from, x_to, True, valid_to)[None, :]
        return jnp.where(valid_to[None, :], Vn, jnp.inf)
    C = _sanitize(pair_cost(x_from[:, None, :], x_to[None, :, :]))  # (K_from, K_to)
    C = jax.lax.optimization_barrier(C)
    K_from, K_to = C.shape
    pad = (-K_from) % _BLOCK
    if pad:  # padded from-nodes cost +inf to reach
        V = jnp.pad(V, ((0, 0), (0, pad)), constant_values=jnp.inf)
        C = jnp.pad(C, ((0, pad), (0, 0)))
    nb = (K_from + pad) // _BLOCK
    CB = C.reshape(nb, _BLOCK, K_to)
    VB = V.reshape(S, nb, _BLOCK)

    def block(b, acc):
        return jnp.minimum(acc, jnp.min(VB[:, b, :, None] + CB[b][None, :, :], axis=1))

    # from-nodes past the last finite value of every row add nothing (a padded node bucket)
    n_used = (_n_used(jnp.any(V < jnp.inf, axis=0)) + _BLOCK - 1) // _BLOCK
    Vn = jax.lax.fori_loop(0, n_used, block, jnp.full((S, K_to), jnp.inf, V.dtype))
    return jnp.where(valid_to[None, :], Vn, jnp.inf)


def _forward(pair_cost, V0, feats, valid, real):
    """Scan :func:`_step` over ``feats[0] -> feats[1] -> ...``.

    V0: (S, K) values at layer ``feats[0]``; feats (m, K, D); valid (m, K); real (m,) bool,
    False for a pass-through layer (:func:`_pad_layers`), whose values are its
    predecessor's: its step is skipped, not computed.
    Returns Vs (m, S, K): the values at every layer (Vs[0] = V0).
    """

    def body(V, layer):
        x_from, x_to, valid_to, real_to = layer
        Vn = jax.lax.cond(real_to, lambda V: _step(pair_cost, V, x_from, x_to, valid_to), lambda V: V, V)
        return Vn, Vn

    _, Vrest = jax.lax.scan(body, V0, (feats[:-1], feats[1:], valid[1:], real[1:]))
    return jnp.concatenate([V0[None], Vrest], axis=0)


def _backtrack(pair_cost, V, feats, last_choice, real):
    """Recover the argmin path from stored values.

    V: (m, K) values of one DP row at each layer; feats (m, K, D); ``last_choice`` the
    node picked in layer m-1; real (m,) as in :func:`_forward` (a pass-through layer's
    node is its successor's).  Returns (m,) choices, recomputing one cost row per layer.
    """

    def body(nxt, layer):
        V_i, x_i, x_next, real_next = layer
        c = _sanitize(pair_cost(x_i, x_next[nxt][None, :]))
        k = jnp.where(real_next, jnp.argmin(V_i + c).astype(jnp.int32), nxt)
        return k, k

    m = feats.shape[0]
    if m == 1:
        return jnp.reshape(last_choice, (1,)).astype(jnp.int32)
    _, ks = jax.lax.scan(
        body, last_choice.astype(jnp.int32), (V[:-1], feats[:-1], feats[1:], real[1:]), reverse=True
    )
    return jnp.concatenate([ks, jnp.reshape(last_choice, (1,)).astype(jnp.int32)])


def _open_dp(pair_cost, feats, valid, home, real):
    """home -> layer 0 -> ... -> layer m-1 -> home.  Returns (choice (m,), cost)."""
    V0 = _sanitize(pair_cost(home[None, :], feats[0]))
    V0 = jnp.where(valid[0], V0, jnp.inf)[None, :]
    Vs = _forward(pair_cost, V0, feats, valid, real)[:, 0, :]  # (n, K)
    total = Vs[-1] + _sanitize(pair_cost(feats[-1], home[None, :]))
    last = jnp.argmin(total).astype(jnp.int32)
    return _backtrack(pair_cost, Vs, feats, last, real), total[last]


def _cycles_from_starts(pair_cost, starts, feats, valid, real):
    """Exact closed tours through layer 0's nodes ``starts``, batched.

    starts: (S,) int indices into layer 0; feats (n, K, D), valid (n, K), n >= 2; real
    (n,) as in :func:`_forward` (layers 0 and 1 real).
    Returns (cost (S,), Vs (n-1, S, K)) where Vs are the values at layers 1..n-1 (padding included)
    (for backtracking) and cost[s] = +inf where the start is invalid.
    """
    x_start = feats[0][starts]  # (S, D)
    ok = valid[0][starts]
    V1 = _sanitize(pair_cost(x_start[:, None, :], feats[1][None, :, :]))  # (S, K)
    V1 = jnp.where(valid[1][None, :] & ok[:, None], V1, jnp.inf)
    Vs = _forward(pair_cost, V1, feats[1:], valid[1:], real[1:])  # (n-1, S, K)
    close = _sanitize(pair_cost(feats[-1][None, :, :], x_start[:, None, :]))  # (S, K)
    cost = jnp.min(Vs[-1] + close, axis=-1)
    return cost, Vs


def _cycle_choice(pair_cost, start, Vs_row, feats, real):
    """Choices (n,) of the best tour from ``start`` given its stored values (n-1, K)."""
    close = _sanitize(pair_cost(feats[-1], feats[0][start][None, :]))
    last = jnp.argmin(Vs_row[-1] + close).astype(jnp.int32)
    rest = _backtrack(pair_cost, Vs_row, feats[1:], last, real[1:])
    return jnp.concatenate([jnp.reshape(start, (1,)).astype(jnp.int32), rest])


def _closed_all_starts(pair_cost, feats, valid):
    """Exact closed tour, every node of layer 0 a start (padded shapes, traceable)."""
    n, K = valid.shape
    if n == 1:
        c = _sanitize(pair_cost(feats[0], feats[0]))
        c = jnp.where(valid[0], c, jnp.inf)
        k = jnp.argmin(c).astype(jnp.int32)
        return k[None], c[k]
    starts = jnp.arange(K, dtype=jnp.int32)
    real = jnp.ones((n,), bool)
    cost, Vs = _cycles_from_starts(pair_cost, starts, feats, valid, real)
    best = jnp.argmin(cost)
    return _cycle_choice(pair_cost, starts[best], Vs[:, best, :], feats, real), cost[best]


def _status(valid, cost):
    empty = ~jnp.all(jnp.any(valid, axis=1))
    return jnp.where(
        empty, STATUS_EMPTY_LAYER, jnp.where(jnp.isfinite(cost), STATUS_OK, STATUS_NO_FINITE_TOUR)
    ).astype(jnp.int32)


def layered_dp(
    features: jax.Array, valid: jax.Array, pair_cost: PairCost, home: Optional[jax.Array] = None
) -> DPResult:
    """Exact layered DP on padded shapes: pure, jit- and vmap-able.

    Args:
      features: (n, K, D) node features, layers in tour order.
      valid: (n, K) bool mask of real nodes.
      pair_cost: element-wise ``(x_from (..., D), x_to (..., D)) -> (...)``.
      home: optional (D,) fixed node; the path is then home -> 0 -> ... -> n-1 -> home.

    Closed tours rotate (by a traced gather) so the layer with the fewest valid nodes
    is first and run the DP from each of its ``K`` padded slots (invalid slots cost
    +inf): ``O(K * sum_i K^2)`` work on padded shapes, meant for ``K`` up to ~100.
    Infeasibility is reported in ``status``, never raised.
    """
    features = jnp.asarray(features)
    valid = jnp.asarray(valid, bool)
    n = valid.shape[0]
    if home is not None:
        choice, cost = _open_dp(pair_cost, features, valid, jnp.asarray(home, features.dtype), jnp.ones((n,), bool))
        return DPResult(choice, cost, _status(valid, cost))
    r = jnp.argmin(jnp.sum(valid, axis=1)).astype(jnp.int32)
    perm = (jnp.arange(n, dtype=jnp.int32) + r) % n
    choice_rot, cost = _closed_all_starts(pair_cost, features[perm], valid[perm])
    choice = jnp.zeros((n,), jnp.int32).at[perm].set(choice_rot)
    return DPResult(choice, cost, _status(valid, cost))


# ----------------------------------------------------------------- prune (relaxed bounds)


def _relaxed_forward(pair_cost, feats, valid, real):
    """Relaxed forward pass of a closed tour cut at layer 0 (the tour may end at another
    node of layer 0 than it starts from).

    Returns F (n, K): cheapest relaxed prefix cost to each node (0 at layer 0),
    F_close (K,): cheapest relaxed tour ending at each node of layer 0's copy, and
    path (n,): the relaxed optimum's nodes at layers 0..n-1 (its start at layer 0).
    """
    V0 = jnp.where(valid[0], 0.0, jnp.inf).astype(feats.dtype)[None, :]
    F = _forward(pair_cost, V0, feats, valid, real)[:, 0, :]  # (n, K)
    F_close = _step(pair_cost, F[-1][None, :], feats[-1], feats[0], valid[0])[0]
    e0 = jnp.argmin(F_close).astype(jnp.int32)
    path = _backtrack(pair_cost, F, feats, _argmin_to(pair_cost, F[-1], feats[-1], feats[0][e0]), real)
    return F, F_close, path


def _relaxed_lower_bounds(pair_cost, feats, valid, F, F_close, real):
    """LB (n, K): cost of the cheapest relaxed tour through each node (+inf if invalid),
    from F and a backward pass G (cheapest relaxed suffix to layer 0's copy).  At
    layer 0 a true tour both starts and ends at its node: LB = max(G, F_close).  The
    closing edge (last real layer -> layer 0) is stepped at the last padding layer, a copy of
    the last real one, and passed down through the others (``real`` as in :func:`_forward`)."""

    def back(G_next, layer):
        x_i, x_next, valid_i, real_next = layer

        def row(G_next):  # min over next nodes
            return jnp.where(valid_i, _minplus_row(pair_cost, G_next, x_next, x_i, False, valid_i), jnp.inf)

        G = jax.lax.cond(real_next, row, lambda G_next: G_next, G_next)
        return G, G

    G_end = jnp.where(valid[0], 0.0, jnp.inf).astype(feats.dtype)
    nxt = jnp.concatenate([feats[1:], feats[:1]], axis=0)
    real_nxt = jnp.concatenate([real[1:], real[:1]])
    _, G = jax.lax.scan(back, G_end, (feats, nxt, valid, real_nxt), reverse=True)  # (n, K)
    LB = F + G
    return LB.at[0].set(jnp.maximum(G[0], F_close))


def _argmin_to(pair_cost, V, x, target):
    return jnp.argmin(V + _sanitize(pair_cost(x, target[None, :]))).astype(jnp.int32)


_SWEEPS = 4  # neighbour-wise re-choice sweeps that tighten the upper bound


def _upper_bound(pair_cost, feats, valid, path, real):
    """A feasible closed tour near the relaxed optimum, and its cost.

    Each real layer's node is re-chosen to minimise the cost to its two tour neighbours'
    nodes (layer 0 first, which repairs the relaxed path's open end), ``_SWEEPS`` times.
    The tour is the real layers' (pass-through layers, last, are skipped).
    """
    n_real = jnp.sum(real).astype(jnp.int32)  # the real layers are a prefix (_pad_layers)

    def rechoose(i, ch):
        prev, nxt = (i - 1) % n_real, (i + 1) % n_real
        x_prev = feats[prev][ch[prev]]
        x_next = feats[nxt][ch[nxt]]
        c = _sanitize(pair_cost(x_prev[None, :], feats[i])) + _sanitize(
            pair_cost(feats[i], x_next[None, :])
        )
        c = jnp.where(valid[i], c, jnp.inf)
        k = jnp.argmin(c).astype(jnp.int32)
        # keep the current node on ties/no finite option, so a sweep never worsens the tour
        return ch.at[i].set(jnp.where(c[k] < c[ch[i]], k, ch[i]))

    choice = jax.lax.fori_loop(0, _SWEEPS * n_real, lambda t, ch: rechoose(t % n_real, ch), path)
    return choice, _tour_cost(pair_cost, feats, choice, real)


def _tour_cost(pair_cost, feats, choice, real):
    """Cost () of the closed tour over the real layers (``real`` as in :func:`_forward`)."""
    n = feats.shape[0]
    x = feats[jnp.arange(n), choice]  # (n, D)
    i = jnp.arange(n)
    nxt = jnp.where(i + 1 < jnp.sum(real), i + 1, 0)
    return jnp.sum(jnp.where(real, _sanitize(pair_cost(x, x[nxt])), 0.0))


@functools.partial(_aot.jit, static_argnums=0)
def _jit_forward_bound(pair_cost, feats, valid, real):
    """Relaxed forward pass + repaired tour: (F, F_close, relaxed min, UB tour, UB)."""
    F, F_close, path = _relaxed_forward(pair_cost, feats, valid, real)
    choice, ub = _upper_bound(pair_cost, feats, valid, path, real)
    return F, F_close, jnp.min(F_close), choice, ub


@functools.partial(_aot.jit, static_argnums=0)
def _jit_lower_bounds(pair_cost, feats, valid, F, F_close, real):
    return _relaxed_lower_bounds(pair_cost, feats, valid, F, F_close, real)


# The exact per-start DP compiles with the elemental emitters (jaxseq._aot.ELEMENTAL_EMITTERS): in
# two thirds of the time, the same bits, its warm call ~20 % slower (10 -> 12 ms for 64 starts on 8
# layers of 256 nodes); it is compiled for every start chunk, node bucket and objective a run
# meets, and runs a few times per DP (docs/benchmarks.md, "The quick tier with fewer one-test
# kernels").  The row kernel of the bound passes keeps the default: it ran 4x slower with them.
@functools.partial(_aot.jit, static_argnums=0, cpu_options=_aot.ELEMENTAL_EMITTERS)
def _jit_starts(pair_cost, starts, feats, valid, real):
    cost, Vs = _cycles_from_starts(pair_cost, starts, feats, valid, real)
    best = jnp.argmin(cost)
    choice = _cycle_choice(pair_cost, starts[best], Vs[:, best, :], feats, real)
    return cost[best], choice


@functools.partial(_aot.jit, static_argnums=0)
def _jit_open(pair_cost, feats, valid, home, real):
    choice, cost = _open_dp(pair_cost, feats, valid, home, real)
    return DPResult(choice, cost, _status(valid, cost))


@functools.partial(_aot.jit, static_argnums=0)
def _jit_layered_dp_closed(pair_cost, feats, valid):
    return layered_dp(feats, valid, pair_cost, None)


# ------------------------------------------------------------------------ host wrapper


def _pad_layers(feats: np.ndarray, valid: np.ndarray):
    """``(feats (m, K, D), valid (m, K), real (m,))`` with the layer count rounded up to its
    task bucket (:func:`jaxseq._buckets.bucket`), so one compilation serves every tour of
    a bucket's task counts.  The padding layers, after the last, are copies of it marked
    not ``real``: the kernels pass values through them without computing a step, so the
    result is the unpadded graph's, whatever the pair cost (an equal copy costs no work
    and needs no triangle inequality).  The kernels rely on the real layers being a prefix."""
    n = feats.shape[0]
    m = bucket(n)
    real = np.arange(m) < n
    last = np.minimum(np.arange(m), n - 1)
    return device_array(np.asarray(feats)[last]), device_array(valid[last]), device_array(real)


def _start_chunk(n_starts: int) -> int:
    """Starts per :func:`_jit_starts` call for ``n_starts`` starts: their power of two, at least 8
    and at most ``_START_CHUNK`` (few distinct compilations).  A padded start repeats its chunk's
    first: the same tour, no other result."""
    return min(_START_CHUNK, max(8, 1 << (max(n_starts, 1) - 1).bit_length()))


def _exact_from_starts(pair_cost, feats, valid, start_order, start_lb, best_cost, best_choice):
    """Exact tours from layer-0 nodes ``start_order`` (sorted by their lower bound
    ``start_lb``), in batches, stopping when no remaining start can beat the best.
    ``feats (n, K, D)`` and ``valid (n, K)`` on the host; returns the choices of the n layers."""
    n = valid.shape[0]
    feats, valid, real = _pad_layers(feats, valid)
    order = np.asarray(start_order, np.int32)
    # one chunk size for the whole call (the last chunk padded to it too): a call compiles one
    # shape, never a second for its remainder.  It follows the number of starts, not the layer
    # width: the starts come from the smallest layer, and a padded start costs a full row
    size = _start_chunk(order.size)
    for lo in range(0, order.size, size):
        if start_lb is not None and start_lb[lo] >= best_cost:
            break
        chunk = order[lo : lo + size]
        chunk = np.concatenate([chunk, np.full(size - chunk.size, chunk[0], np.int32)])
        cost, choice = _jit_starts(pair_cost, device_array(chunk), feats, valid, real)
        cost = float(cost)
        if cost < best_cost:
            best_cost, best_choice = cost, np.asarray(choice)[:n]
    return best_cost, best_choice


def warm_prune_kernels(pair_cost: PairCost, n: int, K: int, D: int, dtype, pruned_sizes=(192, 256)) -> None:
    """Run the ``"prune"`` method's kernels once on trivial graphs (one valid node per
    layer, so every loop stops at once) of ``n`` layers and ``K`` nodes, and its exact stage
    on pruned graphs of ``pruned_sizes`` nodes per layer (a full batch of starts), so that
    the compile cache and the executable store hold them (``jaxseq warmup``): which of them
    a graph needs depends on its values, so a short real run may not reach them all."""

    def graph(k):
        valid = np.zeros((n, k), bool)
        valid[:, 0] = True
        return _pad_layers(np.zeros((n, k, D), dtype), valid)

    feats, valid, real = graph(K)
    F, F_close, *_ = _jit_forward_bound(pair_cost, feats, valid, real)
    jax.block_until_ready(_jit_lower_bounds(pair_cost, feats, valid, F, F_close, real))
    for k in pruned_sizes:
        feats, valid, real = graph(geometric_bucket(k, _PAD_BUCKET))
        starts = np.zeros(_start_chunk(k), np.int32)  # a pruned layer of k nodes: up to k starts
        jax.block_until_ready(_jit_starts(pair_cost, device_array(starts), feats, valid, real))


def _rotation(counts: np.ndarray) -> np.ndarray:
    n = counts.size
    return (np.arange(n) + int(np.argmin(counts))) % n


def cyclic_layered_dp(
    features,
    valid,
    pair_cost: PairCost,
    home=None,
    *,
    method: str = "auto",
) -> DPResult:
    """Exact cheapest closed tour (or home-anchored path) through a layered graph.

    Args:
      features: (n, K, D) node features, layers in tour order (any float dtype).
      valid: (n, K) bool mask; layer i's real nodes.
      pair_cost: element-wise ``(x_from (..., D), x_to (..., D)) -> (...)`` edge cost;
        a Python function hashable by identity (it is a static jit argument: pass the
        same object to reuse compilations).
      home: optional (D,) features of a fixed node that starts and ends the tour.
      method: ``"auto"``, ``"all_starts"`` or ``"prune"`` (closed tours; see module doc).

    Returns:
      :class:`DPResult` with ``choice`` (n,) indices into each layer (original order).

    Raises:
      ValueError: bad shapes, an unknown method, a layer without valid nodes (named),
        or no tour of finite cost.
    """
    features = np.asarray(features)
    features = features.astype(jax.dtypes.canonicalize_dtype(features.dtype), copy=False)  # float32 without x64
    valid_np = np.asarray(valid, bool)
    if features.ndim != 3:
        raise ValueError(f"layered DP: features must be (n, K, D), got shape {features.shape}")
    n, K, D = features.shape
    if valid_np.shape != (n, K):
        raise ValueError(f"layered DP: valid must be {(n, K)}, got shape {valid_np.shape}")
    if n == 0:
        raise ValueError("layered DP: no layers")
    if method not in ("auto", "all_starts", "prune"):
        raise ValueError(f"layered DP: unknown method {method!r}")
    counts = valid_np.sum(axis=1)
    empty = np.flatnonzero(counts == 0)
    if empty.size:
        raise ValueError(f"layered DP: layer {int(empty[0])} has no valid node")
    if home is not None:
        home = jnp.asarray(home, features.dtype)
        if home.shape != (D,):
            raise ValueError(f"layered DP: home must be ({D},), got shape {home.shape}")
        feats, v, real = _pad_layers(features, valid_np)
        res = _checked(_jit_open(pair_cost, feats, v, home, real))
        return res._replace(choice=device_array(np.asarray(res.choice)[:n]))

    pairs = float(np.sum(counts * np.roll(counts, -1)))
    if method == "auto":
        direct = counts.min() <= _AUTO_DIRECT_KMIN or counts.min() * pairs <= _AUTO_DIRECT_PAIRS
        method = "all_starts" if direct else "prune"
    if n <= 2 or method == "all_starts":
        return _all_starts_compact(pair_cost, features, valid_np)
    return _prune(pair_cost, features, valid_np)


def _checked(res: DPResult) -> DPResult:
    status = int(res.status)
    if status == STATUS_NO_FINITE_TOUR:
        raise ValueError("layered DP: every tour has an infinite or NaN cost")
    return res


def _compact(features, keep):
    """Pack each layer's kept nodes (list of index arrays) to the front of a padded array."""
    n = len(keep)
    Kp = geometric_bucket(max(k.size for k in keep), _PAD_BUCKET)
    idx = np.zeros((n, Kp), np.int64)
    v = np.zeros((n, Kp), bool)
    for i, k in enumerate(keep):
        idx[i, : k.size] = k
        idx[i, k.size :] = k[0]
        v[i, : k.size] = True
    feats = np.take_along_axis(np.asarray(features), idx[:, :, None], axis=1)
    return feats, v, idx


def _all_starts_compact(pair_cost, features, valid_np):
    """all_starts on the rotated graph, every layer's valid nodes packed to the front."""
    n = valid_np.shape[0]
    perm = _rotation(valid_np.sum(axis=1))
    keep = [np.flatnonzero(valid_np[i]) for i in perm]
    feats, v, idx = _compact(np.asarray(features)[perm], keep)
    if n == 1:
        res = _jit_layered_dp_closed(pair_cost, device_array(feats), device_array(v))
        choice_c, cost = np.asarray(res.choice), float(res.cost)
    else:
        cost, choice_c = _exact_from_starts(pair_cost, feats, v, np.arange(keep[0].size), None, np.inf, None)
    return _finish(perm, idx, choice_c, cost)


def _finish(perm, idx, choice_c, cost):
    if not np.isfinite(cost) or choice_c is None:
        raise ValueError("layered DP: every tour has an infinite or NaN cost")
    n = perm.size
    choice = np.zeros(n, np.int32)
    choice[perm] = idx[np.arange(n), np.asarray(choice_c)]
    return DPResult(device_array(choice), jnp.asarray(cost), jnp.asarray(STATUS_OK, jnp.int32))


def _prune(pair_cost, features, valid_np):
    n = valid_np.shape[0]
    perm = _rotation(valid_np.sum(axis=1))
    feats_np = np.asarray(features)[perm]
    v = valid_np[perm]
    feats, vj, real = _pad_layers(feats_np, v)
    F, F_close, relaxed_min, ub_choice, ub = _jit_forward_bound(pair_cost, feats, vj, real)
    ub, relaxed_min, ub_choice = float(ub), float(relaxed_min), np.asarray(ub_choice)[:n]
    if not np.isfinite(relaxed_min):
        raise ValueError("layered DP: every tour has an infinite or NaN cost")
    # Rounding: bounds and tours sum the same edge costs in different orders.
    tol = 16.0 * n * float(np.finfo(np.dtype(feats.dtype)).eps) * (abs(ub) + 1.0)
    ident = np.arange(n)
    all_nodes = np.tile(np.arange(v.shape[1]), (n, 1))
    if ub <= relaxed_min + tol:  # the repaired relaxed optimum is optimal: one pass
        return _finish(perm, all_nodes, np.asarray(ub_choice), ub)
    LB = np.asarray(_jit_lower_bounds(pair_cost, feats, vj, F, F_close, real))[:n]
    if ub <= float(np.min(LB[0])) + tol:
        return _finish(perm, all_nodes, np.asarray(ub_choice), ub)
    keep = []
    for i in range(n):
        k = np.flatnonzero(v[i] & (LB[i] <= ub + tol))
        # the incumbent's own nodes stay, whatever rounding did to their bounds
        keep.append(np.union1d(k, [int(ub_choice[i])]))
    # rotate the pruned graph so its smallest layer is the cut layer
    perm2 = _rotation(np.array([k.size for k in keep]))
    keep2 = [keep[i] for i in perm2]
    feats2, v2, idx2 = _compact(feats_np[perm2], keep2)
    lb_start = LB[perm2[0]][keep2[0]]
    order = np.argsort(lb_start, kind="stable")
    # the UB tour, in pruned coordinates, seeds the incumbent
    ub_c = np.array([int(np.searchsorted(keep2[j], int(ub_choice[perm2[j]]))) for j in range(n)])
    cost, choice_c = _exact_from_starts(pair_cost, feats2, v2, order, lb_start[order] - tol, ub, ub_c)
    # compose: pruned -> rotated -> original
    choice_rot = np.zeros(n, np.int64)
    choice_rot[perm2] = idx2[ident, choice_c]
    return _finish(perm, all_nodes, choice_rot, cost)
