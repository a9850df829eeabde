"""Periodic C² contour splines and node frames, against SciPy's periodic CubicSpline."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from jaxseq._contour import chord_knots, make_tasks, node_frames, positions, window_middle

TOL_F64 = 1e-12  # float64 spline evaluation of metre-scale coordinates: rounding only
TOL_F32 = 1e-5  # float32: ~10 ulp of metre-scale coordinates
TOL_F32_ROT = 1e-4  # float32 frames: normalising a tangent of ~0.3 m/unit-k amplifies rounding
TOL_SCIPY = 1e-10  # two float64 spline solvers of the same cyclic system (conditioning ~P)
FD_H = 1e-5  # k step of the finite differences below (k spans [0, 1))
# one-sided differences across a knot: O(h) truncation of a C² function (|p'''| L³ ~ 1e2 m
# here) against a jump of O(1) times |p''| ~ 1 m that a C¹-only spline would show
TOL_FD_D1 = 1e-3
TOL_FD_D2 = 5e-2
# k + shift rounds k by up to |shift| x 2^-52 (shift <= 7): x |p'| ~ 1 m and the 1/|p'| of the frame
TOL_WRAP = 1e-11
# k = 1 - 1e-13 against k = 0: the closing piece's end, 1e-13 x |p'| plus the pieces' rounding
TOL_CLOSE = 1e-9
# the cyclic solve leaves residuals of ~cond x eps relative to the largest coefficient
TOL_PIECES_REL = 1e-9


def _ellipse(n, centre, rx, ry, phase=0.0, wobble=0.0):
    """An irregularly spaced closed curve on a tilted plane, with the plane normal."""
    rng = np.random.default_rng(n)
    t = np.sort(phase + 2 * np.pi * (np.arange(n) + 0.3 * rng.uniform(-1, 1, n)) / n)
    x = rx * np.cos(t) * (1 + wobble * np.cos(3 * t))
    y = ry * np.sin(t)
    tilt = np.radians(20.0)
    p = np.stack([x, y * np.cos(tilt), y * np.sin(tilt)], axis=1) + np.asarray(centre)
    nrm = np.tile([0.0, -np.sin(tilt), np.cos(tilt)], (n, 1)) * 2.5  # not unit on purpose
    return p, nrm


@pytest.fixture(scope="module")
def contours():
    a = _ellipse(20, (1.5, 0.1, 0.6), 0.05, 0.03, wobble=0.2)
    b = _ellipse(7, (1.6, -0.2, 0.7), 0.02, 0.02)
    c = _ellipse(33, (1.4, 0.0, 0.5), 0.08, 0.04, phase=1.0, wobble=0.1)
    windows = np.radians([[[30, 150], [-15, 15], [0, 10]]] * 3)
    return [a[0], b[0], c[0]], [a[1], b[1], c[1]], windows


@pytest.fixture(scope="module")
def tasks(contours):
    pts, nrm, win = contours
    return make_tasks(pts, nrm, win)


N_EVAL = 512  # every evaluation is padded to this many points: one compilation per dtype


@pytest.fixture(scope="module")
def frames_fn():
    jitted = jax.jit(node_frames)

    def frames(tasks, task_idx, k):
        k = np.asarray(k)
        task_idx = np.broadcast_to(np.asarray(task_idx), k.shape)
        n = k.size
        assert n <= N_EVAL
        kp = np.zeros(N_EVAL, k.dtype)
        tp = np.zeros(N_EVAL, int)
        kp[:n], tp[:n] = k.ravel(), task_idx.ravel()
        p, R = jitted(tasks, tp, kp)
        return np.asarray(p[:n]).reshape(*k.shape, 3), np.asarray(R[:n]).reshape(*k.shape, 3, 3)

    return frames


def test_padding_layout(tasks, contours):
    pts = contours[0]
    # pieces padded to the bucket that holds the longest contour (33 points -> 63, jaxseq._buckets)
    assert tasks.coeffs.shape == (3, 63, 4, 3) and tasks.normals.shape == (3, 63, 4, 3)
    assert tasks.knots.shape == (3, 64) and tasks.window.shape == (3, 3, 2)
    np.testing.assert_array_equal(tasks.n_points, [len(p) for p in pts])
    for t, p in enumerate(pts):
        assert tasks.knots[t, 0] == 0.0 and tasks.knots[t, len(p)] == 1.0
        assert np.all(np.diff(np.asarray(tasks.knots[t, : len(p) + 1])) > 0)


def test_interpolates_points(tasks, contours, frames_fn):
    for t, p in enumerate(contours[0]):
        k = tasks.knots[t, : len(p)]
        p_node, _ = frames_fn(tasks, jnp.full(k.shape, t), k)
        np.testing.assert_allclose(p_node, p, atol=TOL_F64)


def test_matches_scipy_periodic_spline(tasks, contours, frames_fn):
    rng = np.random.default_rng(0)
    for t, p in enumerate(contours[0]):
        knots = chord_knots(p)
        ref = CubicSpline(knots, np.vstack([p, p[:1]]), bc_type="periodic")
        k = rng.uniform(0, 1, 200)
        p_node, R = frames_fn(tasks, jnp.full(k.shape, t), k)
        np.testing.assert_allclose(p_node, ref(k), atol=TOL_SCIPY)
        d1 = ref(k, 1)
        np.testing.assert_allclose(R[..., 2], d1 / np.linalg.norm(d1, axis=1, keepdims=True), atol=TOL_SCIPY)


def test_k_wraps(tasks, frames_fn):
    k = jnp.linspace(0.0, 1.0, 50, endpoint=False)
    t = jnp.ones(50, dtype=int) * 2
    p0, R0 = frames_fn(tasks, t, k)
    for shift in (-3.0, -1.0, 1.0, 7.0):
        p1, R1 = frames_fn(tasks, t, k + shift)
        np.testing.assert_allclose(p1, p0, atol=TOL_WRAP)
        np.testing.assert_allclose(R1, R0, atol=TOL_WRAP)
    # the closing piece joins the last point to the first: k -> 1 from below meets k = 0
    p_end, R_end = frames_fn(tasks, t[:1], jnp.asarray([1.0 - 1e-13]))
    np.testing.assert_allclose(p_end[0], p0[0], atol=TOL_CLOSE)
    np.testing.assert_allclose(R_end[0], R0[0], atol=TOL_CLOSE)


def test_c2_at_knots_exact_pieces(tasks, contours):
    """Value, slope and curvature of piece i at its end equal piece i+1's at its start."""
    coeffs, knots = np.asarray(tasks.coeffs), np.asarray(tasks.knots)
    for t, p in enumerate(contours[0]):
        P = len(p)
        h = np.diff(knots[t, : P + 1])[:, None]
        c = coeffs[t, :P]
        end = [c[:, 0] + h * (c[:, 1] + h * (c[:, 2] + h * c[:, 3])), c[:, 1] + h * (2 * c[:, 2] + 3 * h * c[:, 3]),
               2 * c[:, 2] + 6 * h * c[:, 3]]
        start = [np.roll(c[:, 0], -1, 0), np.roll(c[:, 1], -1, 0), np.roll(2 * c[:, 2], -1, 0)]
        for e, s in zip(end, start):
            np.testing.assert_allclose(e, s, atol=TOL_PIECES_REL * np.abs(s).max())


def test_c2_at_knots_finite_differences(tasks, contours, frames_fn):
    """One-sided derivatives of the evaluated positions agree across every knot, the closing one included."""
    h = FD_H
    for t, p in enumerate(contours[0]):
        kn = np.asarray(tasks.knots[t, : len(p) + 1])
        kk = np.concatenate([kn[:, None] + h * np.arange(-2, 3)[None, :]]).ravel()
        pos, _ = frames_fn(tasks, jnp.full(kk.shape, t), kk)
        f = np.asarray(pos).reshape(len(kn), 5, 3)
        d1_left, d1_right = (f[:, 2] - f[:, 1]) / h, (f[:, 3] - f[:, 2]) / h
        d2_left = (f[:, 2] - 2 * f[:, 1] + f[:, 0]) / h**2
        d2_right = (f[:, 4] - 2 * f[:, 3] + f[:, 2]) / h**2
        scale1 = np.abs(d1_left).max()
        scale2 = np.abs(d2_left).max()
        assert np.abs(d1_left - d1_right).max() < TOL_FD_D1 * scale1
        assert np.abs(d2_left - d2_right).max() < TOL_FD_D2 * scale2


def test_frames_orthonormal_right_handed(tasks, contours, frames_fn):
    k = jnp.linspace(-0.5, 1.5, 401)
    for t in range(3):
        _, R = frames_fn(tasks, jnp.full(k.shape, t), k)
        RtR = np.einsum("bji,bjk->bik", R, R)
        np.testing.assert_allclose(RtR, np.broadcast_to(np.eye(3), RtR.shape), atol=TOL_F64)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=TOL_F64)
        # Y = Z x X
        np.testing.assert_allclose(R[..., 1], np.cross(R[..., 2], R[..., 0]), atol=TOL_F64)
    # planar contours with the plane normal: X_w is that normal everywhere (unit, not 2.5)
    n_ref = contours[1][0][0] / np.linalg.norm(contours[1][0][0])
    _, R = frames_fn(tasks, jnp.zeros(k.shape, int), k)
    np.testing.assert_allclose(R[..., 0], np.broadcast_to(n_ref, R[..., 0].shape), atol=TOL_F64)


def test_normal_reorthonormalised_against_tangent(frames_fn):
    """A normal that leans along the contour is made orthogonal to the tangent, not used as is."""
    th = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    p = np.stack([0.1 * np.cos(th), 0.1 * np.sin(th), np.zeros(16)], axis=1)
    tangent = np.stack([-np.sin(th), np.cos(th), np.zeros(16)], axis=1)
    n = np.array([0.0, 0.0, 1.0]) + 0.5 * tangent
    # padded to the fixture's P_max so that the shared compiled function is reused
    tasks = make_tasks([p, _ellipse(33, (0, 0, 0), 0.1, 0.1)[0]], [n, np.tile([0.0, 0.0, 1.0], (33, 1))],
                       np.zeros((2, 3, 2)))
    _, R = frames_fn(tasks, 0, tasks.knots[0, :16])
    np.testing.assert_allclose(np.abs(np.sum(R[..., 0] * R[..., 2], axis=-1)), 0.0, atol=TOL_F64)
    np.testing.assert_allclose(R[..., 0], np.tile([0.0, 0.0, 1.0], (16, 1)), atol=TOL_F64)


def test_batched_vmap_and_traced_indices(tasks, frames_fn):
    rng = np.random.default_rng(1)
    ti = rng.integers(0, 3, size=(4, 5))
    k = rng.uniform(-2, 2, size=(4, 5))
    p, R = jax.jit(node_frames)(tasks, ti, k)
    assert p.shape == (4, 5, 3) and R.shape == (4, 5, 3, 3)
    # vmapped one pose at a time: the kernel sees scalar task indices and k
    pv, Rv = jax.jit(jax.vmap(jax.vmap(lambda i, kk: node_frames(tasks, i, kk))))(ti, k)
    np.testing.assert_allclose(pv, p, atol=TOL_F64)
    np.testing.assert_allclose(Rv, R, atol=TOL_F64)
    # a scalar task index broadcasts against many k
    pb, _ = jax.jit(node_frames)(tasks, 1, k)
    ps, _ = frames_fn(tasks, np.ones_like(ti), k)
    np.testing.assert_allclose(pb, ps, atol=TOL_F64)


def test_float32(contours, tasks, frames_fn):
    pts, nrm, win = contours
    t32 = make_tasks(pts, nrm, win, dtype=jnp.float32)
    k = np.linspace(0, 1, 64, endpoint=False)
    p32, R32 = jax.jit(node_frames)(t32, 2, k.astype(np.float32))
    p64, R64 = frames_fn(tasks, 2, k)
    assert p32.dtype == jnp.float32
    np.testing.assert_allclose(p32, p64, atol=TOL_F32)
    np.testing.assert_allclose(R32, R64, atol=TOL_F32_ROT)


def test_positions_only(tasks, frames_fn):
    k = np.linspace(-1, 1, 37)
    ti = np.arange(37) % 3
    p_node, _ = frames_fn(tasks, ti, k)
    np.testing.assert_allclose(jax.jit(positions)(tasks, ti, k), p_node, atol=TOL_F64)


def test_window_middle(tasks):
    np.testing.assert_allclose(np.degrees(window_middle(tasks)), [[90.0, 0.0, 5.0]] * 3, atol=TOL_F64)
    np.testing.assert_allclose(np.degrees(window_middle(tasks, 1)), [90.0, 0.0, 5.0], atol=TOL_F64)


def test_take_tasks_reorders(tasks, frames_fn):
    from jaxseq._contour import take_tasks

    order = [2, 0, 1]
    t2 = take_tasks(tasks, order)
    k = np.linspace(0, 1, 10, endpoint=False)
    for new, old in enumerate(order):
        np.testing.assert_allclose(frames_fn(t2, new, k)[0], frames_fn(tasks, old, k)[0], atol=TOL_F64)
