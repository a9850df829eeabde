"""A problem ends where it ends alone, in float32 as shipped, whatever batch it is in.

``jaxseq run`` (:func:`jaxseq.optimize`: a single run is a batch of one) and a sweep
(:func:`jaxseq._batch.run_batch`) drive the rubber band with one host driver, the
kernels' per-row arithmetic depends on the batch by a last ulp at most (ordered tour
sums, no reduction across rows), and a gain must exceed IMPROVE_RTOL.  So a cell's path
of accepts, halvings and roll-backs is the one it takes alone: checked on every metric, collision check off and on, with the
cell first beside a smaller instance (its tasks padded) and second beside another
window of its own instance.

float32 (the product's dtype) needs a process of its own: this suite runs in float64
(``conftest.py``) and x64 is process-wide.  The instances are the sweep tests' (4 and
3 tasks); few iterations keep the compiles (one static setting per metric and check,
one and two rows) the test's cost.
"""

import json
import os
import subprocess
import sys

import numpy as np

from random_instances import random_instance, write_instance

N_ITER = 5  # more than one sweep over the 4-task cell: a decision at every task, and a wrap-around
ALONE_RTOL = 1e-4  # the bound on a cell against its run alone

_SCRIPT = r"""
import json, sys, dataclasses
import jax, jax.numpy as jnp
import jaxseq
from jaxseq._batch import run_batch
from jaxseq import OptimizerSettings, start

assert not jax.config.jax_enable_x64
from jaxseq.app._cache import setup_compile_cache
setup_compile_cache()  # the suite's persistent cache (conftest.py): a second run loads, not compiles
d, n_iter = sys.argv[1], int(sys.argv[2])
robot = jaxseq.load_robot()
cell = jaxseq.load_problem(f"{d}/i4.json", {"a": [30, 150], "b": [-15, 15], "c": [0, 10]})
mates = [jaxseq.load_problem(f"{d}/i3.json", {"a": [30, 150], "b": [-15, 15], "c": [0, 10]}),
         jaxseq.load_problem(f"{d}/i4.json", {"a": [60, 120], "b": [-15, 15], "c": [0, 10]})]
settings = OptimizerSettings()
out = []
for enabled in (False, True):
    coll = jaxseq.CollisionSettings(enabled=enabled)
    for metric in ("tspace", "cspace", "time"):
        rba = jaxseq.RubberBand(objective=jaxseq.Objective(metric), ik=jaxseq.IKConfig(include_2pi=True),
                                max_iterations=n_iter)
        alone = jaxseq.optimize(cell, robot=robot, rba=rba, settings=settings, collision=coll)
        assert alone.final_eps.k.dtype == jnp.float32
        starts = {id(p): start(robot, p, rba, settings, coll) for p in [cell] + mates}
        runs = []
        for batch, row in (([cell, mates[0]], 0), ([mates[1], cell], 1)):
            states = run_batch(robot, rba, [starts[id(p)].prob for p in batch], [starts[id(p)].eps0 for p in batch])
            runs.append([[h.objective, h.tspace, h.cspace, h.time] for h in states[row].history])
        out.append(dict(metric=metric, collision=enabled, status=alone.status.value,
                        alone=[[h.objective, h.tspace, h.cspace, h.time] for h in alone.history], batches=runs))
print(json.dumps(out))
"""


def test_cell_ends_where_it_ends_alone(tmp_path):
    write_instance(tmp_path / "i4.json", random_instance(21, n_tasks=4))
    write_instance(tmp_path / "i3.json", random_instance(22, n_tasks=3))
    env = {**os.environ, "JAX_ENABLE_X64": "0", "TF_CPP_MIN_LOG_LEVEL": "3"}
    proc = subprocess.run([sys.executable, "-c", _SCRIPT, str(tmp_path), str(N_ITER)], env=env,
                          capture_output=True, text=True, timeout=3000)
    assert proc.returncode == 0, proc.stderr[-3000:]
    cases = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(cases) == 6
    for c in cases:
        alone = np.array(c["alone"])
        assert c["status"] == "max_iterations" and alone.shape == (N_ITER + 1, 4), c
        assert np.all(np.diff(alone[:, 0]) <= 0), c  # the cost of record never rises
        for hist in c["batches"]:
            # every booked iteration, not only the final one: the same path, step by step
            np.testing.assert_allclose(np.array(hist), alone, rtol=ALONE_RTOL, err_msg=str(c))
