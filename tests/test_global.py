"""The global initialiser (jaxseq._global): exact grid DP over entry points, fixed order.

Every test uses the same small random instance (4 tasks) and one IK chunk size, so the
jitted grid IK compiles once for the module.
"""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxseq
from jaxseq._contour import node_frames
from jaxseq._global import GridSettings, _solve_chunk, global_initial_solution
from jaxseq._objective import Objective
from jaxseq import initial_solution
from random_instances import random_instance, write_instance

# the paper's goal formula and the node frames as one kernel each: eagerly, each of their
# operations compiles on its own
_node_frames, _get_goal = jax.jit(node_frames), jax.jit(jaxseq.get_goal)

CHUNK = 256  # IK poses per call in every test: one compilation for the module
WEIGHT = 0.01  # C-space tie-breaker of the objective under test
OBJ = Objective("time", WEIGHT)
IK = jaxseq.IKConfig(include_2pi=True)
SMALL = GridSettings(n_k=4, n_a=2, n_b=1, n_c=1, ik_chunk=CHUNK)  # 4 k x (2 + middle) orientations
TINY = GridSettings(n_k=2, n_a=1, n_b=1, n_c=1, ik_chunk=CHUNK)  # 2 goals per task; DP shapes as SMALL's
COST_RTOL = 1e-9  # float64 tour sums in different orders and IK from reference vs fused goals (~1e-12 rad)
FK_TOL = 1e-5  # m: the IK acceptance tolerance (IKConfig.tol_pos)
WINDOW_TOL = 1e-12  # rad: grid angles are computed inside the window, only rounding can leave it
SURE = 2e-3  # m: a candidate box must decide both verdicts by at least this much
CLEARANCE_TOL = 1e-5  # m: the JAX check (float64, exact for capsule/box) against MuJoCo C, its convex-solver tolerance


def _time_cost(q_from, q_to, v, a):
    """Independent NumPy time + WEIGHT * C-space of moves ``(..., 6) -> (..., 6)``."""
    d = np.abs(q_to - q_from)
    t = np.where(d < v**2 / a, 2 * np.sqrt(d / a), d / v + v / a)
    return t.max(-1) + WEIGHT * np.linalg.norm(q_to - q_from, axis=-1)


def _tour(q, v, a):
    return float(np.sum(_time_cost(q, np.roll(q, -1, axis=0), v, a)))


@pytest.fixture(scope="module")
def case(robot, tmp_path_factory):
    path = write_instance(tmp_path_factory.mktemp("glob") / "g.json", random_instance(11))
    problem = jaxseq.load_problem(path)
    rba = jaxseq.RubberBand(objective=OBJ, ik=IK)
    _, prob, eps_paper = initial_solution(robot, problem, rba)[:3]
    return prob, eps_paper


@pytest.fixture(scope="module")
def small(robot, case):
    prob, eps_paper = case
    return global_initial_solution(robot, prob, eps_paper, OBJ, IK, SMALL, return_info=True)


def test_cost_is_recomputed_and_beats_paper(robot, case, small):
    prob, eps_paper = case
    eps, info = small
    v, a = robot.v_max, robot.a_max
    cost = _tour(np.asarray(eps.q), v, a)
    np.testing.assert_allclose(cost, info.cost, rtol=COST_RTOL)
    assert info.source == "grid"
    np.testing.assert_allclose(info.round_costs[0], cost, rtol=COST_RTOL)
    paper = _tour(np.asarray(eps_paper.q), v, a)
    np.testing.assert_allclose(paper, info.paper_cost, rtol=COST_RTOL)
    assert cost <= paper * (1 + COST_RTOL)
    assert info.goals_per_task == 12
    assert np.all(info.nodes_per_task > 0)


def test_entry_points_valid(robot, case, small):
    prob, _ = case
    eps, _ = small
    w = np.asarray(prob.tasks.window)
    abc = np.asarray(eps.abc)
    assert np.all((abc >= w[:, :, 0] - WINDOW_TOL) & (abc <= w[:, :, 1] + WINDOW_TOL))
    k = np.asarray(eps.k)
    assert np.all((k >= 0) & (k < 1))
    lo, hi = robot.q_lower, robot.q_upper
    q = np.asarray(eps.q)
    assert np.all((q >= lo) & (q <= hi))
    # the goal of the chosen (k, abc), from the paper's formula (reference), is what q reaches
    M_p, M_R = _node_frames(prob.tasks, jnp.arange(4), eps.k)
    M = np.zeros((4, 4, 4))
    M[:, :3, :3], M[:, :3, 3], M[:, 3, 3] = np.asarray(M_R), np.asarray(M_p), 1.0
    goal = np.asarray(_get_goal(M, *np.degrees(abc).T, float(prob.tool_length)))
    p, R = jaxseq.fk(robot, eps.q)
    np.testing.assert_allclose(np.asarray(p), goal[:, :3, 3], atol=FK_TOL)
    np.testing.assert_allclose(np.asarray(eps.p), goal[:, :3, 3], atol=FK_TOL)
    np.testing.assert_allclose(np.asarray(R), goal[:, :3, :3], atol=FK_TOL)
    # the warm-start branches are IK solutions of the same goal
    bv = np.asarray(eps.branch_valid)
    assert bv.any(axis=1).all()
    pb, _ = jaxseq.fk(robot, eps.branches)
    err = np.linalg.norm(np.asarray(pb) - goal[:, None, :3, 3], axis=-1)
    assert np.all(err[bv] < FK_TOL)


def test_exact_optimum_on_tiny_grid(robot, case):
    """2 goals per task (k_paper, k_paper + 1/2, window middle): brute force over every
    joint vector of every goal, by an O(K^3) exact split of the 4-cycle."""
    prob, eps_paper = case
    eps, info = global_initial_solution(robot, prob, eps_paper, OBJ, IK, TINY, return_info=True)
    n = 4
    k = np.mod(np.asarray(eps_paper.k)[:, None] + np.array([0.0, 0.5]), 1.0)  # (n, 2)
    mid = np.asarray(0.5 * (prob.tasks.window[..., 0] + prob.tasks.window[..., 1]))
    M_p, M_R = _node_frames(prob.tasks, jnp.repeat(jnp.arange(n), 2), jnp.asarray(k.reshape(-1)))
    M = np.zeros((2 * n, 4, 4))
    M[:, :3, :3], M[:, :3, 3], M[:, 3, 3] = np.asarray(M_R), np.asarray(M_p), 1.0
    a, b, c = np.degrees(np.repeat(mid, 2, axis=0)).T
    goal = np.asarray(_get_goal(M, a, b, c, float(prob.tool_length)))
    pad = CHUNK - 2 * n
    p = np.concatenate([goal[:, :3, 3], np.repeat(goal[:1, :3, 3], pad, 0)])
    R = np.concatenate([goal[:, :3, :3], np.repeat(goal[:1, :3, :3], pad, 0)])
    # called as the grid DP calls it (collision None given): the same stored kernel, not one of its own
    _, _, q, valid = (np.asarray(x)[: 2 * n] for x in _solve_chunk(robot, IK, p, R, None))
    layers = [q.reshape(n, -1, 6)[t][valid.reshape(n, -1)[t]] for t in range(n)]
    v, am = robot.v_max, robot.a_max
    C = [_time_cost(layers[t][:, None], layers[(t + 1) % n][None, :], v, am) for t in range(n)]
    # cycle 0 -> 1 -> 2 -> 3 -> 0: min over (i0, i2) of [min_i1 C0 + C1] + [min_i3 C2 + C3]
    left = np.min(C[0][:, :, None] + C[1][None, :, :], axis=1)  # (i0, i2)
    right = np.min(C[2][:, :, None] + C[3][None, :, :], axis=1)  # (i2, i0)
    brute = float(np.min(left + right.T))
    np.testing.assert_allclose(info.round_costs[0], brute, rtol=COST_RTOL)
    np.testing.assert_allclose(_tour(np.asarray(eps.q), v, am), min(brute, info.paper_cost), rtol=COST_RTOL)
    assert sum(len(x) for x in layers) == info.nodes_per_task.sum()


def test_coarse_to_fine_never_worse(robot, case, small):
    prob, eps_paper = case
    _, one = small
    eps2, two = global_initial_solution(robot, prob, eps_paper, OBJ, IK, SMALL._replace(coarse_to_fine=1),
                                        return_info=True)
    assert len(two.round_costs) == 2
    assert two.round_costs[0] == one.round_costs[0]
    assert two.cost <= one.cost
    np.testing.assert_allclose(_tour(np.asarray(eps2.q), robot.v_max, robot.a_max), two.cost, rtol=COST_RTOL)
    w = np.asarray(prob.tasks.window)
    abc = np.asarray(eps2.abc)
    assert np.all((abc >= w[:, :, 0] - WINDOW_TOL) & (abc <= w[:, :, 1] + WINDOW_TOL))


@pytest.mark.parametrize("field, value, msg", [
    ("n_k", 0, "grid.n_k: expected an integer >= 1"),
    ("n_a", 1.5, "grid.n_a: expected an integer >= 1"),
    ("coarse_to_fine", -1, "grid.coarse_to_fine: expected an integer >= 0"),
    ("method", "dijkstra", "grid.method: expected 'auto'"),
])
def test_bad_grid_settings(robot, case, field, value, msg):
    prob, eps_paper = case
    with pytest.raises(ValueError, match=msg):
        global_initial_solution(robot, prob, eps_paper, OBJ, IK, SMALL._replace(**{field: value}))


def test_bad_entry_point_count(robot, case):
    prob, eps_paper = case
    short = jax.tree.map(lambda x: x[:3], eps_paper)
    with pytest.raises(ValueError, match="eps_paper has 3 entry points for 4 tasks"):
        global_initial_solution(robot, prob, short, OBJ, IK, SMALL)


def _boxes_on(robot, q, half=0.02, names=("link_4_1", "link_6_0", "link_5_0")):
    """Candidate boxes (instance JSON, cube of half ``half``) centred on points of the
    capsule axes of the wrist and forearm at joint vector ``q``."""
    import mujoco

    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(q, np.float64)
    mujoco.mj_kinematics(m, d)
    for name in names:
        g = m.geom(name).id
        ez = m.geom_size[g, 1] * d.geom_xmat[g].reshape(3, 3)[:, 2]
        for u in (-1.0, 1.0):
            yield {"name": "post", "pos": [float(x) for x in d.geom_xpos[g] + u * ez], "half_size": [half] * 3,
                   "euler_deg": [0, 0, 0]}


def test_grid_dp_drops_colliding_joint_vectors(robot, case, small, tmp_path):
    """With the problem's collision check, the grid DP never returns a colliding joint
    vector.  A box is put on a wrist capsule of the tour the SMALL grid DP picks without the
    check, such that the paper's start computed with the check (as `jaxseq run` does) exists
    and the grid DP from it without the check still picks a colliding tour (MuJoCo's C
    distances); with the check the grid DP's tour is clear of the box, the base and the
    robot itself by the margin (MuJoCo C)."""
    from jaxseq import CollisionSettings
    from jaxseq._scene import min_clearances

    prob, _ = case
    free, _ = small
    settings = CollisionSettings()
    margin = settings.margin_m
    rba = jaxseq.RubberBand(objective=OBJ, ik=IK)
    found = None
    for t in range(len(free.q)):
        for box in _boxes_on(robot, np.asarray(free.q)[t], names=("link_4_1", "link_6_0")):
            inst = random_instance(11)
            inst["environment"] = {"boxes": [box]}
            problem = jaxseq.load_problem(write_instance(tmp_path / "boxed.json", inst))
            try:
                _, prob_c, eps_paper_c = initial_solution(robot, problem, rba, collision=settings)[:3]
            except jaxseq.ProblemError:  # the box leaves a task no collision-free solution
                continue
            unchecked = global_initial_solution(robot, prob_c._replace(collision=None), eps_paper_c, OBJ, IK, SMALL)
            if min_clearances(robot, problem.environment, np.asarray(unchecked.q)).min() < margin - SURE:
                found = problem, prob_c, eps_paper_c
                break
        if found:
            break
    assert found, "no box that the unchecked grid DP's tour hits and the checked start avoids"
    problem, prob_c, eps_paper_c = found
    eps, info = global_initial_solution(robot, prob_c, eps_paper_c, OBJ, IK, SMALL, return_info=True)
    clear = min_clearances(robot, problem.environment, np.asarray(eps.q))
    assert np.all(clear >= margin - CLEARANCE_TOL), (info.source, clear)


def test_host_tour_costs_run_on_the_task_bucket_exactly(case):
    """The host loops' tour costs (the fallback check here, the polish's accept, the start's
    metrics) pad the tour to its task bucket, so one executable serves every task count of a
    bucket; padded tasks weigh zero and add exact zeros, so the values are the unpadded
    kernel's bit for bit."""
    from jaxseq._buckets import on_task_bucket
    from jaxseq._objective import _exact_metrics, _tour_objective, exact_metrics, tour_objective

    prob, eps = case
    assert eps.q.shape[0] == 4 and on_task_bucket(prob, eps)[1].q.shape[0] == 8
    assert float(tour_objective(OBJ, prob, eps)) == float(_tour_objective(OBJ, prob, eps))
    assert [float(x) for x in exact_metrics(prob, eps)] == [float(x) for x in _exact_metrics(prob, eps)]


def test_warmup_node_axis_is_the_rounds(robot, case, monkeypatch):
    """``warm_grid_dp`` derives the DP's node axis from the settings; it must be the one a
    real round builds, or the warmup would compile a shape no run uses."""
    import jaxseq._global as glob

    prob, eps_paper = case
    seen = []
    real = glob.cyclic_layered_dp
    monkeypatch.setattr(glob, "cyclic_layered_dp", lambda f, *a, **k: seen.append(f.shape[1]) or real(f, *a, **k))
    global_initial_solution(robot, prob, eps_paper, OBJ, IK, TINY)
    assert seen == [glob._node_axis(robot, prob, IK, TINY)]


@pytest.mark.parametrize("include_2pi", [False, True])
def test_candidate_slots_is_the_candidate_sets_width(robot, include_2pi):
    """``candidate_slots`` (the warmup's node axis per goal) is the width ``candidate_set``
    returns for the base IK's branches."""
    from jaxseq._configuration import candidate_set, candidate_slots

    cfg = jaxseq.IKConfig(include_2pi=include_2pi)
    q_base = jnp.zeros((2, cfg.max_branches, 6))
    q, valid, _ = candidate_set(robot, cfg, None, q_base, jnp.ones((2, cfg.max_branches), bool))
    assert q.shape[1] == valid.shape[1] == candidate_slots(robot, cfg)
