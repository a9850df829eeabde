"""The rubber-band optimiser: Stages 1-3 and Alg. 1 on small random instances.

Every test shares one compiled Stage-1 step: the instances have the same shapes and
the optimiser the same static settings.
"""

import dataclasses
import functools
import json
import logging
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxseq
from jaxseq._configuration import Choice
from jaxseq._orientation import OrientationSettings, optimize_orientation
from jaxseq._position import start_probes
from jaxseq.app._report import ResultError, result_files, write_outputs
from random_instances import random_instance, write_instance

N_ITER = 8  # two sweeps over 4 tasks
COST_RTOL = 1e-12  # float64: the recomputed tour cost of record may differ by rounding only


@pytest.fixture(scope="module")
def rba():
    return jaxseq.RubberBand(
        objective=jaxseq.Objective("time"),
        ik=jaxseq.IKConfig(include_2pi=True),
        max_iterations=N_ITER,
    )


def _problem(tmp_path, seed, **kw):
    return jaxseq.load_problem(write_instance(tmp_path / f"r{seed}.json", random_instance(seed, **kw)))


@pytest.fixture(scope="module")
def first_result(robot, rba, tmp_path_factory):
    problem = _problem(tmp_path_factory.mktemp("inst"), 0)
    return jaxseq.optimize(problem, robot=robot, rba=rba)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_cost_never_increases(robot, rba, tmp_path, seed, first_result):
    res = jaxseq.optimize(_problem(tmp_path, seed), robot=robot, rba=rba)
    cost = np.array([r.objective for r in res.history])
    assert len(cost) == N_ITER + 1
    assert np.all(np.diff(cost) <= COST_RTOL * cost[0]), cost
    assert res.final["time"] <= res.initial["time"]
    # every metric is recorded after every iteration
    for key in ("tspace", "cspace", "time"):
        assert all(math.isfinite(getattr(r, key)) for r in res.history)
    result_files(res, robot, "t")  # validates every entry point (window, FK, NaN)


def test_first_run_improves_and_validates(robot, first_result):
    res = first_result
    assert res.status is jaxseq.Status.MAX_ITERATIONS
    assert res.final["time"] < res.initial["time"]
    assert res.evaluations > 0
    assert sorted(res.order.tolist()) == list(range(4))
    eps = res.final_eps
    w = np.asarray(res.prob.tasks.window)
    abc = np.asarray(eps.abc)
    assert np.all((abc >= w[:, :, 0] - 1e-12) & (abc <= w[:, :, 1] + 1e-12))
    p, _ = jaxseq.fk(robot, eps.q)
    np.testing.assert_allclose(p, eps.p, atol=1e-5)


def test_empty_probes_have_the_shapes_of_the_traced_start(robot, rba, first_result):
    """The batched kernels' first state, made on the host without tracing Stage 3
    (``_batch._empty_probes``), has the tree, shapes and dtypes of the probe start's trace, so
    the first round calls the executables later rounds call.  Here in float64 (counts int64); a
    float32 process gets jax's default integer there, int32, as ``jnp.sum`` does."""
    from jaxseq import _batch

    prob, eps = _batch.stack_problems([first_result.prob], [first_result.final_eps])
    settings = _batch.row_settings(rba, 1, eps.k.dtype)
    start = jax.vmap(functools.partial(start_probes, robot, rba.ik))
    traced = jax.eval_shape(start, settings.objective, settings.middle_start, prob, eps, jnp.zeros(1, jnp.int32),
                            jnp.zeros(1, eps.k.dtype))
    made = _batch._empty_probes(rba, 1, eps.k.dtype)
    assert jax.tree.structure(made) == jax.tree.structure(traced)
    assert [(m.shape, m.dtype) for m in jax.tree.leaves(made)] == [(t.shape, t.dtype) for t in jax.tree.leaves(traced)]


def test_other_objective_and_start_compile_nothing(robot, rba, first_result):
    """The objective and Stage 2's start are traced rows of the batched kernels
    (``_batch.RowSettings``): after a run, a rubber band of another metric, tie-breaker weight
    and start compiles nothing for the same shapes (``compile_batch`` returns 0 s)."""
    from jaxseq import _batch

    other = dataclasses.replace(rba, objective=jaxseq.Objective("cspace", 0.01),
                                orientation=OrientationSettings(start="current"))
    for r in (rba, other):  # the same rubber band first: the shapes are the run's
        assert _batch.compile_batch(robot, r, [first_result.prob], [first_result.initial_eps]) == 0.0, r


def test_no_recompilation_after_first_sweep(robot, rba, tmp_path, first_result, caplog):
    """A new instance of the same shapes reuses every compiled function."""
    problem = _problem(tmp_path, 7)
    jaxseq.optimize(problem, robot=robot, rba=dataclasses.replace(rba, max_iterations=1))  # warm the small helpers
    with caplog.at_level(logging.WARNING, logger="jax"):
        jax.config.update("jax_log_compiles", True)
        try:
            res = jaxseq.optimize(problem, robot=robot, rba=rba)
        finally:
            jax.config.update("jax_log_compiles", False)
    compiles = [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]
    assert compiles == []
    assert res.compile_time_s == 0.0


@pytest.mark.parametrize("metric", ["cspace", "tspace"])
def test_other_metrics(robot, rba, tmp_path, metric, first_result):
    # a different static objective compiles its own step; keep it to one sweep
    r = dataclasses.replace(rba, objective=jaxseq.Objective(metric), max_iterations=4)
    res = jaxseq.optimize(_problem(tmp_path, 0), robot=robot, rba=r)
    cost = np.array([getattr(h, metric) for h in res.history])
    assert np.all(np.diff(cost) <= COST_RTOL * cost[0])


@pytest.mark.slow  # the surrogate's kernels (a static flag) are this test's alone
def test_surrogate_search_never_raises_the_exact_objective(robot, rba, tmp_path, first_result):
    """With the log-sum-exp surrogate (a large T, so it disagrees with the max often) the
    rubber band keeps a step only if the exact objective does not rise either."""
    obj = jaxseq.Objective("time", cspace_weight=0.01, temperature=0.05)
    res = jaxseq.optimize(_problem(tmp_path, 1), robot=robot,
                          rba=dataclasses.replace(rba, objective=obj, max_iterations=4))
    exact = np.array([obj.exact_value(h.tspace, h.cspace, h.time) for h in res.history])
    assert np.all(np.diff(exact) <= COST_RTOL * exact[0]), exact
    surrogate = np.array([h.objective for h in res.history])
    assert np.all(np.diff(surrogate) <= COST_RTOL * surrogate[0]), surrogate


def test_interrupt_keeps_best(robot, rba, tmp_path, first_result):
    calls = []

    def cb(state):
        calls.append(state.iteration)
        if state.iteration == 2:
            raise KeyboardInterrupt

    res = jaxseq.optimize(_problem(tmp_path, 4), robot=robot, rba=rba, callback=cb)
    assert res.status is jaxseq.Status.INTERRUPTED
    assert res.iterations == 2 and len(res.history) == 3
    result_files(res, robot, "t")


def test_rel_tol_stops_after_a_sweep_that_gains_less(robot, rba, tmp_path, first_result):
    """`rel_tol`: a whole sweep (4 iterations here) that lowers the cost by at most rel_tol of
    its start ends the run as CONVERGED; one that gains more does not.  The threshold is set
    1 % above and below the first sweep's gain in `first_result` (same problem and settings,
    so the same first sweep)."""
    h = [r.objective for r in first_result.history]
    gain = (h[0] - h[4]) / h[0]
    assert gain > 0.0  # the first sweep improves this instance
    res = jaxseq.optimize(_problem(tmp_path, 0), robot=robot, rba=dataclasses.replace(rba, rel_tol=1.01 * gain))
    assert (res.status, res.iterations) == (jaxseq.Status.CONVERGED, 4)
    res = jaxseq.optimize(_problem(tmp_path, 0), robot=robot,
                          rba=dataclasses.replace(rba, rel_tol=0.99 * gain, max_iterations=5))
    assert (res.status, res.iterations) == (jaxseq.Status.MAX_ITERATIONS, 5)


def test_max_time_s_stops_the_run(robot, rba, tmp_path, first_result, monkeypatch):
    """`max_time_s` counts the wall clock from the run's start: a clock moved past it after
    iteration 2 (by the callback; an hour-long limit no real iteration reaches) ends the run
    there as TIME_LIMIT."""
    import time as real_time
    import types

    from jaxseq import _batch, _rubber_band

    offset = [0.0]
    clock = types.SimpleNamespace(perf_counter=lambda: real_time.perf_counter() + offset[0])
    for module in (_rubber_band, _batch):  # the stop rule, and the driver that reads the clock for it
        monkeypatch.setattr(module, "time", clock)

    def cb(state):
        if state.iteration == 2:
            offset[0] = 2 * 3600.0

    res = jaxseq.optimize(_problem(tmp_path, 4), robot=robot, rba=dataclasses.replace(rba, max_time_s=3600.0),
                          callback=cb)
    assert (res.status, res.iterations) == (jaxseq.Status.TIME_LIMIT, 2) and len(res.history) == 3


def test_result_validation_refuses_bad_entry_points(robot, first_result, tmp_path):
    res = first_result
    bad_q = dataclasses.replace(res, final_eps=res.final_eps._replace(q=res.final_eps.q.at[1, 0].add(0.01)))
    with pytest.raises(ResultError, match="entry point 1 .*misses the goal"):
        result_files(bad_q, robot, "t")
    bad_nan = dataclasses.replace(res, final_eps=res.final_eps._replace(k=res.final_eps.k.at[2].set(jnp.nan)))
    with pytest.raises(ResultError, match="entry point 2 .*NaN"):
        result_files(bad_nan, robot, "t")
    w = res.prob.tasks.window
    bad_win = dataclasses.replace(res, final_eps=res.final_eps._replace(abc=res.final_eps.abc.at[0, 0].set(w[0, 0, 1] + 0.1)))
    with pytest.raises(ResultError, match="entry point 0 .*a = .* outside its window"):
        result_files(bad_win, robot, "t")
    out = tmp_path / "out"
    with pytest.raises(ResultError):
        write_outputs(out, result_files(bad_q, robot, "t"))
    assert not out.exists()  # nothing written half-way


def test_outputs_written(robot, first_result, tmp_path):
    out = tmp_path / "run"
    write_outputs(out, result_files(first_result, robot, "t"))
    assert sorted(p.name for p in out.iterdir()) == ["convergence.png", "history.csv", "summary.json", "tour.png"]
    s = json.loads((out / "summary.json").read_text())
    for key in ("instance", "metric", "initial", "final", "iterations", "wall_time_s", "compile_time_s",
                "sequence", "tool_length", "history", "entry_points"):
        assert key in s
    ep = s["entry_points"][0]
    assert set(ep) >= {"task", "k", "a_deg", "b_deg", "c_deg", "q", "node_frame", "goal"}
    assert np.asarray(ep["goal"]).shape == (4, 4)
    assert len((out / "history.csv").read_text().splitlines()) == N_ITER + 2


def test_orientation_search_on_a_bowl():
    """Stage 2 alone: a smooth cost with its minimum inside the window is found to tol."""
    window = jnp.radians(jnp.array([[30.0, 150.0], [-15.0, 15.0], [0.0, 10.0]]))
    target = jnp.radians(jnp.array([71.0, -6.0, 3.0]))

    def choice(cost):
        z = jnp.zeros_like(cost)
        return Choice(cost, jnp.zeros(cost.shape + (6,)), jnp.zeros(cost.shape + (3,)),
                      jnp.zeros(cost.shape + (2, 6)), jnp.zeros(cost.shape + (2,), bool), z.astype(jnp.int32),
                      z.astype(jnp.int32))

    def bowl(abc):
        return jnp.sum((abc - target) ** 2, axis=-1)

    evaluate = lambda abc, warm: choice(bowl(abc))  # noqa: E731
    abc0 = jnp.mean(window, axis=1)
    settings = OrientationSettings(tol_deg=0.01, max_iters=200)
    res = jax.jit(lambda a: optimize_orientation(evaluate, choice(bowl(a)), a, window, settings))(abc0)
    np.testing.assert_allclose(np.degrees(res.abc), np.degrees(target), atol=0.05)
    assert float(res.choice.cost) <= float(bowl(abc0))


def test_orientation_search_respects_window():
    """A minimum outside the window ends on the window's bound, never beyond it."""
    window = jnp.radians(jnp.array([[30.0, 150.0], [-15.0, 15.0], [0.0, 10.0]]))
    target = jnp.radians(jnp.array([170.0, 40.0, -20.0]))

    def choice(cost):
        return Choice(cost, jnp.zeros(cost.shape + (6,)), jnp.zeros(cost.shape + (3,)),
                      jnp.zeros(cost.shape + (2, 6)), jnp.zeros(cost.shape + (2,), bool),
                      jnp.zeros(cost.shape, jnp.int32), jnp.zeros(cost.shape, jnp.int32))

    evaluate = lambda abc, warm: choice(jnp.sum((abc - target) ** 2, axis=-1))  # noqa: E731
    abc0 = jnp.mean(window, axis=1)
    res = optimize_orientation(evaluate, choice(jnp.sum((abc0 - target) ** 2)), abc0, window,
                               OrientationSettings(tol_deg=0.01, max_iters=200))
    abc = np.degrees(np.asarray(res.abc))
    assert np.all(abc >= np.degrees(window[:, 0]) - 1e-9) and np.all(abc <= np.degrees(window[:, 1]) + 1e-9)
    np.testing.assert_allclose(abc, [150.0, 15.0, 0.0], atol=0.05)
