"""A sequential reference implementation of the paper's Alg. 1-4 in plain NumPy (float64).

This is what a user would otherwise write, the way the paper's Python + IKFast
implementation worked: every Stage-3 probe is evaluated on its own, one after the
other, with a closed-form IK of the spherical-wrist arm.  It is the baseline of
``scripts/bench_reference.py``, the rubber band of ``jaxseq run CONFIG --reference``
(:mod:`jaxseq.app._reference_engine`) and a cross-check that jaxseq's batched optimiser
reaches the same quality from the same initial solution.  It is independent of jaxseq's
optimiser on purpose: no JAX, none of its IK, kernels or search code.

It follows jaxseq's algorithmic choices, written again on purpose (nothing of jaxseq's
driver, :class:`jaxseq._batch.Driver`, is used), so the two differ only in float
precision, in how the IK set is found (closed form here, damped least squares there), in
the clearance code (MuJoCo's C distances here, the JAX kernel there; verdicts agree away
from the margin by ~1e-6 m) and in the slot order of IK solutions, which decides only
between solutions equal in cost and in C-space detour.  The rules it must mirror (jaxseq/_batch.py ``Driver``, _position.py
``decide``, _orientation.py ``orientation_step``, _rubber_band.py ``RubberBand.advance``),
where "c improves on c0" always means ``c < c0 * (1 - IMPROVE_RTOL)``, ``IMPROVE_RTOL =
1e-5`` (a gain within float32 rounding of the tour sum is no gain; jaxseq/_objective.py
says why):

* Alg. 1: ``for i in 1..n`` sweeps, one *iteration* = one task; an accepted Stage-1
  step is kept only if the exact recomputed tour cost improves on the cost of record,
  else the old tour stays, so the cost of record never increases.
* Stage 1 (Alg. 2): ``dk0 = 0.25``; probes ``k - dk``, ``k + dk`` (wrapped), each with
  a whole Stage 2; the better is ``k + dk`` only if it improves on ``k - dk``; accept
  it if it improves on the current cost, else halve ``dk``; roll back when both probe
  costs repeat to within ``stall_rtol`` (default ``IMPROVE_RTOL``) of the current cost
  (at least 1) or ``dk < dk_min``.
* Stage 2 (Alg. 3): from the window middle, six probes ``+-Delta`` around the same
  centre per iteration, scanned in the order a-, a+, b-, b+, c-, c+: a probe replaces
  the best so far only if it improves on it; move to the best if it improves on the
  centre; closed window, a probe within ``WINDOW_ATOL = 1e-5`` rad outside a bound
  being on it (clipped onto it: whether a sum that is on the bound in exact arithmetic
  rounds an ulp out must not decide); a probe outside the window halves its axis' step; no
  improvement halves all; steps below ``tol_deg`` are not probed; stop when every
  step is below ``tol_deg`` or after ``max_iters`` iterations.
* Stage 3 (Alg. 4): goal pose, every in-limit IK solution (2pi variants of the joints
  spanning more than a turn included when enabled), the one with least cost to both
  neighbours' configurations; unreachable costs ``inf``.  Near-ties (jaxseq/_configuration.py
  ``choose_solution``): among the solutions whose whole-tour cost the least one does not
  improve on, the least C-space detour ``|q - q_prev| + |q_next - q|``, then the first (the
  time metric ties whole sets of branches, T-space all of a pose's; the solver's slot order
  must not decide).  With a validity rule (:class:`ClearanceRule`, jaxseq's collision
  check) the same among the VALID solutions: the candidates are checked in cost order up to
  the last near-tie of the first valid one, and a probe without one costs ``inf``.
* Validity (jaxseq/_collision.py, _configuration.py): a joint vector is invalid when a
  checked pair is closer than the margin; the pairs are the collision model's
  (:func:`jaxseq._collision.robot_collision_model`: self pairs when self-collision is on,
  links 2-6 against the base, every robot capsule against every environment geom), an
  environment mesh counts as the stand-in box the JAX kernel checks; the distances are
  MuJoCo's C ``mj_geomDistance`` in float64 (:class:`jaxseq._scene.Clearance`), not the
  JAX kernel.
* Stopping (jaxseq/_rubber_band.py): ``max_iterations``, ``max_time_s`` (checked before
  each iteration), ``rel_tol`` (after every whole sweep of ``n`` iterations: stop when it
  improved the cost by at most ``rel_tol`` of its start), Ctrl-C keeps the best tour.

The closed-form IK is derived from the robot model's own chain (:attr:`Robot.chain`,
read from the MJCF), by the product of exponentials and Paden-Kahan sub-problems:
joint 1 perpendicular to joint 2, joints 2 and 3 parallel, joints 4-6 meeting in a
wrist centre.  Nothing of jaxseq's IK is used.

Public interface::

    ik = ClosedFormIK.from_robot(robot)
    ik.fk(q) -> (p (3,), R (3, 3));  ik.base_solutions(p, R) -> (m, 6);  ik.solutions(p, R, include_2pi)
    tour_metrics(q (n, 6), p (n, 3), v_max, a_max, home_q=None, home_p=None) -> {tspace, cspace, time}
    reference_optimize(robot, problem, order, eps0, metric, max_iterations, ...) -> (eps, history, wall_s)
    reference_run(...) -> RefRun (eps, history, wall_s, status, evaluations, checked, rejected)
    branch_check(robot, problem, order, eps, metric, ...) -> {tasks, better_branch, excess}
    ClearanceRule(robot, environment, margin_m, self_check)(q (6,)) -> bool
"""

from __future__ import annotations

import math
import time
from typing import Callable, NamedTuple, Optional

import numpy as np

from ._contour import chord_knots, periodic_spline

METRICS = ("tspace", "cspace", "time")

_EYE3 = np.eye(3)
_GEOM_TOL = 1e-9  # model axes this close to perpendicular / parallel / intersecting count as exactly so
_REACH_EPS = 1e-12  # |cos| this far past 1 is rounding of a stretched (or folded) arm, not unreachability
_DUP_TOL = 1e-9  # rad: closed-form copies of one configuration (double roots) agree to rounding
IMPROVE_RTOL = 1e-5  # a gain must exceed this fraction of the cost (jaxseq/_objective.py: float32 rounding)
WINDOW_ATOL = 1e-5  # rad: a Stage-2 probe this close outside its window is on the bound (jaxseq/_orientation.py)


def _improves(new: float, old: float) -> bool:
    return new < old * (1.0 - IMPROVE_RTOL)


# ----------------------------------------------------------------------------------------------
# Closed-form IK of a spherical-wrist 6R arm, from the chain of the MJCF model
# ----------------------------------------------------------------------------------------------


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """3-vector cross product (``np.cross`` costs ~10 us of axis handling per call)."""
    return np.array([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])


def _angles_about(w: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Sub-problem 1 for a batch: ``u, v (m, 3)`` -> ``(m,)`` angles about unit ``w``."""
    u = u - np.outer(u @ w, w)
    v = v - np.outer(v @ w, w)
    uxv = np.stack([u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1], u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
                    u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]], axis=1)
    return np.arctan2(uxv @ w, np.einsum("mi,mi->m", u, v))


class ClosedFormIK:
    """Exact IK of the arm in ``robot.chain`` (all 8 base branches of a pose, float64).

    Product of exponentials in the world frame at ``q = 0``: ``T(q) = E1(q1) ... E6(q6) M``,
    ``Ei`` the rotation by ``qi`` about joint ``i``'s axis ``w[i]`` through ``r[i]``.
    Angles rad, lengths m; ``R`` maps flange to world.
    """

    def __init__(self, w, r, R_M, p_M, q_lower, q_upper, where: str = "robot"):
        self.w = np.asarray(w, np.float64)  # (6, 3) unit joint axes at q = 0
        self.r = np.asarray(r, np.float64)  # (6, 3) points on them
        self.R_M = np.asarray(R_M, np.float64)  # flange at q = 0
        self.p_M = np.asarray(p_M, np.float64)
        self.lower = np.asarray(q_lower, np.float64)
        self.upper = np.asarray(q_upper, np.float64)
        self._K = [_skew(wi) for wi in self.w]
        self._KK = [K @ K for K in self._K]
        w = self.w
        if abs(w[0] @ w[1]) > _GEOM_TOL:
            raise ValueError(f"{where}: closed-form IK needs joint 1 perpendicular to joint 2")
        if np.linalg.norm(_cross(w[1], w[2])) > _GEOM_TOL:
            raise ValueError(f"{where}: closed-form IK needs joints 2 and 3 parallel")
        # the wrist centre: least-squares meeting point of axes 4, 5, 6
        A = sum(np.eye(3) - np.outer(w[j], w[j]) for j in (3, 4, 5))
        b = sum((np.eye(3) - np.outer(w[j], w[j])) @ self.r[j] for j in (3, 4, 5))
        self.w0 = np.linalg.lstsq(A, b, rcond=None)[0]
        for j in (3, 4, 5):
            d = self.w0 - self.r[j]
            if np.linalg.norm(d - w[j] * (w[j] @ d)) > _GEOM_TOL:
                raise ValueError(f"{where}: closed-form IK needs axes 4-6 to meet in a wrist centre")
        self.c_flange = self.R_M.T @ (self.w0 - self.p_M)  # wrist centre in the flange frame
        # the arm's constant lateral offset from the plane of joints 1-2 (0 for the KR30)
        self._h = float(w[1] @ (self.w0 - self.r[0]))
        self._v1 = _cross(w[0], w[1])
        u3 = self.w0 - self.r[2]
        u3 = u3 - w[2] * (w[2] @ u3)
        v23 = self.r[2] - self.r[1]
        v23 = v23 - w[2] * (w[2] @ v23)
        # the planar 2-link arm of joints 2, 3: link lengths and the elbow's angle offset
        self._nu, self._nv = float(np.linalg.norm(u3)), float(np.linalg.norm(v23))
        self._psi = math.atan2(float(v23 @ _cross(w[2], u3)), float(v23 @ u3))
        if self._nu * self._nv == 0.0:
            raise ValueError(f"{where}: closed-form IK needs an elbow: joints 2, 3 and the wrist centre apart")
        self._n45 = _cross(w[3], w[4])
        if np.linalg.norm(self._n45) < 0.1:
            raise ValueError(f"{where}: closed-form IK needs joints 4 and 5 far from parallel")
        # a vector normal to joint 6's axis: joint 6's angle is read off its image
        self._x6 = _unit(_cross(w[5], w[4])) if np.linalg.norm(_cross(w[5], w[4])) > 0.1 \
            else _unit(_cross(w[5], [1.0, 0.0, 0.0]) + _cross(w[5], [0.0, 1.0, 0.0]))
        self._wrap = (self.upper - self.lower) >= 2 * np.pi  # joints spanning a full turn
        if np.any(self.upper - self.lower >= 4 * np.pi):
            raise ValueError(f"{where}: closed-form IK supports joint ranges under two turns")
        # 2 pi offsets of the wrapping joints (a canonical angle has at most one alternative
        # on each side when the range is under two turns), the zero offset first
        wrap_j = np.flatnonzero(self._wrap)
        grid = np.array(np.meshgrid(*([[0, -1, 1]] * len(wrap_j)), indexing="ij")).reshape(len(wrap_j), -1).T
        self._offsets = np.zeros((len(grid), 6))
        self._offsets[:, wrap_j] = grid

    @classmethod
    def from_robot(cls, robot) -> "ClosedFormIK":
        """Axes, anchors and flange at ``q = 0`` from ``robot.chain`` (the MJCF's bodies)."""
        chain = robot.chain
        R, p = np.eye(3), np.zeros(3)
        w, r = [], []
        for link in chain.links:
            p = p + R @ link.p_parent_body
            R = R @ link.R_parent_body
            w.append(R @ link.axis)
            r.append(p + R @ link.anchor)
        p_M = p + R @ chain.p_body_site
        R_M = R @ chain.R_body_site
        return cls(np.array(w), np.array(r), R_M, p_M, robot.q_lower, robot.q_upper, str(robot.path))

    def _rot(self, j: int, q: float) -> np.ndarray:
        return _EYE3 + math.sin(q) * self._K[j] + (1.0 - math.cos(q)) * self._KK[j]

    def fk(self, q) -> tuple:
        """Flange pose ``(p (3,), R (3, 3))`` of joints ``q (6,)`` rad."""
        R, t = np.eye(3), np.zeros(3)
        for j in range(6):
            Rj = self._rot(j, float(q[j]))
            t = t + R @ (self.r[j] - Rj @ self.r[j])
            R = R @ Rj
        return t + R @ self.p_M, R @ self.R_M

    def _rots(self, j: int, q: np.ndarray) -> np.ndarray:
        """Rotations ``(m, 3, 3)`` about joint ``j`` by ``q (m,)``."""
        return (_EYE3 + np.sin(q)[:, None, None] * self._K[j]
                + (1.0 - np.cos(q))[:, None, None] * self._KK[j])

    def base_solutions(self, p, R) -> np.ndarray:
        """Every solution of the pose, up to 8, joints in ``[-pi, pi)``; limits not applied: ``(m, 6)``.

        One pose, its branches as a small batch: 2 shoulders, x 2 elbows, x 2 wrist flips.
        """
        w, r = self.w, self.r
        p = np.asarray(p, np.float64)
        R = np.asarray(R, np.float64)
        wc = p + R @ self.c_flange  # wrist centre of the goal
        d = wc - r[0]
        # joint 1 (sub-problem 4): the arm plane must keep the wrist centre's lateral offset h
        A, B = float(d @ w[1]), float(d @ self._v1)
        rho = math.hypot(A, B)
        if rho < abs(self._h) - _REACH_EPS or rho == 0.0:
            return np.zeros((0, 6))
        phi = math.atan2(B, A)
        delta = math.acos(max(-1.0, min(1.0, self._h / rho)))
        q1 = np.array([phi + delta, phi - delta])
        R1 = self._rots(0, q1)
        wc1 = np.einsum("mji,j->mi", R1, d) + r[0]  # goal wrist centre with joint 1 undone
        y = wc1 - r[1]
        y = y - np.outer(y @ w[1], w[1])
        # joint 3 (sub-problem 3): the distance of the wrist centre from joint 2's axis
        c = (np.einsum("mi,mi->m", y, y) - self._nu ** 2 - self._nv ** 2) / (2.0 * self._nu * self._nv)
        ok = np.abs(c) <= 1.0 + _REACH_EPS
        if not ok.any():
            return np.zeros((0, 6))
        q1, R1, y = q1[ok], R1[ok], y[ok]
        g = np.arccos(np.clip(c[ok], -1.0, 1.0))
        q1, R1, y = np.repeat(q1, 2), np.repeat(R1, 2, axis=0), np.repeat(y, 2, axis=0)
        q3 = self._psi + np.stack([g, -g], axis=1).ravel()
        R3 = self._rots(2, q3)
        # joint 2 (sub-problem 1): rotate the arm's wrist centre onto the goal's
        x = R3 @ (self.w0 - r[2]) + (r[2] - r[1])
        q2 = _angles_about(w[1], x, y)
        R123 = R1 @ self._rots(1, q2) @ R3
        Rw = np.swapaxes(R123, 1, 2) @ (R @ self.R_M.T)  # = Rot4 Rot5 Rot6
        # joints 4, 5 (sub-problem 2): Rot4 Rot5 w6 = Rw w6, two wrist flips
        w4, w5, w6 = w[3], w[4], w[5]
        t = Rw @ w6  # (m, 3)
        cw = float(w4 @ w5)
        den = cw * cw - 1.0
        alpha = (cw * float(w5 @ w6) - t @ w4) / den
        beta = (cw * (t @ w4) - float(w5 @ w6)) / den
        g2 = (1.0 - alpha * alpha - beta * beta - 2 * alpha * beta * cw) / float(self._n45 @ self._n45)
        gam = np.sqrt(np.maximum(g2, 0.0))
        gam = np.stack([gam, -gam], axis=1).ravel()
        alpha, beta, t, Rw = (np.repeat(v, 2, axis=0) for v in (alpha, beta, t, Rw))
        q1, q2, q3 = (np.repeat(v, 2) for v in (q1, q2, q3))
        z = alpha[:, None] * w4 + beta[:, None] * w5 + gam[:, None] * self._n45
        q4 = _angles_about(w4, z, t)
        q5 = _angles_about(w5, np.broadcast_to(w6, z.shape), z)
        # joint 6 (sub-problem 1) on a vector normal to its axis
        R45 = self._rots(3, q4) @ self._rots(4, q5)
        v6 = np.einsum("mji,mj->mi", R45, Rw @ self._x6)
        q6 = _angles_about(w6, np.broadcast_to(self._x6, v6.shape), v6)
        q = np.stack([q1, q2, q3, q4, q5, q6], axis=1)
        return _wrap_pi(q)

    def solutions(self, p, R, include_2pi: bool = True) -> np.ndarray:
        """Every in-limit joint vector of the pose, de-duplicated: ``(m, 6)`` rad.

        ``include_2pi``: add ``q + 2 pi k`` on the joints spanning more than a turn
        (A1, A4, A6 of the KR30) wherever that stays inside the limits.
        """
        qb = self.base_solutions(p, R)
        if len(qb) > 1:
            # double roots (stretched arm, wrist singularity) give the same branch twice
            d = _wrap_pi(qb[:, None, :] - qb[None, :, :])
            same = np.max(np.abs(d), axis=-1) < _DUP_TOL
            qb = qb[~np.any(np.tril(same, k=-1), axis=1)]
        # joints under a turn: their one in-limit representative (if any)
        q = np.where(self._wrap, qb, self.lower + np.mod(qb - self.lower, 2 * np.pi))
        offsets = self._offsets if include_2pi else self._offsets[:1]
        cand = (q[:, None, :] + 2 * np.pi * offsets[None]).reshape(-1, 6)
        return cand[np.all((cand >= self.lower) & (cand <= self.upper), axis=1)]


def _wrap_pi(x):
    return x - 2 * np.pi * np.floor((x + np.pi) / (2 * np.pi))


# ----------------------------------------------------------------------------------------------
# Contours, goal pose, metrics
# ----------------------------------------------------------------------------------------------


class Contour:
    """A task's periodic cubic splines (jaxseq._contour's construction), evaluated in NumPy."""

    def __init__(self, points, normals):
        pts = np.asarray(points, np.float64)
        nrm = np.asarray(normals, np.float64)
        nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
        self.knots = chord_knots(pts)
        self.coeffs = periodic_spline(self.knots, pts)  # (P, 4, 3)
        self.normal_coeffs = periodic_spline(self.knots, nrm)

    def frame(self, k: float) -> tuple:
        """Node frame ``(p_world_node (3,), R_world_node (3, 3))`` at ``k`` (wraps modulo 1).

        Columns of ``R``: outward normal X_w (orthogonalised), Y_w = Z_w x X_w, unit tangent Z_w.
        """
        k = k - math.floor(k)
        seg = min(max(int(np.searchsorted(self.knots, k, side="right")) - 1, 0), len(self.coeffs) - 1)
        u = k - self.knots[seg]
        c, n = self.coeffs[seg], self.normal_coeffs[seg]
        p = c[0] + u * (c[1] + u * (c[2] + u * c[3]))
        z = _unit(c[1] + u * (2.0 * c[2] + 3.0 * u * c[3]))
        nr = n[0] + u * (n[1] + u * (n[2] + u * n[3]))
        x = _unit(nr - (nr @ z) * z)
        return p, np.column_stack([x, _cross(z, x), z])


_FLIP = np.diag([1.0, -1.0, -1.0])  # RotX(180 deg)


def goal_pose(p_node, R_node, a: float, b: float, c: float, tool_length: float) -> tuple:
    """The paper's goal (DESIGN.md §1): ``(p_world_flange (3,), R_world_flange (3, 3))``; angles rad."""
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    Rz_b = np.array([[cb, -sb, 0.0], [sb, cb, 0.0], [0.0, 0.0, 1.0]])
    Ry_a = np.array([[ca, 0.0, sa], [0.0, 1.0, 0.0], [-sa, 0.0, ca]])
    Rz_c = np.array([[cc, -sc, 0.0], [sc, cc, 0.0], [0.0, 0.0, 1.0]])
    M_rot = Rz_b @ Ry_a @ Rz_c
    ef = tool_length * np.array([sa * cb, sa * sb, ca])
    return p_node + R_node @ ef, R_node @ M_rot @ _FLIP


def pair_cost(metric: str, q_from, q_to, p_from, p_to, v_max, a_max):
    """Cost ``(*b)`` of moves ``q_from -> q_to`` ``(*b, 6)`` rad; ``p_*`` flange positions ``(*b, 3)`` m."""
    if metric == "tspace":
        return np.linalg.norm(np.asarray(p_to) - np.asarray(p_from), axis=-1)
    if metric == "cspace":
        return np.linalg.norm(np.asarray(q_to) - np.asarray(q_from), axis=-1)
    if metric == "time":
        d = np.abs(np.asarray(q_to) - np.asarray(q_from))
        t = np.where(d * a_max < v_max * v_max, 2.0 * np.sqrt(d / a_max), d / v_max + v_max / a_max)
        return np.max(t, axis=-1)
    raise ValueError(f"metric: expected one of {', '.join(METRICS)}, got {metric!r}")


def _moves(n: int, has_home: bool):
    """The tour's moves as node pairs; node 0 = home, node i + 1 = entry point i."""
    if has_home:
        return [(0, 1)] + [(j, j + 1) for j in range(1, n)] + [(n, 0)]
    return [(j, j + 1) for j in range(1, n)] + [(n, 1)]


def tour_metrics(q, p, v_max, a_max, home_q=None, home_p=None) -> dict:
    """All three metrics of the closed tour ``q (n, 6)``, ``p (n, 3)`` (through home if given)."""
    q, p = np.asarray(q, np.float64), np.asarray(p, np.float64)
    has_home = home_q is not None
    Q = np.vstack([np.zeros(6) if not has_home else np.asarray(home_q, np.float64), q])
    P = np.vstack([np.zeros(3) if not has_home else np.asarray(home_p, np.float64), p])
    src, dst = np.array(_moves(len(q), has_home)).T
    return {m: float(np.sum(pair_cost(m, Q[src], Q[dst], P[src], P[dst], v_max, a_max))) for m in METRICS}


# ----------------------------------------------------------------------------------------------
# The optimiser
# ----------------------------------------------------------------------------------------------


class ReferenceSettings(NamedTuple):
    """Hyper-parameters, defaults equal to jaxseq's (PositionSettings, OrientationSettings)."""

    metric: str = "time"
    cspace_weight: float = 0.0  # as jaxseq.Objective.cspace_weight
    include_2pi: bool = True
    dk0: float = 0.25
    dk_min: float = 1e-4
    stall_rtol: float = IMPROVE_RTOL
    tol_deg: float = 0.5
    max_iters: int = 32
    start: str = "middle"  # Stage 2 from the window "middle" or the "current" angles

    @classmethod
    def from_rubber_band(cls, rba) -> "ReferenceSettings":
        """The settings of a :class:`jaxseq.RubberBand`, for a like-for-like comparison."""
        return cls(rba.objective.metric, rba.objective.cspace_weight, rba.ik.include_2pi, rba.position.dk0,
                   rba.position.dk_min, rba.position.stall_rtol, rba.orientation.tol_deg,
                   rba.orientation.max_iters, rba.orientation.start)


class RefEntryPoints(NamedTuple):
    """Entry points in tour order (NumPy float64)."""

    k: np.ndarray  # (n,)
    abc: np.ndarray  # (n, 3) rad
    q: np.ndarray  # (n, 6) rad
    p: np.ndarray  # (n, 3) m, flange position of the goal


class RefRow(NamedTuple):
    iteration: int  # 0 = the initial solution
    task: int  # tour position optimised (-1 for the initial row)
    objective: float
    tspace: float
    cspace: float
    time: float
    wall_s: float  # since the start of the loop
    improved: bool
    evaluations: int  # Stage-3 probes evaluated in this iteration


class _Ctx(NamedTuple):
    ik: ClosedFormIK
    contours: list
    windows: np.ndarray  # (n, 3, 2) rad
    tool_length: float
    home_q: Optional[np.ndarray]
    home_p: Optional[np.ndarray]
    v_max: np.ndarray
    a_max: np.ndarray
    s: ReferenceSettings
    valid: Optional[Callable[[np.ndarray], bool]] = None  # joint vector (6,) rad -> valid?
    tally: Optional[list] = None  # [validity checks, rejected] over the run


def _pair(ctx: _Ctx, q0, q1, p0, p1):
    c = pair_cost(ctx.s.metric, q0, q1, p0, p1, ctx.v_max, ctx.a_max)
    if ctx.s.cspace_weight:
        c = c + ctx.s.cspace_weight * pair_cost("cspace", q0, q1, p0, p1, ctx.v_max, ctx.a_max)
    return c


def _nodes(ctx: _Ctx, eps: RefEntryPoints):
    Q = np.vstack([np.zeros(6) if ctx.home_q is None else ctx.home_q, eps.q])
    P = np.vstack([np.zeros(3) if ctx.home_p is None else ctx.home_p, eps.p])
    return Q, P


def _objective(ctx: _Ctx, eps: RefEntryPoints) -> float:
    Q, P = _nodes(ctx, eps)
    src, dst = np.array(_moves(len(eps.k), ctx.home_q is not None)).T
    return float(np.sum(_pair(ctx, Q[src], Q[dst], P[src], P[dst])))


class _Neighbours(NamedTuple):
    q_prev: np.ndarray
    p_prev: np.ndarray
    q_next: np.ndarray
    p_next: np.ndarray
    others: float  # cost of every move not touching the entry point


def _neighbours(ctx: _Ctx, eps: RefEntryPoints, i: int) -> _Neighbours:
    n = len(eps.k)
    Q, P = _nodes(ctx, eps)
    node = i + 1
    has_home = ctx.home_q is not None
    prev = node - 1 if i > 0 else (0 if has_home else n)
    nxt = node + 1 if i < n - 1 else (0 if has_home else 1)
    others = 0.0
    for a, b in _moves(n, has_home):
        if a != node and b != node:
            others += float(_pair(ctx, Q[a], Q[b], P[a], P[b]))
    return _Neighbours(Q[prev], P[prev], Q[nxt], P[nxt], others)


class _Probe(NamedTuple):
    cost: float  # whole-tour objective; inf if unreachable
    q: Optional[np.ndarray]
    p: np.ndarray


def _stage3(ctx: _Ctx, nb: _Neighbours, i: int, k: float, abc) -> _Probe:
    """Alg. 4 for one probe: goal, closed-form IK set, best configuration to both neighbours."""
    p_node, R_node = ctx.contours[i].frame(k)
    p_goal, R_goal = goal_pose(p_node, R_node, abc[0], abc[1], abc[2], ctx.tool_length)
    sols = ctx.ik.solutions(p_goal, R_goal, ctx.s.include_2pi)
    if len(sols) == 0:
        return _Probe(math.inf, None, p_goal)
    edge = _pair(ctx, nb.q_prev, sols, nb.p_prev, p_goal) + _pair(ctx, sols, nb.q_next, p_goal, nb.p_next)
    cost = nb.others + edge
    # in cost order: the least-cost valid solution, then every valid one within IMPROVE_RTOL of
    # it (validity is checked only that far); of those the least C-space detour, then the first
    near = []
    for j in np.argsort(cost, kind="stable"):
        if near and _improves(cost[near[0]], cost[j]):
            break
        if ctx.valid is not None:
            ctx.tally[0] += 1
            if not ctx.valid(sols[j]):
                ctx.tally[1] += 1
                continue
        near.append(j)
    if not near:
        return _Probe(math.inf, None, p_goal)
    near = sorted(near)  # "the first" = the closed form's solution order
    detour = [float(pair_cost("cspace", nb.q_prev, sols[j], None, None, None, None)
                    + pair_cost("cspace", sols[j], nb.q_next, None, None, None, None)) for j in near]
    j = near[int(np.argmin(detour))]
    return _Probe(float(cost[j]), sols[j], p_goal)


_SIGN = (-1.0, 1.0, -1.0, 1.0, -1.0, 1.0)  # probes a-, a+, b-, b+, c-, c+
_AXIS = (0, 0, 1, 1, 2, 2)


def _stage2(ctx: _Ctx, nb: _Neighbours, i: int, k: float, abc0, counter: list):
    """Alg. 3 from ``abc0`` (rad): returns ``(probe, abc)``."""
    window = ctx.windows[i]
    tol = math.radians(ctx.s.tol_deg)
    abc = np.array(abc0, np.float64)
    best = _stage3(ctx, nb, i, k, abc)
    counter[0] += 1
    steps = 0.5 * (window[:, 1] - window[:, 0])
    it = 0
    while it < ctx.s.max_iters and np.any(steps > tol):
        n_out = np.zeros(3)
        cand_best, abc_best = None, None
        for j in range(6):
            ax = _AXIS[j]
            delta = steps[ax]
            cand = abc.copy()
            cand[ax] += _SIGN[j] * delta
            if not (window[ax, 0] - WINDOW_ATOL <= cand[ax] <= window[ax, 1] + WINDOW_ATOL):
                n_out[ax] += 1
                continue
            cand[ax] = min(max(cand[ax], window[ax, 0]), window[ax, 1])  # on the bound within WINDOW_ATOL
            if not delta > tol:
                continue
            probe = _stage3(ctx, nb, i, k, cand)
            counter[0] += 1
            if cand_best is None or _improves(probe.cost, cand_best.cost):
                cand_best, abc_best = probe, cand
        improved = cand_best is not None and _improves(cand_best.cost, best.cost)
        if improved:
            best, abc = cand_best, abc_best
        steps = steps * np.exp2(-n_out)
        if not improved:
            steps = 0.5 * steps
        it += 1
    return best, abc


def _stage1(ctx: _Ctx, eps: RefEntryPoints, i: int, cost_cur: float):
    """Alg. 2 on entry point ``i``: returns ``(eps, cost, improved, evaluations)``."""
    s = ctx.s
    nb = _neighbours(ctx, eps, i)
    window = ctx.windows[i]
    dk = s.dk0
    last = None
    counter = [0]
    while True:
        results = []
        for sign in (-1.0, 1.0):
            k = (eps.k[i] + sign * dk) % 1.0
            abc0 = 0.5 * (window[:, 0] + window[:, 1]) if s.start == "middle" else eps.abc[i]
            results.append((k, *_stage2(ctx, nb, i, k, abc0, counter)))
        costs = [r[1].cost for r in results]
        j = 1 if _improves(costs[1], costs[0]) else 0
        if _improves(costs[j], cost_cur):
            k, probe, abc = results[j]
            new = RefEntryPoints(eps.k.copy(), eps.abc.copy(), eps.q.copy(), eps.p.copy())
            new.k[i], new.abc[i], new.q[i], new.p[i] = k, abc, probe.q, probe.p
            return new, costs[j], True, counter[0]
        dk *= 0.5
        scale = s.stall_rtol * max(abs(cost_cur), 1.0)
        stalled = last is not None and all(abs(a - b) <= scale or a == b for a, b in zip(costs, last))
        if stalled or dk < s.dk_min:
            return eps, cost_cur, False, counter[0]  # rollback: EP_i unchanged
        last = costs


def _as_entry_points(ctx: _Ctx, eps0) -> RefEntryPoints:
    k = np.asarray(eps0.k, np.float64).copy()
    abc = np.asarray(eps0.abc, np.float64).copy()
    q = np.asarray(eps0.q, np.float64).copy()
    # the flange positions from this module's own goal, in float64
    p = np.array([goal_pose(*ctx.contours[i].frame(k[i]), *abc[i], ctx.tool_length)[0] for i in range(len(k))])
    return RefEntryPoints(k, abc, q, p)


def _context(robot, problem, order, settings: ReferenceSettings, valid=None) -> _Ctx:
    if settings.metric not in METRICS:
        raise ValueError(f"reference_optimize: metric: expected one of {', '.join(METRICS)}, "
                         f"got {settings.metric!r}")
    if settings.start not in ("middle", "current"):
        raise ValueError(f"reference_optimize: start: expected 'middle' or 'current', got {settings.start!r}")
    order = [int(t) for t in np.asarray(order).ravel()]
    if sorted(order) != list(range(problem.n_tasks)):
        raise ValueError(f"reference_optimize: {problem.path}: order must be a permutation of "
                         f"0..{problem.n_tasks - 1}, got {order}")
    ik = ClosedFormIK.from_robot(robot)
    contours = [Contour(problem.points[t], problem.normals[t]) for t in order]
    windows = np.radians(np.asarray(problem.windows_deg, np.float64)[order])
    home_q = None if problem.home is None else np.asarray(problem.home, np.float64)
    home_p = None if home_q is None else ik.fk(home_q)[0]
    return _Ctx(ik, contours, windows, float(problem.tool_length), home_q, home_p,
                np.asarray(robot.v_max, np.float64), np.asarray(robot.a_max, np.float64), settings, valid, [0, 0])


class RefRun(NamedTuple):
    """A finished :func:`reference_run`."""

    eps: RefEntryPoints
    history: tuple  # of RefRow; history[0] is the initial solution
    wall_s: float  # the loop's wall time
    status: str  # "max_iterations" | "time_limit" | "converged" | "interrupted" (jaxseq's Status values)
    evaluations: int  # Stage-3 probes
    checked: int  # validity checks (0 without a rule)
    rejected: int  # checked joint vectors that were invalid


def reference_optimize(robot, problem, order, eps0, metric: str = "time", max_iterations: int = 100, *,
                       settings: Optional[ReferenceSettings] = None, max_time_s: float = math.inf,
                       callback: Optional[Callable[[RefRow], None]] = None, valid=None):
    """:func:`reference_run`, returning ``(eps RefEntryPoints, history tuple of RefRow, wall_s)``."""
    r = reference_run(robot, problem, order, eps0, metric, max_iterations, settings=settings,
                      max_time_s=max_time_s, callback=callback, valid=valid)
    return r.eps, r.history, r.wall_s


def _start(robot, problem, order, eps0, settings: ReferenceSettings, valid):
    """The run's context and its first entry points ``eps0`` (checked: ``n`` of each)."""
    ctx = _context(robot, problem, order, settings, valid)
    n = problem.n_tasks
    shapes = tuple(np.shape(x) for x in (eps0.k, eps0.abc, eps0.q))
    if shapes != ((n,), (n, 3), (n, 6)):
        raise ValueError(f"reference_optimize: {problem.path}: eps0 must hold {n} entry points "
                         f"(k (n,), abc (n, 3), q (n, 6)), got k {shapes[0]}, abc {shapes[1]}, q {shapes[2]}")
    return ctx, _as_entry_points(ctx, eps0)


def reference_run(robot, problem, order, eps0, metric: str = "time", max_iterations: int = 100, *,
                  settings: Optional[ReferenceSettings] = None, max_time_s: float = math.inf,
                  rel_tol: float = 0.0, callback: Optional[Callable[[RefRow], None]] = None,
                  valid: Optional[Callable[[np.ndarray], bool]] = None) -> RefRun:
    """Alg. 1-4, sequentially, from the entry points ``eps0`` (tour order).

    ``robot``: a :class:`jaxseq.Robot` (chain, limits, speeds); ``problem``: a
    :class:`jaxseq.Problem`; ``order (n,)``: task indices in tour order (``Result.order``);
    ``eps0``: anything with ``k (n,)``, ``abc (n, 3)`` rad and ``q (n, 6)`` rad, e.g.
    ``Result.initial_eps``.  ``settings`` (default: jaxseq's defaults) gives every other
    hyper-parameter; ``metric`` overrides its metric.  Stops at ``max_iterations``,
    ``max_time_s`` or a sweep that gains at most ``rel_tol`` (the module docstring).
    ``valid(q (6,) rad) -> bool``: Stage 3's validity rule (e.g. :class:`ClearanceRule`;
    None: every in-limit solution is valid).  ``callback(row)`` on the initial row and
    after every iteration.
    """
    if max_iterations < 0:
        raise ValueError(f"reference_optimize: max_iterations must be >= 0, got {max_iterations}")
    if not rel_tol >= 0:
        raise ValueError(f"reference_optimize: rel_tol must be >= 0, got {rel_tol}")
    ctx, eps = _start(robot, problem, order, eps0, (settings or ReferenceSettings())._replace(metric=metric), valid)
    n = problem.n_tasks

    def row(it, task, wall, improved, evals):
        m = tour_metrics(eps.q, eps.p, ctx.v_max, ctx.a_max, ctx.home_q, ctx.home_p)
        return RefRow(it, task, _objective(ctx, eps), m["tspace"], m["cspace"], m["time"], wall, improved, evals)

    t0 = time.perf_counter()
    history = [row(0, -1, 0.0, False, 0)]
    cost = sweep_start = history[0].objective
    if callback is not None:
        callback(history[0])
    it, status = 0, None
    try:
        while True:
            # the order of jaxseq.RubberBand.terminate: a converged sweep, iterations, time
            if status is None and it >= max_iterations:
                status = "max_iterations"
            if status is None and time.perf_counter() - t0 >= max_time_s:
                status = "time_limit"
            if status is not None:
                break
            i = it % n
            new, _, improved, evals = _stage1(ctx, eps, i, cost)
            old = eps
            eps = new
            it += 1
            r = row(it, i, time.perf_counter() - t0, improved, evals)
            if improved and not _improves(r.objective, cost):
                # a gain below the rounding of the tour sum: keep the old tour (cost never increases)
                eps = old
                r = row(it, i, r.wall_s, False, evals)
            cost = r.objective
            history.append(r)
            if it % n == 0:
                if rel_tol > 0 and sweep_start - cost <= rel_tol * abs(sweep_start):
                    status = "converged"
                sweep_start = cost
            if callback is not None:
                callback(r)
    except KeyboardInterrupt:  # as jaxseq: keep the best tour so far (eps is only replaced whole)
        status = "interrupted"
    return RefRun(eps, tuple(history), time.perf_counter() - t0, status,
                  sum(r.evaluations for r in history), ctx.tally[0], ctx.tally[1])


def branch_check(robot, problem, order, eps, metric: str = "time", *, cspace_weight: float = 0.0,
                 include_2pi: bool = True, valid: Optional[Callable[[np.ndarray], bool]] = None) -> dict:
    """The IK branches of a finished tour against the closed form (``summary.json``'s
    ``branch_check``): at every entry point of ``eps`` (tour ``order``; ``k``, ``abc`` rad,
    ``q`` rad, e.g. ``Result.final_eps``), this module's Stage 3 (every closed-form solution,
    the validity rule ``valid``) with the tour's own neighbours.  Returns ``{tasks,
    better_branch, excess}``: entry points where a solution improves (``IMPROVE_RTOL``) on the
    tour's objective, and the sum of those gains (objective units).  A branch the warm start
    lost or mis-chose shows here; so does one the search would still switch (its neighbours
    moved after it was chosen), which full discovery leaves too."""
    ctx = _context(robot, problem, order, ReferenceSettings(metric, cspace_weight, include_2pi), valid)
    e = _as_entry_points(ctx, eps)
    cost = _objective(ctx, e)
    better, excess = 0, 0.0
    for i in range(len(e.k)):
        probe = _stage3(ctx, _neighbours(ctx, e, i), i, e.k[i], e.abc[i])
        if _improves(probe.cost, cost):
            better, excess = better + 1, excess + (cost - probe.cost)
    return dict(tasks=len(e.k), better_branch=better, excess=excess)


class ClearanceRule:
    """jaxseq's validity rule of a joint vector (the module docstring), by MuJoCo's C distances.

    ``environment``: the instance's ``Problem.environment`` (meshes become the stand-in
    boxes the JAX kernel checks, :func:`jaxseq._problem.mesh_stand_in`); ``margin_m``: the
    clearance every checked pair must keep (``[collision] margin_m``); ``self_check``: count
    the self pairs.  ``rule(q (6,) rad) -> bool``; :meth:`clearance` for the values.
    """

    def __init__(self, robot, environment, margin_m: float, self_check: bool = True):
        from ._scene import Clearance

        self.margin = float(margin_m)
        self._clearance = Clearance(robot, tuple(_kernel_environment(environment)), self_check)

    def clearance(self, q, cutoff: Optional[float] = None) -> np.ndarray:
        """Minimum clearance ``(m,)`` m of ``q (m, 6)`` rad (exact below ``cutoff``)."""
        return self._clearance(q, cutoff)

    def __call__(self, q) -> bool:
        return bool(self._clearance(q, self.margin)[0] >= self.margin)


def _kernel_environment(environment):
    """``environment`` with every mesh replaced by the stand-in box the JAX kernel checks."""
    import dataclasses

    import mujoco

    from ._problem import mesh_stand_in

    out = []
    for g in environment:
        if g.kind == "mesh":
            R, p, half = mesh_stand_in(g)
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, np.asarray(R, np.float64).ravel())
            g = dataclasses.replace(g, kind="box", pos=tuple(p), quat=tuple(quat), size=tuple(half), mesh=None)
        out.append(g)
    return out
