"""`jaxseq run` / `jaxseq init` end to end on a small instance, and their one-line errors."""

import json
import os
import pathlib

import numpy as np
import pytest

from jaxseq.app import cli
from random_instances import random_instance, write_instance


def _config(tmp_path, extra="", iterations=4, instance=None):
    write_instance(tmp_path / "inst.json", instance or random_instance(11))
    cfg = tmp_path / "exp.toml"
    cfg.write_text(f"""
name = "cli_test"
metric = "time"
[instance]
path = "inst.json"
[stop]
max_iterations = {iterations}
[ik]
include_2pi = true
[output]
dir = "{tmp_path / 'out'}"
{extra}
""")
    return cfg


# the feasibility pass's grid IK in chunks of test_pipelines.py's size (the default is 2048): one
# compiled chunk for the suite's error paths and its grid DP
SMALL_CHUNK = "[optimizer]\ngrid_ik_chunk = 256"


def test_run_writes_results_and_table(tmp_path, capsys):
    cfg = _config(tmp_path)
    out = tmp_path / "run"
    out.mkdir()  # an earlier run's folder, with the robot programs `jaxseq export` added to it
    for name in ("summary.json", "T.src", "T.dat"):
        (out / name).write_text("earlier")
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet"]) == 0
    captured = capsys.readouterr()
    text = captured.out
    # the run owns its folder: the earlier programs are gone, named in a one-line note
    assert f"removed 2 file(s) of an earlier run from {out}: T.dat, T.src" in captured.err
    for row in ("T-space (m)", "Time (s)", "C-space (rad)", "Number of iterations: 4 (rubber band", "Calculation time"):
        assert row in text
    # one breakdown: "wall W s = a x + b y + ... + other z", the parts summing to the wall clock
    wall, parts = text.split("Calculation time: wall ")[1].splitlines()[0].split(" s = ")
    names_s = [p.rsplit(" ", 1) for p in parts.split(" + ")]
    assert [n for n, _ in names_s] == ["startup", "initial solution", "compile", "rubber band",
                                      "validation and outputs", "other"]
    assert abs(sum(float(v) for _, v in names_s) - float(wall)) <= 0.05 * len(names_s) + 1e-9
    assert -0.05 <= float(names_s[-1][1]) < 0.5  # the phases cover the run: nothing big unaccounted
    s = json.loads((out / "summary.json").read_text())
    assert s["metric"] == "time" and s["iterations"] == 4 and s["engine"] == "jax"
    assert s["final"]["time"] <= s["initial"]["time"]
    assert {p.name for p in out.iterdir()} == {"summary.json", "history.csv", "tour.png", "convergence.png"}
    # collision check on by default: counted, and every entry point clear by MuJoCo C
    assert "Collision check: margin 0.01 m" in text
    assert s["collision"]["enabled"] and s["collision"]["removed_initial"] >= 0
    assert s["environment"] == []
    assert all(e["min_clearance_m"] >= s["collision"]["margin_m"] - 1e-5 for e in s["entry_points"])


def test_run_reference_writes_results(tmp_path, capsys):
    """`--reference`: the same initial solution, jaxseq.reference as the rubber band, the same
    files, validated the same way (window, limits, FK, clearance by MuJoCo C)."""
    cfg = _config(tmp_path, extra="[collision]\nmargin_m = 0.02", iterations=5)
    out = tmp_path / "ref"
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet", "--reference"]) == 0
    text = capsys.readouterr().out
    assert "Engine: reference" in text and "Number of iterations: 5" in text
    assert {p.name for p in out.iterdir()} == {"summary.json", "history.csv", "tour.png", "convergence.png"}
    s = json.loads((out / "summary.json").read_text())
    assert s["engine"] == "reference" and s["pipeline"] == "paper" and s["status"] == "max_iterations"
    assert s["iterations"] == 5 and len(s["history"]) == 6
    cost = [r["objective"] for r in s["history"]]
    assert all(b <= a for a, b in zip(cost, cost[1:])) and s["final"]["time"] == cost[-1]
    assert s["collision"]["enabled"] and s["collision"]["margin_m"] == 0.02
    assert all(e["min_clearance_m"] >= 0.02 - 1e-5 for e in s["entry_points"])
    # the start is the JAX run's: the initial costs agree to float32 rounding
    jax_out = tmp_path / "jax"
    assert cli.main(["run", str(cfg), "--out", str(jax_out), "--quiet"]) == 0
    s_jax = json.loads((jax_out / "summary.json").read_text())
    assert s["sequence"] == s_jax["sequence"]
    assert s["initial"]["time"] == pytest.approx(s_jax["initial"]["time"], rel=1e-5)


@pytest.mark.parametrize("extra, args, key", [
    ('[optimizer]\npipeline = "jaxseq"', ["--reference"], "pipeline 'jaxseq'"),
    ("[optimizer]\npolish = true", ["--reference"], "polish"),
    ("", ["--reference", "--compare"], "--compare"),
])
def test_run_reference_refuses_what_it_does_not_implement(tmp_path, capsys, extra, args, key):
    cfg = _config(tmp_path, extra)
    assert cli.main(["run", str(cfg), "--quiet", "--out", str(tmp_path / "out"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--reference" in err[0] and key in err[0], err
    assert not (tmp_path / "out").exists()


def test_init_writes_initial_solution(tmp_path, capsys):
    cfg = _config(tmp_path)
    out = tmp_path / "init"
    assert cli.main(["init", str(cfg), "--out", str(out)]) == 0
    assert "initial solution of random_11" in capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    assert s["iterations"] == 0 and s["initial"] == s["final"]
    assert s["status"] == cli.INIT_STATUS  # not a stop rule's "max_iterations"
    assert sorted(p.name for p in out.iterdir()) == ["history.csv", "summary.json", "tour.png"]  # no empty plot


@pytest.mark.parametrize("extra, key", [
    ("[optimizer]\nbogus = 1", "optimizer.bogus: unknown key"),
    ("[optimizer]\ndk0 = 2.0", "optimizer.dk0: must be in (0, 1]"),
    ("[optimizer]\norientation_start = 3", "optimizer.orientation_start: expected one of middle, current, got an integer"),
])
def test_bad_optimizer_keys_are_one_line_errors(tmp_path, capsys, extra, key):
    cfg = _config(tmp_path, extra)
    assert cli.main(["run", str(cfg), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(cfg) in err[0] and key in err[0]
    assert not (tmp_path / "out").exists()


def test_missing_config_is_a_one_line_error(tmp_path, capsys):
    assert cli.main(["run", str(tmp_path / "nope.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.toml" in err[0]


def test_unreachable_task_is_a_one_line_error(tmp_path, capsys):
    assert cli.main(["run", str(_unreachable(tmp_path)), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'t2'" in err[0] and "no feasible configuration anywhere in its window" in err[0]
    assert err[0].endswith("out of reach: no arm pose reaches any of these goals")


def test_compare_gives_the_paper_run_its_method_keys_and_the_ik_chunk(tmp_path, monkeypatch):
    """--compare: the paper run takes the config's keys of its own method and grid_ik_chunk
    (its window search shares the grid's compiled IK), not the jaxseq pipeline's keys."""
    import types

    from jaxseq import OptimizerSettings, Status

    cfg = _config(tmp_path, "[optimizer]\ngrid_ik_chunk = 256\ndk0 = 0.05\ngrid_n_k = 4\npolish = false")
    seen = []

    def first_run_only(cfg, robot, problem, settings, out, phases, engine="jax"):
        seen.append((out.name, settings))
        return types.SimpleNamespace(status=Status.INTERRUPTED)  # ends --compare after this run

    monkeypatch.setattr(cli, "_run_one", first_run_only)
    assert cli.main(["run", str(cfg), "--out", str(tmp_path / "cmp"), "--quiet", "--compare"]) == 130
    [(name, paper)] = seen
    assert name == "paper" and paper.pipeline == "paper"
    assert paper.grid_ik_chunk == 256 and paper.dk0 == 0.05
    default = OptimizerSettings.for_pipeline("paper")  # the jaxseq pipeline's keys are not the paper's
    assert default.grid_n_k != 4 and default.dk0 != 0.05 and default.grid_ik_chunk != 256
    assert paper.grid_n_k == default.grid_n_k and paper.polish == default.polish


def _box_around(point, half=0.35):
    return {"boxes": [{"name": "cage", "pos": [float(x) for x in point], "half_size": [half] * 3}]}


def test_task_where_everything_collides_is_a_one_line_error(tmp_path, capsys):
    data = random_instance(12)
    for p in data["tasks"][2]["points"]:
        p[1] -= 0.3  # 0.7 m from the other tasks, so the box below blocks t2 only
    t2 = np.asarray(data["tasks"][2]["points"])
    normal = np.asarray(data["tasks"][2]["normals"][0])
    # a box around the wrist's place above task t2 (tool along the normal): every branch hits it
    data["environment"] = _box_around(t2.mean(axis=0) + 0.41 * normal, 0.15)
    # t2's window is its middle only (other orientations would miss the box)
    data["tasks"][2]["window_deg"] = {"a": [90, 90], "b": [0, 0], "c": [5, 5]}
    cfg = _config(tmp_path, SMALL_CHUNK, instance=data)
    assert cli.main(["run", str(cfg), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'t2'" in err[0] and "every in-range IK solution collides" in err[0], err
    assert " vs cage at " in err[0], err  # the pair nearest to contact names the box
    assert not (tmp_path / "out").exists()


def test_out_of_range_home_refused_before_any_optimisation(tmp_path, capsys, monkeypatch):
    """issue 14: a home outside the datasheet ranges is one line, before the initial solution
    (nothing is compiled: the optimiser's start is replaced by a failure here)."""
    from jaxseq import _pipeline

    def no_optimisation(*args, **kwargs):
        raise AssertionError("the optimiser started")

    monkeypatch.setattr(_pipeline, "initial_solution", no_optimisation)
    data = random_instance(11)
    data["home"] = [0.0, -1.5, 1.5, 0.0, 10.0, 0.0]  # A5 = 10 rad, range +-130 deg
    cfg = _config(tmp_path, instance=data)
    assert cli.main(["run", str(cfg), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "inst.json: home[4] (A5) = 10 rad (573.0 deg) is outside its range [-130, 130] deg" in err[0]
    assert not (tmp_path / "out").exists()


def test_run_refuses_a_colliding_result(tmp_path):
    """A result whose chosen configuration collides (here: an obstacle the optimiser did not
    see) is refused when written: ResultError naming the entry point, nothing written."""
    import dataclasses

    import mujoco

    import jaxseq
    from jaxseq import optimize
    from jaxseq.app._report import ResultError, result_files, write_outputs

    cfg = jaxseq.load_config(_config(tmp_path))
    robot = cfg.load_robot()
    problem = cfg.load_problem()
    settings = cfg.settings()
    res = optimize(problem, cfg, robot=robot, rba=cfg.rubber_band(settings), settings=settings)
    d = mujoco.MjData(robot.mj_model)
    d.qpos[:] = np.asarray(res.final_eps.q[1], np.float64)
    mujoco.mj_kinematics(robot.mj_model, d)
    wrist = d.xpos[robot.mj_model.body("link_5").id]
    obstacle = jaxseq.load_problem  # the same instance, plus a box at entry point 1's wrist
    data = json.loads(cfg.instance.read_text())
    data["environment"] = _box_around(wrist, 0.05)
    path = write_instance(tmp_path / "with_box.json", data)
    bad = dataclasses.replace(res, problem=dataclasses.replace(problem, environment=obstacle(path).environment))
    out = tmp_path / "refused"
    with pytest.raises(ResultError, match=r"entry point 1 \(task '.*'\): the chosen configuration collides"):
        write_outputs(out, result_files(bad, robot, "x"))
    assert not out.exists()


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def _unreachable(tmp_path):
    """A config whose optimisation fails with "out of reach" as soon as it starts (its task t2
    5 m further away): an output error reported instead proves the output folder was checked
    before any compute.  The run that does start shares the small chunk, and t2's window is its
    middle only: 64 goals to find out of reach, not 3,072, in the grid shape of the
    everything-collides test."""
    data = random_instance(12)
    for p in data["tasks"][2]["points"]:
        p[0] += 5.0
    data["tasks"][2]["window_deg"] = {"a": [90, 90], "b": [0, 0], "c": [5, 5]}
    return _config(tmp_path, SMALL_CHUNK, instance=data)


def _sweep_file(tmp_path, cfg):
    path = tmp_path / "sweep.toml"
    path.write_text(f'base = "{cfg.name}"\n[grid]\na_half_width_deg = [60]\nb_half_width_deg = [15]\n'
                    f'c_range_deg = [[0, 10]]\n')
    return path


@pytest.mark.parametrize("command", ["run", "init", "sweep"])
@pytest.mark.parametrize("where, expect", [
    ("file", "exists and is a file, not a folder"),
    ("under_file", "is a file, not a folder"),
    ("foreign", "not empty and holds no jaxseq results (notes.txt)"),
])
def test_impossible_output_is_one_line_before_compute(tmp_path, capsys, command, where, expect):
    cfg = _unreachable(tmp_path)
    (tmp_path / "f").write_text("x")
    out = {"file": tmp_path / "f", "under_file": tmp_path / "f" / "run"}.get(where, tmp_path / "mine")
    if where == "foreign":
        out.mkdir()
        (out / "notes.txt").write_text("mine")
    target = str(_sweep_file(tmp_path, cfg) if command == "sweep" else cfg)
    argv = [command, target, "--out", str(out)] + (["--quiet"] if command != "init" else [])
    assert cli.main(argv) == 2
    line = _one_error_line(capsys)
    assert str(out) in line and expect in line, line
    assert (tmp_path / "f").read_text() == "x"
    assert where != "foreign" or sorted(p.name for p in out.iterdir()) == ["notes.txt"]


HOLDER = """
import sys, time
from jaxseq.app._outdir import claim_output
with claim_output(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(120)
"""


@pytest.mark.parametrize("compare", [False, True])
def test_second_run_into_a_locked_folder_is_refused(tmp_path, capsys, compare):
    """Another process holds the folder (as a running `jaxseq run` does): refused in one line
    naming the folder and that process, before any compute; the folder is untouched.
    ``--compare`` writes OUT/paper and OUT/jaxseq, and each is locked."""
    import subprocess
    import sys

    out = tmp_path / "run"
    held = out / "paper" if compare else out
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(held)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert holder.stdout.readline().strip() == "locked"
        argv = ["run", str(_unreachable(tmp_path)), "--out", str(out), "--quiet"] + (["--compare"] if compare else [])
        assert cli.main(argv) == 2
        line = _one_error_line(capsys)
        assert str(held) in line and f"another jaxseq process (pid {holder.pid})" in line, line
        assert not held.exists()
    finally:
        holder.kill()
        holder.wait()


NOBODY = """
import contextlib, io, json, os, sys
import jaxseq, jaxseq.app.cli, jaxseq._optimize, jaxseq.app._sweep, jaxseq.app._export, jaxseq.app._render, jaxseq.app._outdir
os.setgid(65534)
os.setuid(65534)
out = []
for argv in json.loads(sys.argv[1]):  # each command as its own main(), its stderr apart
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = jaxseq.app.cli.main(argv)
    out.append([rc, err.getvalue()])
print(json.dumps(out))
"""


@pytest.mark.skipif(os.geteuid() != 0, reason="drops to uid 65534 (nobody), which needs root")
def test_folder_without_write_permission_is_one_line():
    """As a user without write permission on the output's parent, `run` and `sweep`: exit 2,
    one line, before any compute (the instance is unreachable, as in the tests above).  Both
    commands in one process of that user (one import of the package, not two)."""
    import shutil
    import subprocess
    import sys
    import tempfile

    d = pathlib.Path(tempfile.mkdtemp(prefix="jaxseq_perm_"))  # under /tmp, not the root-only pytest folder
    try:
        d.chmod(0o755)
        cfg = _unreachable(d)
        (d / "locked").mkdir(mode=0o755)  # owned by root: nobody may not write into it
        commands = {"run": cfg, "sweep": _sweep_file(d, cfg)}
        argvs = [[c, str(target), "--out", str(d / "locked" / c), "--quiet"] for c, target in commands.items()]
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path), JAXSEQ_CACHE_DIR="")
        p = subprocess.run([sys.executable, "-c", NOBODY, json.dumps(argvs)], capture_output=True, text=True, env=env,
                           timeout=300)
        assert p.returncode == 0, p.stderr
        results = json.loads(p.stdout.strip().splitlines()[-1])
        for c, (rc, stderr) in zip(commands, results):
            err = stderr.strip().splitlines()
            out = d / "locked" / c
            assert rc == 2 and len(err) == 1, (c, stderr)
            assert str(out) in err[0] and "cannot write into" in err[0] and "ermission denied" in err[0], (c, err)
    finally:
        shutil.rmtree(d)


def test_polish_line_says_off_only_when_off():
    """An interrupted polish (on, no round finished) is not reported as "off"."""
    from jaxseq._rubber_band import Status

    from jaxseq._polish import PolishInfo

    assert cli._polish_line(False, (), Status.MAX_ITERATIONS) == "off"
    line = cli._polish_line(True, (), Status.INTERRUPTED)
    assert "off" not in line and "interrupted" in line
    rounds = (PolishInfo(True, 2.0, 1.5, 0, 10, 1.0), PolishInfo(False, 1.5, 1.5, -1, 10, 1.0))
    assert cli._polish_line(True, rounds, Status.CONVERGED) == "2 rounds, cost 2.0000 -> 1.5000"


def test_export_through_main_adds_programs_to_the_run_folder(tmp_path, capsys):
    """`jaxseq export RUN --format krl` via cli.main: exit 0, prints the .src/.dat it wrote,
    and the run's own files stay (export adds to a run folder, a run replaces it)."""
    import shutil

    run = tmp_path / "test_a"
    run.mkdir()
    shutil.copy(pathlib.Path(__file__).parent / "data" / "summary_test_a.json", run / "summary.json")
    assert cli.main(["export", str(run), "--format", "krl"]) == 0
    printed = [pathlib.Path(line) for line in capsys.readouterr().out.split()]
    assert sorted(p.suffix for p in printed) == [".dat", ".src"] and all(p.parent == run for p in printed)
    assert sorted(p.name for p in run.iterdir()) == sorted(["summary.json"] + [p.name for p in printed])
    src = next(p for p in printed if p.suffix == ".src").read_text()
    assert src.lstrip().upper().startswith(("&", "DEF"))


def test_run_without_config_uses_the_working_directory_default(tmp_path, capsys, monkeypatch):
    """`jaxseq run` with no CONFIG reads ./configs/default.toml: here one whose task t2 is out of
    reach, so the run fails with that task's one-line error (and not on another config)."""
    (tmp_path / "configs").mkdir()
    cfg = _unreachable(tmp_path / "configs")
    cfg.rename(tmp_path / "configs" / "default.toml")
    monkeypatch.chdir(tmp_path)
    assert cli.main(["run", "--out", str(tmp_path / "run"), "--quiet"]) == 2
    line = _one_error_line(capsys)
    assert "t2" in line and "out of reach" in line, line
    assert cli._default_config() == tmp_path / "configs" / "default.toml"
    monkeypatch.chdir(tmp_path / "configs")  # no configs/ here: the checkout's default (test B)
    assert cli._default_config() == pathlib.Path(__file__).resolve().parents[1] / "configs" / "default.toml"


CHILD = """
import signal
# Ctrl-C as in a terminal: a suite started as a shell's background job (`pytest &`) runs with
# SIGINT ignored, and its children inherit that; Python then keeps it ignored
signal.signal(signal.SIGINT, signal.default_int_handler)
import json, sys
import jax
from jax import monitoring
from jaxseq.app import cli

counts = {"requests": 0, "hits": 0}
names = {"/jax/compilation_cache/compile_requests_use_cache": "requests", "/jax/compilation_cache/cache_hits": "hits"}
monitoring.register_event_listener(lambda event, **kw: names.get(event) and counts.__setitem__(
    names[event], counts[names[event]] + 1))
setup = cli._setup_jax


def exact_count():  # cli's own cache settings, then every compilation persisted (not only those over 0.2 s),
    setup()         # so the second process's count below is exact
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


cli._setup_jax = exact_count
try:
    rc = cli.main(sys.argv[2:])
finally:
    pathlib = __import__("pathlib")
    pathlib.Path(sys.argv[1]).write_text(json.dumps(counts))
sys.exit(rc)
"""


@pytest.mark.slow  # two real float32 processes: kernels only the slow tier's float32 tests share
def test_cli_progress_cache_and_ctrl_c_in_real_processes(tmp_path, request):
    """Two real `jaxseq run` processes without --quiet, JAXSEQ_CACHE_DIR set:

    1. runs 2 iterations: the RBA progress bar is drawn on stderr, and the compiled kernels
       are in JAXSEQ_CACHE_DIR;
    2. the same problem with a long iteration budget, sent a real SIGINT once its bar has
       counted an iteration: exit 130, and the best tour so far is written (status
       interrupted, validated entry points); it compiled nothing: every one of its
       compilation requests was a hit of the persistent cache (jax.monitoring events).

    The cache folder is the suite's own (conftest.py), so process 1 loads what the other tests
    of this float32 pipeline stored (tests/test_batch_float32.py) or stores it for them; with the
    suite's cache off, pytest's (.pytest_cache), kept between test sessions."""
    import signal
    import subprocess
    import sys
    import time

    from jaxseq.app._cache import cache_dir

    cache = cache_dir() or request.config.cache.mkdir("jaxseq_xla")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path), JAXSEQ_CACHE_DIR=str(cache))
    short = _config(tmp_path, iterations=2)
    p1 = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path / "c1.json"), "run", str(short), "--out",
                         str(tmp_path / "one")], capture_output=True, text=True, env=env, timeout=1800)
    assert p1.returncode == 0, p1.stderr[-3000:]
    assert "rubber band" in p1.stderr and "2/2" in p1.stderr, p1.stderr[-2000:]  # the progress bar, at its end
    first = json.loads((tmp_path / "c1.json").read_text())
    entries = [p for p in cache.rglob("*") if p.is_file()]
    assert first["requests"] > 0 and entries, first

    long = tmp_path / "long.toml"
    long.write_text(short.read_text().replace("max_iterations = 2", "max_iterations = 100000"))
    out = tmp_path / "two"
    p2 = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path / "c2.json"), "run", str(long), "--out",
                           str(out)], stderr=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
    seen = b""
    deadline = time.monotonic() + 1800
    while b"rubber band" not in seen or not any(f"| {n}/100000".encode() in seen for n in range(1, 10)):
        chunk = os.read(p2.stderr.fileno(), 4096)  # tqdm redraws with \r: read bytes, not lines
        assert chunk and time.monotonic() < deadline, seen.decode(errors="replace")[-2000:]
        seen += chunk
    p2.send_signal(signal.SIGINT)
    stdout, rest = p2.communicate(timeout=300)
    assert p2.returncode == 130, (seen + rest).decode(errors="replace")[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and 1 <= s["iterations"] < 100000, s["status"]
    assert s["final"]["time"] <= s["initial"]["time"] and len(s["entry_points"]) == 4
    assert {p.name for p in out.iterdir()} == {"summary.json", "history.csv", "tour.png", "convergence.png"}
    assert "Status: interrupted" in stdout.decode(), stdout.decode()[-2000:]
    second = json.loads((tmp_path / "c2.json").read_text())
    assert second["requests"] > 0 and second["hits"] == second["requests"], second
