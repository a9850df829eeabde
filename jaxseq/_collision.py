"""Clearance of the robot's collision geometry: an element-wise JAX distance kernel.

The geometry is read from a MuJoCo model (:func:`collision_model`): every capsule
on a moving body of the serial chain is a robot geom; every geom on the world
body is static, either part of the robot's base (``base_geoms``, by name) or the
environment (boxes, capsules, spheres, cylinders).

Checked pairs (the rule, stated once):

* robot vs environment: every robot capsule against every environment geom;
* robot vs base: every robot capsule on link ``i >= 2`` against every base geom
  (link 1 stands on the base, a parent-child pair);
* self-collision: capsules on different links, minus what MuJoCo would exclude:
  parent and child bodies (MuJoCo's default ``filterparent``), bodies with the same
  weld body, incompatible ``contype``/``conaffinity``, and ``<contact><exclude>``
  pairs.  The shipped model lists its built-in overlaps (every parent-child pair and
  the wrist's forearm/flange pair) as excludes (``scripts/make_model.py``), so the
  rule is read from the model, not guessed from ``q = 0``.

Distances (m, negative when penetrating):

* capsule-capsule: exact segment-segment closest points (clamped parameters,
  Ericson's scheme) minus both radii;
* capsule-sphere: exact point-segment distance minus both radii;
* capsule-box: exact and loop-free (:func:`_segment_box`: the squared distance along the
  segment is piecewise quadratic between six breakpoints), minus the capsule radius; a
  segment entering the box gets distance 0, i.e. minus the radius: negative, not the depth;
* capsule-cylinder: the minimum over the segment of the static
  geom's signed distance function, minus the capsule radius.  That function is
  convex along the segment, so a golden-section search with ``_GOLDEN_STEPS``
  steps brackets its minimiser; we return the best value found minus
  ``L * bracket width`` (``L`` = segment length bounds the slope), a lower bound
  that is within 2 * L * 0.618^34 (~2e-7 m) of the exact distance outside the geom.
  Penetration values differ from MuJoCo's contact depths: compare distances only where
  both are positive, verdicts everywhere.

Two ways in.  :func:`collision_model` reads every world geom of an MJCF as a static
(closed-over) geom: the robot's base, or a scene written into the model.  The instance's
environment instead is TRACED (:class:`EnvArrays` in :class:`CollisionArrays`, a field of
``ProblemArrays``: boxes and cylinders in fixed, padded slots, padding inactive), so
problems with different cells stack along a leading axis and share one compilation;
:func:`robot_clearance` combines both (robot capsules stay static from the model).

Everything is element-wise arithmetic on top of :func:`jaxseq._kinematics._chain_frames`:
the capsule ends are ONE fused loop (:func:`jaxseq._kinematics.fused_outputs`), the static
pairs of :func:`robot_clearance` another, on lists of ``(B,)`` arrays; the self pairs are
one expression over a ``(S, B)`` pair axis (:func:`_self_distances`), so a kernel traces
and compiles one segment-segment distance, not 24.  It is traceable under ``jit`` and
``vmap``; the model is static data closed over by the caller.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ._buckets import device_array
from ._kinematics import _chain_frames, _flat, _matvec, _mul, _sum, fused_outputs
from ._robot import Chain

DEFAULT_BASE_GEOMS = ("base",)  # the base box written by scripts/make_model.py
# bracket 0.618^34 ~ 8e-8 of the segment (<= 1.25 m here): error <= 2e-7 m, under the 1e-6 m tolerance
_GOLDEN_STEPS = 34
_PARALLEL = 1e-12  # |d1 x d2|^2 / (|d1|^2 |d2|^2) below this: segments treated as parallel
_TINY = 1e-300  # keeps sqrt's argument positive; the distance it adds is < 1e-150 m

_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_STATIC_TYPES = {_CAPSULE: "capsule", _SPHERE: "sphere", _BOX: "box", _CYLINDER: "cylinder"}


class CollisionError(ValueError):
    """The model's collision geometry is not supported by the kernel."""


class RobotCapsule(NamedTuple):
    geom: int  # MuJoCo geom id
    link: int  # chain link index 0..5 (A1..A6)
    a_link: np.ndarray  # (3,) segment end points in the link frame, m
    b_link: np.ndarray  # (3,)
    radius: float


class StaticGeom(NamedTuple):
    geom: int
    kind: str  # "capsule" | "sphere" | "box" | "cylinder"
    R_world_geom: np.ndarray  # (3, 3)
    p_world_geom: np.ndarray  # (3,)
    size: np.ndarray  # MuJoCo geom_size: radius[, half-length] or box half-sizes
    is_base: bool


class Pair(NamedTuple):
    capsule: int  # index into CollisionModel.capsules
    other: int  # index into capsules (self="self") or statics
    kind: str  # "self" | "static"


@dataclasses.dataclass(frozen=True, eq=False)
class CollisionModel:
    """Robot capsules, static geoms and the checked pairs.  Hashes by identity."""

    capsules: tuple[RobotCapsule, ...]
    statics: tuple[StaticGeom, ...]
    pairs: tuple[Pair, ...]

    def pair_geoms(self) -> list[tuple[int, int]]:
        """MuJoCo geom ids ``(g1, g2)`` of every checked pair, in kernel order."""
        out = []
        for p in self.pairs:
            g1 = self.capsules[p.capsule].geom
            g2 = self.capsules[p.other].geom if p.kind == "self" else self.statics[p.other].geom
            out.append((g1, g2))
        return out


def _chain_bodies(m: mujoco.MjModel, site_id: int) -> list[int]:
    """Body ids carrying the chain's hinges, base to flange (same walk as _robot)."""
    bodies = []
    b = int(m.site_bodyid[site_id])
    while b != 0:
        if m.body_jntnum[b] > 0:
            bodies.append(b)
        b = int(m.body_parentid[b])
    return bodies[::-1]


def _geom_name(m: mujoco.MjModel, g: int) -> str:
    return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"#{g}"


def _chain_links(m: mujoco.MjModel, chain: Chain, site: str) -> dict:
    """``{weld body id: chain link index}`` of the hinge bodies from the base to ``site``."""
    try:
        site_id = m.site(site).id
    except KeyError:
        raise CollisionError(f"collision model: no site named '{site}'") from None
    bodies = _chain_bodies(m, site_id)
    if len(bodies) != len(chain.links):
        raise CollisionError(f"collision model: {len(bodies)} hinge bodies, chain has {len(chain.links)}")
    return {b: i for i, b in enumerate(bodies)}


def _base_ids(m: mujoco.MjModel, base_geoms: Sequence[str]) -> set:
    names = {_geom_name(m, g): g for g in range(m.ngeom)}
    for n in base_geoms:
        if n not in names or m.geom_bodyid[names[n]] != 0:
            raise CollisionError(f"collision model: base geom '{n}' is not a geom of the world body")
    return {names[n] for n in base_geoms}


def _read_geoms(m: mujoco.MjModel, link_of_body: dict, base_ids: set) -> tuple[list, list]:
    """The model's colliding geoms at ``q = 0``: robot capsules in their link frames and
    world geoms in the world frame (``CollisionError`` for an unsupported one)."""
    d = mujoco.MjData(m)
    d.qpos[:] = 0.0
    mujoco.mj_kinematics(m, d)
    capsules, statics = [], []
    for g in range(m.ngeom):
        if m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0:
            continue
        name = _geom_name(m, g)
        weld = int(m.body_weldid[m.geom_bodyid[g]])
        R_wg = d.geom_xmat[g].reshape(3, 3).copy()
        p_wg = d.geom_xpos[g].copy()
        gtype = int(m.geom_type[g])
        if weld == 0:
            if gtype not in _STATIC_TYPES:
                raise CollisionError(f"collision model: world geom '{name}' has unsupported type {gtype}")
            kind = _STATIC_TYPES[gtype]
            statics.append(StaticGeom(g, kind, R_wg, p_wg, m.geom_size[g].copy(), g in base_ids))
            continue
        if weld not in link_of_body:
            raise CollisionError(f"collision model: geom '{name}' is on a body outside the flange chain")
        if gtype != _CAPSULE:
            raise CollisionError(f"collision model: robot geom '{name}' must be a capsule")
        R_wb = d.xmat[weld].reshape(3, 3)
        R_bg = R_wb.T @ R_wg
        p_bg = R_wb.T @ (p_wg - d.xpos[weld])
        half = float(m.geom_size[g, 1])
        a, b = p_bg - half * R_bg[:, 2], p_bg + half * R_bg[:, 2]
        capsules.append(RobotCapsule(g, link_of_body[weld], a, b, float(m.geom_size[g, 0])))
    return capsules, statics


def _mujoco_filter(m: mujoco.MjModel):
    """``filtered(g1, g2)``: MuJoCo's own contact filter would skip the geom pair (contype /
    conaffinity, same weld body, parent and child, an ``<exclude>``)."""
    excluded = {int(x) for x in m.exclude_signature}  # (body1 << 16) + body2, body1 < body2
    filter_parent = not (m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)

    def filtered(g1, g2):
        compatible = (m.geom_contype[g1] & m.geom_conaffinity[g2]) or (
            m.geom_contype[g2] & m.geom_conaffinity[g1]
        )
        b1, b2 = int(m.body_weldid[m.geom_bodyid[g1]]), int(m.body_weldid[m.geom_bodyid[g2]])
        same_weld = b1 == b2
        # MuJoCo's parent filter skips world-body parents (link 1 on the base is our rule)
        parent = filter_parent and 0 not in (b1, b2) and (
            m.body_parentid[b1] == b2 or m.body_parentid[b2] == b1)
        return (not compatible) or same_weld or parent or ((min(b1, b2) << 16) + max(b1, b2)) in excluded

    return filtered


def _pairs(capsules: list, statics: list, filtered) -> list:
    """Every checked pair: capsule x world geom (link 1 not against the base), then capsule
    x capsule on different links, each unless MuJoCo's filter skips it."""
    pairs = []
    for i, c in enumerate(capsules):
        for j, s in enumerate(statics):
            if (s.is_base and c.link == 0) or filtered(c.geom, s.geom):
                continue
            pairs.append(Pair(i, j, "static"))
    for i, c1 in enumerate(capsules):
        for j in range(i + 1, len(capsules)):
            c2 = capsules[j]
            if c1.link == c2.link or filtered(c1.geom, c2.geom):
                continue
            pairs.append(Pair(min(i, j), max(i, j), "self"))
    return pairs


def collision_model(
    mj_model: mujoco.MjModel,
    chain: Chain,
    *,
    site: str = "flange",
    base_geoms: Sequence[str] = DEFAULT_BASE_GEOMS,
) -> CollisionModel:
    """Read the collision geometry of ``mj_model`` (the robot, optionally with a scene).

    Geoms with ``contype == conaffinity == 0`` (visual only) are ignored.  Robot
    geoms must be capsules on the chain's bodies; world geoms must be capsules,
    spheres, boxes or cylinders.  ``base_geoms`` names the world geoms that are
    the robot's own base (not checked against link 1).
    """
    m = mj_model
    link_of_body = _chain_links(m, chain, site)
    capsules, statics = _read_geoms(m, link_of_body, _base_ids(m, base_geoms))
    pairs = _pairs(capsules, statics, _mujoco_filter(m))
    if not pairs:
        raise CollisionError("collision model: no geom pairs to check")
    return CollisionModel(tuple(capsules), tuple(statics), tuple(pairs))


# ---------------------------------------------------------------- scalar geometry


def _sub(a, b):
    return [_sum(x, -y) for x, y in zip(a, b)]


def _dot(a, b):
    return _sum(*(_mul(x, y) for x, y in zip(a, b)))


def _sqrt(x):
    return jnp.sqrt(jnp.maximum(x, _TINY))


def _clip01(x):
    return jnp.clip(x, 0.0, 1.0)


def _segment_segment(p1, d1, p2, d2):
    """Distance between segments ``p1 + s d1`` and ``p2 + t d2``, ``s, t`` in [0, 1]."""
    a, e, b = _dot(d1, d1), _dot(d2, d2), _dot(d1, d2)
    r = _sub(p1, p2)
    c, f = _dot(d1, r), _dot(d2, r)
    denom = a * e - b * b
    parallel = denom <= _PARALLEL * a * e
    s = jnp.where(parallel, 0.0, _clip01((b * f - c * e) / jnp.where(parallel, 1.0, denom)))
    t = (b * s + f) / e
    s = jnp.where(t < 0.0, _clip01(-c / a), jnp.where(t > 1.0, _clip01((b - c) / a), s))
    t = _clip01(t)
    w = [_sum(ri, _mul(s, x), -_mul(t, y)) for ri, x, y in zip(r, d1, d2)]
    return _sqrt(_dot(w, w))


def _point_segment(x, p, dvec):
    a = _dot(dvec, dvec)
    t = _clip01(_dot(_sub(x, p), dvec) / a)
    w = [_sum(xi, -pi, -_mul(t, di)) for xi, pi, di in zip(x, p, dvec)]
    return _sqrt(_dot(w, w))


def _segment_box(p, dvec, half):
    """Exact distance from the segment ``p + t dvec``, ``t`` in [0, 1], to a box of
    ``half``-sizes at the origin (lists of three broadcastable arrays; no loop); 0 when
    the segment enters the box.

    ``f(t) = sum_i max(|p_i + t d_i| - h_i, 0)^2`` is the squared distance of the point at
    ``t``: convex, and between its breakpoints (``p_i + t d_i = +-h_i``, clipped to [0, 1])
    a quadratic with a fixed active set.  Its slope ``g(t) = f'(t) / 2 = sum_i d_i (x_i -
    clip(x_i, -h_i, h_i))`` is non-decreasing, so the minimiser lies between the largest
    breakpoint (or 0) with ``g <= 0`` and the smallest (or 1) with ``g > 0``: no breakpoint
    lies between those two, and on that one interval the closed-form minimiser of the
    quadratic is exact.  No sort is needed: six slope evaluations and one solve.
    """
    zero = jnp.zeros_like(p[0] + dvec[0] + half[0])

    def slope(t):
        return sum(di * ((pi + t * di) - jnp.clip(pi + t * di, -h, h)) for pi, di, h in zip(p, dvec, half))

    lo, hi = zero, zero + 1.0  # g(0) > 0: every breakpoint lowers hi to 0; g(1) <= 0: hi stays 1
    for pi, di, h in zip(p, dvec, half):
        flat = jnp.abs(di) < _PARALLEL
        safe = jnp.where(flat, 1.0, di)
        for sgn in (-1.0, 1.0):
            b = jnp.where(flat, 0.0, jnp.clip((sgn * h - pi) / safe, 0.0, 1.0))
            down = slope(b) <= 0.0
            lo = jnp.where(down, jnp.maximum(lo, b), lo)
            hi = jnp.where(down, hi, jnp.minimum(hi, b))
    hi = jnp.maximum(hi, lo)  # rounding can break the slope's monotonicity by an ulp
    mid = 0.5 * (lo + hi)
    num, den, terms = 0.0, 0.0, []
    for pi, di, h in zip(p, dvec, half):
        x = pi + mid * di
        c = jnp.where(x > h, h, -h)
        w = (jnp.abs(x) > h).astype(x.dtype)  # this axis is outside its slab on the interval
        num = num + w * di * (pi - c)
        den = den + w * di * di
        terms.append((w, pi - c, di))
    t = jnp.clip(-num / jnp.where(den > 0.0, den, 1.0), lo, hi)
    return _sqrt(sum(w * (o + t * di) ** 2 for w, o, di in terms))


def _sdf_cylinder(x, radius, half):
    dr = _sqrt(x[0] * x[0] + x[1] * x[1]) - radius
    dz = jnp.abs(x[2]) - half
    outside = _sqrt(jnp.maximum(dr, 0.0) ** 2 + jnp.maximum(dz, 0.0) ** 2)
    return outside + jnp.minimum(jnp.maximum(dr, dz), 0.0)


_INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0


def _segment_sdf_min(sdf, p, dvec, steps: int = _GOLDEN_STEPS):
    """Lower bound of ``min_t sdf(p + t dvec)``, ``t`` in [0, 1], for a convex ``sdf``.

    ``p``, ``dvec``: three ``(P, B)`` arrays (P pairs of one geom kind).  Golden-section
    search in a ``fori_loop``: unrolled, its dependent steps per pair made XLA's
    compile time explode.  The result is the best sample minus ``|dvec| * width`` of
    the final bracket (the sdf is 1-Lipschitz, so ``t -> sdf`` is ``|dvec|``-Lipschitz
    and the true minimum lies in the bracket).
    """
    at = lambda t: sdf([pi + t * di for pi, di in zip(p, dvec)])
    lo, hi = jnp.zeros_like(p[0]), jnp.ones_like(p[0])
    x1, x2 = hi - _INV_PHI, lo + _INV_PHI

    def step(_, s):
        lo, hi, x1, f1, x2, f2 = s
        left = f1 < f2  # minimiser in [lo, x2]
        lo, hi = jnp.where(left, lo, x1), jnp.where(left, x2, hi)
        xn = jnp.where(left, hi - _INV_PHI * (hi - lo), lo + _INV_PHI * (hi - lo))
        fn = at(xn)
        return (
            lo,
            hi,
            jnp.where(left, xn, x2),
            jnp.where(left, fn, f2),
            jnp.where(left, x1, xn),
            jnp.where(left, f1, fn),
        )

    lo, hi, x1, f1, x2, f2 = jax.lax.fori_loop(0, steps, step, (lo, hi, x1, at(x1), x2, at(x2)))
    best = jnp.minimum(jnp.minimum(f1, f2), jnp.minimum(at(lo), at(hi)))
    length = _sqrt(sum(di * di for di in dvec))
    return best - length * (hi - lo)


# ---------------------------------------------------------------- kernel


def _capsule_end_terms(model: CollisionModel, chain: Chain, cols):
    """World end point ``a`` and direction ``b - a`` of every robot capsule: 6 terms each."""
    links, _ = _chain_frames(chain, cols)
    out = []
    for c in model.capsules:
        R, p, _, _ = links[c.link]
        out += [_sum(pi, x) for pi, x in zip(p, _matvec(R, c.a_link.tolist()))]
        out += _matvec(R, (c.b_link - c.a_link).tolist())
    return out


def _capsule_ends(model: CollisionModel, chain: Chain, cols) -> jax.Array:
    """``(C, 6, B)``: :func:`_capsule_end_terms` of ``cols`` (six ``(B,)`` arrays).

    Stage 1, one fused FK loop.  A separate stage because XLA will not fuse a divide or sqrt
    into several consumers: in one expression each of the ~70 divide/sqrt fusions of the pair
    distances recomputed the whole FK chain (327 cosines, 5 us/config)."""
    e = fused_outputs(lambda c: _capsule_end_terms(model, chain, c), cols)
    return e.reshape(len(model.capsules), 6, e.shape[-1])  # (C, 6, B)


def _self_distances(model: CollisionModel, ends: jax.Array) -> jax.Array:
    """``(S, B)`` m: the surface distance of every self pair, in ``model.pairs`` order, from
    ``ends (C, 6, B)`` (:func:`_capsule_ends`).

    One element-wise expression over a pair axis: unrolled pair by pair, the 24 self pairs
    of the KR 30 were ~1,900 of the ~10,000 equations of a rubber-band kernel, traced,
    lowered and compiled again in every kernel that checks collisions.  The capsule ends
    come materialised from the FK stage, so splitting this into several fusions recomputes
    nothing."""
    pairs = [model.pairs[i] for i in _self_index(model)]
    first = np.array([p.capsule for p in pairs], np.int64)
    second = np.array([p.other for p in pairs], np.int64)
    radii = np.array([model.capsules[p.capsule].radius + model.capsules[p.other].radius for p in pairs],
                     ends.dtype)[:, None]
    one, two = ends[first], ends[second]  # (S, 6, B): a, b - a of each pair's capsules
    rows = lambda e, lo: [e[:, lo + t] for t in range(3)]
    return _segment_segment(rows(one, 0), rows(one, 3), rows(two, 0), rows(two, 3)) - radii


def _pair_terms(model: CollisionModel, ends):
    """``(analytic, sdf)`` of the static pairs (self pairs: :func:`_self_distances`): one
    distance term per capsule/sphere pair, and for every box/cylinder pair the capsule segment
    in the geom frame (six terms ``a, b - a``).  ``ends[i]``: six terms of capsule ``i``."""
    ends = [(list(e[:3]), list(e[3:])) for e in ends]
    analytic, sdf = [], []
    for pair in model.pairs:
        if pair.kind == "self":
            continue
        c = model.capsules[pair.capsule]
        a, dvec = ends[pair.capsule]
        s = model.statics[pair.other]
        if s.kind == "sphere":
            dist = _point_segment(s.p_world_geom.tolist(), a, dvec) - float(s.size[0])
            analytic.append(dist - c.radius)
        elif s.kind == "capsule":
            half = float(s.size[1])
            z = s.R_world_geom[:, 2]
            p2 = (s.p_world_geom - half * z).tolist()
            dist = _segment_segment(a, dvec, p2, (2.0 * half * z).tolist()) - float(s.size[0])
            analytic.append(dist - c.radius)
        else:
            # segment into the geom frame: x_geom = R^T (x_world - p)
            RT = s.R_world_geom.T.tolist()
            sdf += _matvec(RT, [_sum(x, -float(y)) for x, y in zip(a, s.p_world_geom)])
            sdf += _matvec(RT, dvec)
    return analytic, sdf


def _sdf_pairs(model: CollisionModel):
    """Indices (into ``model.pairs``) of the box and of the cylinder pairs, and their sizes."""
    groups = {"box": [], "cylinder": []}
    k = 0
    for i, pair in enumerate(model.pairs):
        if pair.kind == "static" and model.statics[pair.other].kind in groups:
            static, capsule = model.statics[pair.other], model.capsules[pair.capsule]
            groups[static.kind].append((i, k, static.size, capsule.radius))
            k += 1
    return groups


def _sdf_distances(model: CollisionModel, seg: jax.Array):
    """``seg (6 * n_sdf, B)`` from :func:`_pair_terms` -> ``[(pair index, (B,) distance)]``."""
    seg = seg.reshape(-1, 6, seg.shape[-1])
    out = []
    for kind, members in _sdf_pairs(model).items():
        if not members:
            continue
        rows = np.array([k for _, k, _, _ in members])
        sizes = np.array([s for _, _, s, _ in members])  # (P, 3)
        radii = np.array([r for _, _, _, r in members])[:, None]
        x = seg[rows]  # (P, 6, B)
        p, dvec = [x[:, i] for i in range(3)], [x[:, 3 + i] for i in range(3)]
        if kind == "box":
            d = _segment_box(p, dvec, [sizes[:, i : i + 1] for i in range(3)]) - radii
        else:
            sdf = lambda y: _sdf_cylinder(y, sizes[:, 0:1], sizes[:, 1:2])
            d = _segment_sdf_min(sdf, p, dvec) - radii
        out += [(i, d[j]) for j, (i, _, _, _) in enumerate(members)]
    return out


def _self_index(model: CollisionModel):
    """Indices (into ``model.pairs``) of the self pairs: the rows of :func:`_self_distances`."""
    return [i for i, p in enumerate(model.pairs) if p.kind == "self"]


def _analytic_index(model: CollisionModel):
    """Indices of the capsule/sphere static pairs: the terms ``analytic`` of :func:`_pair_terms`."""
    sdf = {i for members in _sdf_pairs(model).values() for i, _, _, _ in members}
    return [i for i, p in enumerate(model.pairs) if p.kind == "static" and i not in sdf]


def _join(ends: jax.Array):
    """``ends (C, 6, B)`` as ``6 C`` rows of ``(B,)``, the operands of :func:`fused_outputs`."""
    return list(ends.reshape(-1, ends.shape[-1]))


def _split(cols):
    return [cols[6 * i : 6 * i + 6] for i in range(len(cols) // 6)]


# ---------------------------------------------------------------- traced environment

# Minimum padded geom counts of EnvArrays.  Every slot costs every robot capsule one
# distance in every Stage-3 probe (a box: 12 segment-segment distances, ~0.2 us; a
# cylinder: the golden-section loop, whose per-iteration cost dominates small batches),
# so by default a problem gets exactly its own geoms; a sweep that stacks problems passes
# its maximum counts (``box_slots``/``cylinder_slots``) so that all shapes agree.
ENV_BOX_SLOTS = 0
ENV_CYLINDER_SLOTS = 0
# Golden-section steps for environment cylinders: bracket 0.618^24 ~ 1e-5 of the segment
# (<= 1.25 m), a lower bound within 2.4e-5 m of the exact distance, inside the 1e-4 m band
# a margin verdict is tested to
ENV_GOLDEN_STEPS = 24


class EnvArrays(NamedTuple):
    """Environment geoms as traced arrays of fixed lengths ``Gb``, ``Gc`` (padding: inactive).

    Boxes and cylinders (axis along the geom frame's z) only: a mesh enters as its
    stand-in box (:func:`jaxseq._problem.mesh_stand_in`).
    """

    box_R: jax.Array  # (Gb, 3, 3) R_world_geom
    box_p: jax.Array  # (Gb, 3) m, p_world_geom
    box_half: jax.Array  # (Gb, 3) m, half-sizes
    box_active: jax.Array  # (Gb,) bool
    cyl_R: jax.Array  # (Gc, 3, 3)
    cyl_p: jax.Array  # (Gc, 3) m
    cyl_size: jax.Array  # (Gc, 2) m, radius and half-height
    cyl_active: jax.Array  # (Gc,) bool


class CollisionArrays(NamedTuple):
    """What the validity check reads from the traced problem (a field of ProblemArrays)."""

    env: EnvArrays
    margin: jax.Array  # () m: a configuration is valid when every checked pair is this far apart
    self_check: jax.Array  # () bool: count self-collision (the model's self pairs)


def env_arrays(geoms: Sequence[tuple], box_slots: int = ENV_BOX_SLOTS, cylinder_slots: int = ENV_CYLINDER_SLOTS,
               dtype=None) -> EnvArrays:
    """``geoms``: ``(kind, R_world_geom (3, 3), p_world_geom (3,), size)`` tuples, ``kind``
    ``"box"`` (size: half-sizes) or ``"cylinder"`` (size: radius, half-height), padded to
    at least ``box_slots`` / ``cylinder_slots`` entries (``dtype``: default JAX float)."""
    dtype = dtype or jnp.result_type(float)
    by = {"box": [], "cylinder": []}
    for g, (k, R_g, p_g, s_g) in enumerate(geoms):
        if k not in by:
            raise CollisionError(f"environment geom {g}: kind {k!r} (expected 'box' or 'cylinder')")
        by[k].append((R_g, p_g, np.asarray(s_g, np.float64)[: 3 if k == "box" else 2]))

    def pack(items, slots, n_size):
        G = max(slots, len(items))
        R, p, size, active = np.tile(np.eye(3), (G, 1, 1)), np.zeros((G, 3)), np.ones((G, n_size)), np.zeros(G, bool)
        for g, (R_g, p_g, s_g) in enumerate(items):
            R[g], p[g], size[g], active[g] = R_g, p_g, s_g, True
        # on the host (device_array): an eager jnp op compiles, or loads, a kernel per process
        return device_array(R, dtype), device_array(p, dtype), device_array(size, dtype), device_array(active)

    return EnvArrays(*pack(by["box"], box_slots, 3), *pack(by["cylinder"], cylinder_slots, 2))


def pad_env(env: EnvArrays, box_slots: int, cylinder_slots: int) -> EnvArrays:
    """``env`` with inactive slots appended up to ``box_slots`` / ``cylinder_slots``, so
    that problems with different environments stack along a batch axis."""
    def pad(R, p, size, active, slots):
        extra = slots - int(p.shape[0])
        if extra <= 0:
            return R, p, size, active
        return (jnp.concatenate([R, jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), (extra, 3, 3))]),
                jnp.concatenate([p, jnp.zeros((extra, 3), p.dtype)]),
                jnp.concatenate([size, jnp.ones((extra, size.shape[1]), size.dtype)]),
                jnp.concatenate([active, jnp.zeros(extra, bool)]))

    return EnvArrays(*pad(env.box_R, env.box_p, env.box_half, env.box_active, box_slots),
                     *pad(env.cyl_R, env.cyl_p, env.cyl_size, env.cyl_active, cylinder_slots))


@functools.lru_cache(maxsize=16)
def robot_collision_model(robot) -> CollisionModel:
    """The robot's own collision model (capsules, base, self pairs), cached per robot object."""
    return collision_model(robot.mj_model, robot.chain)


def _static_terms(model: CollisionModel, ends):
    """``[min over analytic static pairs, *sdf segment terms]`` (:func:`_pair_terms`)."""
    analytic, sdf = _pair_terms(model, ends)
    m_static = float("inf")
    for t in analytic:
        m_static = jnp.minimum(m_static, t)
    return [jnp.broadcast_to(m_static, ends[0][0].shape), *sdf]


def _env_clearance(model: CollisionModel, ends, env: EnvArrays):
    """Minimum over robot capsules x active environment geoms, ``(B,)`` m.

    Broadcast ``(C, G, B)`` element-wise per geom kind: each capsule segment into each
    geom's frame, then the exact box distance, or for cylinders the golden-section sdf
    search of the module docstring with ``ENV_GOLDEN_STEPS`` steps."""
    col = lambda t: ends[:, t, None, :]  # (C, 1, B)
    a, dvec = [col(t) for t in range(3)], [col(3 + t) for t in range(3)]
    radii = jnp.asarray([c.radius for c in model.capsules], env.box_p.dtype)[:, None, None]

    def kind_min(R, p, active, dist):
        if active.shape[0] == 0:  # no slots of this kind: nothing to compute
            return jnp.full(a[0].shape[-1:], jnp.inf, a[0].dtype)
        R, p = R[None, :, :, :, None], p[None, :, :, None]  # (1, G, 3, 3, 1), (1, G, 3, 1)
        rel = [a[j] - p[:, :, j] for j in range(3)]
        x = [sum(R[:, :, j, i] * rel[j] for j in range(3)) for i in range(3)]  # R^T (a - p)
        dx = [sum(R[:, :, j, i] * dvec[j] for j in range(3)) for i in range(3)]
        d = dist(x, dx) - radii
        return jnp.min(jnp.where(active[None, :, None], d, jnp.inf), axis=(0, 1))

    half = [env.box_half[None, :, i, None] for i in range(3)]
    m = kind_min(env.box_R, env.box_p, env.box_active, lambda x, dx: _segment_box(x, dx, half))
    r, h = env.cyl_size[None, :, 0, None], env.cyl_size[None, :, 1, None]
    cyl = lambda x, dx: _segment_sdf_min(lambda y: _sdf_cylinder(y, r, h), x, dx, ENV_GOLDEN_STEPS)
    return jnp.minimum(m, kind_min(env.cyl_R, env.cyl_p, env.cyl_active, cyl))


def robot_clearance(model: CollisionModel, chain: Chain, q: jax.Array, coll: CollisionArrays) -> jax.Array:
    """Minimum clearance ``(*batch,)`` m of ``q (*batch, 6)``: the robot's static pairs of
    ``model`` (self pairs only when ``coll.self_check``; base pairs too) and every robot
    capsule against the traced environment ``coll.env``.  ``model`` static, ``coll`` traced."""
    batch, cols = _flat(q)
    ends = _capsule_ends(model, chain, cols)
    out = fused_outputs(lambda e: _static_terms(model, _split(e)), _join(ends))
    m = out[0]
    for _, d in _sdf_distances(model, out[1:]):
        m = jnp.minimum(m, d)
    if _self_index(model):
        m = jnp.minimum(m, jnp.where(coll.self_check, jnp.min(_self_distances(model, ends), axis=0), jnp.inf))
    m = jnp.minimum(m, _env_clearance(model, ends, coll.env))
    return m.reshape(batch)


def robot_collision_free(robot, q: jax.Array, coll: CollisionArrays) -> jax.Array:
    """``(*batch,)`` bool: ``q (*batch, 6)`` keeps :func:`robot_clearance` ``>= coll.margin``."""
    return robot_clearance(robot_collision_model(robot), robot.chain, q, coll) >= coll.margin
