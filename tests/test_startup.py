"""Time to first result: static things hash by value, shapes come in buckets, the import is light."""

import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxseq
from jaxseq._buckets import PIECE_BUCKETS, TASK_BUCKETS, bucket, on_task_rows
from jaxseq._initial import FeatureCost
from jaxseq._objective import Objective
from jaxseq.app._profile import Profile


def test_robot_is_a_static_argument_by_value(robot):
    """Two loads of one model are one static jit argument: one trace; other limits are another."""
    again = jaxseq.load_robot()
    assert again is not robot and again == robot and hash(again) == hash(robot)
    faster = robot.with_limits(v_max=robot.v_max * 2)
    assert faster != robot and faster.with_limits(v_max=robot.v_max) == robot
    traces = []
    g = jax.jit(lambda r, x: (traces.append(1), x * r.v_max[0])[1], static_argnums=0)
    for r in (robot, again, jaxseq.load_robot()):
        g(r, jnp.ones(3))
    assert len(traces) == 1
    g(faster, jnp.ones(3))
    assert len(traces) == 2


def test_pair_costs_are_static_by_value():
    v, a = np.full(6, 2.0), np.full(6, 20.0)
    c1, c2 = Objective("time").static_pair_cost(v, a), Objective("time").static_pair_cost(v.copy(), a.copy())
    assert c1 == c2 and hash(FeatureCost(c1)) == hash(FeatureCost(c2))
    assert c1 != Objective("cspace").static_pair_cost(v, a)


def test_buckets():
    assert [bucket(m) for m in (1, 8, 9, 20, 64, 65)] == [8, 8, 16, 24, 64, 80]
    assert [bucket(m, PIECE_BUCKETS) for m in (24, 31, 32, 64)] == [31, 31, 63, 127]
    assert list(TASK_BUCKETS) == sorted(TASK_BUCKETS)
    x = jnp.arange(5.0)[:, None] * jnp.ones((5, 2))
    seen = []
    out = on_task_rows(lambda t: (seen.append(t.shape[0]), t * 2)[1], 5, x)
    assert seen == [bucket(5)]  # the kernel saw the bucket
    np.testing.assert_array_equal(out, np.asarray(x) * 2)  # the caller sees its rows


def test_profile_rows_sum_to_the_wall():
    prof = Profile().start()
    with prof.phase("a"):
        jax.jit(lambda x: jnp.sin(x) * 3)(jnp.arange(7.0)).block_until_ready()
    time.sleep(0.01)
    with prof.phase("b"):
        pass
    s = prof.summary()
    assert [r["phase"] for r in s["rows"]][:3] == ["import", "a", "other"]
    for r in s["rows"]:
        assert abs(r["trace"] + r["compile"] + r["cache load"] + r["run"] - r["wall"]) < 1e-9
    assert s["rows"][1]["trace"] > 0 and s["counts"]["traces"] >= 1


def test_import_loads_no_jax():
    """`import jaxseq` is lazy: the CLI can configure XLA first, and sets MUJOCO_GL only."""
    code = ("import os, sys; os.environ.pop('MUJOCO_GL', None); import jaxseq; "
            "assert 'jax' not in sys.modules and 'mujoco' not in sys.modules, sorted(sys.modules); "
            "assert os.environ['MUJOCO_GL'] == 'egl'; jaxseq.Robot; assert 'mujoco.mjx' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)
