"""Layered DP against brute-force enumeration of every tour."""

import itertools

import jax
import numpy as np
import pytest

from jaxseq import _layered_dp as dp
from jaxseq._layered_dp import (
    STATUS_EMPTY_LAYER,
    STATUS_OK,
    cyclic_layered_dp,
    layered_dp,
)

# Brute force sums the same float64 edge costs in another order: a few ulps of a sum
# of O(10) terms of size O(1).
COST_TOL = 1e-12


# Cost functions written with operators only, so the same code runs on NumPy arrays
# (the brute-force reference) and on traced JAX arrays (the DP).
def _max(a, b):
    return 0.5 * (a + b + abs(a - b))


def euclid(x_from, x_to):
    return sum((x_to[..., d] - x_from[..., d]) ** 2 for d in range(x_to.shape[-1])) ** 0.5


def max_abs(x_from, x_to):
    # asymmetric on purpose (a surcharge on moving up the first feature), so the DP's
    # edge orientation is checked too; and 1 for staying put, so that stepping through a
    # padding layer that copies its predecessor would change the optimum
    # (test_layer_count_bucket_shares_kernels_and_keeps_the_optimum, on these tests' kernels)
    out = None
    for d in range(x_to.shape[-1]):
        t = abs(x_to[..., d] - x_from[..., d]) * (1.0 + 0.5 * d)
        out = t if out is None else _max(out, t)
    up = x_to[..., 0] - x_from[..., 0]
    return 1.0 + out + 0.15 * (up + abs(up))


def brute_force(feats, valid, cost, home=None):
    """Cheapest tour by enumerating every choice, in NumPy."""
    n = feats.shape[0]
    tours = np.array(list(itertools.product(*[np.flatnonzero(valid[i]) for i in range(n)])))
    x = feats[np.arange(n)[None, :], tours]  # (T, n, D)
    if home is None:
        total = cost(x, np.roll(x, -1, axis=1)).sum(axis=1)
    else:
        h = np.broadcast_to(home, x[:, :1].shape)
        pts = np.concatenate([h, x, h], axis=1)
        total = cost(pts[:, :-1], pts[:, 1:]).sum(axis=1)
    b = int(np.argmin(total))
    return float(total[b]), tours[b]


def tour_cost(feats, choice, cost, home=None):
    x = feats[np.arange(feats.shape[0]), np.asarray(choice)]
    if home is None:
        return float(cost(x, np.roll(x, -1, axis=0)).sum())
    pts = np.concatenate([home[None], x, home[None]])
    return float(cost(pts[:-1], pts[1:]).sum())


PAD = 4  # every graph is padded to this many slots, so shapes (and compilations) repeat


def random_graph(rng, n, K, D=3, smallest_not_first=False):
    """K candidate slots per layer (padded to PAD), about 70 % of them valid."""
    feats = rng.uniform(-1.0, 1.0, (n, PAD, D))
    valid = np.zeros((n, PAD), bool)
    valid[:, :K] = rng.uniform(size=(n, K)) < 0.7
    valid[np.arange(n), rng.integers(0, K, n)] = True  # every layer feasible
    if smallest_not_first and n > 1:
        valid[:, :K] = True
        j = int(rng.integers(1, n))
        valid[j, 1:] = False  # a single-node layer in the middle
    return feats, valid


CASES = [
    (n, K, cost, home, smallest_not_first, seed)
    for seed, (n, K) in enumerate([(3, 2), (3, 4), (4, 3), (5, 2), (4, 4), (5, 3)])
    for cost in (euclid, max_abs)
    for home in (False, True)
    for smallest_not_first in ((False, True) if not home else (False,))
]


@pytest.mark.parametrize("n,K,cost,home,smallest_not_first,seed", CASES)
@pytest.mark.parametrize("method", ["all_starts", "prune"])
def test_matches_brute_force(n, K, cost, home, smallest_not_first, seed, method):
    rng = np.random.default_rng(100 + seed)
    feats, valid = random_graph(rng, n, K, smallest_not_first=smallest_not_first)
    h = rng.uniform(-1.0, 1.0, 3) if home else None
    ref, _ = brute_force(feats, valid, cost, h)
    res = cyclic_layered_dp(feats, valid, cost, home=h, method=method)
    assert int(res.status) == STATUS_OK
    assert abs(float(res.cost) - ref) < COST_TOL
    choice = np.asarray(res.choice)
    assert valid[np.arange(n), choice].all()
    assert abs(tour_cost(feats, choice, cost, h) - ref) < COST_TOL


def test_traced_form_jit_matches_brute_force():
    rng = np.random.default_rng(7)
    f = jax.jit(lambda F, V: layered_dp(F, V, max_abs))
    for smallest_not_first in (False, True):
        feats, valid = random_graph(rng, 4, 3, smallest_not_first=smallest_not_first)
        ref, _ = brute_force(feats, valid, max_abs)
        res = f(feats, valid)
        assert int(res.status) == STATUS_OK
        assert abs(float(res.cost) - ref) < COST_TOL
        assert abs(tour_cost(feats, res.choice, max_abs) - ref) < COST_TOL


def test_prune_on_larger_graph_matches_all_starts(monkeypatch):
    # big enough that pruning drops nodes but not all; small start batches so the exact
    # stage runs several batches and its bound-based stop is exercised
    monkeypatch.setattr(dp, "_START_CHUNK", 8)
    calls = []
    real = dp._exact_from_starts
    monkeypatch.setattr(dp, "_exact_from_starts", lambda *a: calls.append(a[3].size) or real(*a))
    # (a[3] = the start nodes handed to the exact stage)
    rng = np.random.default_rng(0)
    n, K = 6, 48
    feats = rng.uniform(-1.0, 1.0, (n, K, 2))  # no structure: loose bounds, many survivors
    valid = rng.uniform(size=(n, K)) < 0.8
    a = cyclic_layered_dp(feats, valid, euclid, method="all_starts")
    b = cyclic_layered_dp(feats, valid, euclid, method="prune")
    assert 8 < calls[-1] < valid.sum(1).min()  # the prune reached its exact stage, pruned
    assert abs(float(a.cost) - float(b.cost)) < COST_TOL
    assert abs(tour_cost(feats, b.choice, euclid) - float(a.cost)) < COST_TOL


@pytest.mark.parametrize("method", ["all_starts", "prune"])
@pytest.mark.parametrize("home", [False, True])
def test_layer_count_bucket_shares_kernels_and_keeps_the_optimum(method, home):
    """The layer count is padded to its task bucket with pass-through layers (5 and 7
    layers both run on 8): one compilation serves both, and the optimum is the unpadded
    graph's under a cost for which stepping through a copied layer would not be (``max_abs``:
    1 for staying put), on the brute-force tests' kernels."""
    rng = np.random.default_rng(11)
    # the kernel each method always calls (prune may stop after its forward bound)
    kernel = dp._jit_open if home else dp._jit_starts if method == "all_starts" else dp._jit_forward_bound
    sizes = []
    for n in (5, 7):
        feats, valid = random_graph(rng, n, 3)
        h = rng.uniform(-1.0, 1.0, 3) if home else None
        ref, _ = brute_force(feats, valid, max_abs, h)
        res = cyclic_layered_dp(feats, valid, max_abs, home=h, method=method)
        assert res.choice.shape == (n,) and abs(float(res.cost) - ref) < COST_TOL
        assert abs(tour_cost(feats, res.choice, max_abs, h) - ref) < COST_TOL
        sizes.append(kernel._cache_size())
    assert sizes[0] >= 1 and sizes[1] == sizes[0]  # called, and compiled once for both


@pytest.mark.parametrize("home", [False, True])
@pytest.mark.parametrize("n", [1, 2])
def test_one_and_two_layers(n, home):
    rng = np.random.default_rng(11)
    feats, valid = random_graph(rng, n, 3)
    h = rng.uniform(-1.0, 1.0, 3) if home else None
    ref, _ = brute_force(feats, valid, max_abs, h)
    res = cyclic_layered_dp(feats, valid, max_abs, home=h)
    assert abs(float(res.cost) - ref) < COST_TOL


def test_empty_layer_is_named_and_reported():
    rng = np.random.default_rng(5)
    feats, valid = random_graph(rng, 4, 3)
    valid[2] = False
    with pytest.raises(ValueError, match="layer 2 has no valid node"):
        cyclic_layered_dp(feats, valid, euclid)
    res = jax.jit(lambda F, V: layered_dp(F, V, euclid))(feats, valid)
    assert int(res.status) == STATUS_EMPTY_LAYER
    assert not np.isfinite(float(res.cost))


@pytest.mark.parametrize("method", ["all_starts", "prune"])
def test_no_finite_tour_raises(method):
    # NaN features make every edge cost NaN; with the brute-force tests' cost and graph
    # shape, so the DP's kernels are theirs
    feats = np.full((3, PAD, 3), np.nan)
    valid = np.ones((3, PAD), bool)
    with pytest.raises(ValueError, match="infinite or NaN"):
        cyclic_layered_dp(feats, valid, euclid, method=method)


@pytest.mark.parametrize(
    "bad,match",
    [
        (dict(features=np.zeros((3, 2))), "features must be"),
        (dict(valid=np.ones((3, 3), bool)), "valid must be"),
        (dict(home=np.zeros(4)), "home must be"),
        (dict(method="dijkstra"), "unknown method"),
    ],
)
def test_bad_input(bad, match):
    kw = dict(features=np.zeros((3, 2, 2)), valid=np.ones((3, 2), bool), home=None, method="auto")
    kw.update(bad)
    with pytest.raises(ValueError, match=match):
        cyclic_layered_dp(kw["features"], kw["valid"], euclid, home=kw["home"], method=kw["method"])


def test_traced_form_vmaps_over_problems():
    rng = np.random.default_rng(8)
    graphs = [random_graph(rng, 4, 4) for _ in range(3)]
    F = np.stack([g[0] for g in graphs])
    V = np.stack([g[1] for g in graphs])
    H = rng.uniform(-1.0, 1.0, (3, 3))
    closed = jax.jit(jax.vmap(lambda f, v: layered_dp(f, v, euclid)))(F, V)
    anchored = jax.jit(jax.vmap(lambda f, v, h: layered_dp(f, v, euclid, h)))(F, V, H)
    for b in range(3):
        assert abs(float(closed.cost[b]) - brute_force(F[b], V[b], euclid)[0]) < COST_TOL
        assert abs(float(anchored.cost[b]) - brute_force(F[b], V[b], euclid, H[b])[0]) < COST_TOL


def dense_minplus(V, x_src, x_dst, cost, forward):
    """``min_i V[i] + cost(i, j)`` by the full (K_src, K_dst) matrix, in NumPy."""
    C = cost(x_src[:, None], x_dst[None]) if forward else cost(x_dst[None], x_src[:, None])
    return np.min(V[:, None] + C, axis=0)


@pytest.mark.parametrize("forward", [True, False])
def test_row_kernel_tiles_and_skips_padding_exactly(forward):
    """The one-row kernel in destination tiles (5 of them, the last one partial), its source
    loop stopped at the last finite value and its tile loop at the tile of the last valid
    destination: the same values as the dense matrix, bit for bit (the same sums, minima in
    another order), and +inf in the tiles past it."""
    rng = np.random.default_rng(3)
    K_src, K_dst, used, tile = 45, 37, 29, 8
    x_src, x_dst = rng.uniform(-1.0, 1.0, (K_src, 3)), rng.uniform(-1.0, 1.0, (K_dst, 3))
    V = rng.uniform(0.0, 1.0, K_src)
    V[[3, 17]] = np.inf  # an unreachable node among the sources
    V[31:] = np.inf  # padding: the loop stops after source 30
    valid_dst = np.arange(K_dst) < used
    valid_dst[5] = False  # an invalid node before the last valid one is still computed
    row = jax.jit(lambda V, a, b, v: dp._minplus_row(max_abs, V, a, b, forward, v, tile=tile))
    out = np.asarray(row(V, x_src, x_dst, valid_dst))
    ref = dense_minplus(V, x_src, x_dst, max_abs, forward)
    computed = -(-used // tile) * tile  # whole tiles, up to the one holding the last valid node
    np.testing.assert_array_equal(out[:computed], ref[:computed])
    assert computed < K_dst and np.all(out[computed:] == np.inf)


def test_multi_row_step_skips_padded_sources_exactly():
    """The batched step (S > 1 rows, the exact stage's) stops its source blocks after the
    last source any row can start from: the dense values, bit for bit."""
    rng = np.random.default_rng(4)
    S, K_from, K_to = 3, 29, 11
    x_from, x_to = rng.uniform(-1.0, 1.0, (K_from, 3)), rng.uniform(-1.0, 1.0, (K_to, 3))
    V = rng.uniform(0.0, 1.0, (S, K_from))
    V[:, 13:] = np.inf  # padding: blocks past the second are skipped
    V[1, 2] = np.inf
    valid_to = rng.uniform(size=K_to) < 0.8
    out = np.asarray(jax.jit(lambda V: dp._step(max_abs, V, x_from, x_to, valid_to))(V))
    ref = np.stack([dense_minplus(V[s], x_from, x_to, max_abs, True) for s in range(S)])
    np.testing.assert_array_equal(out, np.where(valid_to[None], ref, np.inf))


def test_warm_prune_kernels_compile_what_a_prune_run_needs(monkeypatch):
    """``jaxseq warmup``'s call runs the prune method's bound kernels on a graph's shapes,
    so that a later prune on a real graph of those shapes, which needs both bound passes,
    compiles neither (its exact stage's pruned size follows the graph's values)."""
    rng = np.random.default_rng(0)
    n, K = 6, 48  # test_prune_on_larger_graph_matches_all_starts's graph: its bound kernels' shapes
    feats = rng.uniform(-1.0, 1.0, (n, K, 2))
    valid = rng.uniform(size=(n, K)) < 0.8
    kernels = (dp._jit_forward_bound, dp._jit_lower_bounds, dp._jit_starts)
    for k in kernels:  # this process's compilations forgotten: the warm call must bring each back
        k.clear_cache()  # (from the persistent cache when another test compiled that shape)
    before = [k._cache_size() for k in kernels]
    dp.warm_prune_kernels(euclid, n, K, 2, feats.dtype, pruned_sizes=(20,))
    warmed = [k._cache_size() for k in kernels]
    assert all(w > b for w, b in zip(warmed, before))  # each compiled (or loaded) a new shape
    calls = []
    real = dp._jit_lower_bounds
    monkeypatch.setattr(dp, "_jit_lower_bounds", lambda *a: calls.append(1) or real(*a))
    res = cyclic_layered_dp(feats, valid, euclid, method="prune")
    assert calls  # the graph needed the backward pass
    assert [k._cache_size() for k in kernels[:2]] == warmed[:2]
    ref = cyclic_layered_dp(feats, valid, euclid, method="all_starts")
    assert abs(float(res.cost) - float(ref.cost)) < COST_TOL
