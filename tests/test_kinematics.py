"""FK and Jacobian of both backends against MuJoCo's C kinematics."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import jaxseq
from jaxseq import fk, fk_jacobian

TOL_F64 = 1e-9  # float64: only rounding of a 6-link product separates the kernels
TOL_F32 = 1e-5  # float32: ~10 ulp of metre-scale coordinates
TOL_FD = 1e-6  # central differences with h=1e-6 in float64: O(h^2) + O(eps/h)
N_RANDOM = 64
# The mjx backend (MuJoCo's own pipeline, the reference the chain kernel replaced): its FK in
# float64 and float32 and its Jacobian, each a kernel no other test compiles (its float64 FK
# alone 8-10 s of XLA), are checked by the slow tier (`python -m pytest -m slow`, and CI).  The
# quick tier checks the chain, what every kernel runs, against MuJoCo's C kinematics directly.
MJX_SLOW = pytest.param("mjx", marks=pytest.mark.slow)


def _random_q(robot, n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(robot.q_lower, robot.q_upper, size=(n, 6))


def _mj_reference(robot, q):
    m = robot.mj_model
    d = mujoco.MjData(m)
    p, R, J = [], [], []
    for qi in q:
        d.qpos[:] = qi
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jacp, jacr, robot.site_id)
        p.append(d.site_xpos[robot.site_id].copy())
        R.append(d.site_xmat[robot.site_id].reshape(3, 3).copy())
        J.append(np.vstack([jacp, jacr]))
    return np.array(p), np.array(R), np.array(J)


def test_home_pose(robot):
    """KUKA's mastering pose A = (0, -90, 90, 0, 0, 0) deg: upper arm vertical, forearm forward."""
    p, R = fk(robot, jnp.asarray(np.radians([0.0, -90.0, 90.0, 0.0, 0.0, 0.0])))
    np.testing.assert_allclose(p, [2.053, 0.0, 2.160], atol=TOL_F64)
    # flange z axis points forward along world x there
    np.testing.assert_allclose(R[:, 2], [1.0, 0.0, 0.0], atol=TOL_F64)


def test_limits_and_speeds(robot):
    np.testing.assert_allclose(np.degrees(robot.q_lower), [-185, -135, -120, -350, -130, -350])
    np.testing.assert_allclose(np.degrees(robot.q_upper), [185, 35, 158, 350, 130, 350])
    np.testing.assert_allclose(np.degrees(robot.v_max), [100, 80, 80, 230, 165, 249])
    np.testing.assert_allclose(robot.a_max, robot.v_max / 0.1)


@pytest.mark.parametrize("backend", ["chain", MJX_SLOW])
def test_fk_matches_mujoco_c_f64(robot, backend):
    q = _random_q(robot, N_RANDOM)
    p_ref, R_ref, _ = _mj_reference(robot, q)
    p, R = fk(robot, jnp.asarray(q), backend=backend)
    assert p.dtype == jnp.float64
    np.testing.assert_allclose(p, p_ref, atol=TOL_F64)
    np.testing.assert_allclose(R, R_ref, atol=TOL_F64)


@pytest.mark.parametrize("backend", ["chain", MJX_SLOW])
def test_fk_matches_mujoco_c_f32(robot, backend):
    q = _random_q(robot, N_RANDOM, seed=1)
    p_ref, R_ref, _ = _mj_reference(robot, q)
    p, R = fk(robot, jnp.asarray(q, jnp.float32), backend=backend)
    assert p.dtype == jnp.float32
    np.testing.assert_allclose(p, p_ref, atol=TOL_F32)
    np.testing.assert_allclose(R, R_ref, atol=TOL_F32)


def test_fk_batch_shapes(robot):
    q = jnp.asarray(_random_q(robot, 12).reshape(3, 4, 6))
    p, R = fk(robot, q)
    assert p.shape == (3, 4, 3) and R.shape == (3, 4, 3, 3)
    p1, R1 = jax.vmap(lambda x: fk(robot, x))(q)
    np.testing.assert_allclose(p1, p, atol=TOL_F64)
    p0, _ = fk(robot, q[1, 2])
    np.testing.assert_allclose(p0, p[1, 2], atol=TOL_F64)


@pytest.mark.parametrize("backend", ["chain", MJX_SLOW])
def test_jacobian_matches_mj_jacsite(robot, backend):
    q = _random_q(robot, N_RANDOM, seed=2)
    p_ref, R_ref, J_ref = _mj_reference(robot, q)
    p, R, J = fk_jacobian(robot, jnp.asarray(q), backend=backend)
    np.testing.assert_allclose(p, p_ref, atol=TOL_F64)
    np.testing.assert_allclose(R, R_ref, atol=TOL_F64)
    np.testing.assert_allclose(J, J_ref, atol=TOL_F64)


def test_jacobian_matches_finite_differences(robot):
    q = jnp.asarray(_random_q(robot, 8, seed=3))
    _, R, J = fk_jacobian(robot, q)
    h = 1e-6
    for j in range(6):
        dq = jnp.zeros(6).at[j].set(h)
        p_plus, R_plus = fk(robot, q + dq)
        p_minus, R_minus = fk(robot, q - dq)
        np.testing.assert_allclose((p_plus - p_minus) / (2 * h), J[:, :3, j], atol=TOL_FD)
        # angular velocity from dR R^T = [w]x
        W = jnp.einsum("bij,bkj->bik", (R_plus - R_minus) / (2 * h), R)
        w = jnp.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=-1)
        np.testing.assert_allclose(w, J[:, 3:, j], atol=TOL_FD)


def test_no_recompile_on_new_batch(robot):
    q1 = jnp.asarray(_random_q(robot, 32, seed=4))
    q2 = jnp.asarray(_random_q(robot, 32, seed=5))
    fk(robot, q1)
    fk_jacobian(robot, q1)
    n_fk, n_jac = fk._cache_size(), fk_jacobian._cache_size()
    fk(robot, q2)
    fk_jacobian(robot, q2)
    assert fk._cache_size() == n_fk
    assert fk_jacobian._cache_size() == n_jac


def test_missing_model_file(tmp_path):
    with pytest.raises(jaxseq.ModelError, match="not found"):
        jaxseq.load_robot(tmp_path / "nope.xml")


def test_malformed_model_file(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(jaxseq.ModelError, match="bad.xml: cannot load MJCF"):
        jaxseq.load_robot(bad)


def test_model_without_flange_site(tmp_path, robot):
    xml = robot.path.read_text().replace('name="flange"', 'name="tool0"')
    f = tmp_path / "noflange.xml"
    f.write_text(xml)
    with pytest.raises(jaxseq.ModelError, match="no site named 'flange'"):
        jaxseq.load_robot(f)


def test_speed_override(robot):
    r2 = robot.with_limits(a_max=np.full(6, 5.0))
    np.testing.assert_allclose(r2.a_max, 5.0)
    with pytest.raises(jaxseq.ModelError, match="v_max"):
        robot.with_limits(v_max=[1, 2, 3])
