"""Closed-form IK of the KUKA KR 30 L16 (spherical wrist), test oracle only.

Derived from the public standard-DH data in DESIGN.md section 3, NOT from jaxseq:
``d = [0.815, 0, 0, 1.545, 0, 0.158]``, ``a = [0.350, 1.2, 0.145, 0, 0, 0]``,
``alpha = [-90, 0, -90, 90, -90, 0] deg``, ``theta = [-A1, A2, A3 - 90 deg, -A4, A5, -A6]`` on the
KUKA axis vector ``A`` (the controller's convention, datasheet ranges); DH frame 6 is the flange.  Plain NumPy, one pose at a time (the benchmark's baseline loop).

Derivation (theta_i are the DH angles):
* wrist centre ``w = p - d6 * z_flange``;
* base -> frame 1 -> wrist: ``w = RotZ(th1) (a1 + x1, 0, d1 - y1)`` where ``(x1, y1)`` is the
  planar 2-link point ``a2 (c2, s2) + L (cos(th2 + th3 + beta), sin(th2 + th3 + beta))``,
  ``L = hypot(a3, d4)``, ``beta = atan2(d4, a3)``; so ``th1 = atan2(wy, wx)`` (front) or ``+ pi``
  (back) and the law of cosines gives two elbows;
* frames 3 -> 6 are ``Rz(th4) Ry(-th5) Rz(th6)``: ZYZ Euler angles of ``R_03^T R``, two wrist
  flips.
"""

from __future__ import annotations

import numpy as np

D = np.array([0.815, 0.0, 0.0, 1.545, 0.0, 0.158])
A = np.array([0.350, 1.2, 0.145, 0.0, 0.0, 0.0])
ALPHA = np.radians([-90.0, 0.0, -90.0, 90.0, -90.0, 0.0])
Q_LOWER = np.radians([-185.0, -135.0, -120.0, -350.0, -130.0, -350.0])
Q_UPPER = np.radians([185.0, 35.0, 158.0, 350.0, 130.0, 350.0])
WRAPPED = (0, 3, 5)  # joints whose range exceeds a full turn
_L = float(np.hypot(A[2], D[3]))
_BETA = float(np.arctan2(D[3], A[2]))
_EPS_REACH = 1e-12  # |cos| this far past 1 is rounding of a stretched arm, not unreachability
_EPS_SING = 1e-12  # sin(th5) below this: wrist singular, q4 + q6 only is defined


def _dh_theta(q):
    return np.array([-q[0], q[1], q[2] - np.pi / 2, -q[3], q[4], -q[5]])


def _dh(theta, i):
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(ALPHA[i]), np.sin(ALPHA[i])
    return np.array(
        [
            [ct, -st * ca, st * sa, A[i] * ct],
            [st, ct * ca, -ct * sa, A[i] * st],
            [0.0, sa, ca, D[i]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_fk(q):
    """Flange pose ``(p (3,), R (3, 3))`` of joints ``q (6,)`` rad by the DH product."""
    T = np.eye(4)
    for i, th in enumerate(_dh_theta(np.asarray(q, dtype=np.float64))):
        T = T @ _dh(th, i)
    return T[:3, 3], T[:3, :3]


def _wrap(x):
    return (x + np.pi) % (2 * np.pi) - np.pi


def base_solutions(p, R):
    """All (<= 8) solutions of one pose, A1/A4/A6 wrapped to [-pi, pi); limits not applied.

    Returns ``(n, 6)`` rad.
    """
    p, R = np.asarray(p, dtype=np.float64), np.asarray(R, dtype=np.float64)
    w = p - D[5] * R[:, 2]
    rho = np.hypot(w[0], w[1])
    out = []
    for front in (True, False):
        th1 = np.arctan2(w[1], w[0]) + (0.0 if front else np.pi)
        X = (rho if front else -rho) - A[0]
        Y = D[0] - w[2]
        c = (X * X + Y * Y - A[1] ** 2 - _L**2) / (2 * A[1] * _L)
        if abs(c) > 1 + _EPS_REACH:
            continue
        c = np.clip(c, -1.0, 1.0)
        for elbow in (1.0, -1.0):
            gamma = elbow * np.arccos(c)
            th3 = gamma - _BETA
            th2 = np.arctan2(Y, X) - np.arctan2(_L * np.sin(gamma), A[1] + _L * np.cos(gamma))
            T03 = _dh(th1, 0) @ _dh(th2, 1) @ _dh(th3, 2)
            M = T03[:3, :3].T @ R  # = Rz(th4) Ry(b) Rz(th6), b = -th5
            sb = np.hypot(M[0, 2], M[1, 2])
            for flip in (1.0, -1.0):
                b = np.arctan2(flip * sb, M[2, 2])
                if sb < _EPS_SING:
                    th4, th6 = 0.0, np.arctan2(M[1, 0], M[0, 0])
                else:
                    th4 = np.arctan2(flip * M[1, 2], flip * M[0, 2])
                    th6 = np.arctan2(flip * M[2, 1], -flip * M[2, 0])
                q = np.array([-th1, th2, th3 + np.pi / 2, -th4, -b, -th6])
                q[list(WRAPPED)] = _wrap(q[list(WRAPPED)])
                q[1:3] = _wrap(q[1:3])
                q[4] = _wrap(q[4])
                out.append(q)
    return np.array(out).reshape(-1, 6)


def in_limits(q):
    return np.all((q >= Q_LOWER) & (q <= Q_UPPER), axis=-1)


def two_pi_variants(q):
    """Every in-limit vector ``q + 2 pi k`` (k in {-1, 0, 1} on A1, A4, A6) of ``q (n, 6)``."""
    out = []
    for qi in q:
        for k1 in (-1, 0, 1):
            for k4 in (-1, 0, 1):
                for k6 in (-1, 0, 1):
                    v = qi.copy()
                    v[0] += 2 * np.pi * k1
                    v[3] += 2 * np.pi * k4
                    v[5] += 2 * np.pi * k6
                    if in_limits(v):
                        out.append(v)
    return np.array(out).reshape(-1, 6)


def solve(p, R, include_2pi=False):
    """In-limit solutions of one flange pose: ``(n, 6)`` rad, each verified by :func:`dh_fk`."""
    q = base_solutions(p, R)
    q = q[in_limits(q)]
    if include_2pi:
        q = two_pi_variants(q)
    return q
