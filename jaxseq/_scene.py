"""The robot in its cell as a MuJoCo model, and clearances by MuJoCo's C distance code.

:func:`scene_xml` adds an instance's environment (:class:`jaxseq._problem.EnvGeom`:
boxes, cylinders, meshes by file) to the robot's MJCF as world geoms.  It serves the
report (:func:`min_clearances`, float64, independent of the JAX kernel: MuJoCo's own
geometry routines, real meshes instead of their stand-in boxes) and ``jaxseq render``.

Pairs checked by :func:`min_clearances` follow :mod:`jaxseq._collision`'s rule: robot
geoms against every environment geom; the robot's own pairs (self-collision between
non-adjacent links, links 2-6 against the base) as the robot-only model's
:func:`jaxseq._collision.collision_model` lists them, matched by geom name.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np

from ._collision import robot_collision_model
from ._problem import mjcf_geoms

DISTMAX = 10.0  # m: mj_geomDistance's search radius; clearances beyond it read as DISTMAX
ENV_PREFIX = "env_"  # scene geom names of the environment objects


def scene_xml(robot, environment, extra_worldbody: str = "", extra_asset: str = "") -> str:
    """The robot's MJCF with ``environment`` (tuple of EnvGeom) and extra XML in the world."""
    asset, geoms = mjcf_geoms(environment, ENV_PREFIX)
    xml = robot.path.read_text()
    asset = asset + extra_asset
    if asset:
        xml = xml.replace("<worldbody>", f"<asset>\n{asset}\n</asset>\n<worldbody>", 1)
    return xml.replace("</worldbody>", f"{geoms}\n{extra_worldbody}\n</worldbody>", 1)


@functools.lru_cache(maxsize=8)
def _scene(robot, environment):
    m = mujoco.MjModel.from_xml_string(scene_xml(robot, environment))
    name = lambda mm, g: mujoco.mj_id2name(mm, mujoco.mjtObj.mjOBJ_GEOM, g)
    own = robot_collision_model(robot)
    pairs_self, pairs_env = [], []
    for p, (g1, g2) in zip(own.pairs, own.pair_geoms()):
        ids = (m.geom(name(robot.mj_model, g1)).id, m.geom(name(robot.mj_model, g2)).id)
        (pairs_self if p.kind == "self" else pairs_env).append(ids)
    robot_geoms = [m.geom(name(robot.mj_model, c.geom)).id for c in own.capsules]
    for e in environment:
        g = m.geom(ENV_PREFIX + e.name).id
        pairs_env += [(r, g) for r in robot_geoms]
    return m, tuple(pairs_self), tuple(pairs_env)


def _segment_pierces_box(m, d, g_capsule, g_box) -> bool:
    """Exact slab test: does the capsule's axis segment enter the box?  MuJoCo's
    capsule-box routine can miss a segment straight through a thin box (tests/test_collision.py)."""
    R, half = d.geom_xmat[g_capsule].reshape(3, 3), m.geom_size[g_capsule, 1]
    a = d.geom_xpos[g_capsule] - half * R[:, 2]
    b = d.geom_xpos[g_capsule] + half * R[:, 2]
    Rb = d.geom_xmat[g_box].reshape(3, 3)
    a, b = (a - d.geom_xpos[g_box]) @ Rb, (b - d.geom_xpos[g_box]) @ Rb
    h = m.geom_size[g_box]
    lo, hi, v = 0.0, 1.0, b - a
    for i in range(3):
        if abs(v[i]) < 1e-15:
            if abs(a[i]) > h[i]:
                return False
            continue
        t0, t1 = sorted(((-h[i] - a[i]) / v[i], (h[i] - a[i]) / v[i]))
        lo, hi = max(lo, t0), min(hi, t1)
        if lo > hi:
            return False
    return True


def _lower_bounds(m, d, pairs: np.ndarray) -> np.ndarray:
    """Cheap lower bounds ``(P,)`` m of the surface distance of ``pairs (P, 2)`` geom ids
    (first: a robot capsule) at the current ``d``: the capsule's bounding sphere
    (``geom_rbound`` about its centre) against a box's exact point-box distance, else
    against the other geom's bounding sphere.  Valid for every geom type; a pair whose
    bound is positive cannot touch, so a box cannot be pierced either."""
    g1, g2 = pairs[:, 0], pairs[:, 1]
    rel = d.geom_xpos[g1] - d.geom_xpos[g2]  # (P, 3) world
    sphere = np.linalg.norm(rel, axis=1) - m.geom_rbound[g1] - m.geom_rbound[g2]
    R = d.geom_xmat[g2].reshape(-1, 3, 3)
    local = np.einsum("pji,pj->pi", R, rel)  # capsule centre in the box frame
    outside = np.linalg.norm(np.maximum(np.abs(local) - m.geom_size[g2], 0.0), axis=1) - m.geom_rbound[g1]
    return np.where(m.geom_type[g2] == int(mujoco.mjtGeom.mjGEOM_BOX), np.maximum(sphere, outside), sphere)


class Clearance:
    """The checked pairs of ``environment`` (tuple of EnvGeom) with one scratch ``MjData``
    (creating one costs ~0.9 ms, more than a whole verdict): for callers that ask for
    many single configurations, e.g. :mod:`jaxseq.reference`'s Stage 3.  Not thread-safe."""

    def __init__(self, robot, environment, self_check: bool = True):
        self.m, pairs_self, pairs_env = _scene(robot, tuple(environment))
        self.pairs = np.array(pairs_env + (pairs_self if self_check else ()), dtype=np.int64).reshape(-1, 2)
        self.d = mujoco.MjData(self.m)

    def __call__(self, q, cutoff: float | None = None) -> np.ndarray:
        """Minimum surface distance ``(n,)`` m of each ``q (n, 6)`` rad; see :func:`min_clearances`."""
        m, d = self.m, self.d
        q = np.asarray(q, np.float64).reshape(-1, 6)
        out = np.full(len(q), DISTMAX)
        for k, qk in enumerate(q):
            d.qpos[:] = qk
            mujoco.mj_kinematics(m, d)
            near = self.pairs if cutoff is None else self.pairs[_lower_bounds(m, d, self.pairs) < cutoff]
            if len(near) < len(self.pairs):
                out[k] = min(cutoff, DISTMAX)  # the skipped pairs: at least cutoff
            for g1, g2 in near:
                out[k] = min(out[k], _pair_distance(m, d, g1, g2))
        return out


def min_clearances(robot, environment, q, self_check: bool = True, cutoff: float | None = None) -> np.ndarray:
    """Minimum surface distance (m, float64; negative: penetration) of each ``q (n, 6)`` rad
    over the checked pairs, by MuJoCo's ``mj_geomDistance``.

    ``cutoff`` (m): when given, pairs whose cheap lower bound (:func:`_lower_bounds`) is at
    least ``cutoff`` are skipped, so a value below ``cutoff`` is exact and a value at or
    above it only says "at least ``cutoff``" (the verdict ``>= cutoff`` is exact and ~10x
    faster: most pairs are far apart).  None: every pair, exact values.
    """
    return Clearance(robot, environment, self_check)(q, cutoff)


def _pair_distance(m, d, g1: int, g2: int) -> float:
    """Surface distance (m) of robot geom ``g1`` and geom ``g2`` at the kinematics in ``d``."""
    dist = mujoco.mj_geomDistance(m, d, g1, g2, DISTMAX, None)
    if dist > 0 and m.geom_type[g2] == int(mujoco.mjtGeom.mjGEOM_BOX) and _segment_pierces_box(m, d, g1, g2):
        dist = -m.geom_size[g1, 0]  # pierced: at least a radius deep
    return float(dist)


def closest_pair(robot, environment, q, self_check: bool = True) -> tuple:
    """The checked pair nearest to contact (or deepest in it) at ``q (6,)`` rad, by MuJoCo's
    C distances: ``(distance m, geom name, geom name)``; environment objects by their
    instance name, the robot's geoms by their MJCF name (``link_3_1``, ``base``)."""
    c = Clearance(robot, environment, self_check)
    m, d = c.m, c.d
    d.qpos[:] = np.asarray(q, np.float64)
    mujoco.mj_kinematics(m, d)
    dist, g1, g2 = min((_pair_distance(m, d, a, b), a, b) for a, b in c.pairs)
    name = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g).removeprefix(ENV_PREFIX)
    return dist, name(g1), name(g2)
