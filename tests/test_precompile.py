"""jaxseq._precompile: the rubber band's kernels compiled by a helper process while the run
computes its start (``jaxseq run``).

The instances and settings are other files' (test_rubber_band.py's random instance and
rubber band, test_pipelines.py's low and near instance and cut-down grid), so the starts
here load those files' executables.  One test compiles the rubber band afresh, in its helper,
into a store of its own: what the helper is for.
"""

import json
import os
import pickle
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import jaxseq
from jaxseq import _aot
from jaxseq._buckets import bucket, pad_problem
from jaxseq._phases import compilations
from jaxseq._precompile import Helper, compile_rubber_band, stored, template
from jaxseq.app._config import optimizer_settings
from random_instances import low_near_instance, random_instance, write_instance
from test_pipelines import _compare_config

# the helper's kernels on this 2-core machine: ~30 s of compilation, its import ~5 s
HELPER_TIMEOUT_S = 900
CLOSE_S = 5  # a helper at work ends within milliseconds of the end of its stdin; the rest is slack for load


def _avals(tree):
    return jax.tree.map(lambda a: (np.shape(a), str(a.dtype), bool(getattr(a, "weak_type", False))), tree)


@pytest.fixture(scope="module")
def rubber_band():
    return jaxseq.RubberBand(objective=jaxseq.Objective("time"), ik=jaxseq.IKConfig(include_2pi=True),
                             max_iterations=2)


@pytest.fixture
def empty_store(tmp_path, monkeypatch):
    """This process on an empty store of its own, every kernel forgotten (as a fresh process)."""
    store = tmp_path / "store"
    monkeypatch.setattr(_aot, "_STORE", [store])
    for f in _aot._ALL:
        monkeypatch.setattr(f, "_memo", {})
    return store


def test_template_has_the_shapes_of_the_run(robot, rubber_band, tmp_path):
    """The stand-ins have the shapes, dtypes and kinds (weak types) of the start the run pads
    (jaxseq.optimize), in both pipelines, with the collision check on and off: the helper's
    kernels are the run's (one stored key)."""
    paper = jaxseq.load_problem(write_instance(tmp_path / "r0.json", random_instance(0)))
    cfg = jaxseq.load_config(_compare_config(tmp_path, low_near_instance(1, 4)))
    cases = [(paper, jaxseq.OptimizerSettings(), jaxseq.CollisionSettings(enabled=on), rubber_band) for on in (True, False)]
    grid = optimizer_settings({**cfg.optimizer, "pipeline": "jaxseq"}, cfg.path)
    cases.append((cfg.load_problem(), grid, cfg.collision, cfg.rubber_band(grid)))
    for problem, settings, coll, rba in cases:
        st = jaxseq.start(robot, problem, rba, settings, coll if coll.enabled else None)
        n = len(st.order)
        run = pad_problem(st.prob, st.eps0, bucket(n), int(st.prob.tasks.coeffs.shape[1]))
        assert _avals(template(robot, problem, rba, coll)) == _avals(run), (settings.pipeline, coll.enabled)


def test_stored_loads_or_says_no_without_compiling(robot, rubber_band, tmp_path, monkeypatch):
    """``stored``: False on a store without the kernels, having compiled nothing; after they are
    compiled, True, and the run's own compile step then compiles nothing."""
    problem = jaxseq.load_problem(write_instance(tmp_path / "r0.json", random_instance(0)))
    prob, eps = template(robot, problem, rubber_band, jaxseq.CollisionSettings())
    with monkeypatch.context() as m:  # an empty store, every kernel forgotten
        m.setattr(_aot, "_STORE", [tmp_path / "empty"])
        for f in _aot._ALL:
            m.setattr(f, "_memo", {})
        n0 = compilations()
        assert not stored(robot, rubber_band, prob, eps)
        assert compilations() == n0 and not (tmp_path / "empty").exists()
    compile_rubber_band(robot, rubber_band, prob, eps)  # the suite's store: test_rubber_band.py's kernels
    for f in _aot._ALL:
        f._memo.clear()  # as a fresh process: from the store
    log = tmp_path / "compiles.jsonl"
    monkeypatch.setenv("JAXSEQ_AOT_LOG", str(log))
    assert stored(robot, rubber_band, prob, eps)
    n0 = compilations()
    assert compile_rubber_band(robot, rubber_band, prob, eps) == 0.0 and compilations() == n0
    assert not log.exists()  # neither stored() nor the compile step after it compiled a kernel


def test_no_helper_where_none_is_needed(robot, rubber_band, tmp_path, monkeypatch):
    """No process is started with JAXSEQ_PRECOMPILE=0, the store off, no iterations, or every
    kernel stored (the previous test's)."""
    import dataclasses

    problem = jaxseq.load_problem(write_instance(tmp_path / "r0.json", random_instance(0)))
    coll = jaxseq.CollisionSettings()
    monkeypatch.setenv("JAXSEQ_PRECOMPILE", "0")
    assert Helper.start(robot, problem, rubber_band, coll) is None
    monkeypatch.setenv("JAXSEQ_PRECOMPILE", "1")
    assert Helper.start(robot, problem, dataclasses.replace(rubber_band, max_iterations=0), coll) is None
    compile_rubber_band(robot, rubber_band, *template(robot, problem, rubber_band, coll))
    assert Helper.start(robot, problem, rubber_band, coll) is None
    with monkeypatch.context() as m:
        m.setattr(_aot, "_STORE", [None])
        assert Helper.start(robot, problem, rubber_band, coll) is None


@pytest.mark.slow  # a helper process compiling the rubber band afresh
def test_helper_compiles_what_the_run_then_loads(robot, rubber_band, tmp_path, empty_store, monkeypatch):
    """On a store without the kernels the helper compiles and stores every one of them, each
    once; the run's compile step then loads them and compiles nothing itself.  A helper closed
    while it works ends at once, leaving neither its arguments' file nor a partial entry."""
    log = tmp_path / "compiles.jsonl"
    monkeypatch.setenv("JAXSEQ_AOT_LOG", str(log))
    monkeypatch.setenv("JAXSEQ_PRECOMPILE", "1")
    # the run's priority: this test waits for the helper while the suite's other worker (XLA on
    # both cores at times) would leave a niced helper a tenth of a core
    monkeypatch.setenv("JAXSEQ_PRECOMPILE_NICE", "0")
    # collision off: test_fidelity.py's float64 cells' kernels (those of the suite's store are not used here)
    problem = jaxseq.load_problem(write_instance(tmp_path / "r0.json", random_instance(0)))
    coll = jaxseq.CollisionSettings(enabled=False)
    helper = Helper.start(robot, problem, rubber_band, coll)
    assert helper is not None
    assert helper.proc.wait(timeout=HELPER_TIMEOUT_S) == 0  # it ends when its work is done
    helper.close()
    lines = [json.loads(s) for s in log.read_text().splitlines()]
    assert lines and {d["pid"] for d in lines} == {helper.proc.pid}
    names = [d["name"] for d in lines]
    assert {"jaxseq._batch.batched_start", "jaxseq._batch.batched_advance", "jaxseq._batch.batched_costs"} <= set(names)
    assert len({d["key"] for d in lines}) == len(lines)  # each key once
    n0 = compilations()
    prob, eps = template(robot, problem, rubber_band, coll)
    assert stored(robot, rubber_band, prob, eps) and compile_rubber_band(robot, rubber_band, prob, eps) == 0.0
    assert compilations() == n0 and len(log.read_text().splitlines()) == len(lines)
    # closed while it compiles (the other collision setting, not stored yet): once its first new
    # lock file shows it at work, inside XLA or its tracing
    locks = set(empty_store.glob("*.lock"))
    other = Helper.start(robot, problem, rubber_band, jaxseq.CollisionSettings())
    assert other is not None
    t0 = time.perf_counter()
    while set(empty_store.glob("*.lock")) == locks:
        assert other.proc.poll() is None and time.perf_counter() - t0 < HELPER_TIMEOUT_S
        time.sleep(0.05)
    time.sleep(0.5)
    t0 = time.perf_counter()
    other.close()
    assert time.perf_counter() - t0 < CLOSE_S and other.proc.returncode == 0  # ended by itself, not killed
    assert not list(empty_store.glob(".tmp_*"))


@pytest.mark.slow  # a helper process compiling the rubber band afresh
def test_a_helper_ends_with_its_run(robot, rubber_band, tmp_path):
    """A run that dies without closing its helper (killed, out of memory) ends it all the same,
    at work as it is: the helper reads the end of its stdin."""
    code = f"""
import jax, pickle, sys, time
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
from jaxseq import _aot
from jaxseq._precompile import Helper
_aot._STORE[:] = [__import__("pathlib").Path({str(tmp_path / "store")!r})]
robot, problem, rba = pickle.load(open({str(tmp_path / "args.pkl")!r}, "rb"))
h = Helper.start(robot, problem, rba, None)
t0 = time.time()
while not list(_aot._STORE[0].glob("*.lock")) and time.time() - t0 < {HELPER_TIMEOUT_S}:
    time.sleep(0.05)  # until the helper is at work
print(h.proc.pid, flush=True)
time.sleep(600)
"""
    problem = jaxseq.load_problem(write_instance(tmp_path / "r0.json", random_instance(0)))
    with open(tmp_path / "args.pkl", "wb") as f:
        pickle.dump((robot, problem, rubber_band), f)
    run = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                           env={**os.environ, "JAXSEQ_PRECOMPILE": "1"})
    try:
        pid = int(run.stdout.readline())
        run.kill()  # SIGKILL: no finally, no atexit
        run.wait()
        t0 = time.perf_counter()
        while _alive(pid):
            assert time.perf_counter() - t0 < CLOSE_S, "the helper outlived its run"
            time.sleep(0.05)
    finally:
        run.kill()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie (ended, its parent gone to init) is not alive
        return f.read().split(")")[-1].split()[0] != "Z"


@pytest.mark.slow  # a helper process compiling the rubber band afresh
def test_optimize_with_precompile(robot, rubber_band, tmp_path, monkeypatch):
    """``optimize(precompile=True)`` (what ``jaxseq run`` does) with a helper at work (made to
    start although the suite's store holds the kernels: it loads them), ended by the run's
    compile step: its phase, then the run as without it, to the bit (the same executables)."""
    import jaxseq._precompile as pre

    monkeypatch.setenv("JAXSEQ_PRECOMPILE", "1")
    monkeypatch.setenv("JAXSEQ_PRECOMPILE_NICE", "0")
    monkeypatch.setattr(pre, "stored", lambda *a: False)
    helpers = []
    start = pre.Helper.start.__func__
    monkeypatch.setattr(pre.Helper, "start", classmethod(lambda cls, *a: helpers.append(start(cls, *a)) or helpers[-1]))
    problem = jaxseq.load_problem(write_instance(tmp_path / "r0.json", random_instance(0)))
    a = jaxseq.optimize(problem, robot=robot, rba=rubber_band, precompile=True)
    assert len(helpers) == 1 and helpers[0] is not None and helpers[0].proc.returncode is not None
    b = jaxseq.optimize(problem, robot=robot, rba=rubber_band)
    assert [n for n, _ in a.phases] == ["precompile", "initial solution", "compile", "rubber band"]
    assert [n for n, _ in b.phases] == ["initial solution", "compile", "rubber band"]
    assert [h.objective for h in a.history] == [h.objective for h in b.history]
    for x, y in zip(jax.tree.leaves(a.final_eps), jax.tree.leaves(b.final_eps)):
        np.testing.assert_array_equal(x, y)
