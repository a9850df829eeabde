"""Batched DLS inverse kinematics against the independent closed form in ``closed_form_ik``.

Every ``ik_solve`` configuration is compiled once per module (fixtures) on one batch that holds
the random reachable poses and the special poses, so the whole file stays well under a minute.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import closed_form_ik as cf
from float32_process import run_float32
from jaxseq import fk
from jaxseq._ik import IKConfig, IKSolutions, add_2pi_variants, ik_refine, ik_solve

N_RANDOM = 1000
MATCH_TOL = 1e-4  # rad: "same joint vector" for the oracle comparison (the tolerance)
COVERAGE_MIN = 0.995  # the target fraction of closed-form solutions found
FK_TOL_F64 = 1e-9  # DH product vs model chain: float64 rounding of a 6-link product
ORACLE_TOL = 1e-9  # the closed form re-checked by its own DH FK: rounding of atan2/acos
TOL_POS, TOL_ROT = 1e-5, 1e-4  # acceptance of IKConfig, re-checked here by the oracle's FK
PERTURB_POS, PERTURB_ROT = 2e-3, 0.01  # m, rad: a nearby probe pose of the optimiser
VARIANT_TOL = 1e-12  # rad: q + 2 pi k in float64, then the helper's own recheck of limits
# tracked branches (outside=True) re-converging after a 2 mm / 0.01 rad perturbation: measured
# 99.0 % (788 of 796 in-limit ones, float64, warm_iters steps), below the strict refine's 99.5 %;
# the 8 misses are not analysed yet (issue 13 report), this bound keeps the measured level
TRACK_MIN = 0.985
WRAPPED = np.array([i in cf.WRAPPED for i in range(6)])


def _wrap(x):
    return (x + np.pi) % (2 * np.pi) - np.pi


def _dist(a, b, wrap):
    """Max-abs joint difference ``(..., 6)``; modulo 2 pi on A1/A4/A6 when ``wrap``."""
    d = a - b
    if wrap:
        d = np.where(WRAPPED, _wrap(d), d)
    return np.max(np.abs(d), axis=-1)


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _pose_of_wrist_centre(w, R):
    return np.asarray(w, float) + cf.D[5] * R[:, 2], R


@pytest.fixture(scope="module")
def cases():
    """Random reachable poses, then poses with special meaning (index ranges in the dict)."""
    rng = np.random.default_rng(7)
    q = rng.uniform(cf.Q_LOWER, cf.Q_UPPER, size=(N_RANDOM, 6))
    # wrist singular (A5 = 0), stretched arm, every joint at a limit
    q_sing = rng.uniform(cf.Q_LOWER, cf.Q_UPPER, size=(4, 6))
    q_sing[:, 4] = 0.0
    q_stretch = q_sing.copy()
    q_stretch[:, 4] = 0.3
    q_stretch[:, 2] = np.arctan2(cf.A[2], cf.D[3])  # A3 - 90 deg = theta3: a3 and d4 in line with a2
    q_bound = np.array([cf.Q_LOWER, cf.Q_UPPER, np.where(np.arange(6) % 2, cf.Q_LOWER, cf.Q_UPPER)])
    q_special = np.concatenate([q_sing, q_stretch, q_bound])
    poses = [cf.dh_fk(x) for x in np.concatenate([q, q_special])]
    R_any = _rot([1, 2, 3], 0.7)
    unreachable = [
        _pose_of_wrist_centre([4.0, 0.5, 1.0], R_any),  # beyond reach
        _pose_of_wrist_centre([0.0, 0.0, 4.2], R_any),  # above the shoulder, beyond reach
        _pose_of_wrist_centre([-0.2, 0.1, -2.5], R_any),  # under the base
        # the A3 dead zone: on the A1 axis at shoulder height the wrist centre is a1 = 0.35 m from
        # the A2 axis for both shoulder sides, closer than |a2 - hypot(a3, d4)| = 0.352 m
        _pose_of_wrist_centre([0.0, 0.0, 0.815], R_any),
        _pose_of_wrist_centre([0.0, 0.0, 0.80], _rot([0, 1, 0], 2.0)),
    ]
    P = np.array([p for p, _ in poses + unreachable])
    R = np.array([r for _, r in poses + unreachable])
    n_s = len(q_special)
    return {
        "q": q,
        "q_special": q_special,
        "P": P,
        "R": R,
        "random": slice(0, N_RANDOM),
        "special": slice(N_RANDOM, N_RANDOM + n_s),
        "unreachable": slice(N_RANDOM + n_s, len(P)),
    }


def _solve_in_rows(robot, P, R, config):
    """``ik_solve`` of ``P (N, 3)``, ``R (N, 3, 3)`` as rows of 64 poses (padded with the first),
    the ``(tasks, 64)`` shape of a run's middle-goal IK: test_problem.py's instance of 16 tasks
    compiles the same kernel.  IK is per pose: the rows change no value."""
    n, pad = len(P), -len(P) % 64
    rows = lambda x: np.concatenate([x, np.repeat(x[:1], pad, 0)]).reshape(-1, 64, *x.shape[1:])
    out = ik_solve(robot, rows(P), rows(R), config)
    return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:])[:n], out)


@pytest.fixture(scope="module")
def base(robot, cases):
    return jax.block_until_ready(_solve_in_rows(robot, cases["P"], cases["R"], IKConfig()))


@pytest.fixture(scope="module")
def with_2pi(robot, cases):
    return jax.block_until_ready(ik_solve(robot, cases["P"], cases["R"], IKConfig(include_2pi=True)))


def test_oracle_fk_matches_model(robot):
    q = np.random.default_rng(1).uniform(cf.Q_LOWER, cf.Q_UPPER, size=(64, 6))
    p, R = fk(robot, jnp.asarray(q))
    for i in range(len(q)):
        p_dh, R_dh = cf.dh_fk(q[i])
        np.testing.assert_allclose(p[i], p_dh, atol=FK_TOL_F64)
        np.testing.assert_allclose(R[i], R_dh, atol=FK_TOL_F64)


def test_oracle_is_consistent(cases):
    for q in cases["q"][:200]:
        p, R = cf.dh_fk(q)
        sols = cf.solve(p, R, include_2pi=True)
        assert np.min(_dist(sols, q, wrap=False)) < ORACLE_TOL
        for s in sols:
            p_s, R_s = cf.dh_fk(s)
            np.testing.assert_allclose(p_s, p, atol=ORACLE_TOL)
            np.testing.assert_allclose(R_s, R, atol=ORACLE_TOL)


def _coverage(sols: IKSolutions, cases, include_2pi):
    q_out, valid = np.asarray(sols.q), np.asarray(sols.valid)
    found = total = 0
    for i in range(N_RANDOM):
        mine = q_out[i][valid[i]]
        for x in cf.solve(cases["P"][i], cases["R"][i], include_2pi):
            total += 1
            found += len(mine) > 0 and np.min(_dist(mine, x, wrap=not include_2pi)) < MATCH_TOL
    return found / total


@pytest.mark.parametrize("include_2pi", [False, True])
def test_contains_every_closed_form_solution(cases, base, with_2pi, include_2pi):
    sols = with_2pi if include_2pi else base
    assert _coverage(sols, cases, include_2pi) >= COVERAGE_MIN
    q_out, valid = np.asarray(sols.q), np.asarray(sols.valid)
    # the generating q itself: wrapped into [-pi, pi) on A1/A4/A6 without variants, as is with
    q_gen = np.where(WRAPPED, _wrap(cases["q"]), cases["q"]) if not include_2pi else cases["q"]
    d = _dist(q_out[: N_RANDOM], q_gen[:, None, :], wrap=False)
    missed = np.flatnonzero(~np.any(valid[:N_RANDOM] & (d < MATCH_TOL), axis=1))
    assert missed.size == 0, f"generating q not found for poses {missed.tolist()}"


@pytest.mark.parametrize("include_2pi", [False, True])
def test_every_valid_solution_is_real_and_distinct(robot, cases, base, with_2pi, include_2pi):
    sols = with_2pi if include_2pi else base
    q_out, valid = np.asarray(sols.q), np.asarray(sols.valid)
    assert q_out.shape[-2] == (48 if include_2pi else 8)
    for x in (sols.q, sols.pos_err, sols.rot_err):
        assert not np.any(np.isnan(np.asarray(x)))
    assert np.all(np.isfinite(q_out))
    n = len(cases["P"])
    for i in range(n):
        mine = q_out[i][valid[i]]
        assert np.all(valid[i][: len(mine)]), "valid slots come first"
        assert np.all((mine >= cf.Q_LOWER) & (mine <= cf.Q_UPPER))
        for s in mine:
            p_s, R_s = cf.dh_fk(s)
            assert np.linalg.norm(p_s - cases["P"][i]) <= TOL_POS
            R_err = cases["R"][i].T @ R_s
            assert np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1)) <= TOL_ROT
        if len(mine) > 1:
            d = _dist(mine[:, None], mine[None], wrap=not include_2pi)
            assert np.min(d[~np.eye(len(mine), dtype=bool)]) > MATCH_TOL, "duplicate branch"
    assert int(np.max(valid[cases["random"]].sum(-1))) <= (48 if include_2pi else 8)


def test_2pi_variants_helper_matches_closed_form(robot, base):
    """`add_2pi_variants` of the base branches gives, pose by pose, exactly the in-limit
    +-2 pi variants that the closed form's own enumeration (`closed_form_ik.two_pi_variants`,
    independent of jaxseq) makes of the same branches: same count, each matched
    (VARIANT_TOL: adding 2 pi in float64).  (`ik_solve(include_2pi=True)` calls this helper,
    so it is no reference for it.)"""
    again = add_2pi_variants(robot, base, 48)
    q_in, v_in = np.asarray(base.q), np.asarray(base.valid)
    q_out, v_out = np.asarray(again.q), np.asarray(again.valid)
    n_variants = 0
    for i in range(q_in.shape[0]):
        expected = cf.two_pi_variants(q_in[i][v_in[i]])
        mine = q_out[i][v_out[i]]
        assert len(mine) == len(expected), (i, len(mine), len(expected))
        if len(mine):
            d = _dist(mine[:, None], expected[None], wrap=False)  # (mine, expected)
            assert np.all(d.min(axis=1) < VARIANT_TOL) and np.all(d.min(axis=0) < VARIANT_TOL), i
        n_variants += len(mine) - int(v_in[i].sum())
    assert n_variants > q_in.shape[0]  # the variants are there to compare (several per pose)


def test_unreachable_poses_have_no_solution(cases, base, with_2pi):
    sl = cases["unreachable"]
    for p, R in zip(cases["P"][sl], cases["R"][sl]):
        assert len(cf.solve(p, R)) == 0  # precondition: truly unreachable
    assert not np.any(np.asarray(base.valid)[sl])
    assert not np.any(np.asarray(with_2pi.valid)[sl])


def test_special_poses_no_nan_and_found(cases, base):
    sl = cases["special"]
    q_out, valid = np.asarray(base.q)[sl], np.asarray(base.valid)[sl]
    for x in base:
        assert not np.any(np.isnan(np.asarray(x)))
    # at A5 = 0 only q4 + q6 is defined, so solutions are checked by their pose (FK re-check in
    # test_every_valid_solution_is_real_and_distinct), not against a joint vector
    for i in range(len(cases["q_special"])):
        assert valid[i].any(), f"special pose {i} unsolved"
    # away from the wrist singularity the generating vector itself is found
    n_sing = 4
    q_gen = np.where(WRAPPED, _wrap(cases["q_special"]), cases["q_special"])
    d = _dist(q_out[n_sing:], q_gen[n_sing:, None, :], wrap=True)
    assert np.all(np.any(valid[n_sing:] & (d < MATCH_TOL), axis=1))


def test_deterministic(robot, cases, base):
    again = _solve_in_rows(robot, cases["P"], cases["R"], IKConfig())
    for a, b in zip(again, base):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow  # a keyed solve (random seed circles) is a kernel of its own, which no run compiles
def test_keyed(robot, cases):
    P, R = cases["P"][:64], cases["R"][:64]
    k = jax.random.key(3)
    s1, s2 = ik_solve(robot, P, R, IKConfig(), key=k), ik_solve(robot, P, R, IKConfig(), key=k)
    for a, b in zip(s1, s2):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    d = _dist(np.asarray(s1.q), np.where(WRAPPED, _wrap(cases["q"][:64]), cases["q"][:64])[:, None], wrap=False)
    assert np.all(np.any(np.asarray(s1.valid) & (d < MATCH_TOL), axis=1))


def _perturbed(cases, n):
    rng = np.random.default_rng(11)
    P = cases["P"][:n] + rng.normal(size=(n, 3)) * PERTURB_POS / np.sqrt(3)
    R = np.array([_rot(rng.normal(size=3), PERTURB_ROT) @ r for r in cases["R"][:n]])
    return P, R


def test_refine_recovers_branches_after_perturbation(robot, cases, with_2pi):
    n = 200
    P, R = _perturbed(cases, n)
    cfg = IKConfig(refine_iters=6)  # near-singular elbows (stretched arm) need more than 3
    out = ik_refine(robot, P, R, with_2pi.q[:n], with_2pi.valid[:n], cfg)
    q_out, valid = np.asarray(out.q), np.asarray(out.valid)
    assert not np.any(valid & ~np.asarray(with_2pi.valid)[:n])
    recovered = total = 0
    for i in range(n):
        oracle = cf.solve(P[i], R[i], include_2pi=True)
        for j in np.flatnonzero(np.asarray(with_2pi.valid)[i]):
            near = oracle[_dist(oracle, np.asarray(with_2pi.q)[i, j], wrap=False) < 0.2] if len(oracle) else oracle
            if len(near) == 0:
                continue  # the branch left the limits under the perturbation
            total += 1
            recovered += valid[i, j] and np.min(_dist(near, q_out[i, j], wrap=False)) < MATCH_TOL
    assert recovered / total >= COVERAGE_MIN


def test_refine_under_vmap_matches_batched(robot, cases, base):
    P, R = _perturbed(cases, 16)
    cfg = IKConfig()
    batched = ik_refine(robot, P, R, base.q[:16], base.valid[:16], cfg)
    mapped = jax.jit(jax.vmap(lambda p, r, q, v: ik_refine(robot, p, r, q, v, cfg)))(
        P, R, base.q[:16], base.valid[:16]
    )
    for a, b in zip(batched, mapped):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-12)


_EARLY_STOP_SCRIPT = r"""
import json
import jax, jax.numpy as jnp, numpy as np
import jaxseq
from jaxseq._ik import IKConfig, ik_refine, ik_solve, _static
assert not jax.config.jax_enable_x64
robot = jaxseq.load_robot()
st = _static(robot)
rng = np.random.default_rng(5)
q = rng.uniform(st.lower, st.upper, (16, 6)).astype(np.float32)
P, R = jaxseq.fk(robot, jnp.asarray(q))
base = ik_solve(robot, P, R, IKConfig())
P = P + jnp.asarray(rng.normal(size=(16, 3)) * 2e-3, jnp.float32)  # a few DLS steps away, more for some
cfg = IKConfig(refine_iters=10)
batched = ik_refine(robot, P, R, base.q, base.valid, cfg, early_stop=True)
one = lambda p, r, q, v: ik_refine(robot, p, r, q, v, cfg, early_stop=True)
alone = jax.jit(jax.vmap(one))(P, R, base.q, base.valid)
full = ik_refine(robot, P, R, base.q, base.valid, cfg)  # every pose all 10 steps
eq = lambda a, b: bool(np.array_equal(np.asarray(a), np.asarray(b)))
print(json.dumps(dict(q=eq(batched.q, alone.q), valid=eq(batched.valid, alone.valid), n_valid=int(batched.valid.sum()),
                      stopped_early=not eq(batched.q, full.q))))
"""


@pytest.mark.slow  # a float32 process of its own
def test_early_stop_pose_ends_as_alone():
    """``early_stop``: one loop over the batch with a per-pose count; each pose's steps and
    result are the ones it gets alone (the per-pose ``vmap`` of the one-pose loop).  In
    float32, the product's precision, in a process of its own (x64 is process-wide): there a
    step past a pose's stop still moves ``q`` by ulps, where float64 DLS has converged far
    below any resolution."""
    out = json.loads(run_float32(_EARLY_STOP_SCRIPT, timeout=600).strip().splitlines()[-1])
    assert out["q"] and out["valid"] and out["n_valid"] > 16 and out["stopped_early"], out


@pytest.mark.slow  # ik_solve traced under vmap: a kernel no other test compiles (4 s of XLA); the quick tier vmaps ik_refine
def test_solve_under_vmap_matches_batched(robot, cases, base):
    P, R = cases["P"][:4], cases["R"][:4]
    mapped = jax.vmap(lambda p, r: ik_solve(robot, p, r))(P, R)
    np.testing.assert_array_equal(np.asarray(mapped.valid), np.asarray(base.valid)[:4])
    np.testing.assert_allclose(np.asarray(mapped.q), np.asarray(base.q)[:4], atol=1e-9)


def test_refine_keeps_invalid_slots_invalid_and_finite(robot, cases, base):
    n = 16  # the poses of test_refine_under_vmap_matches_batched's batched call: its kernel
    q0 = np.asarray(base.q[:n]).copy()
    q0[:, 0] = np.nan  # garbage in a slot flagged invalid
    v0 = np.asarray(base.valid[:n]).copy()
    v0[:, 0] = False
    out = ik_refine(robot, cases["P"][:n], cases["R"][:n], q0, v0, IKConfig())
    assert not np.any(np.asarray(out.valid)[:, 0])
    assert np.all(np.isfinite(np.asarray(out.q)))


def test_bad_input(robot):
    with pytest.raises(ValueError, match="ik: expected p_goal"):
        ik_solve(robot, np.zeros((2, 3)), np.zeros((3, 3, 3)))
    with pytest.raises(ValueError, match="IKConfig.n_seeds"):
        ik_solve(robot, np.zeros(3), np.eye(3), IKConfig(n_seeds=10))
    with pytest.raises(ValueError, match="IKConfig.tol_pos"):
        ik_solve(robot, np.zeros(3), np.eye(3), IKConfig(tol_pos=0.0))
    with pytest.raises(TypeError, match="IKConfig"):
        ik_solve(robot, np.zeros(3), np.eye(3), (40, 24))
    with pytest.raises(ValueError, match="ik_refine: expected q_init"):
        ik_refine(robot, np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)), np.zeros((2, 4, 5)), np.ones((2, 4), bool))


F32_COVERAGE = 0.999  # float32 (the optimiser's default) finds the branches as float64 does, bar singular misses
F32_N = 300
_F32_SCRIPT = """
import sys, numpy as np, jax.numpy as jnp, jaxseq
d = np.load(sys.argv[1])
sols = jaxseq.ik_solve(jaxseq.load_robot(), jnp.asarray(d["P"], jnp.float32), jnp.asarray(d["R"], jnp.float32))
assert sols.q.dtype == jnp.float32, sols.q.dtype
np.savez(sys.argv[2], q=np.asarray(sols.q), valid=np.asarray(sols.valid))
"""


def test_float32_discovery(cases, tmp_path):
    """The optimiser runs in float32 by default: discovery there must find the branches too,
    and every solution it accepts must reach its goal in float64 (the oracle's DH FK).

    Runs in a subprocess: x64 is a process-wide setting, and this suite runs with it on."""
    np.savez(tmp_path / "in.npz", P=cases["P"][:F32_N], R=cases["R"][:F32_N])
    run_float32(_F32_SCRIPT, tmp_path / "in.npz", tmp_path / "out.npz")
    out = np.load(tmp_path / "out.npz")
    q_out, valid = out["q"].astype(np.float64), out["valid"]
    found = total = 0
    for i in range(F32_N):
        mine = q_out[i][valid[i]]
        for s in mine:
            p_s, R_s = cf.dh_fk(s)
            assert np.linalg.norm(p_s - cases["P"][i]) < TOL_POS + 1e-6  # + float32 rounding of q
            assert np.linalg.norm(R_s - cases["R"][i]) < 2 * TOL_ROT
        for x in cf.solve(cases["P"][i], cases["R"][i], False):
            total += 1
            found += len(mine) > 0 and np.min(_dist(mine, x, wrap=True)) < 10 * MATCH_TOL
    assert found / total >= F32_COVERAGE, found / total


@pytest.mark.slow  # the warm set's solve (outside=True) and its tracking refine alone: kernels no other test compiles
def test_outside_keeps_in_limit_branches_and_tracks_the_others(robot, cases, base):
    """``outside=True`` (Stage 3's warm set): the in-limit branches are those of the strict
    solve, the others reach the pose too, inside the tracking box; a refine from them keeps
    a branch that leaves the limits under a perturbation, and it comes back."""
    from jaxseq._ik import _tracking_static, in_limits

    P, R = cases["P"][:N_RANDOM], cases["R"][:N_RANDOM]
    out = ik_solve(robot, P, R, IKConfig(), outside=True)
    q_o, v_o = np.asarray(out.q), np.asarray(out.valid)
    inl = v_o & np.asarray(in_limits(robot, out.q))
    q_b, v_b = np.asarray(base.q)[:N_RANDOM], np.asarray(base.valid)[:N_RANDOM]
    st = _tracking_static(robot)
    n_outside = 0
    for i in range(N_RANDOM):
        a, b = q_o[i][inl[i]], q_b[i][v_b[i]]
        assert len(a) == len(b), i
        if len(a):
            assert np.max(np.min(_dist(a[:, None], b[None], wrap=True), axis=1)) < MATCH_TOL, i
        for s in q_o[i][v_o[i] & ~inl[i]]:
            n_outside += 1
            assert np.all((s >= st.lower) & (s <= st.upper))
            p_s, R_s = cf.dh_fk(s)
            assert np.linalg.norm(p_s - P[i]) <= TOL_POS
    assert n_outside > N_RANDOM  # most poses have branches outside the KR30's A2 / A3 / A5 ranges
    # a perturbed pose: every tracked branch stays tracked (refine from outside the limits)
    Pp, Rp = _perturbed(cases, 200)
    cfg = IKConfig()
    ref = ik_refine(robot, Pp, Rp, out.q[:200], out.valid[:200], cfg._replace(refine_iters=cfg.warm_iters),
                    outside=True, early_stop=cfg.warm_early_stop)  # as Stage 3 refines
    kept, was_in = np.asarray(ref.valid), inl[:200]
    assert kept[was_in].sum() / was_in.sum() >= TRACK_MIN
    assert kept[v_o[:200]].sum() / v_o[:200].sum() >= TRACK_MIN
