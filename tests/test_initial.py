"""CIH + 2-opt ordering and the initial-configuration wrapper."""

import itertools

import numpy as np
import pytest

from jaxseq._cih import cih_tour
from jaxseq._initial import initial_configurations

# Tour lengths are sums of O(10) float64 distances of O(1) m.
LEN_TOL = 1e-9


def circle(centre, radius, P=16, phase=0.0):
    t = phase + 2 * np.pi * np.arange(P) / P
    return np.stack(
        [centre[0] + radius * np.cos(t), centre[1] + radius * np.sin(t), np.full(P, centre[2])], 1
    )


def random_contours(rng, n, P=12):
    # on a gently curved sheet, like the shipped workpieces
    out = []
    for _ in range(n):
        c = rng.uniform(-0.6, 0.6, 2)
        out.append(circle([c[0], c[1], 0.1 * c[0] ** 2], rng.uniform(0.02, 0.06), P, rng.uniform(0, 6)))
    return out


def length(points, order, entry):
    x = np.stack([points[t][entry[t]] for t in order])
    return float(np.sum(np.linalg.norm(x - np.roll(x, -1, 0), axis=1)))


def brute_force_tsp_n(points):
    """Optimal order and entry points, by enumeration (tiny instances only)."""
    n = len(points)
    best = np.inf
    for perm in itertools.permutations(range(1, n)):
        order = (0,) + perm
        for entry in itertools.product(*[range(len(p)) for p in points]):
            best = min(best, length(points, order, entry))
    return best


def assert_rubber_band_settled(points, order, entry):
    n = len(order)
    for pos, t in enumerate(order):
        a = points[order[pos - 1]][entry[order[pos - 1]]]
        b = points[order[(pos + 1) % n]][entry[order[(pos + 1) % n]]]
        c = np.linalg.norm(points[t] - a, axis=1) + np.linalg.norm(points[t] - b, axis=1)
        assert c[entry[t]] <= c.min() + LEN_TOL


def assert_two_opt_settled(points, order, entry):
    x = np.stack([points[t][entry[t]] for t in order])
    n = len(order)
    d = lambda i, j: np.linalg.norm(x[i % n] - x[j % n])
    for i in range(n):
        for j in range(i + 2, n):
            delta = d(i, j) + d(i + 1, j + 1) - d(i, i + 1) - d(j, j + 1)
            assert delta >= -LEN_TOL


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cih_is_a_settled_valid_tour(seed):
    rng = np.random.default_rng(seed)
    pts = random_contours(rng, 20)
    res = cih_tour(pts)
    assert sorted(res.order.tolist()) == list(range(20))
    assert all(0 <= res.entry_idx[t] < len(pts[t]) for t in range(20))
    assert abs(res.length - length(pts, res.order, res.entry_idx)) < LEN_TOL
    assert_rubber_band_settled(pts, res.order, res.entry_idx)
    assert_two_opt_settled(pts, res.order, res.entry_idx)
    before = cih_tour(pts, two_opt=False)
    assert res.length <= before.length + LEN_TOL


def test_cih_optimal_on_tiny_instance():
    # 5 contours of 4 points: 4! * 4^5 tours enumerated
    rng = np.random.default_rng(4)
    pts = [p[::3] for p in random_contours(rng, 5)]
    res = cih_tour(pts)
    assert res.length <= brute_force_tsp_n(pts) + LEN_TOL


def test_cih_ring_keeps_hull_order():
    # contours around a ring are all on the hull: the optimal order is the ring order
    ang = np.array([0.0, 1.0, 2.2, 3.1, 4.0, 5.2])
    pts = [circle([np.cos(a), np.sin(a), 0.0], 0.05, 12) for a in ang]
    order = cih_tour(pts).order.tolist()
    k = order.index(0)
    rot = order[k:] + order[:k]
    assert rot in ([0, 1, 2, 3, 4, 5], [0, 5, 4, 3, 2, 1])


def test_cih_one_and_two_tasks():
    a, b = circle([0, 0, 0], 0.05, 8), circle([1, 0, 0], 0.05, 8)
    r1 = cih_tour([a])
    assert r1.order.tolist() == [0] and r1.length == 0.0
    r2 = cih_tour([a, b])
    assert abs(r2.length - 2 * 0.9) < LEN_TOL  # closest pair: (0.05, 0) and (0.95, 0)
    assert r2.entry_idx.tolist() == [0, 4]


def test_fixed_sequence_keeps_order_and_settles_entries():
    rng = np.random.default_rng(9)
    pts = random_contours(rng, 8)
    seq = [3, 1, 4, 0, 7, 2, 6, 5]
    res = cih_tour(pts, sequence=seq)
    assert res.order.tolist() == seq
    assert_rubber_band_settled(pts, res.order, res.entry_idx)


@pytest.mark.parametrize(
    "points,sequence,match",
    [
        ([], None, "no tasks"),
        ([np.zeros((4, 3)), np.zeros((4, 2))], None, "task 1: points must be"),
        ([np.zeros((4, 3)), np.zeros((0, 3))], None, "task 1: points must be"),
        ([np.full((4, 3), np.nan)], None, "task 0: points contain NaN"),
        ([np.zeros((4, 3)), np.ones((4, 3))], [0, 0], "permutation"),
    ],
)
def test_cih_bad_input(points, sequence, match):
    with pytest.raises(ValueError, match=match):
        cih_tour(points, sequence)


def cspace_tspace(q_from, q_to, p_from, p_to):
    # C-space plus T-space distance, operators only (runs on NumPy and JAX)
    dq = sum((q_to[..., j] - q_from[..., j]) ** 2 for j in range(6)) ** 0.5
    dp = sum((p_to[..., j] - p_from[..., j]) ** 2 for j in range(3)) ** 0.5
    return dq + dp


@pytest.mark.parametrize("with_home", [False, True])
def test_initial_configurations_brute_force(with_home):
    rng = np.random.default_rng(21)
    n, K = 4, 4
    q = rng.uniform(-3, 3, (n, K, 6))
    valid = rng.uniform(size=(n, K)) < 0.75
    valid[:, 0] = True
    p = rng.uniform(-1, 1, (n, 3))
    home, p_home = (rng.uniform(-1, 1, 6), rng.uniform(-1, 1, 3)) if with_home else (None, None)
    best = np.inf
    for ch in itertools.product(*[np.flatnonzero(valid[i]) for i in range(n)]):
        qs = [q[i, k] for i, k in enumerate(ch)]
        ps = list(p)
        if with_home:
            qs, ps = [home] + qs + [home], [p_home] + ps + [p_home]
        else:
            qs, ps = qs + qs[:1], ps + ps[:1]
        best = min(best, sum(cspace_tspace(qs[i], qs[i + 1], ps[i], ps[i + 1]) for i in range(len(qs) - 1)))
    choice, cost = initial_configurations(q, valid, p, cspace_tspace, home=home, p_home=p_home)
    assert abs(float(cost) - best) < LEN_TOL
    assert valid[np.arange(n), np.asarray(choice)].all()


def test_initial_configurations_bad_input():
    q = np.zeros((3, 2, 6))
    v = np.ones((3, 2), bool)
    with pytest.raises(ValueError, match="q_sets must be"):
        initial_configurations(np.zeros((3, 2, 5)), v, np.zeros((3, 3)), cspace_tspace)
    with pytest.raises(ValueError, match="p_flange must be"):
        initial_configurations(q, v, np.zeros((2, 3)), cspace_tspace)
    with pytest.raises(ValueError, match="without p_home"):
        initial_configurations(q, v, np.zeros((3, 3)), cspace_tspace, home=np.zeros(6))
    v[1] = False
    with pytest.raises(ValueError, match="layer 1 has no valid node"):
        initial_configurations(q, v, np.zeros((3, 3)), cspace_tspace)
