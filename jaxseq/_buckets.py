"""Shapes that do not change with the instance: array sizes rounded up to a few buckets.

XLA compiles one executable per input shape, and the persistent compile cache
(:mod:`jaxseq.app._cache`) can only serve a shape it has seen.  Every kernel whose shape
follows the instance therefore sees sizes rounded up to a bucket, so that instances of
8 and 20 contours share the executables of 8 and 24, and ``jaxseq warmup`` can compile
every shipped bucket ahead of time.

* tasks (the rubber band's problem arrays, a sweep's stack, the polish, the goal, IK and
  collision batches of the initial solution and the grid): :data:`TASK_BUCKETS`, then
  steps of 16; padded tasks repeat the last real one and weigh zero
  (``ProblemArrays.n_tasks``, see :mod:`jaxseq._batch`);
* spline pieces per task (``Tasks.coeffs`` ``(n, P, 4, 3)``, one per contour point):
  :data:`PIECE_BUCKETS`, then steps of 64; padded pieces carry the padding knot, never
  picked by the segment search.

Padding, cutting and host-to-device copies run on the host (:func:`device_array`): an
eager jnp op, ``jnp.asarray`` of a NumPy array included, compiles a small kernel per input
shape, so host code on arrays of the instance's own sizes would compile once per size.
The layered DPs' layer count goes to the task bucket too, with pass-through layers
(:mod:`jaxseq._layered_dp`).  The grid DP's node axis is every IK slot of a task's grid:
goals per task on a :func:`geometric_bucket` times the IK slots per goal, a size set by
the grid and IK settings (512 x 64 = 32,768 with the defaults), not by how many of the
slots an instance's IK fills; its loops stop at each layer's last valid node, so the
padding costs no pair costs.  A compacted or pruned graph's layers go to a
:func:`geometric_bucket` of 16 and up, its batches of start nodes to a power of two.
Not bucketed: the sweeps' problem axis (:mod:`jaxseq._batch`).

A bigger bucket costs a little work on padded rows; the buckets are few so that a
warm cache covers 6-64 contours of up to 128 points with a handful of executables.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import numpy as np

if TYPE_CHECKING:
    from ._entry_points import EntryPoints, ProblemArrays

TASK_BUCKETS = (8, 16, 24, 32, 48, 64)
PIECE_BUCKETS = (31, 63, 127)  # 2^j - 1: the segment search runs ceil(log2(P + 1)) steps


def bucket(m: int, sizes: tuple = TASK_BUCKETS) -> int:
    """The smallest of ``sizes`` that holds ``m``; past the last, the next multiple of
    the last step (``sizes[-1] - sizes[-2]``)."""
    for s in sizes:
        if m <= s:
            return s
    step = sizes[-1] - sizes[-2]
    return sizes[-1] + -(-(m - sizes[-1]) // step) * step


def geometric_bucket(m: int, base: int = 16) -> int:
    """The smallest of ``base * 2**j`` and ``1.5 * base * 2**j`` (``j >= 0``) that holds ``m``:
    sizes at most 1.5 times apart, so that a handful of buckets covers sizes that follow the
    instance over a wide range (the grid DP's goals per task, a pruned graph's nodes per layer).
    ``base`` is even, so every bucket is a multiple of ``base / 2``."""
    s = base
    while m > s:
        if m <= s * 3 // 2:
            return s * 3 // 2
        s *= 2
    return s


def pad_problem(prob: "ProblemArrays", eps: "EntryPoints", n: int, n_pieces: int):
    """``(prob, eps)`` padded to ``n`` tasks and ``n_pieces`` spline pieces per task (on the
    host, see :func:`_host_rows`).

    Padded tasks repeat the last real task (finite geometry, a valid entry point);
    ``prob.n_tasks`` stays the real count, which gives them zero weight.  Padded pieces
    repeat the last piece with the padding knot, which the segment search never picks.
    """
    from ._contour import _PAD_KNOT  # local: _contour imports this module

    t = jax.tree.map(np.asarray, prob.tasks)  # one copy to the device per field, in with_rows
    extra = n_pieces - t.coeffs.shape[1]
    if extra > 0:
        pieces = lambda a: np.swapaxes(_np_rows(np.swapaxes(a, 0, 1), n_pieces), 0, 1)
        t = t._replace(coeffs=pieces(t.coeffs), normals=pieces(t.normals),
                       knots=np.concatenate([t.knots, np.full((t.knots.shape[0], extra), _PAD_KNOT, t.knots.dtype)],
                                            axis=1))
    return prob._replace(tasks=with_rows(t, n)), with_rows(eps, n)


def device_array(x, dtype=None) -> jax.Array:
    """Host data ``x`` (NumPy, lists) as a device array of ``dtype``, cast on the host.
    ``jnp.asarray`` of a NumPy array runs a copy kernel compiled once per shape and dtype,
    so host code that builds arrays of the instance's sizes would compile one per size."""
    return jax.device_put(np.asarray(x, dtype))


def _np_rows(a: np.ndarray, n: int) -> np.ndarray:
    """``a``'s first ``n`` rows, the last one repeated past its end."""
    if a.shape[0] < n:
        a = np.concatenate([a, np.repeat(a[-1:], n - a.shape[0], axis=0)], axis=0)
    return a[:n]


def _host_rows(x, n: int):
    """:func:`_np_rows` of ``x`` as a new device array.  On the host (NumPy): a kernel, or an
    eager jnp op, would compile once per input size, and these inputs have the instance's
    own sizes."""
    return device_array(_np_rows(np.asarray(x), n))


def with_rows(tree, n: int):
    """Every array of ``tree`` with exactly ``n`` rows along axis 0: cut, or padded by
    repeating its last row (on the host, see :func:`_host_rows`)."""
    return jax.tree.map(lambda x: _host_rows(x, n), tree)


def on_task_rows(f, n: int, *trees):
    """``f(*trees)`` with every array of ``trees`` padded along axis 0 from ``n`` rows (tasks)
    to ``bucket(n)`` rows, the outputs cut back to ``n`` rows.  For kernels that work row
    by row (IK of a batch of goals, goal construction, collision checks), where padding
    changes no real row.  The inputs go through :func:`with_rows` even when ``n`` is a
    bucket, so that ``f`` sees the same kind of arguments (device arrays) for every ``n``
    and a stored executable of the bucket serves them all."""
    nb = bucket(n)
    out = f(*(with_rows(t, nb) for t in trees))
    return out if nb == n else with_rows(out, n)


def pad_to_bucket(prob: "ProblemArrays", eps: "EntryPoints"):
    """``(prob, eps)`` padded to their task count's bucket and their own piece count
    (:func:`pad_problem`): the shapes a single run's rubber band and polish run on.  Always
    made again on the host, even at a bucket's count, so that every caller's arrays are of one
    kind and one stored executable serves them (the precompile helper's stand-ins too)."""
    return pad_problem(prob, eps, bucket(int(eps.q.shape[0])), int(prob.tasks.coeffs.shape[1]))


def on_task_bucket(prob: "ProblemArrays", eps: "EntryPoints"):
    """``(prob, eps)`` with their task rows padded to their bucket (:func:`pad_problem`; as
    they are when they already have a bucket's rows), for the kernels in which padded tasks
    weigh zero (``prob.n_tasks``): their shapes are then the bucket's, whatever the
    instance's task count."""
    n = eps.q.shape[0]
    return (prob, eps) if bucket(n) == n else pad_to_bucket(prob, eps)
