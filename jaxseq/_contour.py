"""Closed contours as periodic C² cubic splines, and their node frames ``M = T(k)``.

A task's contour is a closed list of points with surface normals.  Positions and
normals are each interpolated by a periodic cubic spline (C², not-a-knot free)
over a chord-length parameter ``k ∈ [0, 1)``: knot ``i`` sits at the fraction of
the closed polygon's length up to point ``i``, so a step ``Δk`` moves about the
same distance anywhere on the contour.  Any real ``k`` wraps modulo 1.

Frame convention (DESIGN.md §1): origin = contour point, ``Z_w`` = unit tangent
(direction of increasing k), ``X_w`` = outward normal made orthogonal to ``Z_w``
(Gram-Schmidt at every k, so the frame is exactly orthonormal even between
knots where the splined normal drifts), ``Y_w = Z_w × X_w``.

The spline pieces are precomputed in NumPy (:func:`make_tasks`); evaluation
(:func:`node_frames`) is jit/vmap-able with traced task indices and k, written as
element-wise terms so callers can fuse it with the goal pose and IK
(:func:`frame_terms`).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._buckets import PIECE_BUCKETS, bucket, device_array
from ._kinematics import fused_outputs

# Knot value given to the padding slots of shorter contours: larger than any
# wrapped k in [0, 1), so the segment search never lands on a padded piece.
_PAD_KNOT = 2.0


class Tasks(NamedTuple):
    """Every task of a problem, padded to a common number of spline pieces ``P_max``.

    ``coeffs[t, i, j]``: coefficient of ``u**j`` of piece ``i`` of task ``t``'s
    position spline, ``u = k - knots[t, i]`` (m, per unit k**j), shape
    ``(n_tasks, P_max, 4, 3)``.  ``normals``: the same for the (unnormalised)
    normal spline.  ``knots``: ``(n_tasks, P_max + 1)``, ``knots[t, 0] = 0``,
    ``knots[t, n_points[t]] = 1``, padding = 2.  ``n_points``: ``(n_tasks,)``
    int.  ``window``: ``(n_tasks, 3, 2)`` rad, ``[[a_l, a_u], [b_l, b_u],
    [c_l, c_u]]``.
    """

    coeffs: jax.Array
    normals: jax.Array
    knots: jax.Array
    n_points: jax.Array
    window: jax.Array

    @property
    def n_tasks(self) -> int:
        return self.coeffs.shape[0]


def chord_knots(points: np.ndarray) -> np.ndarray:
    """``(P + 1,)`` knots in [0, 1] at the cumulative chord length of the closed polygon."""
    seg = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    return cum / cum[-1]


def periodic_spline(knots: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Pieces ``(P, 4, D)`` of the periodic C² cubic spline through ``values (P, D)``.

    ``knots``: ``(P + 1,)`` strictly increasing; the last closes the loop back to
    ``values[0]``.  Piece ``i`` is ``sum_j c[i, j] u**j`` with ``u = k - knots[i]``.
    Solves the cyclic tridiagonal system for the second derivatives ``m_i``
    (dense: P is at most a few hundred).
    """
    P = values.shape[0]
    h = np.diff(knots)  # (P,)
    y = values
    y_next = np.roll(y, -1, axis=0)
    slope = (y_next - y) / h[:, None]
    # continuity of the first derivative at knot i joins piece i-1 and piece i:
    # h_{i-1} m_{i-1} + 2 (h_{i-1} + h_i) m_i + h_i m_{i+1} = 6 (slope_i - slope_{i-1})
    A = np.zeros((P, P))
    idx = np.arange(P)
    h_prev = np.roll(h, 1)
    A[idx, idx] += 2.0 * (h_prev + h)
    A[idx, (idx - 1) % P] += h_prev
    A[idx, (idx + 1) % P] += h
    rhs = 6.0 * (slope - np.roll(slope, 1, axis=0))
    m = np.linalg.solve(A, rhs)  # (P, D)
    m_next = np.roll(m, -1, axis=0)
    c0 = y
    c1 = slope - h[:, None] * (2.0 * m + m_next) / 6.0
    c2 = m / 2.0
    c3 = (m_next - m) / (6.0 * h[:, None])
    return np.stack([c0, c1, c2, c3], axis=1)


def make_tasks(points_list: Sequence, normals_list: Sequence, windows_rad, dtype=None) -> Tasks:
    """Precompute every task's splines (NumPy, float64) and pad them into :class:`Tasks`.

    ``points_list[t]``: ``(P_t, 3)`` m; ``normals_list[t]``: ``(P_t, 3)`` (any
    positive length); ``windows_rad``: ``(n_tasks, 3, 2)`` rad.  Inputs are assumed
    valid (:func:`jaxseq._problem.load_problem` checks them).  ``dtype``: of the
    float arrays, default the JAX default float.
    """
    n = len(points_list)
    sizes = [len(p) for p in points_list]
    P_max = bucket(max(sizes), PIECE_BUCKETS)  # a shape shared by instances (jaxseq._buckets)
    coeffs = np.zeros((n, P_max, 4, 3))
    normals = np.zeros((n, P_max, 4, 3))
    knots = np.full((n, P_max + 1), _PAD_KNOT)
    for t, (pts, nrm) in enumerate(zip(points_list, normals_list)):
        pts = np.asarray(pts, dtype=np.float64)
        nrm = np.asarray(nrm, dtype=np.float64)
        nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
        kn = chord_knots(pts)
        P = len(pts)
        coeffs[t, :P] = periodic_spline(kn, pts)
        normals[t, :P] = periodic_spline(kn, nrm)
        knots[t, : P + 1] = kn
        # padded pieces repeat the last real one: harmless values if ever read
        coeffs[t, P:] = coeffs[t, P - 1]
        normals[t, P:] = normals[t, P - 1]
    fdt = jax.dtypes.canonicalize_dtype(np.float64) if dtype is None else dtype  # the default float: no kernel
    return Tasks(  # cast on the host (device_array): no kernel per instance size
        coeffs=device_array(coeffs, fdt),
        normals=device_array(normals, fdt),
        knots=device_array(knots, fdt),
        n_points=device_array(sizes, jax.dtypes.canonicalize_dtype(np.int64)),
        window=device_array(inward_window(windows_rad, fdt), fdt),
    )


def inward_window(windows_rad, dtype) -> np.ndarray:
    """Windows ``(..., 3, 2)`` rad as values of ``dtype`` rounded INTO the window: the lower
    bound up, the upper down where the nearest value of ``dtype`` lies outside (float32
    cannot hold 120 deg = 2.0943951023931953 rad; its nearest, 2.0943951606750488, is
    120.0000033 deg), so that every angle the search accepts inside the rounded window
    lies inside the real one.  A window narrower than one step of ``dtype`` keeps its
    nearest values (rounding inward would invert it; the report clips those angles)."""
    w = np.asarray(windows_rad, np.float64)
    near = w.astype(dtype)
    lo, hi = near[..., 0], near[..., 1]
    lo = np.where(lo.astype(np.float64) < w[..., 0], np.nextafter(lo, np.asarray(np.inf, dtype)), lo)
    hi = np.where(hi.astype(np.float64) > w[..., 1], np.nextafter(hi, np.asarray(-np.inf, dtype)), hi)
    inverted = lo > hi
    return np.stack([np.where(inverted, near[..., 0], lo), np.where(inverted, near[..., 1], hi)], axis=-1)


def gather_pieces(tasks: Tasks, task_idx: jax.Array, k: jax.Array):
    """Wrap ``k``, find its spline piece, and return the columns for :func:`frame_terms`.

    ``task_idx`` int, ``k`` float, same shape ``(*B)``.  Returns 25 ``(*B)`` arrays:
    ``[u, pos c0..c3 (x,y,z each), normal c0..c3 (x,y,z each)]``.
    """
    k_wrapped = k - jnp.floor(k)
    n_knots = tasks.knots.shape[1]
    knots = tasks.knots.reshape(-1)
    row = task_idx * n_knots
    # binary search for knots[lo] <= k < knots[hi], unrolled: a fixed number of
    # scalar gathers per element fuses into one loop, where comparing against a
    # whole gathered knot row costs a (B, P_max) temporary.  hi starts at the
    # closing knot (= 1 > k), so padding is never read; a k that rounds up to 1.0
    # ends in the last piece.
    lo = jnp.zeros_like(task_idx)
    hi = tasks.n_points[task_idx].astype(task_idx.dtype)
    for _ in range(max(1, int(np.ceil(np.log2(n_knots))))):
        mid = (lo + hi) // 2
        go = knots[row + mid] <= k_wrapped
        lo, hi = jnp.where(go, mid, lo), jnp.where(go, hi, mid)
    seg = lo
    u = k_wrapped - knots[row + seg]
    cp = tasks.coeffs[task_idx, seg]  # (*B, 4, 3)
    cn = tasks.normals[task_idx, seg]
    cols = [u]
    cols += [cp[..., j, d] for j in range(4) for d in range(3)]
    cols += [cn[..., j, d] for j in range(4) for d in range(3)]
    return cols


def frame_terms(cols):
    """Element-wise node frame from :func:`gather_pieces` columns.

    Returns 12 terms ``[p_world_node (3), R_world_node row-major (9)]``.
    """
    u = cols[0]
    cp = [cols[1 + 3 * j : 4 + 3 * j] for j in range(4)]
    cn = [cols[13 + 3 * j : 16 + 3 * j] for j in range(4)]
    p = [cp[0][d] + u * (cp[1][d] + u * (cp[2][d] + u * cp[3][d])) for d in range(3)]
    tan = [cp[1][d] + u * (2.0 * cp[2][d] + 3.0 * u * cp[3][d]) for d in range(3)]
    nrm = [cn[0][d] + u * (cn[1][d] + u * (cn[2][d] + u * cn[3][d])) for d in range(3)]
    inv_t = jax.lax.rsqrt(tan[0] * tan[0] + tan[1] * tan[1] + tan[2] * tan[2])
    z = [t * inv_t for t in tan]
    nz = nrm[0] * z[0] + nrm[1] * z[1] + nrm[2] * z[2]
    xr = [nrm[d] - nz * z[d] for d in range(3)]
    inv_x = jax.lax.rsqrt(xr[0] * xr[0] + xr[1] * xr[1] + xr[2] * xr[2])
    x = [v * inv_x for v in xr]
    y = [z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]]
    return [*p, x[0], y[0], z[0], x[1], y[1], z[1], x[2], y[2], z[2]]


def _flatten(tasks: Tasks, task_idx, k):
    k = jnp.asarray(k, tasks.coeffs.dtype)
    task_idx = jnp.asarray(task_idx)
    batch = jnp.broadcast_shapes(task_idx.shape, k.shape)
    return (
        batch,
        jnp.broadcast_to(task_idx, batch).reshape(-1),
        jnp.broadcast_to(k, batch).reshape(-1),
    )


def node_frames(tasks: Tasks, task_idx, k):
    """Node frames ``(p_world_node (*b, 3) m, R_world_node (*b, 3, 3))`` of ``T(k)``.

    ``task_idx``: int ``(*b)``; ``k``: float ``(*b)`` (broadcast together), any real,
    wraps modulo 1.  ``R_world_node`` columns are ``(X_w, Y_w, Z_w)`` = (normal,
    Z × X, unit tangent).  Jit/vmap-able; call it inside your own ``jax.jit``.
    """
    batch, ti, kf = _flatten(tasks, task_idx, k)
    out = fused_outputs(frame_terms, gather_pieces(tasks, ti, kf)).T
    return out[:, :3].reshape(*batch, 3), out[:, 3:].reshape(*batch, 3, 3)


def positions(tasks: Tasks, task_idx, k):
    """Contour points ``(*b, 3)`` m only (no frame): cheaper for T-space heuristics."""
    batch, ti, kf = _flatten(tasks, task_idx, k)
    cols = gather_pieces(tasks, ti, kf)
    u = cols[0]
    p = [cols[1 + d] + u * (cols[4 + d] + u * (cols[7 + d] + u * cols[10 + d])) for d in range(3)]
    return jnp.stack(p, axis=-1).reshape(*batch, 3)


def _middle(w):
    return 0.5 * (w[..., 0] + w[..., 1])


def window_middle(tasks: Tasks, task_idx=None) -> jax.Array:
    """Window middles ``(*b, 3)`` rad ``(a, b, c)`` of the given (default: all) tasks."""
    return _middle(tasks.window if task_idx is None else tasks.window[jnp.asarray(task_idx)])


def window_middle_host(tasks: Tasks) -> np.ndarray:
    """:func:`window_middle` of all tasks in NumPy, in the windows' dtype (the same bits),
    for host code: an eager op would compile once per task count."""
    return _middle(np.asarray(tasks.window))


def take_tasks(tasks: Tasks, idx) -> Tasks:
    """The tasks ``idx`` (e.g. a tour order), in that order: every field indexed on axis 0,
    on the host (an eager gather would compile once per task count)."""
    idx = np.asarray(idx)
    return jax.tree_util.tree_map(lambda x: device_array(np.asarray(x)[idx]), tasks)
