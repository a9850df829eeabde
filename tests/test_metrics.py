"""Move and tour costs against hand-computed cases."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxseq import EntryPoints, ProblemArrays
from jaxseq._metrics import METRICS, joint_move_time, move_time, pair_cost
from jaxseq._objective import Objective, _Limits, tour_metrics

TOL = 1e-12  # float64 arithmetic on O(1) values: rounding only
TOL_SUM = 1e-10  # float64 sums of 7 random legs in different orders
TOL_F32 = 1e-6  # float32 rounding of an O(1) s move time
V = np.radians([100.0, 80.0, 80.0, 230.0, 165.0, 249.0])  # KR 30 L16 axis speeds
A = V / 0.1  # DESIGN.md default acceleration


class TourCosts(NamedTuple):
    tspace: jax.Array
    cspace: jax.Array
    time: jax.Array


def tour_costs(q, p, v_max, a_max, home_q=None, home_p=None) -> TourCosts:
    """The library's one tour cost (:func:`jaxseq._objective.tour_metrics`) of joint vectors
    ``q (*b, n, 6)`` rad and flange positions ``p (*b, n, 3)`` m in tour order: closed
    ``1 -> ... -> n -> 1`` without a home, ``home -> 1 -> ... -> n -> home`` with one."""
    q, p = jnp.asarray(q), jnp.asarray(p)
    if q.ndim > 2:
        return jax.vmap(lambda q, p: tour_costs(q, p, v_max, a_max, home_q, home_p))(q, p)
    n, dt = q.shape[0], q.dtype
    prob = ProblemArrays(
        tasks=None, tool_length=jnp.zeros((), dt),
        home_q=jnp.zeros(6, dt) if home_q is None else jnp.asarray(home_q, dt),
        home_p=jnp.zeros(3, dt) if home_p is None else jnp.asarray(home_p, dt),
        has_home=jnp.asarray(home_q is not None), v_max=jnp.asarray(v_max, dt), a_max=jnp.asarray(a_max, dt),
        n_tasks=jnp.asarray(n, jnp.int32))
    eps = EntryPoints(jnp.zeros(n, dt), jnp.zeros((n, 3), dt), q, p, q[:, None], jnp.ones((n, 1), bool))
    return TourCosts(*tour_metrics(prob, eps))


def test_metric_names():
    assert METRICS == ("tspace", "cspace", "time")


def test_joint_triangle_and_trapezoid_by_hand():
    v, a = 1.0, 10.0  # v^2 / a = 0.1 rad: shorter moves never reach v
    d = np.array([0.0, 0.025, 0.1, 0.4, -0.4, 2.0])
    expected = [
        0.0,
        2 * np.sqrt(0.025 / 10.0),  # triangle: accelerate 0.05 s, decelerate 0.05 s
        0.2,  # boundary: the triangle just touches v (both formulas give 2 v / a)
        0.4 + 0.1,  # trapezoid: 0.1 s ramps, cruise covers the other 0.3 rad in 0.3 s
        0.5,  # direction does not matter
        2.0 + 0.1,
    ]
    np.testing.assert_allclose(joint_move_time(jnp.asarray(d), v, a), expected, atol=TOL)


def test_trapezoid_profile_covers_the_distance():
    """Integrating the velocity profile the formula implies gives back the distance."""
    v, a = 1.3, 7.0
    for d in (0.01, 0.1, 0.24, 0.5, 3.0):
        t = float(joint_move_time(jnp.asarray(d), v, a))
        t_ramp = min(v / a, t / 2)
        v_peak = a * t_ramp
        covered = v_peak * t_ramp + v_peak * (t - 2 * t_ramp)  # two ramps + cruise
        assert abs(covered - d) < TOL


def test_sync_ptp_is_the_slowest_joint():
    q0 = np.zeros(6)
    q1 = np.radians([90.0, 5.0, -30.0, 180.0, 10.0, 0.0])
    # by hand, deg: A1 90 at 100/s, 1000/s^2 -> trapezoid 0.9 + 0.1 = 1.0 s;
    # A2 5 < 80^2/800 = 8 -> triangle 2 sqrt(5/800) = 0.158 s; A3 30 -> 0.375 + 0.1 = 0.475 s;
    # A4 180 at 230/s -> 0.7826 + 0.1 = 0.8826 s; A5 10 < 16.5 -> 0.1557 s; A6 0 -> 0
    per_joint = np.asarray(joint_move_time(jnp.asarray(q1 - q0), V, A))
    np.testing.assert_allclose(
        per_joint, [1.0, 2 * np.sqrt(5 / 800), 0.475, 180 / 230 + 0.1, 2 * np.sqrt(10 / 1650), 0.0], atol=TOL
    )
    assert float(move_time(q0, q1, V, A)) == pytest.approx(1.0, abs=TOL)
    # swapping the joint with the largest move to a slower axis changes the leader
    q2 = np.radians([0.0, 90.0, 0.0, 0.0, 0.0, 0.0])
    assert float(move_time(q0, q2, V, A)) == pytest.approx(90 / 80 + 0.1, abs=TOL)



@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_column_folds_equal_the_reduce_forms_bit_for_bit(dtype):
    """``move_time`` and the distances fold their last axis column by column (fast in the
    layered DP, jaxseq/_metrics.py); standalone they give the same bits as the plain
    ``max``/``sum`` reduces they replaced, batched or not, with shared or per-row limits."""
    rng = np.random.default_rng(3)
    q0 = jnp.asarray(rng.uniform(-3, 3, (4099, 6)), dtype)
    moves = rng.uniform(size=(4099, 1)) < 0.9
    q1 = jnp.asarray(np.where(moves, rng.uniform(-3, 3, (4099, 6)), np.asarray(q0)), dtype)  # a tenth do not move
    rows_v = jnp.asarray(V * rng.uniform(0.5, 1.5, (4099, 6)), dtype)
    for v, a in ((jnp.asarray(V, dtype), jnp.asarray(A, dtype)), (rows_v, rows_v / 0.1)):
        want = jax.jit(lambda q0, q1: jnp.max(joint_move_time(q1 - q0, v, a), axis=-1))(q0, q1)
        got = jax.jit(lambda q0, q1: move_time(q0, q1, v, a))(q0, q1)
        assert got.dtype == dtype and bool(jnp.all(got == want))
    want = jax.jit(lambda q0, q1: jnp.sqrt(jnp.sum((q1 - q0) ** 2, axis=-1)))(q0, q1)
    got = jax.jit(lambda q0, q1: pair_cost("cspace", q0, q1, None, None, None, None))(q0, q1)
    assert bool(jnp.all(got == want))


# XLA:CPU contracts a multiply and an add into one fma wherever the surrounding code lets it, so two
# programs of the same arithmetic can round apart by an ulp per contraction (a sum of squares, then
# its sqrt, then the weighted sum): 4 ulp of the dtype, relative
FMA_ULPS = 4
OBJECTIVES = [Objective(m, w, t) for m in METRICS for w in (0.0, 0.01) for t in (0.0, 0.05)]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_traced_objective_gives_the_static_values(dtype):
    """The batched kernels take the objective as arrays (``ObjectiveArrays``, one compilation for
    every objective): jitted, its pair cost equals the static ``Objective``'s to FMA_ULPS, for
    every metric, tie-breaker weight and surrogate, one objective per row under ``vmap`` too,
    on moves that include zero moves and infinite ones (``0 * inf`` must not appear)."""
    tol = FMA_ULPS * np.finfo(dtype).eps
    rng = np.random.default_rng(5)
    n = 512
    q0 = rng.uniform(-3, 3, (n, 6))
    q1 = np.where(rng.uniform(size=(n, 1)) < 0.9, rng.uniform(-3, 3, (n, 6)), q0)
    q1[-8:, 2] = np.inf  # a move to nowhere: inf, never nan, whatever the weight
    p0, p1 = rng.uniform(-1, 1, (n, 3)), rng.uniform(-1, 1, (n, 3))
    q0, q1, p0, p1 = (jnp.asarray(x, dtype) for x in (q0, q1, p0, p1))
    limits = _Limits(jnp.asarray(V, dtype), jnp.asarray(A, dtype))
    # one jitted program for all the static objectives, one per traced form (few compilations)
    want = jax.jit(lambda *x: [o.pair_cost(limits)(*x) for o in OBJECTIVES])(q0, q1, p0, p1)
    traced = jax.jit(lambda o, *x: o.pair_cost(limits)(*x))
    per_row = jax.jit(jax.vmap(lambda o, *x: o.pair_cost(limits)(*x), in_axes=(0, None, None, None, None)))
    for obj, w in zip(OBJECTIVES, want):
        got = traced(obj.arrays(dtype), q0, q1, p0, p1)
        assert got.dtype == w.dtype == dtype and not bool(jnp.any(jnp.isnan(got))), obj
        reads_q = obj.metric != "tspace" or obj.cspace_weight > 0
        assert bool(jnp.all(jnp.isinf(got[-8:]) == reads_q)) and bool(jnp.all(jnp.isfinite(got[:-8]))), obj
        np.testing.assert_allclose(got, w, rtol=tol, atol=0, err_msg=str(obj))
    for smooth in (False, True):  # the surrogate is static (its own compilation); the rest is traced
        these = [j for j, o in enumerate(OBJECTIVES) if (o.temperature > 0) == smooth]
        rows = jax.tree.map(lambda *x: np.stack(x), *(OBJECTIVES[j].arrays(dtype) for j in these))
        np.testing.assert_allclose(per_row(rows, q0, q1, p0, p1), jnp.stack([want[j] for j in these]), rtol=tol, atol=0)
    with pytest.raises(ValueError, match="metric"):
        Objective("joules").arrays(dtype)


def test_pair_cost_each_metric():
    q0, q1 = np.zeros(6), np.array([0.3, -0.4, 0.0, 0.0, 0.0, 1.2])
    p0, p1 = np.array([1.0, 0.0, 0.5]), np.array([1.0, 0.3, 0.9])
    assert float(pair_cost("tspace", q0, q1, p0, p1, V, A)) == pytest.approx(0.5, abs=TOL)
    assert float(pair_cost("cspace", q0, q1, p0, p1, V, A)) == pytest.approx(1.3, abs=TOL)
    assert float(pair_cost("time", q0, q1, p0, p1, V, A)) == pytest.approx(float(move_time(q0, q1, V, A)), abs=TOL)
    with pytest.raises(ValueError, match="metric"):
        pair_cost("joules", q0, q1, p0, p1, V, A)


def _square_tour():
    # four configurations on A1/A2 only, flange on a 0.3 x 0.4 rectangle
    q = np.zeros((4, 6))
    q[:, 0] = [0.0, 0.6, 0.6, 0.0]
    q[:, 1] = [0.0, 0.0, 0.8, 0.8]
    p = np.array([[1.0, 0.0, 0.5], [1.3, 0.0, 0.5], [1.3, 0.4, 0.5], [1.0, 0.4, 0.5]])
    return q, p


def test_closed_tour_by_hand():
    q, p = _square_tour()
    c = tour_costs(jnp.asarray(q), jnp.asarray(p), V, A)
    assert float(c.tspace) == pytest.approx(2 * (0.3 + 0.4), abs=TOL)
    assert float(c.cspace) == pytest.approx(2 * (0.6 + 0.8), abs=TOL)
    t_a1 = float(joint_move_time(jnp.asarray(0.6), V[0], A[0]))
    t_a2 = float(joint_move_time(jnp.asarray(0.8), V[1], A[1]))
    assert float(c.time) == pytest.approx(2 * (t_a1 + t_a2), abs=TOL)


def test_tour_with_home_by_hand():
    q, p = _square_tour()
    home_q, home_p = np.zeros(6), np.array([1.0, 0.0, 1.0])
    q, p = q[1:], p[1:]  # home -> (0.6,0) -> (0.6,0.8) -> (0,0.8) -> home
    c = tour_costs(jnp.asarray(q), jnp.asarray(p), V, A, home_q=home_q, home_p=home_p)
    d01 = np.linalg.norm(p[0] - home_p)
    d2h = np.linalg.norm(home_p - p[2])
    assert float(c.tspace) == pytest.approx(d01 + 0.4 + 0.3 + d2h, abs=TOL)
    assert float(c.cspace) == pytest.approx(0.6 + 0.8 + 0.6 + 0.8, abs=TOL)
    t_a1 = float(joint_move_time(jnp.asarray(0.6), V[0], A[0]))
    t_a2 = float(joint_move_time(jnp.asarray(0.8), V[1], A[1]))
    assert float(c.time) == pytest.approx(2 * (t_a1 + t_a2), abs=TOL)


def test_batched_and_jitted_tours():
    rng = np.random.default_rng(0)
    q = rng.uniform(-2, 2, (3, 5, 7, 6))
    p = rng.uniform(-1, 1, (3, 5, 7, 3))
    c = jax.jit(lambda q, p: tour_costs(q, p, V, A))(q, p)
    assert c.tspace.shape == c.cspace.shape == c.time.shape == (3, 5)
    # a closed tour is the sum of its pair costs, the closing leg included
    i, j = 2, 4
    legs = [(n, (n + 1) % 7) for n in range(7)]
    for metric in METRICS:
        total = sum(float(pair_cost(metric, q[i, j, s], q[i, j, t], p[i, j, s], p[i, j, t], V, A)) for s, t in legs)
        assert float(getattr(c, metric)[i, j]) == pytest.approx(total, abs=TOL_SUM)
    # invariant under rotating the tour's starting point
    c_rot = jax.jit(lambda q, p: tour_costs(q, p, V, A))(np.roll(q, 3, axis=2), np.roll(p, 3, axis=2))
    for metric in METRICS:
        np.testing.assert_allclose(getattr(c_rot, metric), getattr(c, metric), atol=TOL_SUM)


def test_move_time_float32():
    q1 = jnp.asarray(np.radians([90.0, 5.0, -30.0, 180.0, 10.0, 0.0]), jnp.float32)
    t = move_time(jnp.zeros(6, jnp.float32), q1, V, A)
    assert t.dtype == jnp.float32
    assert float(t) == pytest.approx(1.0, abs=TOL_F32)


def test_time_gradient_finite_at_zero_move():
    g = jax.grad(lambda q: move_time(jnp.zeros(6), q, V, A))(jnp.zeros(6))
    assert np.all(np.isfinite(g))


def _rows(values):
    from jaxseq._rubber_band import HistoryRow

    return [HistoryRow(i, i - 1, v, v, v, v, 0.1 * i, i > 0) for i, v in enumerate(values)]


def test_zero_length_tour_reports_cleanly():
    """A one-task or all-identical instance has a tour of length 0: Table I shows "-" instead
    of nan%, and there is no convergence plot (no RuntimeWarning on the way)."""
    import warnings

    from jaxseq.app._report import convergence_png, table_one

    zero = dict(tspace=0.0, cspace=0.0, time=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        text = table_one("t", zero, zero, "3", "wall 0.1 s")
        assert convergence_png(_rows([0.0, 0.0, 0.0]), "time", "t") is None
        assert convergence_png(_rows([1.0]), "time", "t") is None  # `jaxseq init`: nothing iterated
        assert convergence_png(_rows([2.0, 1.0]), "time", "t")[:4] == b"\x89PNG"
    assert "nan" not in text and text.splitlines()[2].split()[-1] == "-"
    assert table_one("t", dict(zero, time=2.0), dict(zero, time=1.0), "1", "").splitlines()[3].endswith("50.00%")


def test_history_csv_has_units_stages_and_no_doubled_iteration():
    """history.csv: unit headers, a stage per row, the polish row (task -2) without an
    iteration number of its own, so no iteration appears twice."""
    import csv
    import io

    from jaxseq.app._report import convergence_png, history_csv
    from jaxseq._rubber_band import HistoryRow

    rows = [HistoryRow(0, -1, 3.0, 1, 1, 3.0, 0.0, False), HistoryRow(1, 0, 2.0, 1, 1, 2.0, 0.1, True),
            HistoryRow(2, 1, 1.9, 1, 1, 1.9, 0.2, True), HistoryRow(2, -2, 1.8, 1, 1, 1.8, 0.3, True),
            HistoryRow(3, 0, 1.7, 1, 1, 1.7, 0.4, True)]
    table = list(csv.DictReader(io.StringIO(history_csv(rows))))
    assert {"tspace_m", "cspace_rad", "time_s", "wall_s", "stage"} <= set(table[0])
    assert [r["stage"] for r in table] == ["initial", "rubber band", "rubber band", "polish", "sweep after polish"]
    its = [r["iteration"] for r in table if r["iteration"] != ""]
    assert its == ["0", "1", "2", "3"] and table[3]["iteration"] == "" and table[3]["task"] == "-2"
    # % of the paper's initial solution: a run that started below it (grid DP) still plots
    assert convergence_png(rows, "time", "t", reference=dict(tspace=2.0, cspace=2.0, time=6.0))[:4] == b"\x89PNG"


def test_tour_picture_parts(robot):
    """tour.png's top view: a box's footprint is its rotated rectangle, a cylinder's its
    disc; order labels sit outside the tour (farther from its centroid than the points);
    the arm starts at the robot's base and ends at the flange of entry point 1."""
    import numpy as np

    from jaxseq._problem import EnvGeom
    from jaxseq.app._report import _arm_points, _footprints, _label_offsets

    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    box = EnvGeom("b", "box", (1.0, 0.0, 0.3), (np.cos(np.pi / 8), 0.0, 0.0, np.sin(np.pi / 8)), (0.5, 0.2, 0.3))
    cyl = EnvGeom("c", "cylinder", (0.0, 2.0, 0.5), (1.0, 0.0, 0.0, 0.0), (0.1, 0.5, 0.0))
    (_, fb), (_, fc) = _footprints([box, cyl])
    want = np.array([[sx * 0.5 * c - sy * 0.2 * s + 1.0, sx * 0.5 * s + sy * 0.2 * c]
                     for sx in (-1, 1) for sy in (-1, 1)])
    assert len(fb) == 4 and all(np.min(np.linalg.norm(fb - w, axis=1)) < 1e-12 for w in want)
    assert np.allclose(np.linalg.norm(fc - [0.0, 2.0], axis=1), 0.1)
    pts = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.5, 1.0, 1.0]])
    lab = _label_offsets(pts, 0.1)
    mid = pts[:, :2].mean(0)
    assert np.all(np.linalg.norm(lab[:, :2] - mid, axis=1) > np.linalg.norm(pts[:, :2] - mid, axis=1) + 0.099)
    q = np.array([0.3, -1.2, 1.4, 0.2, 0.5, -0.1])
    arm = _arm_points(robot, q)
    from jaxseq import fk

    assert np.allclose(arm[0], 0.0) and np.allclose(arm[-1], np.asarray(fk(robot, q)[0]), atol=1e-6)


def test_table_one_is_relative_to_the_paper_initial_solution():
    """Table I's % column is final / the paper's initial solution; the grid-DP start is a
    column of its own (jaxseq pipeline), not the reference."""
    from jaxseq.app._report import iterations_line, table_one

    paper = dict(tspace=2.0, cspace=10.0, time=8.0)
    grid = dict(tspace=1.5, cspace=5.0, time=2.0)
    final = dict(tspace=1.0, cspace=4.0, time=1.0)
    lines = table_one("t", paper, final, iterations_line(100, 115, 2), "wall 1.0 s = other 1.0", start=grid).splitlines()
    assert lines[1].split() == ["Metric", "initial", "grid", "DP", "final", "%", "of", "initial"]
    assert lines[3].split() == ["Time", "(s)", "8.000", "2.000", "1.000", "12.50%"]
    assert "Number of iterations: 100 (rubber band" in "\n".join(lines)
    assert "2 polish rounds and 15 iterations of the sweeps after them" in "\n".join(lines)
    assert "grid" not in table_one("t", paper, final, "1", "").splitlines()[1]  # paper pipeline: no such column
