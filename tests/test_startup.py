"""Time to first result: static things hash by value, shapes come in buckets, the import is light."""

import contextlib
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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
    t0 = time.perf_counter()
    s = prof.summary()
    t1 = time.perf_counter()
    # every gap between phases is an "other" row: the sleep, and any time between the
    # profile's start and "a" (registering the listeners; under load it is measurable)
    names = [r["phase"] for r in s["rows"]]
    assert [n for n in names if n != "other"] == ["import", "a", "b"]
    slept = [r for i, r in enumerate(s["rows"]) if r["phase"] == "other" and names.index("a") < i < names.index("b")]
    assert len(slept) == 1 and slept[0]["wall"] >= 0.01
    for r in s["rows"]:
        assert abs(r["trace"] + r["compile"] + r["cache load"] + r["run"] - r["wall"]) < 1e-9
    assert t0 - prof.t_start <= s["wall"] <= t1 - prof.t_start  # the rows cover start to now
    assert s["rows"][names.index("a")]["trace"] > 0 and s["counts"]["traces"] >= 1


def test_import_loads_no_jax():
    """`import jaxseq` is lazy: the CLI can configure XLA first, and sets MUJOCO_GL only."""
    code = ("import os, sys; os.environ.pop('MUJOCO_GL', None); import jaxseq; "
            "assert 'jax' not in sys.modules and 'mujoco' not in sys.modules, sorted(sys.modules); "
            "assert os.environ['MUJOCO_GL'] == 'egl'; jaxseq.Robot; assert 'mujoco.mjx' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)


def _traces(fn):
    """``(result of fn(), number of jaxpr traces it ran)``."""
    from jax import monitoring

    seen = []
    listener = lambda event, duration, **kw: event == "/jax/core/compile/jaxpr_trace_duration" and seen.append(1)
    monitoring.register_event_duration_secs_listener(listener)
    try:
        return fn(), len(seen)
    finally:
        monitoring.unregister_event_duration_listener(listener)


def test_stored_executable_runs_untraced_and_bit_identical(robot, tmp_path, monkeypatch):
    """jaxseq._aot: a kernel's first call writes its executable; after the process forgets it
    (the memo cleared, as in a fresh process) the next call loads it and traces nothing, with
    the plain jit's bits; another static value, shape or dtype is another entry; a torn entry
    is compiled again and replaced; inside a trace the plain jit runs."""
    from jaxseq import _aot
    from jaxseq._kinematics import fk

    monkeypatch.setattr(_aot, "_STORE", [tmp_path])
    monkeypatch.setattr(fk, "_memo", {})
    q = jnp.linspace(-1.0, 1.0, 18).reshape(3, 6)  # a shape no other test compiles
    first = fk(robot, q)
    plain = fk._jit(robot, q)
    entries = sorted(tmp_path.glob("*.bin"))
    assert len(entries) == 1
    fk._memo.clear()
    _aot._prepare_process()  # its one lowering of a solve, once per process, is not the kernel's
    loaded, n_traces = _traces(lambda: jax.block_until_ready(fk(robot, q)))
    assert n_traces == 0 and sorted(tmp_path.glob("*.bin")) == entries
    for a, b, c in zip(jax.tree.leaves(plain), jax.tree.leaves(first), jax.tree.leaves(loaded)):
        np.testing.assert_array_equal(a, b)  # the same executable: exact
        np.testing.assert_array_equal(a, c)
    fk(robot, q[:2])  # another shape
    fk(robot, q.astype(jnp.float32))  # another dtype
    fk(robot.with_limits(v_max=robot.v_max * 2), q)  # another static value
    assert len(list(tmp_path.glob("*.bin"))) == 4
    entries[0].write_bytes(entries[0].read_bytes()[:100])  # torn
    fk._memo.clear()
    np.testing.assert_array_equal(fk(robot, q)[0], plain[0])
    assert entries[0].stat().st_size > 100  # replaced by a whole entry
    inner = jax.jit(lambda x: fk(robot, x)[0])(q)  # tracers: the plain jit inlines it
    np.testing.assert_allclose(inner, plain[0], rtol=0, atol=1e-12)  # fused differently: rounding only


def test_stored_key_follows_code_and_settings(robot, monkeypatch):
    """The key of a stored executable changes with the environment (library versions, the
    jaxseq sources' hash, jax settings) and with the static arguments' values."""
    from jaxseq import _aot
    from jaxseq._kinematics import fk

    q = jnp.zeros((2, 6))
    key = lambda r=robot: fk._key(fk._sig.bind(r, q))
    k0 = key()
    assert k0 == key(jaxseq.load_robot())  # equal robots, equal keys
    assert k0 != key(robot.with_limits(v_max=robot.v_max * 2))
    monkeypatch.setattr(_aot, "environment", lambda: "another jaxseq source tree")
    assert key() != k0
    assert _aot.fingerprint(Objective("time", 0.01)) != _aot.fingerprint(Objective("time", 0.02))


_SOLVE_KERNEL = """
import sys, jax, jax.numpy as jnp, numpy as np, pathlib
from jaxseq import _aot
_aot._STORE[:] = [pathlib.Path(sys.argv[1])]
solve = _aot.jit(lambda a, b: jnp.linalg.solve(a, b))
x = solve(jnp.array([[2.0, 1.0], [1.0, 3.0]]), jnp.array([1.0, 2.0]))
np.testing.assert_allclose(np.asarray(x), [0.2, 0.6], rtol=1e-6)
print(_aot.stats()["stored"], _aot.stats()["loaded"])
"""


@pytest.mark.slow  # a fresh process / two forced host devices
def test_stored_linear_solve_runs_in_a_fresh_process(tmp_path):
    """A stored executable with a LAPACK call, loaded by a process that never lowered one
    (the polish kernel's SIGSEGV): the first process stores it, the second loads and runs it."""
    run = lambda: subprocess.run([sys.executable, "-c", _SOLVE_KERNEL, str(tmp_path)], check=True,
                                 capture_output=True, text=True, timeout=300).stdout.split()
    assert run() == ["1", "0"]
    assert run() == ["0", "1"]


_SHARDED_KERNEL = """
import sys, json, pathlib, jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxseq import _aot
_aot._STORE[:] = [pathlib.Path(sys.argv[1])]
assert jax.device_count() == 2, jax.devices()
mesh = Mesh(np.array(jax.devices()), ("problems",))
x = jax.device_put(np.arange(8.0), NamedSharding(mesh, PartitionSpec("problems")))
scale = _aot.jit(lambda x: 3.0 * x)
y = scale(x)
z = scale(np.arange(8.0))  # the same shapes, uncommitted: not the sharded executable
print(json.dumps(dict(y=np.asarray(y).tolist(), y_devices=len(y.sharding.device_set),
                      z=np.asarray(z).tolist(), z_devices=len(z.sharding.device_set), **_aot.stats())))
"""


@pytest.mark.slow  # a fresh process / two forced host devices
def test_sharded_executable_is_stored_and_guarded(tmp_path):
    """A call on arguments spread over a 2-device mesh is stored by one process and loaded by
    the next (which neither traces nor compiles it), runs sharded in both, and a later call of
    the same shapes on an uncommitted array is not handed to that sharded executable."""
    env = dict(__import__("os").environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    run = lambda: __import__("json").loads(subprocess.run(
        [sys.executable, "-c", _SHARDED_KERNEL, str(tmp_path)], env=env, check=True, capture_output=True,
        text=True, timeout=300).stdout.strip().splitlines()[-1])
    first, second = run(), run()
    for out in (first, second):
        assert out["y"] == out["z"] == [3.0 * i for i in range(8)]
        assert out["y_devices"] == 2 and out["z_devices"] == 1
    assert first["stored"] >= 1 and first["loaded"] == 0
    assert second["loaded"] >= 1 and second["stored"] == 0


def test_host_callbacks_are_not_stored(tmp_path, monkeypatch):
    """An executable that calls back into this process's Python (a custom call the store does
    not know) runs, and is never written for another process to load."""
    from jaxseq import _aot

    monkeypatch.setattr(_aot, "_STORE", [tmp_path])
    seen = []
    f = _aot.jit(lambda x: (jax.debug.callback(seen.append, x), x + 1)[1])
    np.testing.assert_array_equal(jax.block_until_ready(f(jnp.arange(3.0))), [1.0, 2.0, 3.0])
    jax.effects_barrier()
    assert len(seen) == 1 and not list(tmp_path.glob("*.bin"))


def test_cpu_options_are_a_kernels_own(tmp_path, monkeypatch):
    """A kernel's ``cpu_options`` (here XLA:CPU's elemental emitters, which the rubber band's
    kernels and the IK compile with) key its stored executable apart from the same function's
    without them; the store-off path compiles with them too; inside another trace, where jax
    refuses options on a nested jit, the call runs as the plain jit, with tracers or with
    concrete arguments."""
    from jaxseq import _aot

    rtol = 1e-13  # float64: two emitters' sin may round its last ulps differently
    monkeypatch.setattr(_aot, "_STORE", [tmp_path])

    def wave(x):
        return jnp.sin(x) * x + 1.0

    plain, elemental = _aot.jit(wave), _aot.jit(wave, cpu_options=_aot.ELEMENTAL_EMITTERS)
    x = np.linspace(0.0, 1.0, 7)
    y = np.asarray(plain(x))
    np.testing.assert_allclose(elemental(x), y, rtol=rtol)
    assert len(list(tmp_path.glob("*.bin"))) == 2 and elemental._options() == dict(_aot.ELEMENTAL_EMITTERS)
    np.testing.assert_allclose(jax.jit(lambda v: elemental(v) * 2.0)(x), 2.0 * y, rtol=rtol)  # a tracer
    np.testing.assert_allclose(jax.jit(lambda: elemental(x) * 2.0)(), 2.0 * y, rtol=rtol)  # concrete, in a trace
    monkeypatch.setattr(_aot, "_STORE", [None])  # the store off
    np.testing.assert_allclose(elemental(x), y, rtol=rtol)
    assert elemental._top is not None


def test_compile_log_has_a_line_per_fresh_compilation(tmp_path, monkeypatch):
    """``JAXSEQ_AOT_LOG``: one JSON line per kernel compiled afresh (its name, static values,
    argument shapes, seconds), none for a call served from memory or loaded from the store:
    how docs/benchmarks.md's census of a cold suite's compilations is taken."""
    import json

    from jaxseq import _aot

    log = tmp_path / "compiles.jsonl"
    monkeypatch.setenv("JAXSEQ_AOT_LOG", str(log))
    monkeypatch.setattr(_aot, "_STORE", [tmp_path / "store"])

    def scaled(x, n):
        return x * n

    f = _aot.jit(scaled, static_argnames=("n",))
    x = jnp.arange(3.0)
    f(x, n=2)
    f(x, n=2)  # from memory
    f._memo.clear()
    f(x, n=2)  # from the store
    f(x, n=3)  # another static value: compiled
    lines = [json.loads(s) for s in log.read_text().splitlines()]
    assert [d["static"] for d in lines] == [{"n": "2"}, {"n": "3"}]
    assert all(d["name"].endswith("scaled") and d["avals"] == ["float64[3]"] for d in lines)
    assert all(d["lower_s"] >= 0 and d["compile_s"] >= 0 for d in lines)


_HOLD = ("import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT); "
         "fcntl.flock(fd, fcntl.LOCK_EX); print('held', flush=True); time.sleep(60)")


@contextlib.contextmanager
def _lock_held(entry):
    """Another process holds the compile lock of the store entry ``entry`` inside the block;
    it is killed at the end, which releases the lock."""
    entry.parent.mkdir(parents=True, exist_ok=True)
    p = subprocess.Popen([sys.executable, "-c", _HOLD, str(entry.with_suffix(".lock"))], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        yield
    finally:
        p.kill()
        p.wait()


def _entry(f, *args):
    """The store entry of the AotJit ``f`` called on ``args``."""
    from jaxseq import _aot

    return _aot.store_dir() / f"{f._key(f._sig.bind(*args))}.bin"


def test_a_second_process_waits_for_the_compilation_under_way(tmp_path, monkeypatch):
    """jaxseq._aot's compile lock (a ``flock`` of ``<key>.lock``): while another process holds it a
    caller waits, and gets False (load, do not compile) once that process's entry is there; a
    holder that hangs past LOCK_WAIT_S is given up on (False, no entry: compile on its own); a
    holder that dies releases it (True); a failed compilation releases it too; an entry stored
    just before the lock is had gives False."""
    import threading

    from jaxseq import _aot

    entry = tmp_path / "k.bin"
    with _lock_held(entry):
        threading.Timer(0.5, lambda: entry.write_bytes(b"entry")).start()
        t0 = time.monotonic()
        with _aot._compile_lock(entry) as mine:
            assert mine is False and entry.is_file() and time.monotonic() - t0 >= 0.4
        entry.unlink()
        monkeypatch.setattr(_aot, "LOCK_WAIT_S", 0.3)  # the holder hangs: given up on
        t0 = time.monotonic()
        with _aot._compile_lock(entry) as mine:
            assert mine is False and not entry.exists() and time.monotonic() - t0 >= 0.3
        monkeypatch.undo()
    with _aot._compile_lock(entry) as mine:  # its process gone, the lock is free
        assert mine is True
    try:
        with _aot._compile_lock(entry) as mine:
            raise KeyError("a failed compilation")
    except KeyError:
        pass
    with _aot._compile_lock(entry) as again:
        assert mine is True and again is True
    entry.write_bytes(b"entry")
    with _aot._compile_lock(entry) as mine:
        assert mine is False


def test_skip_busy_defers_a_key_another_process_compiles(tmp_path, monkeypatch):
    """``_aot.skip_busy()``: a call whose key another process is compiling (its lock held, no
    entry yet) raises Busy at once and compiles nothing; once that process's entry is there
    the call loads it, and with the lock free it compiles: how compile_batch lets a run and its
    precompile helper compile different kernels at the same time."""
    import json

    from jaxseq import _aot

    log = tmp_path / "compiles.jsonl"
    monkeypatch.setenv("JAXSEQ_AOT_LOG", str(log))
    monkeypatch.setattr(_aot, "_STORE", [tmp_path / "store"])
    f = _aot.jit(lambda x: x * 2 - 1)
    x = jnp.arange(3.0)
    entry = _entry(f, x)
    with _lock_held(entry):
        t0 = time.monotonic()
        with _aot.skip_busy(), pytest.raises(_aot.Busy):
            f(x)
        assert time.monotonic() - t0 < 1.0 and not log.exists() and not entry.exists()
    with _aot.skip_busy():  # the lock free: compiled (and stored) here
        np.testing.assert_array_equal(f(x), np.arange(3.0) * 2 - 1)
    assert entry.is_file() and len(log.read_text().splitlines()) == 1
    f._memo.clear()
    with _lock_held(entry), _aot.skip_busy():  # held again, but the entry is there: loaded, not Busy
        np.testing.assert_array_equal(f(x), np.arange(3.0) * 2 - 1)
    assert [json.loads(s)["avals"] for s in log.read_text().splitlines()] == [["float64[3]"]]


def test_call_all_compiles_a_busy_kernel_last(tmp_path, monkeypatch):
    """``_aot.call_all``: a kernel whose lock another process holds is called after the others
    (here the holder never stores it: after LOCK_WAIT_S this process compiles it), the results
    in the calls' order; with ``skip=False`` (a multi-process batch) strictly in order."""
    import json

    from jaxseq import _aot

    log = tmp_path / "compiles.jsonl"
    monkeypatch.setenv("JAXSEQ_AOT_LOG", str(log))
    monkeypatch.setattr(_aot, "_STORE", [tmp_path / "store"])
    monkeypatch.setattr(_aot, "LOCK_WAIT_S", 0.3)

    def plus_one(x):
        return x + 1

    def times_five(x):
        return x * 5

    f, g = _aot.jit(plus_one), _aot.jit(times_five)
    for x, skip, order in ((jnp.arange(2.0), True, ["times_five", "plus_one"]),
                           (jnp.arange(3.0), False, ["plus_one", "times_five"])):
        log.unlink(missing_ok=True)
        with _lock_held(_entry(f, x)):
            out = _aot.call_all([lambda: f(x), lambda: g(x)], skip=skip)
        np.testing.assert_array_equal(out[0], x + 1)
        np.testing.assert_array_equal(out[1], x * 5)
        assert [json.loads(s)["name"].rsplit(".", 1)[-1] for s in log.read_text().splitlines()] == order


def test_a_host_value_and_a_default_device_array_key_alike():
    """The stored key of an argument: a host value and an array on the default device key alike
    (one executable serves both), another dtype or shape does not."""
    from jaxseq import _aot

    x = np.zeros((2, 3), np.float32)
    assert _aot._aval(x) == _aot._aval(jax.device_put(x))
    assert _aot._aval(x) != _aot._aval(x.astype(np.float64)) and _aot._aval(x) != _aot._aval(x[:1])


def test_stored_only_loads_or_raises_without_compiling(tmp_path, monkeypatch):
    """``_aot.stored_only()``: a call the store lacks raises NotStored and compiles nothing (no
    log line, no entry); a stored one loads and runs; outside the block the call compiles."""
    import json

    import pytest

    from jaxseq import _aot

    log = tmp_path / "compiles.jsonl"
    monkeypatch.setenv("JAXSEQ_AOT_LOG", str(log))
    monkeypatch.setattr(_aot, "_STORE", [tmp_path / "store"])
    f = _aot.jit(lambda x: x * 3 + 1)
    x = jnp.arange(4.0)
    with _aot.stored_only(), pytest.raises(_aot.NotStored):
        f(x)
    assert not log.exists() and not list(tmp_path.glob("store/*.bin"))
    np.testing.assert_array_equal(f(x), np.arange(4.0) * 3 + 1)  # compiled and stored
    f._memo.clear()
    with _aot.stored_only():
        np.testing.assert_array_equal(f(x), np.arange(4.0) * 3 + 1)  # loaded
    assert [json.loads(s)["avals"] for s in log.read_text().splitlines()] == [["float64[4]"]]


def test_an_entry_interrupted_while_written_leaves_no_partial_file(tmp_path, monkeypatch):
    """An interruption while an entry is written (Ctrl-C, an error)
    leaves neither a partial entry nor its temporary file."""
    import pickle

    import pytest

    from jaxseq import _aot

    monkeypatch.setattr(_aot, "_STORE", [tmp_path])
    f = _aot.jit(lambda x: x - 2)

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(pickle, "dump", interrupted)
    with pytest.raises(KeyboardInterrupt):
        f(jnp.arange(3.0))
    assert list(tmp_path.iterdir()) == [] or all(p.suffix == ".lock" for p in tmp_path.iterdir())
