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
from jaxseq._config import CollisionSettings
from jaxseq._configuration import optimize_configuration
from jaxseq._entry_points import Neighbours
from jaxseq._optimize import problem_arrays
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


@pytest.fixture(scope="module")
def random_cell(robot, cell):
    q = np.random.default_rng(7).uniform(robot.q_lower, robot.q_upper, (N_CONFIGS, 6))
    f = jax.jit(lambda x, c: robot_clearance(robot_collision_model(robot), robot.chain, x, c))
    ours = np.asarray(f(q, _coll(cell)))
    ref = min_clearances(robot, cell.environment, q)
    return q, ours, ref


def test_kernel_verdict_matches_mujoco_in_test_b_cell(random_cell):
    _, ours, ref = random_cell
    decided = np.abs(ref - MARGIN) > BAND
    assert decided.mean() > 0.99
    np.testing.assert_array_equal((ours >= MARGIN)[decided], (ref >= MARGIN)[decided])
    free = ref >= MARGIN
    assert 0.05 < free.mean() < 0.95  # both verdicts occur in the cell
    pos = (ours > 0) & (ref > 0)
    np.testing.assert_allclose(ours[pos], ref[pos], rtol=0, atol=DIST_TOL)


def test_self_flag_and_no_environment(robot, cell, random_cell):
    q, ours, _ = random_cell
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
