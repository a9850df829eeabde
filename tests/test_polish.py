"""The joint gradient polish (jaxseq._polish): implicit IK derivative, projection, never worse.

float64 throughout (conftest).  Instances of 4 tasks share one shape, so the polish step
compiles once for the module.
"""

import functools
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxseq
from jaxseq._configuration import probe_goal
from jaxseq._objective import Objective, smooth_move_time
from jaxseq._metrics import move_time
from jaxseq import initial_solution
from jaxseq._buckets import pad_to_bucket
from jaxseq._polish import PolishSettings, follow_ik, from_z, goals, polish, project, reached, to_z
from random_instances import random_instance, write_instance

IK = jaxseq.IKConfig(include_2pi=True)
OBJ = Objective("time", 0.01)
FD_STEP = 1e-6  # m / rad of the central difference: truncation ~1e-12, rounding ~1e-10
FD_RTOL = 1e-5  # relative agreement of dq/dt with the central difference (DLS converges to ~1e-12)
GOAL_TOL = 1e-12  # plain-jnp goals vs the fused kernel: same formulas, float64 rounding only
FEW = PolishSettings(max_steps=50, restarts=3, learning_rate=0.01)  # chunk shared with test_pipelines (any learning rate)
# random instances whose paper start's exact DP runs 16 starts at a time, as test_global's instance
# does under this objective (seeds 22 and 23 ran 8: a DP kernel no other test compiles)
SEEDS = (21, 27, 28)


@pytest.fixture(scope="module")
def cases(robot, tmp_path_factory):
    """Three random 4-task instances with their paper initial solutions, collision-checked as a
    run checks them (no boxes: the robot against itself and the floor).  So the polish here
    compiles what test_pipelines' jaxseq run compiles (the same task bucket, checks and chunks)."""
    out = []
    d = tmp_path_factory.mktemp("polish")
    rba = jaxseq.RubberBand(objective=OBJ, ik=IK)
    for seed in SEEDS:
        inst = random_instance(seed, n_tasks=4)
        problem = jaxseq.load_problem(write_instance(d / f"p{seed}.json", inst))
        _, prob, eps = initial_solution(robot, problem, rba, collision=jaxseq.CollisionSettings(), ik_chunk=256)[:3]
        out.append((prob, eps))
    return out


@functools.partial(jax.jit, static_argnums=0)
def _exact_cost_and_reached(robot, prob, eps):
    """The tour's exact objective (s) and whether every joint vector reaches its entry point's
    goal (:func:`reached`); jitted: run eagerly, their operations compiled one by one."""
    exact = jaxseq._entry_points.tour_cost(prob, eps, OBJ.pair_cost(prob))
    p, R = probe_goal(prob, jnp.arange(eps.k.shape[0], dtype=jnp.int32), eps.k, eps.abc)
    return exact, jnp.all(reached(robot, IK, eps.q, p, R))


def _skew(u):
    """``[u]x (n, 3, 3)`` of ``u (n, 3)``: ``[u]x x = u x x``."""
    z = np.zeros(len(u))
    return np.stack([np.stack([z, -u[:, 2], u[:, 1]], -1), np.stack([u[:, 2], z, -u[:, 0]], -1),
                     np.stack([-u[:, 1], u[:, 0], z], -1)], -2)


def _rotation(axis, angle: float):
    """Rotations ``(n, 3, 3)`` by ``angle`` rad about unit ``axis (n, 3)``: Rodrigues, in NumPy."""
    K = _skew(axis)
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


@pytest.mark.slow  # follow_ik alone, its derivative rule eagerly: kernels no other test compiles
def test_implicit_ik_derivative_matches_finite_differences(robot):
    """Along the pose path ``t -> (p0 + t v, Rot(u, t) R0)``, whose tangent at 0 is ``(v, [u]x R0)``:
    the forward derivative of :func:`follow_ik` is the central difference of its values, and
    reverse mode (what the polish uses) is the transpose of the same linear map.  The path is
    built in NumPy and only ``follow_ik`` runs in JAX: its kernels and its derivative rule's few
    operations, not the path's, compile."""
    rng = np.random.default_rng(0)
    q0 = jnp.asarray(rng.uniform(-0.6, 0.6, (5, 6)) + np.array([0.0, -1.2, 1.4, 0.0, 0.8, 0.0]))
    p0, R0 = (np.asarray(x) for x in jaxseq.fk(robot, q0))
    v = rng.normal(size=(5, 3))
    w = rng.normal(size=(5, 3))
    u = w / np.linalg.norm(w, axis=-1, keepdims=True)
    follow = lambda p, R: follow_ik(robot, IK, p, R, q0)

    def q_at(t: float):
        return np.asarray(follow(jnp.asarray(p0 + t * v), jnp.asarray(_rotation(u, t) @ R0)))

    fd = (q_at(FD_STEP) - q_at(-FD_STEP)) / (2 * FD_STEP)
    primals, tangents = (jnp.asarray(p0), jnp.asarray(R0)), (jnp.asarray(v), jnp.asarray(_skew(u) @ R0))
    _, dq = jax.jvp(follow, primals, tangents)
    np.testing.assert_allclose(np.asarray(dq), fd, rtol=FD_RTOL, atol=FD_RTOL * float(np.abs(fd).max()))
    ct = rng.normal(size=(5, 6))
    _, pullback = jax.vjp(follow, *primals)
    g = sum(float(np.sum(np.asarray(gx) * np.asarray(tx))) for gx, tx in zip(pullback(jnp.asarray(ct)), tangents))
    np.testing.assert_allclose(g, float(np.sum(ct * fd)), rtol=FD_RTOL)


def test_goals_match_fused_kernel(cases):
    prob, eps = cases[0]
    p, R = jax.jit(goals)(prob, eps.k, eps.abc)  # jitted, as the polish runs them (eagerly each op compiles)
    p_ref, R_ref = jax.jit(probe_goal)(prob, jnp.arange(4, dtype=jnp.int32), eps.k, eps.abc)
    np.testing.assert_allclose(np.asarray(p), np.asarray(p_ref), atol=GOAL_TOL)
    np.testing.assert_allclose(np.asarray(R), np.asarray(R_ref), atol=GOAL_TOL)


def test_projection_keeps_windows(cases):
    prob, _ = cases[0]
    window = prob.tasks.window
    z = jnp.asarray(np.random.default_rng(1).normal(0, 3, (4, 4)))
    zp = project(window, z)
    k, abc = from_z(window, zp)
    w = np.asarray(window)
    assert np.all((np.asarray(k) >= 0) & (np.asarray(k) < 1))
    assert np.all((np.asarray(abc) >= w[:, :, 0] - 1e-12) & (np.asarray(abc) <= w[:, :, 1] + 1e-12))
    np.testing.assert_allclose(np.asarray(project(window, zp)), np.asarray(zp), atol=1e-15)
    # a point inside the window is a fixed point, k periodic
    k_in, abc_in = jnp.asarray([0.1, 0.5, 0.9, 0.0]), jnp.asarray(w.mean(-1))
    z_in = to_z(window, k_in, abc_in)
    np.testing.assert_allclose(np.asarray(project(window, z_in.at[:, 0].add(3.0))), np.asarray(z_in), atol=1e-12)


def test_smooth_time_bounds_exact_time(robot):
    q = jnp.asarray(np.random.default_rng(2).normal(0, 1, (50, 2, 6)))
    T = 0.01
    # the objective's surrogate is the smooth time plus the tie-breaker; .exact() switches it off
    obj = Objective("time", 0.01, T)
    limits = types.SimpleNamespace(v_max=robot.v_max, a_max=robot.a_max)  # all pair_cost reads
    zero = jnp.zeros((50, 3))

    @jax.jit  # one kernel: eagerly each operation compiles on its own
    def times(q):
        return (move_time(q[:, 0], q[:, 1], robot.v_max, robot.a_max),
                smooth_move_time(q[:, 0], q[:, 1], robot.v_max, robot.a_max, T),
                obj.pair_cost(limits)(q[:, 0], q[:, 1], zero, zero),
                obj.exact().pair_cost(limits)(q[:, 0], q[:, 1], zero, zero))

    exact, smooth, c, c_exact = (np.asarray(x) for x in times(q))
    assert np.all(smooth >= exact)
    assert np.all(smooth <= exact + T * np.log(6) + 1e-12)
    dq = np.asarray(q[:, 1] - q[:, 0])
    # the smooth C-space norm sits within _NORM_EPS = 1e-9 rad of the exact one
    np.testing.assert_allclose(c, smooth + 0.01 * np.linalg.norm(dq, axis=-1), atol=1e-10)
    np.testing.assert_allclose(np.asarray(c_exact), np.asarray(exact) + 0.01 * np.linalg.norm(dq, axis=-1), rtol=1e-12)


@pytest.mark.parametrize("settings", [FEW, FEW._replace(learning_rate=5.0, seed=3)], ids=["adam", "huge-step"])
def test_polish_never_worse_and_valid(robot, cases, settings):
    improved = []
    for prob, eps in (cases if settings is FEW else cases[:1]):
        out, info = polish(robot, prob, eps, OBJ, IK, settings, return_info=True)
        improved.append(info.improved)
        assert info.cost_out <= info.cost_in
        exact, all_reached = _exact_cost_and_reached(robot, prob, out)
        np.testing.assert_allclose(float(exact), info.cost_out, rtol=1e-12)
        assert bool(all_reached)
        w = np.asarray(prob.tasks.window)
        abc = np.asarray(out.abc)
        assert np.all((abc >= w[:, :, 0]) & (abc <= w[:, :, 1]))  # exactly: no rounding past a bound
        assert np.all((np.asarray(out.k) >= 0) & (np.asarray(out.k) < 1))
        if not info.improved:
            assert out is eps
    # from the paper's initial solution, a well-tuned polish finds something better
    if settings is FEW:
        assert improved[0]


def _first_tasks(prob, eps, m: int):
    """The tour of the first ``m`` tasks of ``(prob, eps)``: a smaller instance, still valid."""
    cut = lambda t: jax.tree.map(lambda x: x[:m], t)
    return prob._replace(tasks=cut(prob.tasks), n_tasks=jnp.asarray(m, prob.n_tasks.dtype)), cut(eps)


def test_polish_compiles_once_per_task_bucket(robot, cases):
    """Instances of 4 and 3 tasks share the polish's kernels (both run on the bucket of 8 tasks,
    padded tasks weigh zero), and so do learning rates (an argument of the kernel); the result
    has the instance's own rows, valid, never worse."""
    from jaxseq import _polish

    polish(robot, *cases[1], OBJ, IK, FEW)
    n_kernels = _polish._polish_chunk._cache_size()
    prob, eps = _first_tasks(*cases[1], 3)
    out, info = polish(robot, prob, eps, OBJ, IK, FEW, return_info=True)
    polish(robot, prob, eps, OBJ, IK, FEW._replace(learning_rate=0.002, max_steps=FEW.steps_per_check))
    assert _polish._polish_chunk._cache_size() == n_kernels
    assert out.k.shape == (3,) and info.cost_out <= info.cost_in
    exact, all_reached = _exact_cost_and_reached(robot, prob, out)
    np.testing.assert_allclose(float(exact), info.cost_out, rtol=1e-12)
    assert bool(all_reached)
    # the learning rate is the kernel's argument, and it acts: one chunk of adam from the same
    # carry moves z further at a larger rate
    prob_b, eps_b = pad_to_bucket(*cases[1])
    carry = _polish._start_carry(prob_b.tasks.window, eps_b.k, eps_b.abc, eps_b.q,
                                 _polish._noise(FEW, int(eps_b.k.shape[0]), 4).astype(eps_b.k.dtype))
    moved = []
    for lr in (0.002, 0.02):
        c = _polish._polish_chunk(robot, IK, OBJ.smooth(FEW.temperature), OBJ.exact(), FEW.steps_per_check, prob_b,
                                  eps_b, carry, jnp.asarray(lr, eps_b.k.dtype))
        moved.append(float(jnp.abs(c.z - carry.z).max()))
    assert _polish._polish_chunk._cache_size() == n_kernels
    assert 0 < moved[0] < moved[1], moved


def test_bad_settings_are_one_line_errors():
    with pytest.raises(ValueError, match="polish.restarts"):
        PolishSettings(restarts=0).check()
    with pytest.raises(ValueError, match="polish.temperature"):
        PolishSettings(temperature=0.0).check()


CLEARANCE_TOL = 1e-5  # m: the JAX check (float64, exact for capsule/box) against MuJoCo C, its convex-solver tolerance
SURE = 2e-3  # m: a candidate box must decide both verdicts below by at least this much


def _box_in_the_way(robot, q_start, q_moved, margin):
    """Candidate boxes (half 0.01 m, as instance JSON, with their task t), largest motion
    first: beside a point of a robot capsule that the polish moved sideways by more than
    1 cm at task t, half a margin off the moved capsule's surface, on the side it moved to."""
    import mujoco

    m = robot.mj_model
    d = mujoco.MjData(m)
    half = 0.01

    def capsule_axes(q):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        for g in range(m.ngeom):
            if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE and m.geom_bodyid[g] != 0:
                ez = d.geom_xmat[g].reshape(3, 3)[:, 2] * m.geom_size[g, 1]
                yield d.geom_xpos[g] - ez, d.geom_xpos[g] + ez, m.geom_size[g, 0]

    candidates = []
    for t in range(len(q_start)):
        for (a_s, b_s, r), (a_m, b_m, _) in zip(list(capsule_axes(q_start[t])), list(capsule_axes(q_moved[t]))):
            axis = (b_m - a_m) / np.linalg.norm(b_m - a_m)
            for u in np.linspace(0.0, 1.0, 5):
                p_m = a_m + u * (b_m - a_m)
                shift = p_m - (a_s + u * (b_s - a_s))
                perp = shift - (shift @ axis) * axis  # the capsule's own motion, sideways
                if np.linalg.norm(perp) > 0.01:
                    centre = p_m + (r + half + 0.5 * margin) * perp / np.linalg.norm(perp)
                    candidates.append((np.linalg.norm(perp), t, centre))
    for _, t, centre in sorted(candidates, key=lambda c: -c[0]):
        yield {"name": "post", "pos": [float(x) for x in centre], "half_size": [half] * 3, "euler_deg": [0, 0, 0]}, t


@pytest.mark.slow  # a one-box polish kernel, this test's alone
def test_polish_never_moves_into_a_collision(robot, cases, tmp_path):
    """With the box in the problem's collision check the polish keeps every joint vector clear
    of it.  A box is put beside a robot capsule where the polish that knew no box (the cases
    check only the robot against itself and the floor) moved it: its start is clear of the box
    (and of itself and the base), its result is not (MuJoCo C distances); with the box in the
    check, its result is clear by the margin (MuJoCo C)."""
    from jaxseq import CollisionSettings
    from jaxseq import collision_arrays
    from jaxseq._scene import min_clearances

    margin = CollisionSettings().margin_m
    found = None
    for seed, (prob, eps) in zip(SEEDS, cases):
        moved, info = polish(robot, prob, eps, OBJ, IK, FEW, return_info=True)
        if not info.improved:
            continue
        q_start, q_moved = np.asarray(eps.q), np.asarray(moved.q)
        for box, t in _box_in_the_way(robot, q_start, q_moved, margin):
            inst = random_instance(seed, n_tasks=4)
            inst["environment"] = {"boxes": [box]}
            problem = jaxseq.load_problem(write_instance(tmp_path / "boxed.json", inst))
            env = problem.environment
            if (min_clearances(robot, env, q_start).min() >= margin + SURE
                    and min_clearances(robot, env, q_moved[t:t + 1])[0] < margin - SURE):
                found = prob, eps, problem
                break
        if found:
            break
    assert found, "no box both clear of the start and in the way of the polish without it"
    prob, eps, problem = found
    prob_c = prob._replace(collision=collision_arrays(problem, CollisionSettings(), prob.tool_length.dtype))
    out, info = polish(robot, prob_c, eps, OBJ, IK, FEW, return_info=True)
    assert info.cost_out <= info.cost_in
    clear = min_clearances(robot, problem.environment, np.asarray(out.q))
    assert np.all(clear >= margin - CLEARANCE_TOL), clear
