"""The clearance kernel against MuJoCo's C ``mj_geomDistance``, pair by pair."""

import jax
import mujoco
import numpy as np
import pytest

import jaxseq
from jaxseq._collision import (CollisionArrays, CollisionError, _analytic_index, _capsule_ends, _flat, _join,
                               _pair_terms, _sdf_distances, _self_distances, _self_index, _split, collision_model,
                               env_arrays, fused_outputs, robot_clearance, robot_collision_free)

N_CONFIGS = 1000
DISTMAX = 1.0  # m; mj_geomDistance returns distmax for pairs farther than this
# Both sides are exact float64 geometry for capsule/sphere/box pairs (~1e-15 m seen); MuJoCo's
# cylinder/box distances come from its convex solver (ccd_tolerance 1e-6 by default, ~1e-10 m
# seen), our golden-section lower bound for cylinders is within 2 |segment| 0.618^34 ~ 2e-7 m.
DIST_TOL = 1e-6
BAND = 1e-4  # m; robot_collision_free may disagree only this close to the margin (the DIST_TOL scale x100)
MARGIN = 0.02  # m, a typical safety margin

SCENE = """
    <geom name="table" type="box" pos="1.5 0 0.45" size="0.45 0.7 0.03" rgba="0.5 0.5 0.5 1"/>
    <geom name="fixture" type="box" pos="1.3 -0.9 0.9" euler="20 30 40" size="0.2 0.15 0.3"/>
    <geom name="post" type="capsule" fromto="-0.9 0.9 0 -0.9 0.9 1.8" size="0.12"/>
    <geom name="ball" type="sphere" pos="0.2 -1.3 1.2" size="0.25"/>
    <geom name="pillar" type="cylinder" pos="-1.1 -0.9 0.8" size="0.15 0.8"/>
"""


def pair_clearances(model, chain, q):
    """Surface distance of every checked pair of ``model``, ``(*batch, n_pairs)`` m, for
    ``q (*batch, 6)`` rad, in ``model.pairs`` order: the kernel's terms one by one (the
    library only ever takes their minimum, :func:`jaxseq._collision.robot_clearance`)."""
    batch, cols = _flat(q)
    n_analytic = len(_analytic_index(model))
    ends = _capsule_ends(model, chain, cols)
    out = fused_outputs(lambda e: (lambda a, s: a + s)(*_pair_terms(model, _split(e))), _join(ends))
    rows = [None] * len(model.pairs)
    for i, d in zip(_self_index(model), _self_distances(model, ends)):
        rows[i] = d
    for i, d in zip(_analytic_index(model), out[:n_analytic]):
        rows[i] = d
    for i, d in _sdf_distances(model, out[n_analytic:]):
        rows[i] = d
    return jax.numpy.stack(rows, axis=-1).reshape(*batch, len(model.pairs))


def _random_q(robot, n, seed):
    return np.random.default_rng(seed).uniform(robot.q_lower, robot.q_upper, (n, 6))


def _mujoco_pairs(m, cm, q):
    d = mujoco.MjData(m)
    pairs = cm.pair_geoms()
    out = np.empty((len(q), len(pairs)))
    for k, qk in enumerate(q):
        d.qpos[:] = qk
        mujoco.mj_kinematics(m, d)
        for j, (g1, g2) in enumerate(pairs):
            out[k, j] = mujoco.mj_geomDistance(m, d, g1, g2, DISTMAX, None)
    return out


def _fix_pierced_boxes(m, cm, q, ours, ref):
    """MuJoCo's capsule-box routine misses a capsule whose axis pierces a thin box (seen:
    the forearm straight through the table, -0.13 m reported as +0.019 m).  Where the two
    disagree on the sign of a box pair, the box's exact sdf sampled densely along the
    segment is the reference; it must confirm the kernel's penetration."""
    d = mujoco.MjData(m)
    pairs = cm.pair_geoms()
    ref = ref.copy()
    for k, j in zip(*np.nonzero((ours < 0) & (ref > 0))):
        g1, g2 = pairs[j]
        assert m.geom_type[g2] == mujoco.mjtGeom.mjGEOM_BOX, (m.geom(g1).name, m.geom(g2).name)
        d.qpos[:] = q[k]
        mujoco.mj_kinematics(m, d)
        ref[k, j] = _sampled_capsule_box(m, d, g1, g2)
        # the sampled sdf confirms the penetration; inside a box the kernel reports distance 0
        # minus the radius, not the depth
        assert ref[k, j] < 0.0 and abs(ours[k, j] + m.geom_size[g1, 0]) < 1e-9, (ref[k, j], ours[k, j])
    return ref


SAMPLES = 20001  # points along the segment; spacing * |segment| < 1e-4 m, the BAND


def _sampled_capsule_box(m, d, g_capsule, g_box):
    R, half = d.geom_xmat[g_capsule].reshape(3, 3), m.geom_size[g_capsule, 1]
    a, b = d.geom_xpos[g_capsule] - half * R[:, 2], d.geom_xpos[g_capsule] + half * R[:, 2]
    t = np.linspace(0.0, 1.0, SAMPLES)[:, None]
    x = (a + t * (b - a) - d.geom_xpos[g_box]) @ d.geom_xmat[g_box].reshape(3, 3)
    e = np.abs(x) - m.geom_size[g_box]
    sdf = np.linalg.norm(np.maximum(e, 0.0), axis=1) + np.minimum(e.max(axis=1), 0.0)
    return sdf.min() - m.geom_size[g_capsule, 0]


def _case(robot, seed):
    cm = collision_model(robot.mj_model, robot.chain)
    q = _random_q(robot, N_CONFIGS, seed)
    ours = np.asarray(jax.jit(lambda x: pair_clearances(cm, robot.chain, x))(q))
    ref = _fix_pierced_boxes(robot.mj_model, cm, q, ours, _mujoco_pairs(robot.mj_model, cm, q))
    return cm, q, ours, ref


@pytest.fixture(scope="module")
def scene_robot(robot, tmp_path_factory):
    xml = robot.path.read_text().replace("</worldbody>", SCENE + "</worldbody>")
    path = tmp_path_factory.mktemp("scene") / "scene.xml"
    path.write_text(xml)
    return jaxseq.load_robot(path)


@pytest.fixture(scope="module")
def scene(scene_robot):
    return _case(scene_robot, seed=1)


def _pair_names(m, cm):
    return [(m.geom(a).name, m.geom(b).name) for a, b in cm.pair_geoms()]


@pytest.fixture(scope="module")
def bare(robot, scene_robot, scene):
    """The shipped model's pairs (self pairs and the base's), read from the scene's columns:
    the scene adds world geoms and their pairs only, each pair's distance is the same
    arithmetic, so the bare robot needs no clearance kernel of its own compiled."""
    cm = collision_model(robot.mj_model, robot.chain)
    scene_cm, q, ours, ref = scene
    column = {names: j for j, names in enumerate(_pair_names(scene_robot.mj_model, scene_cm))}
    assert len(column) == len(scene_cm.pairs)  # every pair named apart
    cols = [column[names] for names in _pair_names(robot.mj_model, cm)]
    assert [p.kind for p in cm.pairs] == [scene_cm.pairs[j].kind for j in cols]
    return cm, q, ours[:, cols], ref[:, cols]


def _check_pairs(cm, ours, ref):
    # Penetration depths are defined differently (sdf depth vs MuJoCo's contact depth for
    # box/cylinder), so distances are compared where both are positive, and the sign always.
    near = (ours < DISTMAX) & (ref < DISTMAX) & (ours > 0) & (ref > 0)
    assert near.sum() > N_CONFIGS
    np.testing.assert_allclose(ours[near], ref[near], rtol=0, atol=DIST_TOL)
    decided = np.abs(ref) > BAND
    np.testing.assert_array_equal((ours < 0)[decided], (ref < 0)[decided])


def test_pairs_match_mujoco(bare):
    cm, _, ours, ref = bare
    _check_pairs(cm, ours, ref)
    capsule_pairs = [j for j, p in enumerate(cm.pairs) if p.kind == "self"]
    both = (ours < DISTMAX) & (ref < DISTMAX)
    # capsule-capsule is exact on both sides, penetration included
    sel = both[:, capsule_pairs]
    np.testing.assert_allclose(ours[:, capsule_pairs][sel], ref[:, capsule_pairs][sel], rtol=0, atol=DIST_TOL)


def test_robot_clearance_and_collision_free(robot, bare):
    """The library's check (no environment, self pairs on) is the minimum over the pairs."""
    cm, q, ours, ref = bare
    coll = CollisionArrays(env_arrays([]), jax.numpy.asarray(MARGIN), jax.numpy.asarray(True))
    f = jax.jit(lambda x: (robot_clearance(cm, robot.chain, x, coll), robot_collision_free(robot, x, coll)))
    dmin, free = (np.asarray(a) for a in f(q))
    np.testing.assert_allclose(dmin, ours.min(axis=1), rtol=0, atol=1e-12)  # same arithmetic
    ref_min = ref.min(axis=1)
    decided = np.abs(ref_min - MARGIN) > BAND
    assert decided.mean() > 0.95
    np.testing.assert_array_equal(free[decided], (ref_min >= MARGIN)[decided])
    assert 0 < free.sum() < N_CONFIGS  # both outcomes occur


def test_bare_robot_self_collides(bare):
    cm, _, ours, ref = bare
    self_pairs = [j for j, p in enumerate(cm.pairs) if p.kind == "self"]
    hits = (ref[:, self_pairs] < 0).any(axis=1)
    assert hits.sum() >= 10  # random in-limit configurations do fold the arm into itself
    assert ((ours[:, self_pairs] < 0).any(axis=1) == hits).all()


def test_pair_rule(robot):
    cm = collision_model(robot.mj_model, robot.chain)
    for p in cm.pairs:
        c = cm.capsules[p.capsule]
        if p.kind == "self":
            assert abs(cm.capsules[p.other].link - c.link) >= 2
        else:
            assert c.link >= 1  # link 1 stands on the base
    # the wrist's built-in overlap (forearm vs flange capsule) is excluded
    names = set(_pair_names(robot.mj_model, cm))
    assert ("link_4_0", "link_6_0") not in names and ("link_2_0", "link_4_0") in names


def test_scene_matches_mujoco(scene_robot, scene):
    cm, _, ours, ref = scene
    _check_pairs(cm, ours, ref)
    env = [j for j, p in enumerate(cm.pairs) if p.kind == "static" and not cm.statics[p.other].is_base]
    kinds = {cm.statics[cm.pairs[j].other].kind for j in env}
    assert kinds == {"box", "capsule", "sphere", "cylinder"}
    on_link1 = [j for j in env if cm.capsules[cm.pairs[j].capsule].link == 0]
    assert on_link1  # the environment is checked against link 1 too
    assert (ref[:, env] < 0).any(axis=1).sum() >= 10  # the environment is really hit


def test_bad_models(robot, tmp_path):
    with pytest.raises(CollisionError, match="base geom 'plinth'"):
        collision_model(robot.mj_model, robot.chain, base_geoms=("plinth",))
    xml = robot.path.read_text().replace(
        '<site name="flange"', '<geom name="tool" type="box" size="0.05 0.05 0.05"/><site name="flange"'
    )
    m = mujoco.MjModel.from_xml_string(xml)  # MJX cannot load it (no cylinder-box), so no load_robot
    with pytest.raises(CollisionError, match="robot geom 'tool' must be a capsule"):
        collision_model(m, robot.chain)


def test_make_model_regenerates_the_shipped_model(robot):
    import sys

    sys.path.insert(0, str(robot.path.parents[2] / "scripts"))
    try:
        import make_model
    finally:
        sys.path.pop(0)
    assert make_model.build_xml() == make_model.MODEL_PATH.read_text()
    assert make_model.MODEL_PATH.resolve() == robot.path.resolve()
    # every excluded body pair is in the model, and no checked self pair touches at q = 0
    m = robot.mj_model
    assert len(m.exclude_signature) == len(make_model.EXCLUDES)
    cm = collision_model(m, robot.chain)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    for p, (g1, g2) in zip(cm.pairs, cm.pair_geoms()):
        if p.kind == "self":
            assert mujoco.mj_geomDistance(m, d, g1, g2, DISTMAX, None) > 0, (m.geom(g1).name, m.geom(g2).name)


N_SAMPLES = 2001  # points along each segment for the sampled reference


def test_segment_box_is_the_minimum_along_the_segment():
    """The closed-form segment-box distance equals the minimum of the point-box distance
    sampled densely along the segment (float64): never above it (it is the exact
    minimum), below it by at most the sampling's error: the point-box distance is
    1-Lipschitz in the point, so a sample lies within half a spacing, ``|d| / (2 (N - 1))``
    m, of the minimiser's distance; points, axis-parallel segments and segments through the
    box included."""
    import jax.numpy as jnp

    from jaxseq._collision import _segment_box

    rng = np.random.default_rng(7)
    n = 3000
    p = rng.normal(size=(3, n)) * 0.6
    d = rng.normal(size=(3, n)) * rng.choice([0.01, 0.5, 2.0], size=n)
    d[:, :300] = 0.0  # points
    d[0, 300:600] = 0.0  # parallel to a face
    h = np.abs(rng.normal(size=(3, n))) * 0.3 + 0.01
    got = np.asarray(_segment_box(*([jnp.asarray(x) for x in a] for a in (p, d, h))))
    t = np.linspace(0.0, 1.0, N_SAMPLES)[:, None]
    x = p[:, None, :] + t[None] * d[:, None, :]
    sampled = np.sqrt((np.maximum(np.abs(x) - h[:, None, :], 0.0) ** 2).sum(0)).min(0)
    assert (sampled == 0).sum() > 100  # some segments enter their box
    assert np.all(got <= sampled + 1e-12)  # 1e-12 m: float64 rounding of the sampled distances
    half_spacing = np.linalg.norm(d, axis=0) / (2 * (N_SAMPLES - 1))
    assert np.all(got >= sampled - half_spacing - 1e-12)
