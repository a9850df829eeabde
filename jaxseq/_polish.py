"""Joint gradient polish of every entry point at once (the ``jaxseq`` pipeline), with optax.

The rubber band moves one entry point at a time along a pattern; this moves all tasks'
``(k, a, b, c)`` together along the gradient of a smooth tour cost.

* **IK branches fixed, q follows implicitly.**  The joint vector of task i is the DLS
  solution of its goal warm-started from the previous iterate (``_ik.ik_refine``), so it
  stays on its branch and 2pi variant.  Its derivative is that of the IK map on that
  branch, by the implicit function theorem: FK(q) = goal gives
  ``dq = J(q)^-1 [dp; omega]`` with ``J`` the geometric Jacobian (``fk_jacobian``) and
  ``omega = vee(dR R^T)`` the goal's angular velocity (:func:`follow_ik`, a
  ``jax.custom_jvp``; reverse mode transposes its linear tangent rule).
* **Smooth objective.**  The pair cost of ``objective.smooth(temperature)``: the
  log-sum-exp surrogate of the time metric plus the C-space tie-breaker
  (:mod:`jaxseq._objective`).  Acceptance uses the exact objective.
* **Variables and projection.**  ``z = (k, a / s_a, b / s_b, c / s_c)`` per task with
  ``s`` the window widths (1 rad for a zero-width range), so one optax learning rate
  fits every coordinate.  After every update k wraps modulo 1 and the angles are
  clipped into the window (:func:`project`).
* **Batched restarts.**  Restart 0 is the given tour; restarts 1..R-1 are perturbed
  copies (seeded Gaussian steps in k and the angles, projected).  All R are polished as
  ONE batch: the loss is the sum of the per-restart costs (independent, so its gradient
  is every restart's own), one optax state over the ``(R, n, 4)`` array.
* **Stopping.**  Chunks of ``steps_per_check`` jitted steps (``lax.scan``); stop when a
  chunk lowers the best exact objective by less than ``stall_rtol`` (relative), or after
  ``max_steps``.
* **Never worse, never invalid.**  Every iterate's exact objective is recomputed and its
  joint vectors re-validated (forward kinematics within the IK acceptance of the goal,
  joint limits, finite, collision-free when the problem has the check); the best valid iterate over all steps and restarts is returned
  only if it beats the input's exact objective, else the input is returned unchanged.

Static: ``robot``, ``ik_config``, the objectives and :class:`PolishSettings` (jit
arguments); traced: the problem, the entry points and the optax state.
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import _aot, _ik
from ._buckets import pad_to_bucket, with_rows
from ._configuration import base_config
from ._collision import robot_collision_free
from ._contour import frame_terms, gather_pieces
from ._entry_points import EntryPoints, ProblemArrays, tour_cost
from ._goal import goal_terms
from ._kinematics import fk, fk_jacobian
from ._objective import Objective, tour_objective
from ._phases import compilations, compile_excess


class PolishSettings(NamedTuple):
    """Hyper-parameters of the gradient polish (host values; the kernels are compiled per
    ``temperature`` and ``steps_per_check``, the learning rate is their argument)."""

    temperature: float = 0.005  # s: log-sum-exp temperature of the smooth time
    learning_rate: float = 0.003  # adam step in z units (k, angle / window width)
    steps_per_check: int = 25  # jitted steps between stagnation checks
    max_steps: int = 300
    stall_rtol: float = 1e-4  # stop when a chunk gains less than this fraction
    restarts: int = 8  # R: batch of starts, restart 0 = the input
    sigma_k: float = 0.01  # std of the k perturbation of restarts 1.. (contour fraction)
    sigma_z: float = 0.05  # std of the angle perturbation, in window widths
    seed: int = 0

    def check(self) -> "PolishSettings":
        """Raise a one-line ``ValueError`` naming the first bad field; return self."""
        pos = ("temperature", "learning_rate")
        for name in pos:
            if not getattr(self, name) > 0:
                raise ValueError(f"polish.{name}: expected > 0, got {getattr(self, name)!r}")
        for name in ("steps_per_check", "max_steps", "restarts"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"polish.{name}: expected an integer >= 1, got {v!r}")
        for name in ("stall_rtol", "sigma_k", "sigma_z"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"polish.{name}: expected >= 0, got {getattr(self, name)!r}")
        return self


class PolishInfo(NamedTuple):
    """What one polish did (host values)."""

    improved: bool
    cost_in: float  # exact objective of the input
    cost_out: float  # exact objective of the returned tour
    best_restart: int  # -1 when the input was kept
    steps: int
    wall_s: float  # compile excluded
    compile_s: float = 0.0  # XLA compilation of the polish step (0 when cached in-process)


# ------------------------------------------------------------------------------- goals


def goals(prob: ProblemArrays, k, abc):
    """Goal flange poses ``(p (n, 3) m, R (n, 3, 3))`` of every task at ``k (n,)``, ``abc (n, 3)`` rad.

    The same terms as :func:`jaxseq._goal.entry_goal`, evaluated as plain element-wise
    ``jnp`` instead of the fused reduce kernel, so that JAX can differentiate them.
    """
    n = k.shape[0]
    ti = jnp.arange(n, dtype=jnp.int32)
    f = frame_terms(gather_pieces(prob.tasks, ti, k))
    g = goal_terms(f[:3], f[3:], abc[:, 0], abc[:, 1], abc[:, 2], prob.tool_length)
    g = [jnp.broadcast_to(jnp.asarray(t, k.dtype), (n,)) for t in g]
    return jnp.stack(g[:3], axis=-1), jnp.stack(g[3:], axis=-1).reshape(n, 3, 3)


# ------------------------------------------------------------------------ implicit IK


def follow_ik(robot, ik_config: _ik.IKConfig, p, R, q_warm):
    """Joint vectors ``(n, 6)`` rad on the branches of ``q_warm (n, 6)`` that reach ``(p, R)``.

    Forward: ``ik_config.refine_iters`` warm-started DLS steps (:func:`jaxseq._ik.ik_refine`).
    Derivative (``custom_jvp``): ``dq = J(q)^-1 [dp; vee(dR R^T)]``; ``q_warm`` gets none.
    Whether the solve converged is not part of the value: check it with :func:`reached`.
    """
    return _follow(robot, ik_config, p, R, q_warm)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _follow(robot, ik_config, p, R, q_warm):
    ones = jnp.ones(q_warm.shape[:-1] + (1,), bool)
    sols = _ik.ik_refine(robot, p, R, q_warm[:, None], ones, base_config(ik_config))
    return sols.q[:, 0]


@_follow.defjvp
def _follow_jvp(robot, ik_config, primals, tangents):
    p, R, q_warm = primals
    dp, dR, _ = tangents
    q = _follow(robot, ik_config, p, R, q_warm)
    _, _, J = fk_jacobian(robot, q)  # (n, 6, 6): rows (v, omega) of the flange in world
    W = dR @ jnp.swapaxes(R, -1, -2)  # skew for a rotation tangent: omega^
    omega = jnp.stack([W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0], W[:, 1, 0] - W[:, 0, 1]], -1) * 0.5
    dq = jnp.linalg.solve(J, jnp.concatenate([dp, omega], axis=-1)[..., None])[..., 0]
    return q, dq


def reached(robot, ik_config: _ik.IKConfig, q, p, R, collision=None):
    """``(n,)`` bool: ``q`` is finite, inside the joint limits, its FK within the IK
    acceptance (``tol_pos`` m, ``tol_rot`` rad) of the goal ``(p, R)``, and, with
    ``collision`` (``ProblemArrays.collision``), collision-free: the polish moves the
    joint vectors continuously and may slide a branch into an obstacle."""
    p_q, R_q = fk(robot, q)
    pos_err = jnp.sqrt(jnp.sum((p_q - p) ** 2, axis=-1))
    # rotation angle of R_q^T R from its trace, clipped: acos is steep near 1, so use
    # the chord |R_q - R|_F = 2 sqrt(2) sin(theta / 2), within 1 % of theta below 0.3 rad
    chord = jnp.sqrt(jnp.sum((R_q - R) ** 2, axis=(-1, -2)))
    rot_err = 2.0 * jnp.arcsin(jnp.clip(chord / (2.0 * np.sqrt(2.0)), 0.0, 1.0))
    lo = jnp.asarray(robot.q_lower, q.dtype)
    hi = jnp.asarray(robot.q_upper, q.dtype)
    in_lim = jnp.all((q >= lo) & (q <= hi), axis=-1)
    ok = (jnp.all(jnp.isfinite(q), axis=-1) & in_lim & (pos_err <= ik_config.tol_pos)
          & (rot_err <= ik_config.tol_rot))
    if collision is not None:
        ok = ok & robot_collision_free(robot, q, collision)
    return ok


# ------------------------------------------------------------------ variables, projection


def _scales(window):
    """``(n, 4)`` scale of ``z``: 1 for k, window width (1 rad if zero) for each angle."""
    w = window[..., 1] - window[..., 0]  # (n, 3)
    w = jnp.where(w > 0, w, jnp.ones_like(w))
    return jnp.concatenate([jnp.ones_like(w[..., :1]), w], axis=-1)


def to_z(window, k, abc):
    """Variables ``z (n, 4)`` of entry points ``k (n,)``, ``abc (n, 3)`` rad."""
    return jnp.concatenate([k[..., None], abc], axis=-1) / _scales(window)


def from_z(window, z):
    """``(k (n,), abc (n, 3) rad)`` of ``z (n, 4)``."""
    x = z * _scales(window)
    return x[..., 0], x[..., 1:]


def project(window, z):
    """``z`` with k wrapped into [0, 1) and the angles clipped into ``window (n, 3, 2)`` rad."""
    s = _scales(window)
    k = z[..., 0] - jnp.floor(z[..., 0])
    abc = jnp.clip(z[..., 1:], window[..., 0] / s[..., 1:], window[..., 1] / s[..., 1:])
    return jnp.concatenate([k[..., None], abc], axis=-1)


# ------------------------------------------------------------------------------- steps


class _Carry(NamedTuple):
    z: jax.Array  # (R, n, 4)
    q: jax.Array  # (R, n, 6) warm start: the joint vectors of the last iterate
    opt: object  # optax state
    best_cost: jax.Array  # (R,) best valid exact objective so far (inf: none)
    best_z: jax.Array  # (R, n, 4)
    best_q: jax.Array  # (R, n, 6)


def _optimizer(learning_rate):
    """Adam at ``learning_rate`` (z units; a traced scalar in :func:`_polish_chunk`, so that one
    kernel serves every step size: the state's layout does not depend on it)."""
    return optax.adam(learning_rate)


def _tour(prob, eps, k, abc, q, p):
    return eps._replace(k=k, abc=abc, q=q, p=p)


def _padding(prob: ProblemArrays, k):
    """``(n,)`` bool: the padded tasks (bucket rows past ``prob.n_tasks``), which weigh zero and
    never move: their validity is not the tour's."""
    return jnp.arange(k.shape[-1], dtype=prob.n_tasks.dtype) >= prob.n_tasks


def _one_cost(robot, ik_config, smooth: Objective, exact: Objective, prob, eps, z, q_warm):
    """Smooth cost (scalar) of one restart's ``z (n, 4)`` and aux ``(q, exact, valid)``."""
    window = prob.tasks.window
    k, abc = from_z(window, z)
    p, R = goals(prob, k, abc)
    q = follow_ik(robot, ik_config, p, R, q_warm)
    tour = _tour(prob, eps, k, abc, q, p)
    cost = tour_cost(prob, tour, smooth.pair_cost(prob))
    q_s, p_s, R_s = jax.lax.stop_gradient((q, p, R))
    exact_cost = tour_cost(prob, _tour(prob, eps, k, abc, q_s, p_s), exact.pair_cost(prob))
    valid = jnp.all(reached(robot, ik_config, q_s, p_s, R_s, prob.collision) | _padding(prob, k))
    return cost, (q_s, jax.lax.stop_gradient(exact_cost), valid)


@functools.partial(_aot.jit, static_argnames=("robot", "ik_config", "smooth", "exact", "steps"))
def _polish_chunk(robot, ik_config, smooth, exact, steps: int, prob, eps, carry: _Carry, learning_rate):
    """``steps`` adam steps of ``learning_rate`` (scalar array, z units) on every restart at once."""
    opt = _optimizer(learning_rate)
    window = prob.tasks.window

    def total(z, q_warm):
        costs, aux = jax.vmap(
            lambda zr, qr: _one_cost(robot, ik_config, smooth, exact, prob, eps, zr, qr))(z, q_warm)
        return jnp.sum(costs), aux

    def step(c: _Carry, _):
        (_, (q, exact_cost, valid)), g = jax.value_and_grad(total, has_aux=True)(c.z, c.q)
        better = valid & (exact_cost < c.best_cost)
        best_cost = jnp.where(better, exact_cost, c.best_cost)
        best_z = jnp.where(better[:, None, None], c.z, c.best_z)
        best_q = jnp.where(better[:, None, None], q, c.best_q)
        g = jnp.where(jnp.isfinite(g), g, jnp.zeros_like(g))
        with jax.numpy_dtype_promotion("standard"):  # optax mixes int32 step counts with floats
            upd, opt_state = opt.update(g, c.opt, c.z)
        z = project(window, optax.apply_updates(c.z, upd))
        # a restart whose IK lost the goal restarts its warm start from its best iterate
        has_best = jnp.isfinite(best_cost)[:, None, None]
        q_next = jnp.where(valid[:, None, None], q, jnp.where(has_best, best_q, q))
        return _Carry(z, q_next, opt_state, best_cost, best_z, best_q), None

    carry, _ = jax.lax.scan(step, carry, None, length=steps)
    return carry


def _noise(settings: PolishSettings, n: int, n_real: int) -> np.ndarray:
    """``(R, n, 4)`` perturbation of the restarts in ``z`` units: zero for restart 0 and for
    the padded tasks past ``n_real`` (so the draws do not depend on the padding)."""
    R = settings.restarts
    rng = np.random.default_rng(settings.seed)
    noise = np.zeros((R, n, 4))
    noise[1:, :n_real, 0] = rng.normal(0.0, settings.sigma_k, (R - 1, n_real))
    noise[1:, :n_real, 1:] = rng.normal(0.0, settings.sigma_z, (R - 1, n_real, 3))
    return noise


@_aot.jit
def _start_carry(window, k, abc, q0, noise) -> _Carry:
    """The first carry: restart 0 the input ``z`` of ``k (n,)``, ``abc (n, 3)``, restarts
    1.. perturbed by ``noise (R, n, 4)`` and projected, every one warm-started at ``q0
    (n, 6)``, the optax state initialised.  One kernel: as eager jnp ops these were a
    dozen small compilations (or cache loads) per process."""
    z0 = to_z(window, k, abc)
    z = project(window, z0[None] + noise.astype(z0.dtype))
    q = jnp.broadcast_to(q0, (noise.shape[0],) + q0.shape)
    with jax.numpy_dtype_promotion("standard"):
        opt_state = _optimizer(1.0).init(z)  # the state's layout is the same for every step size
    return _Carry(z, q, opt_state, jnp.full((noise.shape[0],), jnp.inf, k.dtype), z, q)


@functools.partial(_aot.jit, static_argnames=("robot", "ik_config"))
def _finish(robot, ik_config, prob, eps, z, q):
    """The polished tour of ``z (n, 4)``, ``q (n, 6)`` as :class:`EntryPoints`: goals from the
    fused kernel (what the rest of jaxseq evaluates), branches refined from the input's,
    validity re-checked."""
    from ._configuration import probe_goal

    window = prob.tasks.window
    k, abc = from_z(window, z)
    n = k.shape[0]
    # z * scale can round one ulp past a window end: clip exactly (the IK check below decides)
    abc = jnp.clip(abc, window[..., 0], window[..., 1])
    k = k - jnp.floor(k)
    p, R = probe_goal(prob, jnp.arange(n, dtype=jnp.int32), k, abc)
    base = _ik.ik_refine(robot, p, R, eps.branches, eps.branch_valid, base_config(ik_config))
    ok = jnp.all(reached(robot, ik_config, q, p, R, prob.collision) | _padding(prob, k))
    return EntryPoints(k, abc, q, p, base.q, base.valid), ok


def polish(robot, prob: ProblemArrays, eps: EntryPoints, objective: Objective, ik_config: _ik.IKConfig,
           settings: PolishSettings = PolishSettings(), return_info: bool = False):
    """Gradient polish of ``eps`` (module docstring); never worse under ``objective.exact()``.

    Args:
      robot: :class:`jaxseq.Robot` (static).
      prob, eps: the problem and a valid tour ``(n, ...)`` in tour order.
      objective: the minimised objective; its exact form decides acceptance, its smooth
        form at ``settings.temperature`` drives the gradient.
      ik_config: IK acceptance (``tol_pos`` m, ``tol_rot`` rad) and ``refine_iters``.
      settings: :class:`PolishSettings`.

    Returns:
      :class:`EntryPoints` (the input itself when nothing better and valid was found),
      or ``(eps, PolishInfo)`` with ``return_info``.
    """
    settings = settings.check()
    t0 = time.perf_counter()
    exact = objective.exact()
    smooth = objective.smooth(settings.temperature)
    eps_in, n = eps, int(eps.k.shape[0])
    # the kernels run on the task count rounded up to a bucket, so one compilation serves every
    # instance of the bucket: padded tasks weigh zero, so their gradient is zero and they never
    # move, and the tour costs are exactly the unpadded ones (jaxseq._entry_points.ordered_sum)
    prob, eps = pad_to_bucket(prob, eps)
    window = prob.tasks.window
    cost_in = float(tour_objective(exact, prob, eps))
    # of the settings only the temperature (in `smooth`) and steps_per_check shape the compiled
    # kernels: the learning rate is an argument, and the rest is the host loop's
    lr = jnp.asarray(settings.learning_rate, eps.k.dtype)
    carry = _start_carry(window, eps.k, eps.abc, eps.q, _noise(settings, int(eps.k.shape[0]), n).astype(eps.k.dtype))
    steps, best_prev = 0, np.inf
    chunk_s = []  # wall of every chunk: the first one's excess over the second is compilation
    n_compiled = compilations()
    while steps < settings.max_steps:
        tc = time.perf_counter()
        carry = jax.block_until_ready(_polish_chunk(robot, ik_config, smooth, exact, settings.steps_per_check, prob,
                                                    eps, carry, lr))
        chunk_s.append(time.perf_counter() - tc)
        if len(chunk_s) == 1:
            compiled = compilations() > n_compiled  # the first chunk compiled (or loaded) its kernel
        steps += settings.steps_per_check
        best = float(np.min(np.asarray(carry.best_cost)))
        if np.isfinite(best_prev) and best_prev - best <= settings.stall_rtol * abs(best_prev):
            break
        best_prev = min(best_prev, best)
    out, info = eps_in, PolishInfo(False, cost_in, cost_in, -1, steps, 0.0)
    costs, best_z, best_q = jax.device_get((carry.best_cost, carry.best_z, carry.best_q))
    for r in np.argsort(costs):
        if not np.isfinite(costs[r]) or not costs[r] < cost_in:
            break
        cand, ok = _finish(robot, ik_config, prob, eps, best_z[r], best_q[r])
        cost = float(tour_objective(exact, prob, cand))
        if bool(ok) and cost < cost_in:  # the fused kernel's goal agrees: accept
            out, info = with_rows(cand, n), PolishInfo(True, cost_in, cost, int(r), steps, 0.0)
            break
    compile_s = compile_excess(chunk_s[0], chunk_s[1] if len(chunk_s) > 1 else 0.0, compiled)
    info = info._replace(wall_s=time.perf_counter() - t0 - compile_s, compile_s=compile_s)
    return (out, info) if return_info else out
