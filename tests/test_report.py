"""Reported angles lie inside their windows exactly (issue 13 item 6), in float32.

120 deg = 2.0943951023931953 rad has no float32; its nearest, 2.0943951606750488, is
120.0000033 deg: a float32 run that accepted a probe on that bound reported it.  Both the
source (the float32 window rounded inward, :func:`jaxseq._contour.inward_window`) and the
report (:func:`jaxseq.app._report.reported_entry_points`: clipped, goal from the clipped angles)
must keep it inside.
"""

import math
import pathlib

import numpy as np
import pytest

import jaxseq
from jaxseq import reference as ref
from jaxseq._contour import inward_window, make_tasks
from jaxseq.app._report import GOAL_TOL_POS, GOAL_TOL_ROT, ResultError, reported_entry_points

ROOT = pathlib.Path(__file__).resolve().parents[1]
WINDOW_DEG = {"a": [60, 120], "b": [-15, 15], "c": [0, 10]}
GOAL_TOL = 1e-12  # m / rotation entries: the record's goal and the reference's, both float64


def _f32_nearest(deg: float) -> np.float32:
    return np.float32(math.radians(deg))


def test_float32_window_is_rounded_inward():
    hi = math.radians(120.0)
    assert float(_f32_nearest(120.0)) > hi  # the premise: the nearest float32 lies outside
    w = np.radians(np.array([[[60.0, 120.0], [-15.0, 15.0], [0.0, 10.0]], [[90.0, 90.0], [0.0, 0.0], [0, 0]]]))
    got = inward_window(w, np.float32)
    assert got.dtype == np.float32
    g = got.astype(np.float64)
    assert np.all(g[0, :, 0] >= w[0, :, 0]) and np.all(g[0, :, 1] <= w[0, :, 1])
    assert g[0, 0, 1] == float(np.nextafter(_f32_nearest(120.0), np.float32(0)))  # one float32 step in
    # a zero-width window keeps its nearest value (inward rounding would invert it)
    assert got[1, 0, 0] == got[1, 0, 1] == _f32_nearest(90.0)
    tasks = make_tasks([np.eye(3)], [np.eye(3)], w[:1], dtype=np.float32)
    assert np.array_equal(np.asarray(tasks.window), got[:1])
    # float64 keeps the windows as they are
    assert np.array_equal(inward_window(w, np.float64), w)


@pytest.fixture(scope="module")
def case(robot):
    """Test A with the window a in [60, 120]; one task whose goal at a = 120 deg is reachable."""
    problem = jaxseq.load_problem(ROOT / "configs" / "instances" / "test_a.json", window_override_deg=WINDOW_DEG)
    ik = ref.ClosedFormIK.from_robot(robot)
    for t in range(problem.n_tasks):
        contour = ref.Contour(problem.points[t], problem.normals[t])
        k = np.float32(0.25)
        abc = np.array([_f32_nearest(120.0), np.float32(0.0), _f32_nearest(5.0)], np.float32)
        # the optimiser's q: IK of the float32 probe's own (unclipped) goal
        p, R = ref.goal_pose(*contour.frame(float(k)), *abc.astype(np.float64), problem.tool_length)
        sols = ik.solutions(p, R)
        if len(sols):
            eps = ref.RefEntryPoints(np.array([k]), abc[None], sols[:1].astype(np.float32), p[None].astype(np.float32))
            return robot, problem, t, contour, eps
    pytest.fail("no task of test A reaches a = 120 deg at k = 0.25")


def test_reported_angles_are_clipped_and_the_goal_follows(case):
    robot, problem, t, contour, eps = case
    name = problem.task_names[t]
    (rec,) = reported_entry_points(robot, problem, [t], [name], eps)
    assert rec["a_deg"] == 120.0 and rec["a_deg"] <= WINDOW_DEG["a"][1]
    assert WINDOW_DEG["c"][0] <= rec["c_deg"] <= WINDOW_DEG["c"][1]
    # the goal of record is the CLIPPED angles' (exactly 120 deg), and FK(q) meets it
    p, R = ref.goal_pose(*contour.frame(float(eps.k[0])), math.radians(120.0), 0.0,
                         float(eps.abc[0, 2]), problem.tool_length)
    goal = np.asarray(rec["goal"])
    np.testing.assert_allclose(goal[:3, 3], p, atol=GOAL_TOL)
    np.testing.assert_allclose(goal[:3, :3], R, atol=GOAL_TOL)
    assert rec["goal_error_m"] < GOAL_TOL_POS and rec["goal_error_rad"] < GOAL_TOL_ROT


def test_an_angle_beyond_rounding_is_an_error(case):
    robot, problem, t, _, eps = case
    far = eps._replace(abc=eps.abc.astype(np.float64) + np.array([[1e-5, 0.0, 0.0]]))
    with pytest.raises(ResultError, match=r"entry point 0 .*: a = 120\.0005.* deg outside its window"):
        reported_entry_points(robot, problem, [t], [problem.task_names[t]], far)


def _stage2_on_a_slope(window32):
    """Stage 2 in float32 on a cost that falls with every angle: the search ends on the
    windows' upper bounds.  Returns the accepted angles ``(3,)`` as float64."""
    import jax
    import jax.numpy as jnp

    from jaxseq._configuration import Choice
    from jaxseq._orientation import OrientationSettings, optimize_orientation

    def choice(abc):  # (*b, 3) -> Choice with the same leading axes
        b = abc.shape[:-1]
        z = lambda *s: jnp.zeros(b + s, jnp.float32)
        return Choice(cost=-jnp.sum(abc, axis=-1), q=z(6), p=z(3), branches=z(1, 6),
                      branch_valid=jnp.ones(b + (1,), bool), n_solutions=jnp.ones(b, jnp.int32),
                      n_removed=jnp.zeros(b, jnp.int32))

    window = jnp.asarray(window32, jnp.float32)
    abc0 = 0.5 * (window[:, 0] + window[:, 1])
    run = jax.jit(lambda w, a0: optimize_orientation(lambda cand, warm: choice(cand), choice(a0), a0, w,
                                                     OrientationSettings(tol_deg=1e-4, max_iters=64)).abc)
    abc = run(window, abc0)
    assert abc.dtype == jnp.float32
    return np.asarray(abc, np.float64)


def test_float32_stage2_accepts_no_angle_outside_the_window():
    w = np.radians(np.array([[60.0, 120.0], [-15.0, 15.0], [0.0, 10.0]]))
    # the old float32 window (rounded to nearest): the search ends on 120.0000033 deg
    nearest = _stage2_on_a_slope(w.astype(np.float32))
    assert nearest[0] > w[0, 1]
    # rounded inward (make_tasks): every accepted angle lies inside the real window
    inward = _stage2_on_a_slope(inward_window(w, np.float32))
    assert np.all(inward <= w[:, 1]) and np.all(inward >= w[:, 0])
    assert w[0, 1] - inward[0] < 3e-7  # still on the bound, to one float32 step
