"""`jaxseq sweep` over 2 processes on localhost (jax.distributed, CPU devices, gloo):
the same rows as one process, a killed process ends the other with one line, and the
checkpoint of a 2-process sweep is refused by a run over another process count.

The sweep: 2 random instances (4 and 3 tasks) x 2 a-windows x 2 seeds, 5 iterations
(test_sweep.py's: 8 cells, one batch of 4 rows per process).  The single-process run is
test_sweep.py's own sweep, so it loads the executables that file stored (the suite's
executable store, conftest.py) instead of compiling a batch of its own.  The processes
run the ``jaxseq`` command line in float64, as these tests do.
"""

import os
import pickle
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

import jaxseq
from jaxseq.app import _distributed, _sweep
from test_sweep import _write_sweep

KILL_BOUND_S = 120  # after the kill, the survivor must be gone: its next collective fails at once
# (compiling the batch first, from the persistent cache or not, fits well inside)
CLI = r"""
import sys
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
from jaxseq.app import cli
sys.exit(cli.main(sys.argv[1:]))
"""


def _port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _launch(args, n=2, quiet=(True, True), extra_env=None):
    """``n`` processes of ``jaxseq sweep args`` joined on a free localhost port."""
    port = _port()
    procs = []
    for i in range(n):
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path), JAX_PLATFORMS="cpu",
                   JAXSEQ_COORDINATOR=f"localhost:{port}", JAXSEQ_NUM_PROCESSES=str(n), JAXSEQ_PROCESS_ID=str(i),
                   **(extra_env or {}))
        env.pop("XLA_FLAGS", None)  # one CPU device per process
        procs.append(subprocess.Popen([sys.executable, "-c", CLI, "sweep", *args] + (["--quiet"] if quiet[i] else []),
                                      env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    return procs


@pytest.fixture(scope="module")
def runs(robot, tmp_path_factory):
    """The sweep over one process (in this one) and over 2 (`jaxseq sweep`, float64)."""
    d = tmp_path_factory.mktemp("dist")
    path = _write_sweep(d)
    procs = _launch([str(path), "--out", str(d / "two")])
    one = _sweep.run_sweep(_sweep.load_sweep(path), d / "one", robot=robot)
    outs = [p.communicate(timeout=900) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    return path, one, outs


@pytest.mark.slow  # two real processes, each compiling its own sharded kernels
def test_two_processes_same_rows(runs):
    """Every cell's row equals the single-process sweep's (axes, task count, initial and
    final metrics, iterations, status: all but the times); process 0 alone wrote the
    outputs and prints the table, process 1 prints nothing."""
    path, one, outs = runs
    d = path.parent
    assert sorted(p.name for p in (d / "two").iterdir()) == ["checkpoint.pkl", "sweep.csv", "sweep.json", "sweep.png"]
    assert "Results:" in outs[0][0] and outs[1][0] == ""
    two = (d / "two" / "sweep.csv").read_text().splitlines()
    ref = (d / "one" / "sweep.csv").read_text().splitlines()
    assert len(two) == len(ref) == 9 and two[0] == ref[0]
    head = ref[0].split(",")
    keep = [j for j, k in enumerate(head) if k not in ("init_s", "wall_s")]
    for a, b in zip(two[1:], ref[1:]):
        a, b = a.split(","), b.split(",")
        assert [a[j] for j in keep] == [b[j] for j in keep], (a, b)  # the same digits: the same floats
    ck = pickle.loads((d / "two" / _sweep.CHECKPOINT).read_bytes())
    assert ck["processes"] == 2 and sorted(ck["starts"]) == list(range(8))
    for c in one.sweep.cells:  # the starts each process computed for its own cells, gathered
        ref_ck = pickle.loads((d / "one" / _sweep.CHECKPOINT).read_bytes())
        np.testing.assert_array_equal(ck["starts"][c.index]["eps0"].k, ref_ck["starts"][c.index]["eps0"].k)


@pytest.mark.slow  # two real processes, each compiling its own sharded kernels
def test_other_process_count_refused(runs, robot):
    """A checkpoint of 2 processes, resumed by one: one line, nothing written."""
    path, _, _ = runs
    out = path.parent / "two"
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    with pytest.raises(jaxseq.ConfigError) as e:
        _sweep.run_sweep(_sweep.load_sweep(path), out, robot=robot)
    msg = str(e.value)
    assert "over 2 process(es), this run has 1; rerun over 2 or with --fresh" in msg and "\n" not in msg
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before


@pytest.mark.slow  # two real processes, each compiling its own sharded kernels
def test_killed_process_ends_the_other(runs, tmp_path):
    """SIGKILL process 1 once process 0 compiles the batch (long stop rule, starts taken
    from the finished sweep's checkpoint): process 0 exits within KILL_BOUND_S with exit
    3 and one `lost contact` line, leaving the checkpoint and no outputs."""
    path, one, _ = runs
    long = _write_sweep(tmp_path)
    (tmp_path / "base.toml").write_text((tmp_path / "base.toml").read_text().replace(
        "max_iterations = 5", "max_iterations = 100000"))
    sweep = _sweep.load_sweep(long)
    out = tmp_path / "killed"
    out.mkdir()
    starts = pickle.loads((path.parent / "one" / _sweep.CHECKPOINT).read_bytes())["starts"]
    (out / _sweep.CHECKPOINT).write_bytes(pickle.dumps(dict(
        version=_sweep.CHECKPOINT_VERSION, fingerprint=sweep.fingerprint(), starts=starts, groups={}, processes=2)))
    p0, p1 = _launch([str(long), "--out", str(out)], quiet=(False, True))
    for line in p0.stderr:
        if "compiling" in line:
            break
    p1.send_signal(signal.SIGKILL)
    t0 = time.monotonic()
    try:
        _, err = p0.communicate(timeout=KILL_BOUND_S)
    finally:
        p0.kill()
        p1.communicate()
    assert time.monotonic() - t0 < KILL_BOUND_S
    assert p0.returncode == _distributed.EXIT_PEER_LOST, err[-3000:]
    lines = [l for l in err.replace("\r", "\n").splitlines() if l.startswith("jaxseq: error:")]
    assert len(lines) == 1 and "process 0 of 2: lost contact with another process" in lines[0], err[-3000:]
    assert "run the same command over 2 processes to resume" in lines[0]
    assert sorted(p.name for p in out.iterdir()) == [_sweep.CHECKPOINT]
    assert pickle.loads((out / _sweep.CHECKPOINT).read_bytes())["fingerprint"] == sweep.fingerprint()


@pytest.mark.parametrize("env, message", [
    ({"JAXSEQ_COORDINATOR": "localhost:1"}, "set without JAXSEQ_NUM_PROCESSES, JAXSEQ_PROCESS_ID"),
    ({"JAXSEQ_COORDINATOR": "h:1", "JAXSEQ_NUM_PROCESSES": "2", "JAXSEQ_PROCESS_ID": "2"}, "must be in [0, "),
    ({"JAXSEQ_COORDINATOR": "h:1", "JAXSEQ_NUM_PROCESSES": "two", "JAXSEQ_PROCESS_ID": "0"}, "expected integers"),
])
def test_environment_errors(env, message):
    with pytest.raises(_distributed.DistributedError, match=message.replace("[", r"\[")):
        _distributed.initialize_from_env(env)


def test_environment_one_process():
    """No variables, one process named, or a one-task SLURM step: nothing to join."""
    for env in ({}, {"JAXSEQ_COORDINATOR": "h:1", "JAXSEQ_NUM_PROCESSES": "1", "JAXSEQ_PROCESS_ID": "0"},
                {"SLURM_STEP_NUM_TASKS": "1", "SLURM_JOB_ID": "7"}):
        assert _distributed._settings(env) is None
    assert _distributed._settings({"SLURM_STEP_NUM_TASKS": "4"}) == {}  # jax reads SLURM's own variables
