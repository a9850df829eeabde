"""Shapes that do not change with the instance: array sizes rounded up to a few buckets.

XLA compiles one executable per input shape, and the persistent compile cache
(:mod:`jaxseq.app._cache`) can only serve a shape it has seen.  Every kernel whose shape
follows the instance therefore sees sizes rounded up to a bucket, so that instances of
8 and 20 contours share the executables of 8 and 24, and ``jaxseq warmup`` can compile
every shipped bucket ahead of time.

* tasks (the rubber band's problem arrays, the initial solution's IK batches):
  :data:`TASK_BUCKETS`, then steps of 16; padded tasks repeat the last real one and
  weigh zero (``ProblemArrays.n_tasks``, see :mod:`jaxseq._batch`);
* spline pieces per task (``Tasks.coeffs`` ``(n, P, 4, 3)``, one per contour point):
  :data:`PIECE_BUCKETS`, then steps of 64; padded pieces carry the padding knot, never
  picked by the segment search.

The gradient polish (:mod:`jaxseq._polish`) runs on the padded problem too.  Not bucketed:
the layered DPs' layer count (the initial solution's DP over IK solutions and the jaxseq
pipeline's grid DP run on the real task count; their node axes are padded by
:mod:`jaxseq._layered_dp`) and the sweeps' problem axis (:mod:`jaxseq._batch`).

A bigger bucket costs a little work on padded rows; the buckets are few so that a
warm cache covers 6-64 contours of up to 128 points with a handful of executables.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from . import _aot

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


def repeat_last(x: jax.Array, n: int, axis: int = 0) -> jax.Array:
    """``x`` padded to length ``n`` along ``axis`` by repeating its last slice."""
    extra = n - x.shape[axis]
    if extra <= 0:
        return x
    last = jax.lax.slice_in_dim(x, x.shape[axis] - 1, x.shape[axis], axis=axis)
    return jnp.concatenate([x, jnp.repeat(last, extra, axis=axis)], axis=axis)


@functools.partial(_aot.jit, static_argnames=("n", "n_pieces"))  # one kernel, not an eager op per array
def pad_problem(prob: ProblemArrays, eps: EntryPoints, n: int, n_pieces: int):
    """``(prob, eps)`` padded to ``n`` tasks and ``n_pieces`` spline pieces per task.

    Padded tasks repeat the last real task (finite geometry, a valid entry point);
    ``prob.n_tasks`` stays the real count, which gives them zero weight.  Padded pieces
    repeat the last piece with the padding knot, which the segment search never picks.
    """
    from ._contour import _PAD_KNOT  # local: _contour imports this module

    t = prob.tasks
    extra = n_pieces - t.coeffs.shape[1]
    if extra > 0:
        t = t._replace(coeffs=repeat_last(t.coeffs, n_pieces, 1), normals=repeat_last(t.normals, n_pieces, 1),
                       knots=jnp.concatenate([t.knots, jnp.full((t.knots.shape[0], extra), _PAD_KNOT,
                                                                t.knots.dtype)], axis=1))
    t = jax.tree.map(lambda x: repeat_last(x, n), t)
    return prob._replace(tasks=t), jax.tree.map(lambda x: repeat_last(x, n), eps)


@functools.partial(_aot.jit, static_argnames=("n",))  # one kernel, not an eager op per array
def pad_rows(tree, n: int):
    """Every array of ``tree`` padded along axis 0 to ``n`` rows by repeating its last row."""
    return jax.tree.map(lambda x: repeat_last(x, n), tree)


@functools.partial(_aot.jit, static_argnames=("n",))
def _first_rows(tree, n: int):
    return jax.tree.map(lambda x: x[:n], tree)


def on_task_rows(f, n: int, *trees):
    """``f(*trees)`` with every array of ``trees`` padded along axis 0 from ``n`` rows (tasks)
    to ``bucket(n)`` rows, the outputs cut back to ``n`` rows.  For kernels that work row
    by row (IK of a batch of goals, goal construction, collision checks), where padding
    changes no real row."""
    nb = bucket(n)
    if nb == n:
        return f(*trees)
    out = f(*(pad_rows(t, nb) for t in trees))
    return _first_rows(out, n)
