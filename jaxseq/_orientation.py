"""Stage 2 (paper Alg. 3, OptimizeOrientation): pattern search on ``(a, b, c)``.

From a start orientation, each iteration probes the six moves ``+-Delta`` on one angle
at a time, all six evaluated together by Stage 3 (one batched call), and moves to the
best probe if it beats the current cost by more than the rounding tolerance
(:func:`jaxseq._objective.improves`; near-equal probes go to the first in the order
a-, a+, b-, b+, c-, c+).  A probe outside the window is not evaluated
and halves its angle's step; an iteration with no improvement halves every step.
Initial steps are half the window widths.  Stops when every step is below ``tol`` or
after ``max_iters`` iterations.

One deviation, forced by evaluating the six probes together: in the paper's sequential
pseudo-code a step halved by an out-of-window ``-Delta`` probe is already halved for
the ``+Delta`` probe of the same iteration; here both use the step the iteration began
with.  The window itself is closed: a probe on its bound is inside, and a probe within
:data:`WINDOW_ATOL` of a bound counts as on it (it is clipped onto the bound).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._configuration import Choice
from ._objective import best_index, improves

# The six probe directions (a-, a+, b-, b+, c-, c+) as signs per axis.
_MOVES = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], np.float64)
_AXIS = np.array([0, 0, 1, 1, 2, 2])

# A probe this close (rad) outside its window is on the bound: it is clipped onto it and
# evaluated.  Why: the first probes (middle +- half the width) and many later ones lie on a
# bound in exact arithmetic, and whether their rounded sum lands an ulp inside or outside
# decides whether the probe is evaluated or halves its step; that coin flip differs between
# float32 and float64 and parted the two on generated instances.  1e-5 rad is ~40 float32
# ulp at pi, and far below the spacing of the probe grid from the window middle (the least
# probed step exceeds ``tol_deg``, 0.5 deg = 8.7e-3 rad by default), where no probe is
# genuinely that close outside; from an off-grid start (a polished one) such a probe is
# evaluated on the bound, inside the window all the same.
WINDOW_ATOL = 1e-5


# Where Stage 2 starts: the window's "middle" (the paper) or the entry point's "current" angles
STARTS = ("middle", "current")


class OrientationSettings(NamedTuple):
    """Static hyper-parameters of Stage 2."""

    tol_deg: float = 0.5  # stop once every step is below this
    max_iters: int = 32  # iteration cap (each iteration = 6 probes)
    start: str = "middle"  # "middle" of the window (the paper) or "current" angles
    # measuring only (scripts/bench_fidelity.py): evaluate every active warm-started probe a
    # second time with full IK discovery and tally, through a host callback, the probes whose
    # usable solution set shrank or whose choice is worse (:func:`warm_check_tally`); the
    # search itself still follows the warm-started probes, so the run is unchanged
    check_warm: bool = False


class OrientationResult(NamedTuple):
    choice: Choice
    abc: jax.Array  # (3,) rad
    iterations: jax.Array  # () int
    n_removed: jax.Array  # () int, colliding joint vectors removed over every evaluated probe


class OrientationState(NamedTuple):
    """Stage 2 between iterations (add leading axes when batched)."""

    choice: Choice  # the best probe so far
    abc: jax.Array  # (3,) rad, its angles
    steps: jax.Array  # (3,) rad, current step per angle
    it: jax.Array  # () int32, iterations done
    removed: jax.Array  # () int, colliding joint vectors removed over every evaluated probe


# host-side tally of the warm-start check: [active probes, fewer usable solutions, worse choice]
_WARM_CHECK = np.zeros(3, np.int64)
_CHOICE_RTOL = 1e-6  # a warm choice this much costlier than discovery's is a different (worse) branch


def _tally(counts):
    _WARM_CHECK[:] += np.asarray(counts, np.int64).reshape(-1, 3).sum(axis=0)


def warm_check_tally(reset: bool = False) -> dict:
    """The check's counts since the last reset (``OrientationSettings.check_warm``):
    ``{probes, fewer_solutions, worse_choice}``; ``reset`` zeroes them after reading."""
    out = dict(zip(("probes", "fewer_solutions", "worse_choice"), (int(x) for x in _WARM_CHECK)))
    if reset:
        _WARM_CHECK[:] = 0
    return out


def _check_warm(evaluate, cand, probes: Choice, active):
    """Tally ``probes`` (warm) against full discovery of the same candidates ``cand (6, 3)``."""
    full = evaluate(cand, None)
    fewer = active & (probes.n_solutions < full.n_solutions)
    scale = jnp.maximum(jnp.abs(full.cost), 1.0)
    worse = active & jnp.isfinite(full.cost) & (probes.cost > full.cost + _CHOICE_RTOL * scale)
    counts = jnp.stack([jnp.sum(active), jnp.sum(fewer), jnp.sum(worse)]).astype(jnp.int32)
    jax.debug.callback(_tally, counts)


def orientation_init(start_choice: Choice, abc0, window) -> OrientationState:
    """The state before the first iteration: ``abc0 (3,)`` rad with Stage-3 result
    ``start_choice``, steps half the widths of ``window (3, 2)`` rad."""
    return OrientationState(start_choice, abc0, 0.5 * (window[:, 1] - window[:, 0]), jnp.zeros((), jnp.int32),
                            jnp.asarray(start_choice.n_removed))


def orientation_done(s: OrientationState, settings: OrientationSettings):
    """``(*b)`` bool: the search of each state has stopped (every step below ``tol`` or
    ``max_iters``)."""
    tol = jnp.asarray(np.radians(settings.tol_deg), s.abc.dtype)
    # zero-width windows have zero steps and are never probed
    return ~((s.it < settings.max_iters) & jnp.any(s.steps > tol, axis=-1))


def _propose(s: OrientationState, window, settings: OrientationSettings):
    """The six probes of one state: ``(cand (6, 3) rad, inside (6,), active (6,))``."""
    dtype = s.abc.dtype
    moves = jnp.asarray(_MOVES, dtype)
    axis = jnp.asarray(_AXIS)
    tol = jnp.asarray(np.radians(settings.tol_deg), dtype)
    delta = s.steps[axis]  # (6,)
    cand = s.abc[None, :] + moves * delta[:, None]
    ax_val = cand[jnp.arange(6), axis]
    inside = (ax_val >= window[axis, 0] - WINDOW_ATOL) & (ax_val <= window[axis, 1] + WINDOW_ATOL)
    cand = jnp.clip(cand, window[:, 0], window[:, 1])  # moves only a probe within WINDOW_ATOL of a bound
    return cand, inside, inside & (delta > tol)


def _accept(s: OrientationState, cand, inside, active, probes: Choice) -> OrientationState:
    """One state after its six probes were evaluated (``probes`` with leading axis 6)."""
    dtype = s.abc.dtype
    axis = jnp.asarray(_AXIS)
    cost = jnp.where(active, probes.cost, jnp.inf)
    j = best_index(cost)  # near-ties go to the earlier move, not to rounding
    improved = improves(cost[j], s.choice.cost)
    best = jax.tree.map(lambda new, old: jnp.where(improved, new[j], old), probes, s.choice)
    abc = jnp.where(improved, cand[j], s.abc)
    # out-of-window probes halve their own step; no improvement halves all steps
    n_out = jnp.zeros(3, dtype).at[axis].add((~inside).astype(dtype))
    steps = s.steps * jnp.exp2(-n_out)
    steps = jnp.where(improved, steps, 0.5 * steps)
    removed = s.removed + jnp.sum(jnp.where(active, probes.n_removed, 0)).astype(s.removed.dtype)
    return OrientationState(best, abc, steps, s.it + 1, removed)


def _each(f, n: int):
    """``f`` of one state mapped over ``n`` leading axes."""
    for _ in range(n):
        f = jax.vmap(f)
    return f


def orientation_step(evaluate: Callable, s: OrientationState, window, settings: OrientationSettings
                     ) -> OrientationState:
    """One iteration of Alg. 3 (six probes) of states ``s`` with leading axes ``(*b)``
    (``()``: one search); ``evaluate`` as in :func:`optimize_orientation`, called ONCE on
    every state's probes ``(*b, 6, 3)`` with the warm start ``(*b, 1, K_base, ...)`` (each
    state's own, shared by its six probes); ``window (3, 2)`` or ``(*b, 3, 2)`` rad.

    Only the cheap proposal and acceptance are vmapped over states: Stage 3 batches its
    probes natively (:func:`jaxseq._configuration.optimize_configuration`).  Traceable."""
    nb = s.abc.ndim - 1
    window = jnp.broadcast_to(window, s.abc.shape[:-1] + (3, 2))
    cand, inside, active = _each(lambda x, w: _propose(x, w, settings), nb)(s, window)
    warm = (s.choice.branches[..., None, :, :], s.choice.branch_valid[..., None, :])
    probes = evaluate(cand, warm)
    if settings.check_warm:  # a finished state runs the body too (a masked loop): not counted
        _check_warm(evaluate, cand, probes, active & ~orientation_done(s, settings)[..., None])
    return _each(_accept, nb)(s, cand, inside, active, probes)


def orientation_run(step: Callable, s: OrientationState, settings: OrientationSettings,
                    n_iters=None) -> OrientationState:
    """``step`` (one iteration of every state, e.g. :func:`orientation_step`) on states
    ``s`` with any leading axes, until every state is done, or for at most ``n_iters``
    (static int) more iterations, so that a batch can carry the search across calls.

    Traceable: ONE ``lax.while_loop`` that runs while a state runs and updates the running
    states only, a done state returned unchanged: the semantics of a ``vmap`` of the
    one-state loop (each state iterates as it would alone), without vmapping a
    ``while_loop``, whose batching rule re-traces the body to a fixpoint at every
    ``vmap`` level around it."""
    def running(c):
        x, t = c
        run = ~orientation_done(x, settings)
        return run if n_iters is None else run & (t < n_iters)

    def body(c):
        x, t = c
        run = running(c)
        hold = lambda new, old: jnp.where(run.reshape(run.shape + (1,) * (new.ndim - run.ndim)), new, old)  # noqa: E731
        return jax.tree.map(hold, step(x), x), t + 1

    return jax.lax.while_loop(lambda c: jnp.any(running(c)), body, (s, jnp.zeros((), jnp.int32)))[0]


def orientation_result(s: OrientationState) -> OrientationResult:
    return OrientationResult(s.choice, s.abc, s.it, s.removed)


def optimize_orientation(evaluate: Callable, start_choice: Choice, abc0, window, settings: OrientationSettings
                         ) -> OrientationResult:
    """Pattern search from ``abc0 (3,)`` (rad) whose Stage-3 result is ``start_choice``.

    ``evaluate(abc (6, 3), warm) -> Choice`` with a leading axis of 6 runs Stage 3 for
    the six probes, warm-started from ``warm = (branches (1, K_base, 6), valid (1, K_base))``
    of the current best (broadcast over the six).  ``window (3, 2)`` rad.  Traceable: a
    ``lax.while_loop`` over :func:`orientation_step`.
    """
    return orientation_result(orientation_run(lambda x: orientation_step(evaluate, x, window, settings),
                                              orientation_init(start_choice, abc0, window), settings))
