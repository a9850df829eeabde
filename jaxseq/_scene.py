"""The robot in its cell as a MuJoCo model, and clearances by MuJoCo's C distance code.

:func:`scene_model` adds an instance's environment (:class:`jaxseq._problem.EnvGeom`:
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


def min_clearances(robot, environment, q, self_check: bool = True) -> np.ndarray:
    """Minimum surface distance (m, float64; negative: penetration) of each ``q (n, 6)`` rad
    over the checked pairs, by MuJoCo's ``mj_geomDistance``."""
    m, pairs_self, pairs_env = _scene(robot, tuple(environment))
    pairs = pairs_env + (pairs_self if self_check else ())
    d = mujoco.MjData(m)
    out = np.full(len(q), DISTMAX)
    for k, qk in enumerate(np.asarray(q, np.float64)):
        d.qpos[:] = qk
        mujoco.mj_kinematics(m, d)
        for g1, g2 in pairs:
            out[k] = min(out[k], _pair_distance(m, d, g1, g2))
    return out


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
    m, pairs_self, pairs_env = _scene(robot, tuple(environment))
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(q, np.float64)
    mujoco.mj_kinematics(m, d)
    dist, g1, g2 = min((_pair_distance(m, d, a, b), a, b) for a, b in pairs_env + (pairs_self if self_check else ()))
    name = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g).removeprefix(ENV_PREFIX)
    return dist, name(g1), name(g2)
