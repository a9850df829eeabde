"""Stage 2 (paper Alg. 3, OptimizeOrientation): pattern search on ``(a, b, c)``.

From a start orientation, each iteration probes the six moves ``+-Delta`` on one angle
at a time, all six evaluated together by Stage 3 (one vmapped call), and moves to the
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
    """``()`` bool: the search has stopped (every step below ``tol`` or ``max_iters``)."""
    tol = jnp.asarray(np.radians(settings.tol_deg), s.abc.dtype)
    # zero-width windows have zero steps and are never probed
    return ~((s.it < settings.max_iters) & jnp.any(s.steps > tol))


def orientation_step(evaluate: Callable, s: OrientationState, window, settings: OrientationSettings
                     ) -> OrientationState:
    """One iteration of Alg. 3 (six probes); ``evaluate`` and ``window`` as in
    :func:`optimize_orientation`.  Traceable."""
    dtype = s.abc.dtype
    moves = jnp.asarray(_MOVES, dtype)
    axis = jnp.asarray(_AXIS)
    tol = jnp.asarray(np.radians(settings.tol_deg), dtype)
    delta = s.steps[axis]  # (6,)
    cand = s.abc[None, :] + moves * delta[:, None]
    ax_val = cand[jnp.arange(6), axis]
    inside = (ax_val >= window[axis, 0] - WINDOW_ATOL) & (ax_val <= window[axis, 1] + WINDOW_ATOL)
    cand = jnp.clip(cand, window[:, 0], window[:, 1])  # moves only a probe within WINDOW_ATOL of a bound
    active = inside & (delta > tol)
    probes = evaluate(cand, (s.choice.branches, s.choice.branch_valid))
    if settings.check_warm:  # a finished state runs the body too (batched while_loop): not counted
        _check_warm(evaluate, cand, probes, active & ~orientation_done(s, settings))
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


def orientation_run(evaluate: Callable, s: OrientationState, window, settings: OrientationSettings,
                    n_iters=None) -> OrientationState:
    """Iterate from ``s`` until done, or for at most ``n_iters`` (static int) more
    iterations, so that a batch can carry the search across calls.  Traceable: a
    ``lax.while_loop``; a finished state is returned unchanged."""
    def step(x):
        return orientation_step(evaluate, x, window, settings)

    if n_iters is None:
        return jax.lax.while_loop(lambda x: ~orientation_done(x, settings), step, s)
    s, _ = jax.lax.while_loop(lambda c: (c[1] < n_iters) & ~orientation_done(c[0], settings),
                              lambda c: (step(c[0]), c[1] + 1), (s, jnp.zeros((), jnp.int32)))
    return s


def orientation_result(s: OrientationState) -> OrientationResult:
    return OrientationResult(s.choice, s.abc, s.it, s.removed)


def optimize_orientation(evaluate: Callable, start_choice: Choice, abc0, window, settings: OrientationSettings
                         ) -> OrientationResult:
    """Pattern search from ``abc0 (3,)`` (rad) whose Stage-3 result is ``start_choice``.

    ``evaluate(abc (6, 3), warm) -> Choice`` with a leading axis of 6 runs Stage 3 for
    the six probes, warm-started from ``warm = (branches, valid)`` of the current best.
    ``window (3, 2)`` rad.  Traceable: a ``lax.while_loop`` over :func:`orientation_step`.
    """
    return orientation_result(orientation_run(evaluate, orientation_init(start_choice, abc0, window), window,
                                              settings))
