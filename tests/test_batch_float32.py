"""A problem ends where it ends alone, in float32 as shipped, whatever batch it is in.

``jaxseq run`` (:func:`jaxseq.optimize`: a single run is a batch of one) and a sweep
(:func:`jaxseq._batch.run_batch`) drive the rubber band with one host driver, the
kernels' per-row arithmetic depends on the batch by a last ulp at most (ordered tour
sums, no reduction across rows), and a gain must exceed IMPROVE_RTOL.  So a cell's path
of accepts, halvings and roll-backs is the one it takes alone: checked on every metric
and with the collision check off and on (:data:`SETTINGS`), in two batches of four: first
beside a smaller instance (its tasks padded), second beside another window of its own instance.

The same process checks that ``jaxseq run``'s helper (:mod:`jaxseq._precompile`) makes its
stand-ins in the shapes of this float32 start.

float32 (the product's dtype) needs a process of its own: this suite runs in float64
(``conftest.py``) and x64 is process-wide.  The instances are the sweep tests' (4 and
3 tasks); few iterations keep the compiles the test's cost: the metric is a traced row of
the kernels (``_batch.RowSettings``), so each collision setting compiles one row and four
rows, and four rows with the check off are what ``test_fidelity.py``'s float32 batch runs.
"""

import json

import numpy as np
import pytest

from float32_process import run_float32
from random_instances import random_instance, write_instance

# float32 batches of one and four rows, with the check off and on: eight kernels no test of the
# default run compiles
pytestmark = pytest.mark.slow

N_ITER = 5  # more than one sweep over the 4-task cell: a decision at every task, and a wrap-around
ALONE_RTOL = 1e-4  # the bound on a cell against its run alone
# Each metric once and each collision setting at least once, not their product: the metric
# enters the kernels as the pair cost only, the collision check as a mask of the IK
# candidates only, and no code path depends on both.
# The product default (time, check on) is among them; test_sweep.py checks it in float64 too.
SETTINGS = (("tspace", False), ("cspace", False), ("time", True))

_SCRIPT = r"""
import json, sys, dataclasses
import jax, jax.numpy as jnp
import jaxseq
from jaxseq._batch import run_batch
from jaxseq import OptimizerSettings, start
from jaxseq._buckets import bucket, pad_problem
from jaxseq._precompile import template

assert not jax.config.jax_enable_x64
d, n_iter, settings_ = sys.argv[1], int(sys.argv[2]), json.loads(sys.argv[3])
robot = jaxseq.load_robot()
cell = jaxseq.load_problem(f"{d}/i4.json", {"a": [30, 150], "b": [-15, 15], "c": [0, 10]})
mates = [jaxseq.load_problem(f"{d}/i3.json", {"a": [30, 150], "b": [-15, 15], "c": [0, 10]}),
         jaxseq.load_problem(f"{d}/i4.json", {"a": [60, 120], "b": [-15, 15], "c": [0, 10]}),
         jaxseq.load_problem(f"{d}/i3.json", {"a": [60, 120], "b": [-15, 15], "c": [0, 10]})]
settings = OptimizerSettings()
out = []
for metric, enabled in settings_:
    coll = jaxseq.CollisionSettings(enabled=enabled)
    rba = jaxseq.RubberBand(objective=jaxseq.Objective(metric), ik=jaxseq.IKConfig(include_2pi=True),
                            max_iterations=n_iter)
    alone = jaxseq.optimize(cell, robot=robot, rba=rba, settings=settings, collision=coll)
    assert alone.final_eps.k.dtype == jnp.float32
    starts = {id(p): start(robot, p, rba, settings, coll) for p in [cell] + mates}
    # jaxseq run's helper compiles from stand-ins (jaxseq._precompile): the shapes of this start, in float32 too
    st = starts[id(cell)]
    padded = pad_problem(st.prob, st.eps0, bucket(len(st.order)), int(st.prob.tasks.coeffs.shape[1]))
    avals = lambda t: jax.tree.map(lambda a: (a.shape, str(a.dtype), bool(getattr(a, "weak_type", False))), t)
    template_ok = avals(template(robot, cell, rba, coll)) == avals(padded)
    runs = []
    for batch, row in (([cell, mates[0], mates[2], mates[1]], 0), ([mates[1], cell, mates[0], mates[2]], 1)):
        states = run_batch(robot, rba, [starts[id(p)].prob for p in batch], [starts[id(p)].eps0 for p in batch])
        runs.append([[h.objective, h.tspace, h.cspace, h.time] for h in states[row].history])
    out.append(dict(metric=metric, collision=enabled, status=alone.status.value, template=template_ok,
                    alone=[[h.objective, h.tspace, h.cspace, h.time] for h in alone.history], batches=runs))
print(json.dumps(out))
"""


def test_cell_ends_where_it_ends_alone(tmp_path):
    write_instance(tmp_path / "i4.json", random_instance(21, n_tasks=4))
    write_instance(tmp_path / "i3.json", random_instance(22, n_tasks=3))
    cases = json.loads(run_float32(_SCRIPT, tmp_path, N_ITER, json.dumps(SETTINGS)).strip().splitlines()[-1])
    assert [[c["metric"], c["collision"]] for c in cases] == [list(x) for x in SETTINGS]
    for c in cases:
        alone = np.array(c["alone"])
        assert c["status"] == "max_iterations" and alone.shape == (N_ITER + 1, 4) and c["template"], c
        assert np.all(np.diff(alone[:, 0]) <= 0), c  # the cost of record never rises
        for hist in c["batches"]:
            # every booked iteration, not only the final one: the same path, step by step
            np.testing.assert_allclose(np.array(hist), alone, rtol=ALONE_RTOL, err_msg=str(c))
