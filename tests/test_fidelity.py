"""The JAX rubber band is as good as the algorithm it implements (issue 13, items 3 and 7).

On generated instances spread over the workspace (``fidelity_instance``: low contours close to
the robot, far ones, tilted ones, each task its own window), C-space metric, the paper's
pipeline: ``jaxseq.optimize`` and the sequential ``jaxseq.reference`` start from the same
initial solution and run the same settings; the JAX final may be at most 5 % worse than the
reference's on any instance and not worse at the median.  One task count and one point count,
so every instance shares the compiled Stage-1 step; one sweep each keeps the CI share small
(``scripts/bench_fidelity.py`` runs the full table).  The default run checks four instances with
the collision check on; the slow run (``-m slow``, CI) all twelve, with the check on and off.

The suite runs in float64 (conftest.py); the product runs float32, so the float32 test runs
``optimize`` and ``run_batch`` in a subprocess with x64 off.
"""

import dataclasses
import json
import statistics

import numpy as np
import pytest

import jaxseq
from jaxseq import reference
from jaxseq import CollisionSettings
from jaxseq import OptimizerSettings
from jaxseq._random_instances import fidelity_instance, write_instance

from float32_process import run_float32

N_TASKS = 6
N_INSTANCES = 12
# The default run checks the first QUICK instances with the check on, as a run does (its kernels
# are test_cli.py's: the same task bucket, point count and empty environment); the slow run (CI)
# all twelve, with the check on and off, so the median bound is the twelve's, as the issue set it
QUICK = 4
N_ITER = N_TASKS  # one sweep
RATIO_MAX, RATIO_MEDIAN = 1.05, 1.0  # the bounds: every instance, the median
COST_RTOL = 1e-12  # float64: the cost of record may only move by rounding
F32_COST_RTOL = 1e-6  # float32: the recomputed tour sum of record, rounded


def _rba():
    return jaxseq.RubberBand(objective=jaxseq.Objective("cspace"), ik=jaxseq.IKConfig(include_2pi=True),
                             max_iterations=N_ITER)


def _ratios(robot, tmp_path, collision: bool, seeds):
    # the feasibility pass's grid IK in test_cli.py's chunk: its compiled kernel, not one of its own
    rba, settings = _rba(), dataclasses.replace(OptimizerSettings.for_pipeline("paper"), grid_ik_chunk=256)
    coll = CollisionSettings(enabled=collision)
    out = []
    for seed in seeds:
        data = fidelity_instance(seed, N_TASKS, robot=robot)
        problem = jaxseq.load_problem(write_instance(tmp_path / f"f{seed}.json", data))
        res = jaxseq.optimize(problem, robot=robot, rba=rba, settings=settings, collision=coll)
        cost = np.array([r.objective for r in res.history])
        assert np.all(np.diff(cost) <= COST_RTOL * cost[0]), cost
        # the reference's validity rule: MuJoCo C distances on the JAX check's pairs
        valid = reference.ClearanceRule(robot, problem.environment, coll.margin_m, coll.self_check) if collision else None
        _, hist, _ = reference.reference_optimize(robot, problem, res.order, res.initial_eps, "cspace", N_ITER,
                                                  settings=reference.ReferenceSettings.from_rubber_band(rba),
                                                  valid=valid)
        assert hist[0].cspace == pytest.approx(res.initial["cspace"], rel=1e-9)  # the same start
        out.append(res.final["cspace"] / hist[-1].cspace)
    return out


@pytest.mark.parametrize("collision, seeds", [
    pytest.param(True, range(QUICK), id="check-on-first"),
    pytest.param(True, range(N_INSTANCES), id="check-on-all", marks=pytest.mark.slow),
    pytest.param(False, range(N_INSTANCES), id="check-off-all", marks=pytest.mark.slow),
])
def test_jax_as_good_as_reference(robot, tmp_path, collision, seeds):
    ratios = _ratios(robot, tmp_path, collision, seeds)
    assert max(ratios) <= RATIO_MAX, ratios
    assert statistics.median(ratios) <= RATIO_MEDIAN, ratios


_F32_SCRIPT = r"""
import json, statistics, sys
import numpy as np, jax, jaxseq
from jaxseq import reference
from jaxseq import CollisionSettings
from jaxseq import OptimizerSettings
from jaxseq._random_instances import fidelity_instance, write_instance
import pathlib
assert not jax.config.jax_enable_x64
folder, n_tasks, n_iter, n_inst = pathlib.Path(sys.argv[1]), *map(int, sys.argv[2:5])
robot = jaxseq.load_robot()
rba = jaxseq.RubberBand(objective=jaxseq.Objective("cspace"), ik=jaxseq.IKConfig(include_2pi=True),
                        max_iterations=n_iter)
settings, coll = OptimizerSettings.for_pipeline("paper"), CollisionSettings(enabled=False)
out = {"optimize": [], "batch": []}
probs, eps0, problems = [], [], []
for seed in range(n_inst):
    data = fidelity_instance(seed, n_tasks, robot=robot)
    problem = jaxseq.load_problem(write_instance(folder / f"f{seed}.json", data))
    res = jaxseq.optimize(problem, robot=robot, rba=rba, settings=settings, collision=coll)
    assert res.final_eps.q.dtype == np.float32, res.final_eps.q.dtype
    _, hist, _ = reference.reference_optimize(robot, problem, res.order, res.initial_eps, "cspace", n_iter,
                                              settings=reference.ReferenceSettings.from_rubber_band(rba))
    eps = res.final_eps
    p, _ = jaxseq.fk(robot, eps.q)
    w = np.asarray(res.prob.tasks.window)
    out["optimize"].append(dict(
        cost=[r.objective for r in res.history], ratio=res.final["cspace"] / hist[-1].cspace,
        in_limits=bool(np.all((np.asarray(eps.q) >= robot.q_lower - 1e-6) & (np.asarray(eps.q) <= robot.q_upper + 1e-6))),
        fk_err=float(np.max(np.abs(np.asarray(p) - np.asarray(eps.p)))),
        in_window=bool(np.all((np.asarray(eps.abc) >= w[:, :, 0] - 1e-5) & (np.asarray(eps.abc) <= w[:, :, 1] + 1e-5))),
        final=res.final["cspace"]))
    probs.append(res.prob); eps0.append(res.initial_eps)
finals = jaxseq.run_batch(robot, rba, probs, eps0)
for st in finals:
    out["batch"].append(dict(cost=[r.objective for r in st.history], final=st.history[-1].cspace))
json.dump(out, sys.stdout)
"""


@pytest.mark.slow  # a float32 process, its kernels (one row and a batch) of its own
def test_float32_optimize_and_batch_agree_with_reference(tmp_path):
    """float32, as shipped: monotone cost of record, valid entry points, the reference's
    quality within the same bounds, and ``run_batch`` ending where ``optimize`` ends."""
    n_inst = 4
    out = json.loads(run_float32(_F32_SCRIPT, tmp_path, N_TASKS, N_ITER, n_inst))
    ratios = []
    for run in out["optimize"]:
        cost = np.array(run["cost"])
        assert np.all(np.diff(cost) <= F32_COST_RTOL * cost[0]), cost
        assert run["in_limits"] and run["in_window"]
        assert run["fk_err"] < 1e-4  # m: float32 FK of a 2 m arm, and the stored goal
        ratios.append(run["ratio"])
    assert max(ratios) <= RATIO_MAX, ratios
    assert statistics.median(ratios) <= RATIO_MEDIAN, ratios
    for alone, batched in zip(out["optimize"], out["batch"]):
        cost = np.array(batched["cost"])
        assert np.all(np.diff(cost) <= F32_COST_RTOL * cost[0]), cost
        # the batch runs other kernel shapes: float32 rounding may part the paths (issue 13
        # item 4); here it must still reach the reference's quality
        assert batched["final"] <= RATIO_MAX * alone["final"] / alone["ratio"], (batched, alone)
