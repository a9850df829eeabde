"""The sequential NumPy reference (jaxseq.reference) against MuJoCo, the DH closed form, and jaxseq.

The jaxseq run uses the same RubberBand settings and instance shapes as test_rubber_band.py, so in
the full suite its compiled Stage-1 step is shared (jaxseq._position keeps one per signature).
"""


import pathlib

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import closed_form_ik as cf
import jaxseq
import jaxseq._objective
from jaxseq import reference as ref
from jaxseq._initial import entry_goals as _goals
from random_instances import random_instance, write_instance

N_POSES = 100
N_ITER = 8  # two sweeps over the 4 tasks of a random instance
SAME_ITER = 3  # iterations whose costs must agree closely (see test_same_start_same_first_iterations)
FK_TOL = 1e-9  # m / rotation entries: float64 rounding of a 6-link product and of atan2/acos
MATCH_TOL = 1e-7  # rad: the closed form returns the generating q to rounding (~1e-12)
METRIC_RTOL = 1e-9  # float64: two summations of the same tour, different order of operations
TRAJ_RTOL = 1e-9  # float64 on both sides: the same probes, the same decisions, only rounding differs
# After a few iterations the two optimisers make one decision differently: a probe comparison
# that is an exact tie mathematically (the time metric's max over joints leaves roll moves
# cost-neutral when A1-A3 lead; both give the same first argmin only if the rounding agrees) or a
# near-tie resolved by rounding.  From then on they are different local searches of the same
# quality: measured final gap 1.5 % on this instance (time, 8 iterations); 5 % leaves room
# for either side to end in a slightly different local minimum.
FINAL_RTOL = 0.05
COST_RTOL = 1e-12  # the cost of record is an exact recomputation: it may only move by rounding


@pytest.fixture(scope="module")
def ik(robot):
    return ref.ClosedFormIK.from_robot(robot)


@pytest.fixture(scope="module")
def poses(robot):
    """Random in-limit joint vectors and their flange poses by MuJoCo's C FK."""
    rng = np.random.default_rng(1)
    q = rng.uniform(robot.q_lower, robot.q_upper, size=(N_POSES, 6))
    m = robot.mj_model
    d = mujoco.MjData(m)
    p, R = [], []
    for qi in q:
        d.qpos[:] = qi
        mujoco.mj_kinematics(m, d)
        p.append(d.site_xpos[robot.site_id].copy())
        R.append(d.site_xmat[robot.site_id].reshape(3, 3).copy())
    return q, np.array(p), np.array(R)


def test_fk_matches_mujoco_and_jaxseq(robot, ik, poses):
    q, p_mj, R_mj = poses
    p_jx, R_jx = (np.asarray(x) for x in jaxseq.fk(robot, q))
    for n in range(N_POSES):
        p, R = ik.fk(q[n])
        np.testing.assert_allclose(p, p_mj[n], atol=FK_TOL)
        np.testing.assert_allclose(R, R_mj[n], atol=FK_TOL)
        np.testing.assert_allclose(p, p_jx[n], atol=FK_TOL)
        np.testing.assert_allclose(R, R_jx[n], atol=FK_TOL)


def test_ik_solutions_reproduce_fk_and_find_generator(robot, ik, poses):
    q, p_mj, R_mj = poses
    m = robot.mj_model
    d = mujoco.MjData(m)
    for n in range(N_POSES):
        base = ik.base_solutions(p_mj[n], R_mj[n])
        # a generic reachable pose: 2 elbows x 2 wrists for each shoulder (front, back) that reaches it
        assert len(base) in (4, 8), n
        sols = ik.solutions(p_mj[n], R_mj[n], include_2pi=True)
        assert np.all((sols >= robot.q_lower) & (sols <= robot.q_upper))
        assert np.min(np.max(np.abs(sols - q[n]), axis=1)) < MATCH_TOL, n
        for s in sols:  # every solution by MuJoCo's C FK, independently of ik.fk
            d.qpos[:] = s
            mujoco.mj_kinematics(m, d)
            np.testing.assert_allclose(d.site_xpos[robot.site_id], p_mj[n], atol=FK_TOL)
            np.testing.assert_allclose(d.site_xmat[robot.site_id].reshape(3, 3), R_mj[n], atol=FK_TOL)
        # no two solutions are the same joint vector
        gap = np.max(np.abs(sols[:, None] - sols[None]), axis=-1) + np.eye(len(sols))
        assert np.all(gap > MATCH_TOL)


def test_ik_set_equals_dh_closed_form(ik, poses):
    """The same set as the independent DH derivation in tests/closed_form_ik.py."""
    _, p_mj, R_mj = poses
    for n in range(N_POSES):
        for with_2pi in (False, True):
            mine = ik.solutions(p_mj[n], R_mj[n], include_2pi=with_2pi)
            other = cf.solve(p_mj[n], R_mj[n], include_2pi=with_2pi)
            assert len(mine) == len(other), (n, with_2pi)
            dist = np.max(np.abs(mine[:, None] - other[None]), axis=-1)
            assert np.all(dist.min(axis=1) < MATCH_TOL), (n, with_2pi)


def test_unreachable_pose_has_no_solution(ik):
    assert ik.solutions(np.array([5.0, 0.0, 1.0]), np.eye(3)).shape == (0, 6)


def test_not_a_spherical_wrist_is_an_error(ik):
    r = ik.r.copy()
    r[5] = r[5] + np.array([0.0, 0.0, 0.1])  # joint 6 axis no longer through the wrist centre
    with pytest.raises(ValueError, match="wrist centre"):
        ref.ClosedFormIK(ik.w, r, ik.R_M, ik.p_M, ik.lower, ik.upper, "bad.xml")


# ---------------------------------------------------------------------------------------------
# The optimiser, from jaxseq's initial solution
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rba():
    return jaxseq.RubberBand(objective=jaxseq.Objective("time"), ik=jaxseq.IKConfig(include_2pi=True),
                             max_iterations=N_ITER)


@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "r0.json"
    return jaxseq.load_problem(write_instance(path, random_instance(0)))


@pytest.fixture(scope="module")
def jax_result(robot, rba, problem):
    return jaxseq.optimize(problem, robot=robot, rba=rba)


@pytest.fixture(scope="module")
def ref_run(robot, rba, problem, jax_result):
    return ref.reference_optimize(robot, problem, jax_result.order, jax_result.initial_eps, "time", N_ITER,
                                  settings=ref.ReferenceSettings.from_rubber_band(rba))


def test_metrics_and_goal_agree_with_jaxseq(robot, problem, jax_result):
    """The reference's NumPy metrics, contours and goal against jaxseq's on the same tour."""
    for eps, costs in ((jax_result.initial_eps, jax_result.initial), (jax_result.final_eps, jax_result.final)):
        mine = ref.tour_metrics(eps.q, eps.p, robot.v_max, robot.a_max)
        for key in ref.METRICS:
            assert mine[key] == pytest.approx(costs[key], rel=METRIC_RTOL), key
    # with a home the tour has two more moves: both sides must agree on which
    home = np.zeros(6)
    home_p = ref.ClosedFormIK.from_robot(robot).fk(home)[0]
    eps = jax_result.final_eps
    mine = ref.tour_metrics(eps.q, eps.p, robot.v_max, robot.a_max, home, home_p)
    prob = jax_result.prob._replace(home_q=jnp.asarray(home, eps.q.dtype), home_p=jnp.asarray(home_p, eps.q.dtype),
                                    has_home=jnp.asarray(True))
    theirs = dict(zip(ref.METRICS, jaxseq._objective.exact_metrics(prob, eps)))
    for key in ref.METRICS:
        assert mine[key] == pytest.approx(float(theirs[key]), rel=METRIC_RTOL), key
    contours = [ref.Contour(problem.points[t], problem.normals[t]) for t in jax_result.order]
    n = len(contours)
    rng = np.random.default_rng(2)
    for k in (np.zeros(n), np.full(n, 0.999), rng.uniform(0, 1, n)):
        abc = rng.uniform([0.5, -0.3, 0.0], [2.6, 0.3, 0.2], size=(n, 3))
        p_j, R_j = (np.asarray(x) for x in _goals(jax_result.prob, k, abc))  # one compile, all tasks
        for i, c in enumerate(contours):
            p, R = ref.goal_pose(*c.frame(k[i]), *abc[i], problem.tool_length)
            np.testing.assert_allclose(p, p_j[i], atol=FK_TOL)
            np.testing.assert_allclose(R, R_j[i], atol=FK_TOL)


def test_cost_never_increases(ref_run):
    eps, history, wall = ref_run
    cost = np.array([r.objective for r in history])
    assert len(history) == N_ITER + 1 and wall > 0
    assert np.all(np.diff(cost) <= COST_RTOL * cost[0]), cost
    assert cost[-1] < cost[0]
    assert sum(r.evaluations for r in history) > 0


def test_same_start_same_first_iterations(jax_result, ref_run):
    """From the same start both make the same decisions at first: the same algorithm."""
    _, history, _ = ref_run
    assert history[0].objective == pytest.approx(jax_result.history[0].objective, rel=TRAJ_RTOL)
    for r_ref, r_jax in zip(history[1:SAME_ITER + 1], jax_result.history[1:SAME_ITER + 1]):
        assert r_ref.objective == pytest.approx(r_jax.objective, rel=TRAJ_RTOL), r_ref.iteration


def test_final_cost_close_to_jaxseq(robot, problem, jax_result, ref_run):
    eps, history, _ = ref_run
    assert history[-1].time == pytest.approx(jax_result.final["time"], rel=FINAL_RTOL)
    # the result is a valid tour: window, limits, FK of every q at its goal
    w = np.radians(np.asarray(problem.windows_deg)[jax_result.order])
    assert np.all((eps.abc >= w[:, :, 0]) & (eps.abc <= w[:, :, 1]))
    assert np.all((eps.q >= robot.q_lower) & (eps.q <= robot.q_upper))
    p, _ = jaxseq.fk(robot, eps.q)
    np.testing.assert_allclose(p, eps.p, atol=FK_TOL)


def test_branch_check_sees_a_worse_branch(robot, problem, jax_result, ref_run):
    """``branch_check`` (summary.json): an entry point moved onto its costliest closed-form
    branch is counted, with a gain, against the same tour without it."""
    eps, order = ref_run[0], jax_result.order
    clean = ref.branch_check(robot, problem, order, eps, "cspace")
    assert clean["tasks"] == len(eps.k) and clean["excess"] >= 0
    con = ref.Contour(problem.points[order[0]], problem.normals[order[0]])
    sols = ref.ClosedFormIK.from_robot(robot).solutions(
        *ref.goal_pose(*con.frame(eps.k[0]), *eps.abc[0], problem.tool_length), True)
    q = eps.q.copy()
    q[0] = sols[np.argmax(np.linalg.norm(sols - eps.q[0], axis=-1))]
    bad = ref.branch_check(robot, problem, order, eps._replace(q=q), "cspace")
    assert bad["better_branch"] >= 1 and bad["excess"] > clean["excess"]


def test_bad_input(robot, problem, jax_result):
    order, eps0 = jax_result.order, jax_result.initial_eps
    with pytest.raises(ValueError, match="metric"):
        ref.reference_optimize(robot, problem, order, eps0, "joules", 1)
    with pytest.raises(ValueError, match="permutation"):
        ref.reference_optimize(robot, problem, [0, 0, 1, 2], eps0, "time", 1)
    with pytest.raises(ValueError, match="entry points"):
        ref.reference_optimize(robot, problem, order, eps0._replace(q=eps0.q[:, :5]), "time", 1)
    with pytest.raises(ValueError, match="max_iterations"):
        ref.reference_optimize(robot, problem, order, eps0, "time", -1)
    with pytest.raises(ValueError, match="start"):
        ref.reference_optimize(robot, problem, order, eps0, "time", 1,
                               settings=ref.ReferenceSettings(start="random"))


def test_stopping_rules(robot, problem, jax_result):
    """The JAX loop's rules: rel_tol after a whole sweep, max_time_s before each iteration."""
    order, eps0, n = jax_result.order, jax_result.initial_eps, problem.n_tasks
    # a sweep must gain more than the whole cost: converged after exactly one sweep
    run = ref.reference_run(robot, problem, order, eps0, "time", 10 * n, rel_tol=1.0)
    assert run.status == "converged" and len(run.history) == n + 1
    run = ref.reference_run(robot, problem, order, eps0, "time", 10 * n, max_time_s=0.0)
    assert run.status == "time_limit" and len(run.history) == 1
    run = ref.reference_run(robot, problem, order, eps0, "time", 2)
    assert run.status == "max_iterations" and len(run.history) == 3 and run.checked == 0


# MuJoCo's convex distance against the kernel's exact capsule-box distance: within ~1e-6 m
# (tests/test_collision.py); a configuration whose clearance lies this close to the margin
# may get either verdict (jaxseq/app/_report.py's CLEARANCE_TOL, for the same reason)
VERDICT_TOL = 1e-5
N_CONFIGS = 400


def test_clearance_rule_agrees_with_the_jax_rule(robot):
    """The reference's validity rule (MuJoCo C, float64) and the JAX kernel's
    (jaxseq._configuration / _collision) on random joint vectors in the test-A cell."""
    from jaxseq import CollisionSettings
    from jaxseq import collision_arrays
    from jaxseq._collision import robot_collision_model
    from jaxseq._feasibility import free_of_collision

    cfg = jaxseq.load_config(pathlib.Path(__file__).resolve().parents[1] / "configs" / "test_a.toml")
    problem = cfg.load_problem()
    assert len(problem.environment) == 5
    rng = np.random.default_rng(7)
    q = rng.uniform(robot.q_lower, robot.q_upper, size=(N_CONFIGS, 6))
    for self_check in (True, False):
        settings = CollisionSettings(enabled=True, margin_m=0.01, self_check=self_check)
        coll = collision_arrays(problem, settings, np.float64)
        # the jitted kernel the runs call (eager, its ~2,000 operations dispatched one by one took 20 s)
        jax_ok = np.asarray(free_of_collision(robot, q, coll))
        rule = ref.ClearanceRule(robot, problem.environment, settings.margin_m, self_check)
        ref_ok = np.array([rule(qi) for qi in q])
        exact = rule.clearance(q)  # every pair: the values, for the boundary band
        boundary = np.abs(exact - settings.margin_m) <= VERDICT_TOL
        assert np.array_equal(jax_ok[~boundary], ref_ok[~boundary]), np.flatnonzero(jax_ok != ref_ok)
        assert 0.2 < ref_ok.mean() < 0.9  # both verdicts occur: the comparison is not vacuous
        # the verdict with the cut-off is the exact one's
        assert np.array_equal(ref_ok, exact >= settings.margin_m)
    # the same pairs on both sides: the model's own (self, base) plus capsule x environment
    model = robot_collision_model(robot)
    n_env = len(model.capsules) * len(problem.environment)
    assert len(rule._clearance.pairs) == n_env + sum(p.kind != "self" for p in model.pairs)
