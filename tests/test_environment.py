"""The instance's environment and collision-aware validity (issue 7), against MuJoCo's C code."""

import dataclasses
import json
import pathlib
import struct

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import jaxseq
from jaxseq._collision import CollisionArrays, env_arrays, robot_clearance, robot_collision_model
from jaxseq import CollisionSettings
from jaxseq._configuration import optimize_configuration
from jaxseq._entry_points import Neighbours
from jaxseq import problem_arrays
from jaxseq._problem import kernel_geoms, load_problem, mesh_stand_in
from jaxseq._scene import min_clearances, scene_xml

ROOT = pathlib.Path(__file__).resolve().parents[1]
TEST_B = ROOT / "configs" / "instances" / "test_b.json"
N_CONFIGS = 1000
MARGIN = CollisionSettings().margin_m
# The traced kernel's box distances are exact (float64), MuJoCo's convex solver is within
# ~1e-6 m (tests/test_collision.py); inside a geom the two measure depth
# differently (sdf depth vs contact depth), which only moves values already below 0 < margin.
# So verdicts must agree wherever MuJoCo's clearance is more than BAND from the margin.
BAND = 1e-4  # m
DIST_TOL = 1e-6  # m, distances where both sides are positive: MuJoCo's convex-solver tolerance
ROT_TOL = 1e-12  # quaternion -> matrix in float64
VERT_TOL = 1e-9  # m, mesh vertices inside their stand-in box (float64 transforms)


@pytest.fixture(scope="module")
def cell():
    return load_problem(TEST_B)


def _coll(problem, margin=MARGIN, self_check=True):
    return CollisionArrays(env_arrays(kernel_geoms(problem.environment)), jnp.asarray(margin),
                           jnp.asarray(self_check))


def _write_cube_stl(path, half=(0.1, 0.2, 0.05)):
    """A binary STL box (12 triangles), corners at +-half."""
    h = np.asarray(half)
    c = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
             (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    data = b"\0" * 80 + struct.pack("<I", len(faces))
    for f in faces:
        data += struct.pack("<3f", 0, 0, 0) + b"".join(struct.pack("<3f", *c[i]) for i in f) + b"\0\0"
    path.write_bytes(data)


def test_environment_rotations_and_mesh_stand_in(tmp_path, cell):
    _write_cube_stl(tmp_path / "part.stl")
    data = json.loads(TEST_B.read_text())
    data["environment"] = {
        "boxes": [{"name": "b", "pos": [1, 0, 0.5], "half_size": [0.1, 0.2, 0.3], "euler_deg": [10, 20, 30]}],
        "cylinders": [{"name": "c", "pos": [0, 1, 0.5], "radius": 0.1, "half_height": 0.4, "quat": [2, 0, 0, 2]}],
        "meshes": [{"name": "m", "pos": [1, 1, 0.2], "file": "part.stl", "euler_deg": [0, 45, 10],
                    "scale": [1, 2, 1]}],
    }
    (tmp_path / "inst.json").write_text(json.dumps(data))
    prob = load_problem(tmp_path / "inst.json")
    assert [g.kind for g in prob.environment] == ["box", "cylinder", "mesh"]
    # our euler/quat against MuJoCo's own parsing of the same attributes
    xml = ('<mujoco><worldbody><geom type="box" size="1 1 1" euler="10 20 30"/>'
           '<geom type="box" size="1 1 1" quat="2 0 0 2"/></worldbody></mujoco>')
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    for g in range(2):
        np.testing.assert_allclose(prob.environment[g].R_world_geom, d.geom_xmat[g].reshape(3, 3), atol=ROT_TOL)
    # the stand-in box holds every (scaled, placed) mesh vertex: conservative for the kernel
    scene = mujoco.MjModel.from_xml_string(scene_xml(jaxseq.load_robot(), prob.environment))
    sd = mujoco.MjData(scene)
    mujoco.mj_kinematics(scene, sd)
    g = scene.geom("env_m").id
    v = scene.mesh_vert[scene.mesh_vertadr[0]:][: scene.mesh_vertnum[0]]
    world = sd.geom_xpos[g] + v @ sd.geom_xmat[g].reshape(3, 3).T
    R, p, half = mesh_stand_in(prob.environment[2])
    local = (world - p) @ R
    assert np.all(np.abs(local) <= half + VERT_TOL)
    np.testing.assert_allclose(np.sort(2 * half), np.sort([0.2, 0.8, 0.1]), atol=1e-6)  # float32 STL
    assert len(kernel_geoms(prob.environment)) == 3


def _mjcf_pairs(xml: str, base: str = "base") -> set:
    """The geom pairs to check, read from the MJCF text alone (not from jaxseq's collision
    model): MuJoCo's contact filter (https://mujoco.readthedocs.io, "Contact filtering"):
    geoms of different bodies, contype/conaffinity compatible, bodies not named by an
    `<exclude>`, and not parent and child unless the parent is the world body; then the
    README's one rule of its own: the base geom is not checked against link 1 (it stands on it).
    Returns name pairs, sorted within each pair."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(xml)
    dflt = root.find("default/geom")
    bits = lambda g, key: int(g.get(key, dflt.get(key, "1") if dflt is not None else "1"))
    geoms, parent = [], {"world": None}  # (name, body, contype, conaffinity); body -> parent body

    def walk(elem, body):
        for child in elem:
            if child.tag == "geom":
                assert child.get("class") is None, "geom classes are not modelled here"
                geoms.append((child.get("name"), body, bits(child, "contype"), bits(child, "conaffinity")))
            elif child.tag == "body":
                assert child.find("joint") is not None, "a body without a joint would be welded to its parent"
                parent[child.get("name")] = body
                walk(child, child.get("name"))

    walk(root.find("worldbody"), "world")
    excluded = {frozenset((e.get("body1"), e.get("body2"))) for e in root.iter("exclude")}
    pairs = set()
    for i, (n1, b1, t1, a1) in enumerate(geoms):
        for n2, b2, t2, a2 in geoms[i + 1:]:
            if b1 == b2 or not (t1 & a2 or t2 & a1) or frozenset((b1, b2)) in excluded:
                continue
            if "world" not in (b1, b2) and (parent[b1] == b2 or parent[b2] == b1):
                continue
            if base in (n1, n2) and "link_1" in (b1, b2):
                continue
            pairs.add(tuple(sorted((n1, n2))))
    return pairs


def _reference_clearances(scene, pairs, q) -> tuple:
    """Minimum over ``pairs`` of MuJoCo's C ``mj_geomDistance`` (float64) for each ``q``, with
    one substitution: where a capsule's axis segment passes through a box (an exact slab
    test), the pair counts as penetrating by the capsule's radius, whatever MuJoCo returns
    (its capsule-box routine can report a positive distance for a capsule straight through
    a thin box, tests/test_collision.py).  Returns the clearances and how many of the
    configurations the substitution changed."""
    from jaxseq._scene import DISTMAX, _segment_pierces_box

    d = mujoco.MjData(scene)
    ids = [(scene.geom(a).id, scene.geom(b).id) for a, b in sorted(pairs)]
    # capsule first: the robot's geoms are capsules, the world's are not
    ids = [(g1, g2) if scene.geom_type[g1] == mujoco.mjtGeom.mjGEOM_CAPSULE else (g2, g1) for g1, g2 in ids]
    box = int(mujoco.mjtGeom.mjGEOM_BOX)
    out, plain = np.full(len(q), DISTMAX), np.full(len(q), DISTMAX)
    for k, qk in enumerate(np.asarray(q, np.float64)):
        d.qpos[:] = qk
        mujoco.mj_kinematics(scene, d)
        for g1, g2 in ids:
            dist = mujoco.mj_geomDistance(scene, d, g1, g2, DISTMAX, None)
            plain[k] = min(plain[k], dist)
            if dist > 0 and scene.geom_type[g2] == box and _segment_pierces_box(scene, d, g1, g2):
                dist = -scene.geom_size[g1, 0]
            out[k] = min(out[k], dist)
    return out, int(np.sum(out != plain))


@pytest.fixture(scope="module")
def random_cell(robot, cell):
    q = np.random.default_rng(7).uniform(robot.q_lower, robot.q_upper, (N_CONFIGS, 6))
    f = jax.jit(lambda x, c: robot_clearance(robot_collision_model(robot), robot.chain, x, c))
    ours = np.asarray(f(q, _coll(cell)))
    xml = scene_xml(robot, cell.environment)
    ref, n_pierced = _reference_clearances(mujoco.MjModel.from_xml_string(xml), _mjcf_pairs(xml), q)
    return q, ours, ref, n_pierced


def test_checked_pairs_are_mujocos_filter(robot, cell):
    """jaxseq's collision model (through the report's MuJoCo check, jaxseq._scene) checks
    exactly the pairs MuJoCo's own contact filter selects from the MJCF (+ base/link 1)."""
    from jaxseq._scene import _scene

    xml = scene_xml(robot, cell.environment)
    m, pairs_self, pairs_env = _scene(robot, tuple(cell.environment))
    name = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
    ours = {tuple(sorted((name(a), name(b)))) for a, b in pairs_self + pairs_env}
    expected = _mjcf_pairs(xml)
    assert ours == expected, (sorted(ours - expected), sorted(expected - ours))
    n_self = sum(not (a.startswith("env_") or "base" in (a, b)) for a, b in expected)
    # 10 capsules x 5 cell boxes, links 2-6's 8 capsules against the base, the self pairs
    assert len(expected) == 10 * 5 + 8 + n_self and n_self > 0, sorted(expected)


def test_kernel_verdict_matches_mujoco_in_test_b_cell(random_cell):
    """The kernel against a reference that is MuJoCo's C `mj_geomDistance` except where a
    capsule's axis pierces a box (there: minus the capsule's radius, see
    `_reference_clearances`), over the pairs of MuJoCo's own contact filter (`_mjcf_pairs`),
    on 1000 random configurations in the test B cell: the verdicts (clearance >= margin)
    agree wherever the reference is more than BAND from the margin, and where both are
    positive the distances agree to DIST_TOL."""
    _, ours, ref, n_pierced = random_cell
    assert n_pierced <= 0.1 * N_CONFIGS  # what the substitution changes: the minimum of 70 of the 1000 here
    decided = np.abs(ref - MARGIN) > BAND
    assert decided.mean() > 0.99
    np.testing.assert_array_equal((ours >= MARGIN)[decided], (ref >= MARGIN)[decided])
    free = ref >= MARGIN
    assert 0.05 < free.mean() < 0.95  # both verdicts occur in the cell
    pos = (ours > 0) & (ref > 0)
    np.testing.assert_allclose(ours[pos], ref[pos], rtol=0, atol=DIST_TOL)


def test_self_flag_and_no_environment(robot, cell, random_cell):
    q, ours, _, _ = random_cell
    f = jax.jit(lambda x, c: robot_clearance(robot_collision_model(robot), robot.chain, x, c))
    env_only = np.asarray(f(q, _coll(cell, self_check=False)))
    ref_env = min_clearances(robot, cell.environment, q[:200], self_check=False)
    assert np.all(env_only >= ours)
    decided = np.abs(ref_env - MARGIN) > BAND
    np.testing.assert_array_equal((env_only[:200] >= MARGIN)[decided], (ref_env >= MARGIN)[decided])
    bare = np.asarray(f(q, _coll(dataclasses.replace(cell, environment=()))))
    ref_bare = min_clearances(robot, (), q[:200])
    decided = np.abs(ref_bare - MARGIN) > BAND
    np.testing.assert_array_equal((bare[:200] >= MARGIN)[decided], (ref_bare >= MARGIN)[decided])


@pytest.mark.slow  # Stage 3 vmapped apart from the rubber band's kernels: a plain jax.jit, traced on every run
def test_stage3_never_picks_a_colliding_branch(robot, cell):
    """At a vent_left node point one wrist-flip branch hits the clamp: with both
    neighbours AT that branch it is the cheapest; Stage 3 must pick the free one."""
    ik = jaxseq.IKConfig(include_2pi=True)
    prob = problem_arrays(cell, robot, np.arange(cell.n_tasks), CollisionSettings())
    pair = jaxseq.Objective("time").pair_cost(prob)
    k = jnp.arange(16, dtype=jnp.float64) / 16.0
    mid = 0.5 * (prob.tasks.window[0, :, 0] + prob.tasks.window[0, :, 1])
    # one compiled Stage 3 per check setting, vmapped over 16 k of task 0 (vent_left)
    run = jax.jit(jax.vmap(lambda pr, nb, kk: optimize_configuration(robot, ik, pair, pr, nb, jnp.asarray(0), kk, mid),
                           in_axes=(None, None, 0)))
    zero = Neighbours(jnp.zeros(6), jnp.zeros(3), jnp.zeros(6), jnp.zeros(3), jnp.asarray(0.0))
    first = run(prob._replace(collision=None), zero, k)
    d = np.asarray(robot_clearance(robot_collision_model(robot), robot.chain, first.branches, _coll(cell)))
    valid = np.asarray(first.branch_valid)
    mixed = np.flatnonzero((valid & (d < MARGIN)).any(1) & (valid & (d >= MARGIN)).any(1))
    assert mixed.size, "the test_b cell must make one branch collide at some vent_left node point"
    j = int(mixed[0])
    q_bad = first.branches[j, int(np.flatnonzero(valid[j] & (d[j] < MARGIN))[0])]
    nbrs = Neighbours(q_bad, first.p[j], q_bad, first.p[j], jnp.asarray(0.0))
    with_check = jax.tree.map(lambda x: x[j], run(prob, nbrs, k))
    without = jax.tree.map(lambda x: x[j], run(prob._replace(collision=None), nbrs, k))
    # without the check the colliding branch (zero move cost) wins; with it, a free one
    assert float(without.cost) == 0.0
    assert min_clearances(robot, cell.environment, np.asarray(without.q)[None])[0] < MARGIN
    assert np.isfinite(float(with_check.cost)) and float(with_check.cost) > 0.0
    assert min_clearances(robot, cell.environment, np.asarray(with_check.q)[None])[0] >= MARGIN
    assert int(with_check.n_removed) >= 1 and int(without.n_removed) == 0
