"""Forward kinematics and the geometric Jacobian of the flange site.

Two backends behind :func:`fk`:

* ``"mjx"`` calls ``mjx.kinematics`` on the robot's ``mjx.Model``: the reference,
  ~0.15-0.5 ms per pose on a 2-core CPU.
* ``"chain"`` is a serial-chain kernel compiled from the same model's fields
  (:class:`jaxseq._robot.Chain`).  It is written as scalar, element-wise arithmetic
  over the batch: the 3x3 products are unrolled at trace time with the model's
  constant zeros and ones folded away, so XLA sees one fused element-wise loop
  instead of tiny batched ``dot``s, which are ~0.5-1 us per element on XLA:CPU
  (DESIGN.md section 3).

Shapes: ``q`` is ``(*batch, 6)`` in rad; positions are ``(*batch, 3)`` in m in the
robot base (world) frame; rotations ``(*batch, 3, 3)`` map flange to world;
the Jacobian is ``(*batch, 6, 6)``, rows ``[linear; angular]`` in the world frame,
columns A1..A6, the layout of ``mujoco.mj_jacSite``'s ``jacp``/``jacr``.
"""

from __future__ import annotations

import functools
from typing import Union

import jax
import jax.numpy as jnp
import numpy as np
from . import _aot
from ._robot import Chain, Robot, mjx_module

Term = Union[float, jax.Array]  # a trace-time constant or a (B,) array


# Trace-time algebra on scalar terms: a Python float 0.0 / 1.0 is an exact constant,
# so products with it cost nothing in the compiled kernel.
def _mul(x: Term, y: Term) -> Term:
    if isinstance(x, float) and isinstance(y, float):
        return x * y
    if isinstance(x, float):
        x, y = y, x
    if isinstance(y, float):
        if y == 0.0:
            return 0.0
        if y == 1.0:
            return x
        if y == -1.0:
            return -x
    return x * y


def _sum(*terms: Term) -> Term:
    const = 0.0
    arrays = []
    for t in terms:
        if isinstance(t, float):
            const += t
        else:
            arrays.append(t)
    if not arrays:
        return const
    out = arrays[0]
    for a in arrays[1:]:
        out = out + a
    return out + const if const != 0.0 else out


def _matmul(A, B):
    """3x3 @ 3x3 on nested lists of terms."""
    return [[_sum(*(_mul(A[i][k], B[k][j]) for k in range(3))) for j in range(3)] for i in range(3)]


def _matvec(A, v):
    return [_sum(*(_mul(A[i][k], v[k]) for k in range(3))) for i in range(3)]


def _const(x: np.ndarray):
    return x.tolist()  # nested Python floats


def _axis_rotation(axis: np.ndarray, c, s):
    """Rodrigues' rotation about a constant unit axis, from cos/sin terms."""
    k = axis.tolist()
    one_c = 1.0 - c
    K = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]]
    return [
        [_sum(_mul(c, float(i == j)), _mul(s, K[i][j]), _mul(one_c, k[i] * k[j])) for j in range(3)]
        for i in range(3)
    ]


def _chain_frames(chain: Chain, q_cols):
    """World frames of every link (after its joint) and of the site.

    ``q_cols``: six ``(B,)`` arrays.  Returns ``(links, (R_site, p_site))`` with
    ``links[i] = (R_world_link, p_world_link, z_world_axis, p_world_anchor)``.
    """
    R = _const(np.eye(3))
    p = [0.0, 0.0, 0.0]
    links = []
    for link, qi in zip(chain.links, q_cols):
        p = _sum_vec(p, _matvec(R, _const(link.p_parent_body)))
        R = _matmul(R, _const(link.R_parent_body))
        # world position of the hinge anchor; for the KR30 model the anchor is 0
        p_anchor = _sum_vec(p, _matvec(R, _const(link.anchor)))
        z = _matvec(R, _const(link.axis))
        Rj = _axis_rotation(link.axis, jnp.cos(qi), jnp.sin(qi))
        # rotation about the anchor: p' = p_anchor + R Rj (-anchor)
        p = _sum_vec(p_anchor, _matvec(_matmul(R, Rj), _const(-link.anchor)))
        R = _matmul(R, Rj)
        links.append((R, p, z, p_anchor))
    p_site = _sum_vec(p, _matvec(R, _const(chain.p_body_site)))
    R_site = _matmul(R, _const(chain.R_body_site))
    return links, (R_site, p_site)


def _sum_vec(a, b):
    return [_sum(x, y) for x, y in zip(a, b)]


def _neg(x: Term) -> Term:
    return -x


def _cross(a, b):
    return [
        _sum(_mul(a[1], b[2]), _neg(_mul(a[2], b[1]))),
        _sum(_mul(a[2], b[0]), _neg(_mul(a[0], b[2]))),
        _sum(_mul(a[0], b[1]), _neg(_mul(a[1], b[0]))),
    ]


def _as_array(t: Term, like: jax.Array) -> jax.Array:
    return jnp.full_like(like, t) if isinstance(t, float) else t


def fused_outputs(fn, cols):
    """Evaluate ``fn(cols) -> list of (B,) terms`` as ONE fused loop; return ``(n_out, B)``.

    XLA:CPU has no multi-output loop fusion, so returning many outputs of one
    element-wise expression makes it clone the whole expression into one fusion
    per output (12 clones of the FK chain ran at ~450 ns/pose against ~50 ns for
    one output).  A variadic ``reduce`` is the one op whose operands XLA emits
    together in a single loop, with shared sub-expressions computed once.  We
    reduce over a dummy axis of length 2 whose second slot is masked to zero; a
    length-1 axis would be simplified away.  The sum with 0 is exact.
    """
    B = cols[0].shape[0]
    dummy = [jnp.broadcast_to(c[:, None], (B, 2)) for c in cols]
    first = jax.lax.broadcasted_iota(jnp.int32, (B, 2), 1) == 0
    terms = [_as_array(t, dummy[0]) for t in fn(dummy)]
    zero = jnp.zeros((), cols[0].dtype)
    masked = [jnp.where(first, t, zero) for t in terms]
    out = jax.lax.reduce(masked, [zero] * len(masked), _add_lists, (1,))
    return jnp.stack(out)


def _add_lists(a, b):
    # module level, so eager calls of fused_outputs hit JAX's cache instead of recompiling
    return [x + y for x, y in zip(a, b)]


def _flat(q: jax.Array):
    batch = q.shape[:-1]
    qf = q.reshape(-1, q.shape[-1])
    return batch, [qf[:, i] for i in range(qf.shape[-1])]


def _fk_terms(chain: Chain, cols):
    _, (R, p) = _chain_frames(chain, cols)
    return [*p, *R[0], *R[1], *R[2]]


def _fk_jac_terms(chain: Chain, cols):
    links, (R, p) = _chain_frames(chain, cols)
    J = [[None] * 6 for _ in range(6)]
    for c, (_, _, z, p_anchor) in enumerate(links):
        # revolute joint: linear column z x (p_site - p_anchor), angular column z
        r = [_sum(a, _neg(b)) for a, b in zip(p, p_anchor)]
        jv = _cross(z, r)
        for row in range(3):
            J[row][c] = jv[row]
            J[3 + row][c] = z[row]
    return [*p, *R[0], *R[1], *R[2], *(t for row in J for t in row)]


def _chain_fk(chain: Chain, q: jax.Array):
    batch, cols = _flat(q)
    out = fused_outputs(lambda c: _fk_terms(chain, c), cols).T
    return out[:, :3].reshape(*batch, 3), out[:, 3:].reshape(*batch, 3, 3)


def _chain_fk_jac(chain: Chain, q: jax.Array):
    batch, cols = _flat(q)
    out = fused_outputs(lambda c: _fk_jac_terms(chain, c), cols).T
    return (
        out[:, :3].reshape(*batch, 3),
        out[:, 3:12].reshape(*batch, 3, 3),
        out[:, 12:].reshape(*batch, 6, 6),
    )


def _mjx_kinematics(robot: Robot, q: jax.Array, with_jacobian: bool):
    """The reference: ``mjx.kinematics`` (and ``mjx.com_pos`` + ``mjx.jac``) per pose, vmapped."""
    batch = q.shape[:-1]
    qf = q.reshape(-1, q.shape[-1])
    mjx = mjx_module()
    model = robot.mjx_model
    data0 = mjx.make_data(model)
    site, body = robot.site_id, int(robot.mj_model.site_bodyid[robot.site_id])

    def one(qi):
        d = mjx.kinematics(model, data0.replace(qpos=qi.astype(data0.qpos.dtype)))
        p, R = d.site_xpos[site], d.site_xmat[site].reshape(3, 3)
        if not with_jacobian:
            return p, R
        d = mjx.com_pos(model, d)
        jacp, jacr = mjx.jac(model, d, p, body)  # (nv, 3) each
        return p, R, jnp.concatenate([jacp.T, jacr.T], axis=0)

    # MJX relies on standard promotion (``bool * 1`` in mjx.jac); tests run strict.
    with jax.numpy_dtype_promotion("standard"):
        out = jax.vmap(one)(qf)
    shapes = [(3,), (3, 3), (6, 6)]
    return tuple(o.reshape(*batch, *s).astype(q.dtype) for o, s in zip(out, shapes))


@functools.partial(_aot.jit, static_argnames=("robot", "backend"))
def fk(robot: Robot, q: jax.Array, backend: str = "chain"):
    """Flange pose ``(p (*batch, 3) m, R (*batch, 3, 3))`` for joints ``q (*batch, 6)`` rad."""
    if backend == "chain":
        return _chain_fk(robot.chain, q)
    if backend == "mjx":
        return _mjx_kinematics(robot, q, with_jacobian=False)
    raise ValueError(f"fk backend: expected 'chain' or 'mjx', got {backend!r}")


@functools.partial(_aot.jit, static_argnames=("robot", "backend"))
def fk_jacobian(robot: Robot, q: jax.Array, backend: str = "chain"):
    """Flange pose and its geometric Jacobian ``J (*batch, 6, 6)``.

    ``chain``: analytic columns ``[z_i x (p - p_i); z_i]`` from the fused kernel.
    ``mjx``: ``mjx.kinematics`` + ``mjx.com_pos`` + ``mjx.jac``, the reference.
    """
    if backend == "chain":
        return _chain_fk_jac(robot.chain, q)
    if backend == "mjx":
        return _mjx_kinematics(robot, q, with_jacobian=True)
    raise ValueError(f"fk_jacobian backend: expected 'chain' or 'mjx', got {backend!r}")
