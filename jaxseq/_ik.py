"""Inverse kinematics of the flange: every branch of every pose, by batched damped least squares.

Full discovery (:func:`ik_solve`) runs three DLS stages on fixed, pose-independent seeds, all
poses x seeds of a stage in one fused element-wise loop per iteration (``fused_outputs``,
DESIGN.md section 3), iterations in ``lax.fori_loop``:

1. **Arm** (A1-A3, 3x3 damped solve): drive the wrist centre to its goal
   ``p_goal + R_goal c_flange``.  A spherical wrist makes this exact: the wrist centre moves with
   A1-A3 only.  Seeds: ``n_seeds // 8`` A1 angles spread over the circle x the 8 (A2, A3) pairs
   of ``_ARM_PATTERN`` (upper arm forward / back / low, forearm mid / folded, both elbows).  The
   A3 range is split at the stretched-arm singularity and each seed's DLS is projected onto its
   half, so a seed cannot cross it.  (The folded-arm singularity, 180 deg further, lies inside the
   upper half; the pattern seeds both of its sides.)  Converged arms are de-duplicated into
   ``max_branches // 2`` slots.
2. **Wrist** (A4-A6, 3x3 damped solve on the orientation error in the link-3 frame): each arm x
   ``2 n_wrist_seeds`` seeds on both sides of the wrist singularity (A4 || A6).  Each converged
   wrist also gives its other flip ``(q4 + pi, 2 q5* - q5, q6 + pi)`` (an identity of the wrist's
   geometry, checked numerically on the model at load time, not assumed), so a flip stranded by
   its seed is still found.  De-duplicated into ``max_branches`` slots.
3. **Polish**: ``refine_iters`` full 6-DOF DLS steps, then an FK re-check of every solution
   against ``tol_pos`` / ``tol_rot`` and the joint limits, and a last de-duplication.

No closed form is used: the wrist centre, the elbow split and the wrist flip are found
numerically from the model's axes.  Every DLS step is ``dq = J^T (J J^T + lambda^2 I)^-1 e``
with the damping growing with the error (``lambda^2 = lambda0^2 + k |e|^2``: far-from-goal steps
are damped, the end converges quadratically), a trust region on ``|dq|`` and projection onto the
joint box.  The rotation error is the Gibbs vector ``2 tan(theta/2) axis``.  The Cholesky
factorisation of the SPD matrix is unrolled on scalar terms, and the kernels use multiplies
only (bit-trick ``rsqrt``): XLA will not duplicate divides / square roots into the consumers of
a fusion, and the split fusions each recomputed the FK (4x slower, measured).

Branch identity: A1, A4 and A6 span more than a turn, so one branch has several in-limit joint
vectors.  With ``include_2pi=False`` each branch is returned once, those joints wrapped into
``[-pi, pi)``; with ``include_2pi=True`` every in-limit ``+-2 pi`` variant is added
(:func:`add_2pi_variants`).  Two solutions are the same branch when they agree modulo 2 pi on the
wrapping joints and exactly on the others (within ``_DUP_TOL``).

Shapes: poses ``p_goal (*batch, 3)`` m, ``R_goal (*batch, 3, 3)`` world_from_flange; solutions
``(*batch, K, 6)`` rad.  ``robot`` and ``config`` are static (hashable) jit arguments.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import _aot
from ._kinematics import _chain_frames, _cross, _fk_jac_terms, _fk_terms, _mul, _sum, fused_outputs
from ._robot import Chain, Robot

Array = jax.Array

_DUP_TOL = 1e-3  # rad: converged copies of one branch agree to ~1e-8; distinct branches differ by >> this
_ARM_TOL = 1e-7  # m: wrist-centre residual to call an arm seed converged (polish takes it to ~1e-12)
_ELBOW_MARK = 1.0  # rad: pseudo-joint separating the two elbow halves in the arm de-duplication (>> _DUP_TOL)
_WRIST_TOL = 1e-6  # rad: orientation residual to call a wrist seed converged
# float32 rounds a 2 m chain to ~2e-7 m and a rotation to ~1e-7 rad, so the stage tolerances above
# sit at its noise floor; there they are 20x looser, still 5x inside the final acceptance (1e-5 m)
_F32_STAGE_TOL_SCALE = 20.0


def _stage_tol(tol: float, dtype) -> float:
    return tol * (_F32_STAGE_TOL_SCALE if jnp.dtype(dtype) == jnp.float32 else 1.0)
_TRUST = 0.5  # rad: largest joint step (2-norm) of one DLS iteration; keeps far seeds from jumping branches
_LAMBDA0_SQ = 1e-10  # floor of lambda^2: keeps J J^T + lambda^2 I SPD at singularities
_LAMBDA_K = 0.1  # lambda^2 grows as k |e|^2: damps big (far-from-goal) steps only
_CAYLEY_FLOOR = 1e-2  # floor of 1 + cos(theta) in the Gibbs error: finite near theta = pi
_TINY = 1e-12  # guard for divisions by a norm (sin of the rotation angle, step size)


class IKConfig(NamedTuple):
    """Static, hashable IK hyper-parameters (a static jit argument)."""

    n_seeds: int = 48  # arm seeds per pose for full discovery (a multiple of len(_ARM_PATTERN) = 8)
    max_iters: int = 16  # DLS iterations of the arm stage and of the wrist stage
    refine_iters: int = 3  # full 6-DOF DLS iterations: polish of discovery, and ik_refine
    tol_pos: float = 1e-5  # m, acceptance
    tol_rot: float = 1e-4  # rad, acceptance
    max_branches: int = 8  # K of the de-duplicated base set
    include_2pi: bool = False  # add in-limit +-2pi variants of the joints spanning > 1 turn
    max_solutions: int = 48  # K_total after variants
    n_wrist_seeds: int = 2  # wrist seeds per arm and flip (A4 offsets spread over the turn)
    # Stage 3's warm start (jaxseq._configuration): DLS iterations of ik_refine from the best
    # probe's branches, and whether those branches include the ones outside the joint limits
    # (tracked through the box of _tracking_static, so that a branch out of limits at the entry
    # point comes back at a probe where it is in them).  Measured (scripts/bench_ik.py, float32,
    # Stage-2 probes of generated instances): probes that lose a closed-form branch, 3 iterations
    # in limits 21 %, outside 18 %; 10 outside 0.2 %.
    warm_iters: int = 10
    warm_outside: bool = True
    # the warm start stops early once every tracked branch of the probe has converged (per probe,
    # _iterate_until_converged): the small Stage-2 steps, most of them, need fewer than the large
    # first ones, which warm_iters is sized for
    warm_early_stop: bool = True


class IKSolutions(NamedTuple):
    """A fixed-size set of IK solutions per pose.

    ``q (*batch, K, 6)`` rad (invalid slots hold finite in-limit filler, never NaN),
    ``valid (*batch, K)`` bool, ``pos_err (*batch, K)`` m, ``rot_err (*batch, K)`` rad
    (``inf`` in empty slots).  Valid slots come first.
    """

    q: Array
    valid: Array
    pos_err: Array
    rot_err: Array


# ----------------------------------------------------------------------------------------------
# Static robot data for the staged solver
# ----------------------------------------------------------------------------------------------


class _Static(NamedTuple):
    arm: Chain  # links A1..A3, site = wrist centre in the link-3 frame
    wrist: Chain  # links A4..A6 starting from the link-3 frame, site = flange
    c_flange: np.ndarray  # (3,) wrist centre in the flange frame
    q3_split: float  # A3 of the stretched arm: elbow up/down boundary
    q5_split: float  # A5 with A4 || A6: wrist flip boundary
    lower: np.ndarray
    upper: np.ndarray
    wrapping: tuple[bool, ...]  # joints wrapped into [-pi, pi) for the canonical vector
    wrist_flip: bool  # (q4 + pi, 2 q5_split - q5, q6 + pi) gives the same flange rotation
    seed_lower: np.ndarray  # the joint ranges the seed pattern is laid on (the limits, also when tracking)
    seed_upper: np.ndarray


def _rot_about(axis: np.ndarray, angle: float) -> np.ndarray:
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _chain_rotation_np(chain: Chain, q) -> np.ndarray:
    R = np.eye(3)
    for link, qi in zip(chain.links, q):
        R = R @ link.R_parent_body @ _rot_about(link.axis, qi)
    return R @ chain.R_body_site


def _signed_angle(u: np.ndarray, v: np.ndarray, k: np.ndarray) -> float:
    """Angle that rotates ``u`` onto ``v`` about unit ``k`` (components along ``k`` dropped)."""
    u = u - k * (k @ u)
    v = v - k * (k @ v)
    return float(np.arctan2(k @ np.cross(u, v), u @ v))


def _frames_np(chain: Chain):
    """Rest-pose (q = 0) axes and anchors of every link, in the chain's root frame (NumPy)."""
    R, p = np.eye(3), np.zeros(3)
    axes, anchors, Rs = [], [], []
    for link in chain.links:
        p = p + R @ link.p_parent_body
        R = R @ link.R_parent_body
        anchors.append(p + R @ link.anchor)
        axes.append(R @ link.axis)
        Rs.append((R.copy(), p.copy()))
    return axes, anchors, Rs


@functools.lru_cache(maxsize=8)  # keyed on the robot's value (Robot.__hash__): one entry per model and limits
def _static(robot: Robot) -> _Static:
    chain = robot.chain
    if len(chain.links) != 6:
        raise ValueError(f"ik: {robot.path}: expected a 6-joint chain, got {len(chain.links)}")
    wrist_chain = Chain(chain.links[3:], chain.R_body_site, chain.p_body_site)
    axes, anchors, Rs = _frames_np(wrist_chain)  # in the link-3 frame
    # wrist centre: least-squares point nearest to the A4, A5, A6 axes
    M, b = np.zeros((3, 3)), np.zeros(3)
    for z, a in zip(axes, anchors):
        P = np.eye(3) - np.outer(z, z)
        M += P
        b += P @ a
    w3 = np.linalg.solve(M, b)
    miss = max(np.linalg.norm((np.eye(3) - np.outer(z, z)) @ (w3 - a)) for z, a in zip(axes, anchors))
    if miss > 1e-9:
        raise ValueError(f"ik: {robot.path}: axes A4-A6 do not meet in a point (spherical wrist), miss {miss:.2e} m")
    R_3f, p_3f = Rs[-1][0] @ chain.R_body_site, Rs[-1][1] + Rs[-1][0] @ chain.p_body_site
    c_flange = R_3f.T @ (w3 - p_3f)
    # elbow boundary: A2 anchor, A3 axis and wrist centre in line (arm stretched), seen in link 2
    l2, l3 = chain.links[1], chain.links[2]
    k3 = l3.R_parent_body @ l3.axis
    c3 = l3.p_parent_body + l3.R_parent_body @ l3.anchor
    a = c3 - l2.anchor  # A2 anchor -> A3 anchor, link-2 frame
    bvec = l3.R_parent_body @ (w3 - l3.anchor)  # A3 anchor -> wrist centre at q3 = 0
    q3_split = _signed_angle(bvec, a, k3)
    # wrist boundary: A6 axis parallel to A4, in the link-5 frame
    l5, l6 = chain.links[4], chain.links[5]
    k4_in5 = l5.R_parent_body.T @ chain.links[3].axis
    q5_split = _signed_angle(l6.R_parent_body @ l6.axis, k4_in5, l5.axis)
    lower, upper = robot.q_lower.astype(np.float64), robot.q_upper.astype(np.float64)
    for j, s in ((2, q3_split), (4, q5_split)):
        if not lower[j] <= s <= upper[j]:
            raise ValueError(f"ik: {robot.path}: singular A{j + 1} = {s:.4f} rad lies outside its limits")
    arm_chain = Chain(chain.links[:3], np.eye(3), w3)
    wrapping = tuple(bool(lo <= -np.pi and hi >= np.pi) for lo, hi in zip(lower, upper))
    # the other wrist flip of a solution, when the wrist is of the KR30's (ZYZ-like) kind:
    # checked numerically on a few configurations rather than assumed
    rng = np.random.default_rng(0)
    flip = True
    for q in rng.uniform(-np.pi, np.pi, size=(4, 3)):
        qf = (q[0] + np.pi, 2 * q5_split - q[1], q[2] + np.pi)
        flip &= bool(np.allclose(_chain_rotation_np(wrist_chain, q), _chain_rotation_np(wrist_chain, qf), atol=1e-12))
    return _Static(arm_chain, wrist_chain, c_flange, float(q3_split), float(q5_split), lower, upper, wrapping, flip,
                   lower, upper)


@functools.lru_cache(maxsize=None)
def _tracking_static(robot: Robot) -> _Static:
    """:func:`_static` with the DLS box widened to every geometric branch (``outside=True``).

    A2 over a whole turn, A3 over the whole turn around the stretched-arm split (the elbow
    halves then meet again at the folded arm, 180 deg from it), A5 over the whole turn around
    its wrist split (a flip ``2 q5* - q5`` stays inside); A1, A4, A6 already span a turn.
    The seeds stay on the joint limits' ranges.
    """
    st = _static(robot)
    lo, hi = st.lower.copy(), st.upper.copy()
    for j, centre in ((1, 0.5 * (st.lower[1] + st.upper[1])), (2, st.q3_split), (4, st.q5_split)):
        lo[j], hi[j] = min(lo[j], centre - np.pi), max(hi[j], centre + np.pi)
    return st._replace(lower=lo, upper=hi)


def _box_static(robot: Robot, outside: bool) -> _Static:
    return _tracking_static(robot) if outside else _static(robot)


def in_limits(robot: Robot, q):
    """``(*batch,)`` bool: ``q (*batch, 6)`` rad lies inside the joint limits (closed box)."""
    st = _static(robot)
    return jnp.all((q >= jnp.asarray(st.lower, q.dtype)) & (q <= jnp.asarray(st.upper, q.dtype)), axis=-1)


# Arm seed pattern per A1 angle: (A2 as a fraction of its range, elbow, A3 as a fraction of that
# elbow's half of the A3 range, measured from the stretched-arm split).  Upper arm forward / back
# and forearm mid / folded cover the KR30's reachable space (measured against the closed form).
# The last seed (upper arm at 97 % of A2's range, elbow down, nearly stretched) is for low, far
# wrist centres with A2 near its +35 deg limit: seeds from further away ran into that bound and
# stalled there (float32, 3000 poses a third biased to A2 in [0, 35], A3 in [-30, 30] deg: 64
# closed-form solutions missed with the old (0.05, -1, 0.5) seed, 23 with this one, all 23 at a
# singularity: A3 within 0.15 deg of the split, A5 = 0, or the wrist centre 2 mm from the A1 axis).
_ARM_PATTERN = (
    (0.35, +1, 0.5),
    (0.35, -1, 0.5),
    (0.90, +1, 0.5),
    (0.90, -1, 0.5),
    (0.95, +1, 0.9),
    (0.60, +1, 0.9),
    (0.05, +1, 0.1),
    (0.97, -1, 0.05),
)


def _arm_seeds(st: _Static, n_seeds: int) -> np.ndarray:
    """``(n_seeds, 3)`` pose-independent A1-A3 seeds: A1 circle x ``_ARM_PATTERN``."""
    n_pat = len(_ARM_PATTERN)
    if n_seeds < n_pat or n_seeds % n_pat:
        raise ValueError(f"IKConfig.n_seeds: expected a positive multiple of {n_pat}, got {n_seeds}")
    n1 = n_seeds // n_pat
    q1 = -np.pi + (np.arange(n1) + 0.5) * 2 * np.pi / n1
    lo, hi, s3 = st.seed_lower, st.seed_upper, st.q3_split
    arm = [
        (lo[1] + f2 * (hi[1] - lo[1]), s3 + f3 * (hi[2] - s3) if up > 0 else s3 - f3 * (s3 - lo[2]))
        for f2, up, f3 in _ARM_PATTERN
    ]
    return np.array([(a1, a2, a3) for a1 in q1 for a2, a3 in arm])


# ----------------------------------------------------------------------------------------------
# Scalar-term linear algebra (unrolled at trace time)
# ----------------------------------------------------------------------------------------------


def _rsqrt(x):
    """``1 / sqrt(x)`` for ``x > 0`` from multiplies only: bit-trick seed + Newton steps.

    XLA's fusion pass will not duplicate "expensive" ops (divide, sqrt, rsqrt, atan2) into
    several consumers, so a Cholesky written with them was split into ~20 loop fusions that each
    recomputed the whole FK chain (measured 420 ns per arm step against ~100 ns).  Multiplies
    fuse freely.  The seed is within 3.5 %; each Newton step squares the relative error, so four
    steps reach float64 rounding (three float32).
    """
    if x.dtype == jnp.float64:
        magic, itype, steps = 0x5FE6EB50C7B537A9, jnp.int64, 4
    else:
        magic, itype, steps = 0x5F3759DF, jnp.int32, 3
    i = jax.lax.bitcast_convert_type(x, itype)
    y = jax.lax.bitcast_convert_type(jnp.asarray(magic, itype) - (i >> 1), x.dtype)
    half_x = 0.5 * x
    for _ in range(steps):
        y = y * (1.5 - half_x * y * y)
    return y


def _recip(x):
    """``1 / x`` for ``x > 0`` without a divide (see :func:`_rsqrt`)."""
    r = _rsqrt(x)
    return r * r


def _damped_solve(J, e, lam_sq):
    """``J^T (J J^T + lam_sq I)^-1 e`` for an ``n x n`` list-of-terms ``J``; Cholesky unrolled."""
    n = len(e)
    A = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            A[i][j] = _sum(*(_mul(J[i][k], J[j][k]) for k in range(len(J[i]))))
        A[i][i] = A[i][i] + lam_sq
    L = [[None] * n for _ in range(n)]
    inv_d = [None] * n
    for j in range(n):
        s = A[j][j] - _sum(0.0, *(L[j][k] * L[j][k] for k in range(j)))
        s = jnp.maximum(s, _LAMBDA0_SQ)
        inv_d[j] = _rsqrt(s)
        L[j][j] = s * inv_d[j]
        for i in range(j + 1, n):
            L[i][j] = (A[i][j] - _sum(0.0, *(L[i][k] * L[j][k] for k in range(j)))) * inv_d[j]
    y = [None] * n
    for i in range(n):
        y[i] = (e[i] - _sum(0.0, *(L[i][k] * y[k] for k in range(i)))) * inv_d[i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - _sum(0.0, *(L[k][i] * x[k] for k in range(i + 1, n)))) * inv_d[i]
    return [_sum(*(_mul(J[k][c], x[k]) for k in range(n))) for c in range(len(J[0]))]


def _rot_angle_terms(R, G):
    """``(sin^2, cos)`` of the angle of ``G R^T``: cheap terms for the fused loop.

    The angle is ``_angle(sin_sq, cos)``, outside it (sqrt and atan2 are "expensive" ops that
    split a fusion, see :func:`_rsqrt`).
    """
    E = [[_sum(*(_mul(G[i][k], R[j][k]) for k in range(3))) for j in range(3)] for i in range(3)]
    v = [0.5 * (E[2][1] - E[1][2]), 0.5 * (E[0][2] - E[2][0]), 0.5 * (E[1][0] - E[0][1])]
    return [v[0] * v[0] + v[1] * v[1] + v[2] * v[2], 0.5 * (E[0][0] + E[1][1] + E[2][2] - 1.0)]


def _angle(sin_sq, cos):
    return jnp.arctan2(jnp.sqrt(jnp.maximum(sin_sq, 0.0)), cos)


def _rot_err_vec(R, G):
    """DLS rotation error taking ``R`` to ``G``: ``2 tan(theta / 2) * axis`` (Cayley / Gibbs vector).

    Same zero and direction as the log map, monotone in the angle up to pi, and built from
    multiplies only (no atan2 / divide, see :func:`_rsqrt`); the trust clip bounds the step when
    the angle nears pi.
    """
    E = [[_sum(*(_mul(G[i][k], R[j][k]) for k in range(3))) for j in range(3)] for i in range(3)]
    v = [0.5 * (E[2][1] - E[1][2]), 0.5 * (E[0][2] - E[2][0]), 0.5 * (E[1][0] - E[0][1])]
    one_plus_c = 0.5 * (E[0][0] + E[1][1] + E[2][2] + 1.0)
    f = 2.0 * _recip(jnp.maximum(one_plus_c, _CAYLEY_FLOOR))
    return [vi * f for vi in v]


def _dls_update(q, J, e, lo, hi):
    """One damped, trust-clipped, box-projected step; ``q``, ``lo``, ``hi`` lists of terms."""
    e_sq = _sum(*(ei * ei for ei in e))
    dq = _damped_solve(J, e, _LAMBDA0_SQ + _LAMBDA_K * e_sq)
    # trust region on the step's 2-norm (a max-abs norm fed to the bit trick sends XLA's
    # algebraic simplifier into a rewrite cycle)
    step_sq = _sum(*(d * d for d in dq))
    scale = jnp.minimum(1.0, _TRUST * _rsqrt(jnp.maximum(step_sq, _TINY * _TINY)))
    return [jnp.clip(qi + d * scale, l, h) for qi, d, l, h in zip(q, dq, lo, hi)]


def _mat(t):
    return [t[0:3], t[3:6], t[6:9]]


# ----------------------------------------------------------------------------------------------
# Fused per-element kernels: cols are lists of (B,) arrays
# ----------------------------------------------------------------------------------------------


def _arm_point(st: _Static, q):
    links, (_, w) = _chain_frames(st.arm, q)
    J = [[None] * 3 for _ in range(3)]
    for c, (_, _, z, p_anchor) in enumerate(links):
        col = _cross(z, [wi - ai for wi, ai in zip(w, p_anchor)])
        for r in range(3):
            J[r][c] = col[r]
    return w, J


def _arm_step(st: _Static, cols):
    q, w_goal, box = cols[0:3], cols[3:6], cols[6:8]
    w, J = _arm_point(st, q)
    e = [g - wi for g, wi in zip(w_goal, w)]
    lo = [float(st.lower[0]), float(st.lower[1]), box[0]]
    hi = [float(st.upper[0]), float(st.upper[1]), box[1]]
    return _dls_update(q, J, e, lo, hi)


def _arm_residual(st: _Static, cols):
    """Squared wrist-centre error (m^2); the root is taken outside the fused loop."""
    q, w_goal = cols[0:3], cols[3:6]
    w, _ = _arm_point(st, q)
    d = [g - wi for g, wi in zip(w_goal, w)]
    return [_sum(*(x * x for x in d))]


def _link3_rotation(st: _Static, cols):
    """``R_link3_flange_goal = R_world_link3^T R_world_flange_goal`` (9 terms, row-major)."""
    q, G = cols[0:3], _mat(cols[3:12])
    links, _ = _chain_frames(st.arm, q)
    R3 = links[-1][0]
    return [_sum(*(_mul(R3[k][i], G[k][j]) for k in range(3))) for i in range(3) for j in range(3)]


def _wrist_rotation_jac(st: _Static, q):
    links, (R, _) = _chain_frames(st.wrist, q)
    J = [[links[c][2][r] for c in range(3)] for r in range(3)]
    return R, J


def _wrist_step(st: _Static, cols):
    q, G, box = cols[0:3], _mat(cols[3:12]), cols[12:14]
    R, J = _wrist_rotation_jac(st, q)
    e = _rot_err_vec(R, G)
    lo = [float(st.lower[3]), box[0], float(st.lower[5])]
    hi = [float(st.upper[3]), box[1], float(st.upper[5])]
    return _dls_update(q, J, e, lo, hi)


def _wrist_residual(st: _Static, cols):
    q, G = cols[0:3], _mat(cols[3:12])
    R, _ = _wrist_rotation_jac(st, q)
    return _rot_angle_terms(R, G)


def _full_step(chain: Chain, lower, upper, cols, with_error: bool = False):
    """One 6-DOF DLS step; ``with_error``: also the squared position (m^2) and Gibbs-vector
    rotation (rad^2) errors of the q it started from."""
    q, p_goal, G = cols[0:6], cols[6:9], _mat(cols[9:18])
    t = _fk_jac_terms(chain, q)
    p, R, Jf = t[0:3], _mat(t[3:12]), t[12:48]
    e_rot = _rot_err_vec(R, G)
    e_pos = [g - pi for g, pi in zip(p_goal, p)]
    J = [Jf[6 * r : 6 * r + 6] for r in range(6)]
    q_new = _dls_update(q, J, e_pos + e_rot, [float(x) for x in lower], [float(x) for x in upper])
    if not with_error:
        return q_new
    return q_new + [_sum(*(x * x for x in e_pos)), _sum(*(x * x for x in e_rot))]


def _full_residual(chain: Chain, cols):
    q, p_goal, G = cols[0:6], cols[6:9], _mat(cols[9:18])
    t = _fk_terms(chain, q)
    p, R = t[0:3], _mat(t[3:12])
    d = [g - pi for g, pi in zip(p_goal, p)]
    return [_sum(*(x * x for x in d)), *_rot_angle_terms(R, G)]


def _iterate(step, n_iter: int, q_cols, fixed_cols):
    """``n_iter`` fused DLS steps in a ``fori_loop``; returns the final ``(n_q, B)``."""
    q0 = jnp.stack(q_cols)
    n = len(q_cols)

    def body(_, qs):
        return fused_outputs(step, [qs[i] for i in range(n)] + list(fixed_cols))

    return jax.lax.fori_loop(0, n_iter, body, q0)


# The warm start stops iterating once every tracked branch of a pose is this fraction of the
# acceptance tolerances from its goal (position and rotation), and the step it stops after
# lowers the error further.  float32: a quarter, which keeps its noise floor (~2e-7 m, ~1e-7
# rad) below the test; float64: 1e-4 of them, so q is as converged as after every step
# (DLS converges quadratically there: one or two steps more) and the costs Stage 3 compares
# stay far inside IMPROVE_RTOL of the fully iterated ones.
_WARM_STOP = {"float32": 0.25, "float64": 1e-4}


def _iterate_until_converged(chain, st: _Static, n_iter: int, q_cols, goal_cols, active, config: IKConfig):
    """Like :func:`_iterate` with :func:`_full_step`, for at most ``n_iter`` steps per pose,
    each pose of the ``B = P * M`` rows (``M`` tracked branches per pose, ``active (P, M)``)
    stopping after the step at whose start its every active row was within
    :data:`_WARM_STOP` of the tolerances.  Returns the final ``(6, B)``.

    One loop over every pose with a per-pose count and mask, the semantics of a ``vmap`` of
    the one-pose loop over poses (run while a pose runs, update the running poses only; a
    pose's result does not depend on the others), without batching a ``while_loop``: under
    the callers' own ``vmap`` levels (Stage 3 in :mod:`jaxseq._batch`'s kernels) every level
    re-runs the batching rule's fixpoint over a vmapped loop's body, which cost most of
    their trace time."""
    step = functools.partial(_full_step, chain, st.lower, st.upper, with_error=True)
    dtype = q_cols[0].dtype
    P, M = active.shape
    frac = _WARM_STOP[jnp.dtype(dtype).name]
    tol_p = jnp.asarray((frac * config.tol_pos) ** 2, dtype)
    tol_r = jnp.asarray((frac * config.tol_rot) ** 2, dtype)

    def running(c):
        it, _, done = c
        return (it < n_iter) & ~done  # (P,)

    def body(c):
        it, qs, done = c
        run = running(c)
        out = fused_outputs(step, [qs[i] for i in range(6)] + list(goal_cols))
        near = ((out[6] <= tol_p) & (out[7] <= tol_r)).reshape(P, M)
        qs = jnp.where(jnp.repeat(run, M), out[:6], qs)
        return it + run.astype(it.dtype), qs, jnp.where(run, jnp.all(near | ~active, axis=-1), done)

    c0 = (jnp.zeros(P, jnp.int32), jnp.stack(q_cols), jnp.zeros(P, bool))
    return jax.lax.while_loop(lambda c: jnp.any(running(c)), body, c0)[1]


# ----------------------------------------------------------------------------------------------
# Branch bookkeeping
# ----------------------------------------------------------------------------------------------


def _wrap_pi(x):
    return x - 2 * jnp.pi * jnp.floor((x + jnp.pi) / (2 * jnp.pi))


def _canonical(q, wrapping):
    """Wrap the joints spanning a full turn into ``[-pi, pi)``; ``q (..., n)``."""
    mask = jnp.asarray(wrapping[: q.shape[-1]])
    return jnp.where(mask, _wrap_pi(q), q)


def _dedup(q, valid, wrapping, K: int, *extra):
    """Keep the first of each set of same-branch solutions, compacted into ``K`` slots.

    ``q (B, S, n)``, ``valid (B, S)``, ``extra`` arrays ``(B, S, ...)`` gathered alongside.
    Returns ``(q (B, K, n), valid (B, K), *extra)``.
    """
    d = q[:, :, None, :] - q[:, None, :, :]
    d = jnp.where(jnp.asarray(wrapping[: q.shape[-1]]), _wrap_pi(d), d)
    same = jnp.max(jnp.abs(d), axis=-1) < _DUP_TOL
    S = q.shape[1]
    earlier = jnp.tril(jnp.ones((S, S), dtype=bool), k=-1)
    dup = jnp.any(same & earlier & valid[:, None, :], axis=-1)
    keep = valid & ~dup
    if K > S:  # more slots than candidates: pad
        pad = K - S
        q = jnp.concatenate([q, jnp.zeros((q.shape[0], pad, q.shape[2]), q.dtype)], axis=1)
        keep = jnp.concatenate([keep, jnp.zeros((keep.shape[0], pad), bool)], axis=1)
        extra = tuple(jnp.concatenate([x, jnp.zeros((x.shape[0], pad, *x.shape[2:]), x.dtype)], axis=1) for x in extra)
    order = jnp.argsort(~keep, axis=1, stable=True)[:, :K]
    take = lambda x: jnp.take_along_axis(x, order.reshape(order.shape + (1,) * (x.ndim - 2)), axis=1)
    return (take(q), take(keep), *(take(x) for x in extra))


def _filler(st: _Static, dtype):
    return jnp.asarray(np.clip(0.0, st.lower, st.upper), dtype)


def _finish(st: _Static, q, valid, pos_err, rot_err) -> tuple:
    """Finite filler in invalid slots, ``inf`` residuals there."""
    q = jnp.where(valid[..., None], q, _filler(st, q.dtype))
    inf = jnp.asarray(jnp.inf, pos_err.dtype)
    return q, valid, jnp.where(valid, pos_err, inf), jnp.where(valid, rot_err, inf)


def _check_goal(p_goal, R_goal):
    p_goal, R_goal = jnp.asarray(p_goal), jnp.asarray(R_goal)
    if p_goal.shape[-1:] != (3,) or R_goal.shape[-2:] != (3, 3) or p_goal.shape[:-1] != R_goal.shape[:-2]:
        raise ValueError(
            f"ik: expected p_goal (*batch, 3) and R_goal (*batch, 3, 3), got {p_goal.shape} and {R_goal.shape}"
        )
    if not jnp.issubdtype(p_goal.dtype, jnp.floating):
        p_goal = p_goal.astype(jnp.float32)
    return p_goal, R_goal.astype(p_goal.dtype)


def _check_config(config: IKConfig):
    if not isinstance(config, IKConfig):
        raise TypeError(f"ik: config must be an IKConfig, got {type(config).__name__}")
    if config.max_branches < 1 or config.max_solutions < 1:
        raise ValueError("IKConfig.max_branches / max_solutions: expected >= 1")
    if config.max_iters < 0 or config.refine_iters < 0 or config.warm_iters < 0 or config.n_wrist_seeds < 1:
        raise ValueError("IKConfig.max_iters / refine_iters / warm_iters: expected >= 0, n_wrist_seeds >= 1")
    if not (config.tol_pos > 0 and config.tol_rot > 0):
        raise ValueError("IKConfig.tol_pos / tol_rot: expected > 0")


def _polish_and_check(robot: Robot, st: _Static, q, valid, p_goal, R_goal, n_iter: int, config: IKConfig,
                      until_converged: bool = False):
    """``n_iter`` 6-DOF DLS steps on ``q (B, M, 6)`` then the FK / limit re-check;
    ``until_converged``: fewer for a pose once its valid rows have converged
    (:func:`_iterate_until_converged`)."""
    B, M = q.shape[:2]
    qf = q.reshape(B * M, 6)
    goal = jnp.concatenate([p_goal, R_goal.reshape(B, 9)], axis=-1)  # (B, 12)
    goal_cols = [jnp.repeat(goal[:, i], M) for i in range(12)]
    q_cols = [qf[:, i] for i in range(6)]
    step = functools.partial(_full_step, robot.chain, st.lower, st.upper)
    if n_iter <= 0:
        qs = jnp.stack(q_cols)
    elif until_converged:
        qs = _iterate_until_converged(robot.chain, st, n_iter, q_cols, goal_cols, valid, config)
    else:
        qs = _iterate(step, n_iter, q_cols, goal_cols)
    res = fused_outputs(functools.partial(_full_residual, robot.chain), [qs[i] for i in range(6)] + goal_cols)
    q_out = qs.T.reshape(B, M, 6)
    pos_err = jnp.sqrt(res[0]).reshape(B, M)
    rot_err = _angle(res[1], res[2]).reshape(B, M)
    in_lim = jnp.all((q_out >= st.lower) & (q_out <= st.upper), axis=-1)
    ok = valid & in_lim & (pos_err <= config.tol_pos) & (rot_err <= config.tol_rot)
    ok = ok & jnp.all(jnp.isfinite(q_out), axis=-1)
    return q_out, ok, pos_err, rot_err


# ----------------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------------


def _variant_candidates(robot: Robot, q, valid):
    """Every ``+-2 pi`` variant on A1/A4/A6 of ``q (B, K, 6)``, uncompacted.

    Returns ``(qv (B, V, K, 6), vv (B, V, K))``: ``V = 2^3`` combinations (the canonical
    vector first), ``vv`` = valid and inside the limits.
    """
    st = _static(robot)
    q = _canonical(q, st.wrapping)
    # a canonical x in [-pi, pi) has at most one in-limit alternative x +- 2 pi per joint when the
    # range is under two turns (A1 370 deg, A4/A6 700 deg): 2^3 combinations, canonical first
    wrap_j = [j for j in range(6) if st.wrapping[j]]
    for j in wrap_j:
        if st.upper[j] - st.lower[j] >= 4 * np.pi:
            raise ValueError(f"add_2pi_variants: {robot.path}: joint A{j + 1} spans two turns or more")
    alt = jnp.where(q + 2 * np.pi <= st.upper, q + 2 * np.pi, q - 2 * np.pi)
    combos = np.array(np.meshgrid(*([[False, True]] * len(wrap_j)), indexing="ij")).reshape(len(wrap_j), -1).T
    use_alt = np.zeros((combos.shape[0], 6), bool)
    use_alt[:, wrap_j] = combos  # (V, 6), all-False first
    qv = jnp.where(jnp.asarray(use_alt)[None, :, None, :], alt[:, None], q[:, None])  # (B, V, K, 6)
    in_lim = jnp.all((qv >= st.lower) & (qv <= st.upper), axis=-1)
    return qv, valid[:, None, :] & in_lim


def variant_slots(robot: Robot) -> int:
    """``V``: the slots per branch of :func:`enumerate_2pi_variants` (one per combination of
    the wrapping joints' ``+-2 pi`` alternatives, the canonical vector included)."""
    return 2 ** int(sum(bool(w) for w in _static(robot).wrapping))


def enumerate_2pi_variants(robot: Robot, q, valid):
    """All in-limit joint vectors of the branches ``q (*batch, K, 6)``, without sorting.

    Returns ``(q (*batch, V*K, 6), valid (*batch, V*K))`` with ``V = 8`` slots per branch
    (invalid ones masked).  Cheaper than :func:`add_2pi_variants` where a fixed-size
    compacted set is not needed, e.g. an exhaustive argmin over the set (Stage 3).
    """
    batch, K = q.shape[:-2], q.shape[-2]
    qv, vv = _variant_candidates(robot, q.reshape(-1, K, 6), valid.reshape(-1, K))
    V = qv.shape[1]
    return qv.reshape(*batch, V * K, 6), vv.reshape(*batch, V * K)


@functools.partial(_aot.jit, static_argnames=("robot", "max_solutions"))
def add_2pi_variants(robot: Robot, sols: IKSolutions, max_solutions: int) -> IKSolutions:
    """Every in-limit ``+-2 pi k`` variant (on A1, A4, A6) of each valid solution.

    ``sols``: ``(*batch, K, ...)``; returns ``(*batch, max_solutions, ...)``, the canonical
    (wrapped) vectors of all branches first, then the variants.
    """
    st = _static(robot)
    batch, K = sols.q.shape[:-2], sols.q.shape[-2]
    pe, re = sols.pos_err.reshape(-1, K), sols.rot_err.reshape(-1, K)
    qv, vv = _variant_candidates(robot, sols.q.reshape(-1, K, 6), sols.valid.reshape(-1, K))
    V = qv.shape[1]
    B = qv.shape[0]
    flat = lambda x: x.reshape(B, V * K, *x.shape[3:])
    order = jnp.argsort(~flat(vv), axis=1, stable=True)
    if max_solutions > V * K:
        order = jnp.concatenate([order, jnp.broadcast_to(order[:, -1:], (B, max_solutions - V * K))], axis=1)
        pad_invalid = jnp.arange(max_solutions) >= V * K
    else:
        pad_invalid = jnp.zeros(max_solutions, bool)
    order = order[:, :max_solutions]
    take = lambda x: jnp.take_along_axis(x, order.reshape(order.shape + (1,) * (x.ndim - 2)), axis=1)
    rep = lambda x: flat(jnp.broadcast_to(x[:, None], (B, V, K)))
    q_o = take(flat(qv))
    v_o = take(flat(vv)) & ~pad_invalid
    out = _finish(st, q_o, v_o, take(rep(pe)), take(rep(re)))
    return IKSolutions(*(x.reshape(*batch, max_solutions, *x.shape[2:]) for x in out))


@functools.partial(_aot.jit, static_argnames=("robot", "config", "outside"), cpu_options=_aot.ELEMENTAL_EMITTERS)
def ik_solve(robot: Robot, p_goal, R_goal, config: IKConfig = IKConfig(), key: Optional[Array] = None,
             outside: bool = False) -> IKSolutions:
    """All IK branches of flange poses by staged, batched DLS from fixed seeds (module docstring).

    ``p_goal (*batch, 3)`` m, ``R_goal (*batch, 3, 3)`` world_from_flange.  Returns
    ``(*batch, K, ...)`` with ``K = max_solutions if include_2pi else max_branches``.
    Deterministic without ``key``; with a ``key`` the A1 seed circle is rotated randomly per pose.
    ``outside=True``: also the branches outside the joint limits (A2, A3, A5 over a whole turn,
    :func:`_tracking_static`), ``valid`` then meaning "a converged branch" (:func:`in_limits`
    tells which are usable); not with ``include_2pi``.
    """
    _check_config(config)
    if outside and config.include_2pi:
        raise ValueError("ik_solve: outside=True returns base branches only (include_2pi=False)")
    p_goal, R_goal = _check_goal(p_goal, R_goal)
    st = _box_static(robot, outside)
    dt = p_goal.dtype
    batch = p_goal.shape[:-1]
    p = p_goal.reshape(-1, 3)
    R = R_goal.reshape(-1, 3, 3)
    B = p.shape[0]

    # 1. arm: wrist centre by A1-A3
    seeds = jnp.asarray(_arm_seeds(st, config.n_seeds), dt)  # (S, 3)
    S = seeds.shape[0]
    q_arm = jnp.broadcast_to(seeds, (B, S, 3))
    if key is not None:
        shift = jax.random.uniform(key, (B, 1), dt, -np.pi, np.pi) * (4.0 / S)
        q_arm = q_arm.at[..., 0].add(shift)
    w_goal = p + jnp.einsum("bij,j->bi", R, jnp.asarray(st.c_flange, dt))  # (B, 3)
    elbow_up = _arm_seeds(st, config.n_seeds)[:, 2] >= st.q3_split
    box_lo = np.where(elbow_up, st.q3_split, st.lower[2])
    box_hi = np.where(elbow_up, st.upper[2], st.q3_split)
    qa = q_arm.reshape(B * S, 3)
    w_cols = [jnp.repeat(w_goal[:, i], S) for i in range(3)]
    box_cols = [jnp.asarray(np.tile(b, B), dt) for b in (box_lo, box_hi)]
    step = functools.partial(_arm_step, st)
    qa = _iterate(step, config.max_iters, [qa[:, i] for i in range(3)], w_cols + box_cols)
    res = jnp.sqrt(fused_outputs(functools.partial(_arm_residual, st), [qa[i] for i in range(3)] + w_cols)[0])
    q_arm = _canonical(qa.T.reshape(B, S, 3), st.wrapping)
    ok_arm = (res.reshape(B, S) < _stage_tol(_ARM_TOL, dt)) & jnp.all(jnp.isfinite(q_arm), axis=-1)
    P = max(1, config.max_branches // 2)
    # the elbow half is part of an arm's identity: within ~1e-3 rad of the stretched-arm split
    # the two elbows' arms agree to under _DUP_TOL (the residual is quadratic in A3 there, so a
    # converged arm's A3 is only good to ~3e-4 rad), yet their wrists differ by more, and
    # merging them lost the second branch (measured: 1 of 1000 random poses of tests/test_ik.py)
    side = jnp.broadcast_to(jnp.asarray(elbow_up, dt) * _ELBOW_MARK, (B, S))
    q_arm, ok_arm = _dedup(jnp.concatenate([q_arm, side[..., None]], axis=-1), ok_arm,
                           st.wrapping[:3] + (False,), P)
    q_arm = q_arm[..., :3]  # (B, P, 3)

    # 2. wrist: A4-A6 on the orientation in the link-3 frame, both flips x n_wrist_seeds
    W = config.n_wrist_seeds
    G_cols = fused_outputs(
        functools.partial(_link3_rotation, st),
        [q_arm.reshape(B * P, 3)[:, i] for i in range(3)] + [jnp.repeat(R.reshape(B, 9)[:, i], P) for i in range(9)],
    )  # (9, B * P)
    # seeds on both sides of the wrist singularity, DLS within the joint limits only (a box split
    # at A5 = q5_split strands seeds on the singular plane); each converged wrist also yields its
    # other flip exactly, which seeds the polish
    n_w = 2 * W
    q4_seed = -np.pi + (np.arange(W) + 0.5) * 2 * np.pi / W
    side = np.repeat([1.0, -1.0], W)
    q5_seed = st.q5_split + side * 0.5 * np.where(side > 0, st.seed_upper[4] - st.q5_split,
                                                  st.q5_split - st.seed_lower[4])
    wrist_seeds = np.stack([np.tile(q4_seed, 2), q5_seed, np.zeros(n_w)], axis=-1)  # (n_w, 3)
    BW = B * P * n_w
    qw0 = jnp.broadcast_to(jnp.asarray(wrist_seeds, dt), (B * P, n_w, 3)).reshape(BW, 3)
    Gw = [jnp.repeat(g, n_w) for g in G_cols]
    boxw = [jnp.full((BW,), st.lower[4], dt), jnp.full((BW,), st.upper[4], dt)]
    step = functools.partial(_wrist_step, st)
    qw = _iterate(step, config.max_iters, [qw0[:, i] for i in range(3)], Gw + boxw)
    res_w = _angle(*fused_outputs(functools.partial(_wrist_residual, st), [qw[i] for i in range(3)] + Gw))
    qw = qw.T.reshape(B, P, n_w, 3)
    ok_w = ok_arm[:, :, None] & (res_w.reshape(B, P, n_w) < _stage_tol(_WRIST_TOL, dt))
    if st.wrist_flip:
        flipped = jnp.stack([qw[..., 0] + np.pi, 2 * st.q5_split - qw[..., 1], qw[..., 2] + np.pi], axis=-1)
        qw = jnp.concatenate([qw, flipped], axis=2)
        ok_w = jnp.concatenate([ok_w, ok_w], axis=2)
    n_c = qw.shape[2]
    q_full = jnp.concatenate([jnp.broadcast_to(q_arm[:, :, None, :], (B, P, n_c, 3)), qw], axis=-1)
    q_full = _canonical(q_full.reshape(B, P * n_c, 6), st.wrapping)
    ok_w = ok_w.reshape(B, P * n_c) & jnp.all((q_full >= st.lower) & (q_full <= st.upper), axis=-1)
    K = config.max_branches
    q_full, ok_w = _dedup(q_full, ok_w, st.wrapping, K)

    # 3. polish by full 6-DOF DLS, FK re-check, final de-duplication
    q_full, ok, pe, re = _polish_and_check(robot, st, q_full, ok_w, p, R, config.refine_iters, config)
    wrapped = _canonical(q_full, st.wrapping)
    ok = ok & jnp.all((wrapped >= st.lower) & (wrapped <= st.upper), axis=-1)
    q_full, ok, pe, re = _dedup(wrapped, ok, st.wrapping, K, pe, re)
    sols = IKSolutions(*_finish(st, q_full, ok, pe, re))
    if config.include_2pi:
        sols = add_2pi_variants(robot, sols, config.max_solutions)
        K = config.max_solutions
    return IKSolutions(*(x.reshape(*batch, K, *x.shape[2:]) for x in sols))


# not on the elemental emitters: with them a float32 pose's early-stopped result moved by ulps with its
# batch-mates (tests/test_ik.py::test_early_stop_pose_ends_as_alone); the fusion emitters' does not
@functools.partial(_aot.jit, static_argnames=("robot", "config", "outside", "early_stop"))
def ik_refine(robot: Robot, p_goal, R_goal, q_init, valid_init, config: IKConfig = IKConfig(),
              outside: bool = False, early_stop: bool = False) -> IKSolutions:
    """Warm start: ``refine_iters`` 6-DOF DLS steps from each known solution ``q_init (*batch, M, 6)``.

    Keeps the ``M`` slots in order (no de-duplication, no wrapping: a 2 pi variant stays that
    variant); ``valid = converged & in limits & valid_init``.  ``outside=True``: the box is
    :func:`_tracking_static`'s, so a branch may leave the limits and come back (``valid`` =
    converged and tracked; :func:`in_limits` tells which are usable).  ``early_stop``: each
    pose stops once its valid slots have converged (:func:`_iterate_until_converged`), at most
    ``refine_iters`` steps; a pose's result does not depend on the others in the batch.
    """
    _check_config(config)
    p_goal, R_goal = _check_goal(p_goal, R_goal)
    st = _box_static(robot, outside)
    q_init = jnp.asarray(q_init, p_goal.dtype)
    if q_init.shape[-1] != 6 or q_init.shape[:-2] != p_goal.shape[:-1] or valid_init.shape != q_init.shape[:-1]:
        raise ValueError(
            f"ik_refine: expected q_init (*batch, M, 6) and valid_init (*batch, M) for batch {p_goal.shape[:-1]}, "
            f"got {q_init.shape} and {jnp.shape(valid_init)}"
        )
    batch, M = q_init.shape[:-2], q_init.shape[-2]
    valid = jnp.asarray(valid_init, bool).reshape(-1, M)
    q0 = jnp.where(valid[..., None], q_init.reshape(-1, M, 6), _filler(st, p_goal.dtype))
    q0 = jnp.where(jnp.isfinite(q0), q0, _filler(st, p_goal.dtype))
    q0 = jnp.clip(q0, st.lower, st.upper)
    q, ok, pe, re = _polish_and_check(robot, st, q0, valid, p_goal.reshape(-1, 3), R_goal.reshape(-1, 3, 3),
                                      config.refine_iters, config, until_converged=early_stop)
    out = _finish(st, q, ok, pe, re)
    return IKSolutions(*(x.reshape(*batch, M, *x.shape[2:]) for x in out))
