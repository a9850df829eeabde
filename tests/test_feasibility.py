"""Feasibility over the whole window (issue 14): the one check, its one-line reasons, the
paper start's nearest feasible orientation, and the home check.

Instances are low and close to the robot (``low_near_instance``), where the window middle of
some tasks collides at every k.  Verdicts are re-checked independently of jaxseq's IK and
collision kernel: the DH closed form (tests/closed_form_ik.py) and MuJoCo's C distances.
Every instance here has 4 tasks of 24 points and one collision setting, so the middle-stage
IK and the window-grid IK compile once for the file.
"""

import copy
import re

import jax
import numpy as np
import pytest

import closed_form_ik
from jaxseq import CollisionSettings
from jaxseq._feasibility import WINDOW_GRID, check_home, task_feasibility
from jaxseq._goal import entry_goal
from jaxseq._ik import IKConfig
from jaxseq._problem import ProblemError, load_problem
from jaxseq._scene import min_clearances
from random_instances import low_near_instance, write_instance

IK = IKConfig(include_2pi=True)
COLL = CollisionSettings()
CHUNK = 256  # poses per window-grid IK call (tests/test_pipelines.py's grid_ik_chunk)
N_K = 64  # k samples per contour: the run's default (samples_per_contour), so its kernels are a run's
CLEAR_TOL = 1e-5  # m: the kernel's verdict read by MuJoCo's distances (jaxseq.app._report.CLEARANCE_TOL)
FIXED_MIDDLE = {"a": [90, 90], "b": [0, 0], "c": [5, 5]}  # a zero-width window: its middle only


def _problem(tmp_path, data):
    return load_problem(write_instance(tmp_path / "inst.json", data))


def _feas(robot, prob):
    return task_feasibility(robot, prob, IK, COLL, n_k=N_K, ik_chunk=CHUNK)


_entry_goal = jax.jit(entry_goal)  # one kernel for every goal asked below: eagerly, each operation compiles


def _feasible_by_oracle(robot, prob, t, k, abc):
    """(closed-form in-range solutions, MuJoCo clearances) of task t's goal at k, abc (rad)."""
    p, R = _entry_goal(prob.tasks, t, k, abc[0], abc[1], abc[2], prob.tool_length)
    q = closed_form_ik.solve(np.asarray(p, np.float64), np.asarray(R, np.float64))
    return q, (min_clearances(robot, prob.environment, q, COLL.self_check) if len(q) else np.zeros(0))


@pytest.fixture(scope="module")
def low_near(tmp_path_factory, robot):
    prob = _problem(tmp_path_factory.mktemp("low_near"), low_near_instance(1, 4))
    return prob, _feas(robot, prob)


def test_middle_infeasible_everywhere_but_window_feasible(low_near, robot):
    """Task t0 of low_near_1: its window middle collides at every k, other orientations do not.
    The nearest feasible grid orientation is feasible by the closed form and MuJoCo; the
    middle and every grid orientation nearer to it are not."""
    prob, f = low_near
    assert f.middle.shape == (4, N_K) and not f.middle[0].any() and f.middle[1:].all(axis=1).all()
    assert f.feasible[0].any()
    np.testing.assert_array_equal(f.feasible[1:], f.middle[1:])
    mid = np.radians([90.0, 0.0, 5.0])
    np.testing.assert_allclose(f.abc[1:][f.middle[1:]], np.broadcast_to(mid, (int(f.middle[1:].sum()), 3)))
    assert np.all(np.isnan(f.abc[0][~f.feasible[0]]))
    s = int(np.flatnonzero(f.feasible[0])[0])
    abc = f.abc[0, s]
    w = np.radians(prob.windows_deg[0])
    assert np.all((abc >= w[:, 0] - 1e-12) & (abc <= w[:, 1] + 1e-12)) and not np.allclose(abc, mid)
    q, clear = _feasible_by_oracle(robot, prob, 0, f.k[s], abc)
    assert len(q) and clear.max() >= COLL.margin_m - CLEAR_TOL
    # the orientation grid of the search, nearer to the middle than the chosen one: all infeasible
    vals = [np.linspace(w[d, 0], w[d, 1], n) for d, n in enumerate((WINDOW_GRID.n_a, WINDOW_GRID.n_b, WINDOW_GRID.n_c))]
    grid = np.stack(np.meshgrid(*vals, indexing="ij"), -1).reshape(-1, 3)
    grid = np.concatenate([grid, mid[None]])
    nearer = grid[np.linalg.norm(np.degrees(grid - mid), axis=1) < np.linalg.norm(np.degrees(abc - mid)) - 1e-9]
    assert len(nearer) >= 2  # the middle and at least one more
    for o in nearer:
        q, clear = _feasible_by_oracle(robot, prob, 0, f.k[s], o)
        assert not len(q) or clear.max() < COLL.margin_m + CLEAR_TOL, np.degrees(o)


def _with_task0(prob_data, points=None, window=None):
    d = copy.deepcopy(prob_data)
    if points is not None:
        d["tasks"][0]["points"] = points
        d["tasks"][0]["normals"] = [[0.0, 0.0, 1.0]] * len(points)
    d["tasks"][0]["window_deg"] = window
    return d


def _circle(x, y, z, r=0.03, n=24):
    s = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return [[x + r * np.cos(a), y + r * np.sin(a), z] for a in s]


@pytest.mark.parametrize("points, window, why", [
    (_circle(6.0, 0.1, 0.5), None, r"out of reach: no arm pose reaches any of these goals"),
    # above the base axis, the flange pointing down: the arm reaches it, but only outside the ranges
    (_circle(0.2, 0.0, 2.35), FIXED_MIDDLE, r"joint ranges: every IK solution leaves them \(nearest: A\d = "),
    # low_near_1's t0 with its middle only: every in-range branch folds the arm onto itself
    (None, FIXED_MIDDLE, r"collision: every in-range IK solution collides \(least colliding: link_\d_\d vs link_\d_\d"),
])
def test_infeasible_task_named_with_reason(tmp_path, robot, low_near, points, window, why):
    """``low_near``: runs after the fixture compiled the same IK shapes."""
    prob = _problem(tmp_path, _with_task0(low_near_instance(1, 4), points, window))
    with pytest.raises(ProblemError) as err:
        _feas(robot, prob)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{prob.path}: tasks[0] ('t0'): no feasible configuration anywhere")
    assert f"{N_K} evenly spaced k" in msg
    assert re.search(why, msg), msg


def test_home_outside_ranges_or_colliding_named(tmp_path, robot):
    base = low_near_instance(1, 4)
    prob = _problem(tmp_path, dict(base, home=[0, 1.0, 0, 0, 0, 0]))  # A2 = 57.3 deg, range [-135, 35]
    with pytest.raises(ProblemError, match=r"home\[1\] \(A2\) = 1 rad \(57\.3 deg\) is outside its range \[-135, 35\] deg"):
        check_home(robot, prob, None)  # the range check needs no collision check
    home = np.radians([0.0, -90.0, 90.0, 0.0, 0.0, 0.0])  # KUKA's mastering pose: clear
    check_home(robot, _problem(tmp_path, dict(base, home=home.tolist())), COLL)
    folded = np.radians([0.0, -10.0, -120.0, 0.0, 0.0, 0.0])  # forearm folded down onto the upper arm
    assert min_clearances(robot, (), folded[None], True)[0] < 0  # MuJoCo agrees it collides
    prob = _problem(tmp_path, dict(base, home=folded.tolist()))
    with pytest.raises(ProblemError) as err:
        check_home(robot, prob, COLL)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{prob.path}: home collides: ") and "margin 0.01 m" in msg
    check_home(robot, prob, CollisionSettings(enabled=False))  # no collision check: accepted
