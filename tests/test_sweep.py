"""Sweeps: batched rubber band over problems (padding, same answer as alone), checkpoint and
resume, 2 forced host devices, and the sweep file's one-line errors.

One small sweep (2 random instances of 4 and 3 tasks x 2 a-windows x seeds 0/1, 5
iterations) is run once per module and shared; the optimiser's static settings equal
those of test_rubber_band.py so the single-problem step compiles once per session.
"""

import json
import os
import pathlib
import pickle
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import jaxseq
from jaxseq.app import _sweep
from jaxseq._buckets import pad_problem
from jaxseq._entry_points import neighbours, tour_cost
from random_instances import random_instance, write_instance

N_ITER = 5  # the 3-task instance wraps around its tour, the 4-task one does not
SAME_RTOL = 1e-6  # batched and alone: one driver, per-row arithmetic independent of the batch (float32: test_batch_float32.py)
DEVICES_RTOL = 1e-9  # sharding splits the problem axis only: per-problem arithmetic is the same
PAD_ATOL = 1e-12  # padded tasks add exact zeros; only the summation order of the tour sum may change


def _write_sweep(d: pathlib.Path, extra_grid: str = "", base_extra: str = "") -> pathlib.Path:
    write_instance(d / "i4.json", random_instance(21, n_tasks=4))
    write_instance(d / "i3.json", random_instance(22, n_tasks=3))
    (d / "base.toml").write_text(f"""
metric = "time"
[instance]
path = "i4.json"
window_deg = {{ a = [30, 150], b = [-15, 15], c = [0, 10] }}
[stop]
max_iterations = {N_ITER}
[ik]
include_2pi = true
{base_extra}
""")
    grid = {"instance": '["i4.json", "i3.json"]', "a_half_width_deg": "[30, 60]", "seed": "[0, 1]"}
    if extra_grid:  # replaces an axis of the same name
        key, val = (x.strip() for x in extra_grid.split("=", 1))
        grid[key] = val
    grid_text = "\n".join(f"{k} = {v}" for k, v in grid.items())
    path = d / "sweep.toml"
    path.write_text(f"""
name = "tiny"
base = "base.toml"
[grid]
{grid_text}
[output]
dir = "{d / 'out'}"
""")
    return path


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    return _write_sweep(d).parent


@pytest.fixture(scope="module")
def done(robot, sweep_dir):
    sweep = _sweep.load_sweep(sweep_dir / "sweep.toml")
    return _sweep.run_sweep(sweep, sweep_dir / "out", robot=robot)


def test_outputs_validated_and_tidy(done, sweep_dir):
    out = sweep_dir / "out"
    assert {"sweep.csv", "sweep.png", "sweep.json", "checkpoint.pkl"} <= {p.name for p in out.iterdir()}
    rows = (out / "sweep.csv").read_text().splitlines()
    assert rows[0].split(",") == list(_sweep.CSV_FIELDS) and len(rows) == 1 + 8
    assert (out / "sweep.png").read_bytes()[:4] == b"\x89PNG"
    cells = json.loads((out / "sweep.json").read_text())["cells"]
    assert len(cells) == 8 and all(len(c["entry_points"]) == c_n for c, c_n in
                                   zip(cells, [r["n_tasks"] for r in done.rows]))
    for r in done.rows:
        assert r["iterations"] == N_ITER and r["status"] == "max_iterations"
        assert r["final_time"] <= r["initial_time"]
    # seed 1 starts elsewhere than seed 0 (same instance and window), inside its window
    by = {(r["instance"], r["a_half_width_deg"], r["seed"]): r for r in done.rows}
    assert by[("i4", 30.0, 1)]["initial_time"] != by[("i4", 30.0, 0)]["initial_time"]
    starts = pickle.loads((out / _sweep.CHECKPOINT).read_bytes())["starts"]
    for c in done.sweep.cells:
        abc = np.degrees(np.asarray(starts[c.index]["eps0"].abc))
        w = np.asarray(c.window_deg)
        assert np.all(abc >= w[:, 0] - 1e-9) and np.all(abc <= w[:, 1] + 1e-9), (c, abc)


def test_each_cell_as_alone(robot, done):
    """Every seed-0 cell of the batch ends where `jaxseq.optimize` of that cell alone ends."""
    sweep = done.sweep
    settings = sweep.settings()
    for cell, row in zip(sweep.cells, done.rows):
        if cell.seed:
            continue  # seeded starts exist only in sweeps
        alone = jaxseq.optimize(cell.problem(), robot=robot, rba=sweep.rubber_band(cell.metric), settings=settings)
        assert alone.iterations == row["iterations"]
        for m in ("tspace", "cspace", "time"):
            np.testing.assert_allclose(row[f"final_{m}"], alone.final[m], rtol=SAME_RTOL, err_msg=f"cell {cell}")
            np.testing.assert_allclose(row[f"initial_{m}"], alone.initial[m], rtol=SAME_RTOL)


def test_padding_adds_exact_zero(done, robot):
    """A problem padded with copies of its last task has the same tour cost and the same
    neighbours of every real entry point."""
    cell = done.sweep.cells[[r["n_tasks"] for r in done.rows].index(3)]
    from jaxseq import initial_solution

    rba = done.sweep.rubber_band("time")
    _, prob, eps = initial_solution(robot, cell.problem(), rba)[:3]
    big_prob, big_eps = pad_problem(prob, eps, 6, int(prob.tasks.coeffs.shape[1]) + 3)
    # jitted, with the objective traced, as the batched kernels take it (ObjectiveArrays): one
    # compilation per shape for the three metrics (eagerly, their few hundred operations compile one by one)
    cost = jax.jit(lambda obj, prob, eps: tour_cost(prob, eps, obj.pair_cost(prob)))
    nbrs = jax.jit(lambda obj, prob, eps, i: neighbours(prob, eps, i, obj.pair_cost(prob)))
    for m in ("tspace", "cspace", "time"):
        obj = jaxseq.Objective(m).arrays(eps.k.dtype)
        np.testing.assert_allclose(cost(obj, big_prob, big_eps), cost(obj, prob, eps), rtol=0, atol=PAD_ATOL)
        for i in range(3):
            a, b = nbrs(obj, prob, eps, i), nbrs(obj, big_prob, big_eps, i)
            for x, y in zip(a, b):
                np.testing.assert_allclose(x, y, rtol=0, atol=PAD_ATOL)


def test_interrupt_and_resume(robot, done, tmp_path, monkeypatch):
    sweep = _sweep.load_sweep(_write_sweep(tmp_path))
    out = tmp_path / "resumed"
    seen = []

    def stop_midway(states):
        seen.append(sum(s.iteration for s in states))
        if seen[-1] >= 2 * len(states):  # about two iterations per cell booked
            raise KeyboardInterrupt

    first = _sweep.run_sweep(sweep, out, robot=robot, callback=stop_midway)
    assert first.interrupted and not (out / "sweep.csv").exists()
    ck = pickle.loads((out / _sweep.CHECKPOINT).read_bytes())
    booked = [s.iteration for s in ck["groups"]["time"]["snapshot"].states]
    assert sum(booked) == seen[-1] and 0 < max(booked) < N_ITER

    import jaxseq._pipeline

    def no_restart(*a, **k):
        raise AssertionError("initial solutions must come from the checkpoint")

    monkeypatch.setattr(jaxseq._pipeline, "start", no_restart)
    seen.clear()
    second = _sweep.run_sweep(sweep, out, robot=robot, callback=lambda s: seen.append([x.iteration for x in s]))
    assert not second.interrupted
    assert seen[0] == booked  # the first report is the restored state: booked iterations are not redone
    for a, b in zip(second.rows, done.rows):
        for key in ("initial_time", "final_time", "final_cspace", "final_tspace", "iterations"):
            assert a[key] == b[key], (key, a, b)
    # a finished sweep rerun reads everything from the checkpoint
    seen.clear()
    third = _sweep.run_sweep(sweep, out, robot=robot, callback=lambda s: seen.append(1))
    assert seen == [] and [r["final_time"] for r in third.rows] == [r["final_time"] for r in done.rows]


@pytest.mark.slow  # kernels of shapes no other test compiles, or a process of its own
def test_gathered_calls_same_finals(robot, done, sweep_dir, tmp_path, monkeypatch):
    """Calls that gather the running problems into a smaller bucket end every cell where
    calls over all 8 rows (the fixture: one bucket) end it.

    With 8 cells a batch uses one bucket; calls of 4 rows are forced here, and used: by
    the Stage-1 starts (a few problems need one at a time) and by Stage 2 once half the
    cells have finished.  A call's row count may change a row's last ulp, never its
    decisions (:mod:`jaxseq._batch`), so the finals agree (SAME_RTOL)."""
    from jaxseq import _batch

    out = tmp_path / "gathered"
    out.mkdir()
    full = pickle.loads((sweep_dir / "out" / _sweep.CHECKPOINT).read_bytes())
    sweep = _sweep.load_sweep(sweep_dir / "sweep.toml")
    (out / _sweep.CHECKPOINT).write_bytes(pickle.dumps(dict(  # the fixture's starts: no initial solutions
        version=_sweep.CHECKPOINT_VERSION, fingerprint=sweep.fingerprint(), starts=full["starts"], groups={})))
    sizes = {"start": set(), "advance": set()}

    def recording(name, kernel):
        def call(*a):
            sizes[name].add(int(a[6 if name == "start" else 7].shape[0]))
            return kernel(*a)
        return call

    monkeypatch.setattr(_batch, "_buckets", lambda P, n_devices: sorted({P, P // 2}))
    monkeypatch.setattr(_batch, "batched_start", recording("start", _batch.batched_start))
    monkeypatch.setattr(_batch, "batched_advance", recording("advance", _batch.batched_advance))
    res = _sweep.run_sweep(sweep, out, robot=robot)
    assert sizes == {"start": {4, 8}, "advance": {4, 8}}, sizes
    for a, b in zip(res.rows, done.rows):
        assert a["iterations"] == b["iterations"]
        for m in ("tspace", "cspace", "time"):
            np.testing.assert_allclose(a[f"final_{m}"], b[f"final_{m}"], rtol=SAME_RTOL, err_msg=str(a))


_TWO_DEVICES = r"""
import sys, json
sys.path.insert(0, {tests!r})
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
assert jax.device_count() == 2, jax.devices()
from jaxseq import _batch
from jaxseq.app import _sweep
from jaxseq.app._cache import setup_compile_cache
setup_compile_cache()  # the suite's persistent cache and executable store (conftest.py): a second run loads
seen = []  # how each Stage-2 call's problem-axis arrays (inputs and result) are laid out over the devices

def layout(tree):
    return sorted({{(str(x.sharding.spec[0]) if getattr(x.sharding, "spec", ()) else None, len(x.sharding.device_set),
                    tuple(sorted(s.data.shape[0] for s in x.addressable_shards)), x.shape[0])
                   for x in jax.tree.leaves(tree) if getattr(x, "ndim", 0)}})

def recording(*a):
    out = advance(*a)
    seen.append(dict(settings=layout(a[4]), prob=layout(a[5]), eps=layout(a[6]), state=layout(a[10]),
                     result=layout(out)))
    return out

advance, _batch.batched_advance = _batch.batched_advance, recording
res = _sweep.run_sweep(_sweep.load_sweep({path!r}), {out!r})
print(json.dumps(dict(finals=[[r["final_time"], r["final_cspace"], r["iterations"]] for r in res.rows],
                      layouts=[{{k: [list(x) for x in v] for k, v in d.items()}} for d in seen])))
"""


@pytest.mark.slow  # kernels of shapes no other test compiles, or a process of its own
def test_two_host_devices_same_finals(done, sweep_dir, tmp_path):
    """The seed-0 cells (2 per device) on 2 forced host devices end where they end on one,
    and the batch's arrays are sharded over both devices (not merely equal finals).

    Seeded cells are left out: one of them starts at a near tie of the time metric that
    the rounding of a differently compiled batch settles either way (measured: it ends
    at 0.8050 s in batches of 2, 4 and 8 on one device, at 0.8030 s alone and on 2)."""
    path = _write_sweep(tmp_path, "seed = [0]")
    # the subprocess resumes from a checkpoint holding the fixture's starts: it compiles
    # and runs the sharded batch only
    dev = _sweep.load_sweep(path)
    full = pickle.loads((sweep_dir / "out" / _sweep.CHECKPOINT).read_bytes())
    src = {(c.instance.name, c.window_deg, c.seed): c.index for c in done.sweep.cells}
    starts = {c.index: full["starts"][src[(c.instance.name, c.window_deg, c.seed)]] for c in dev.cells}
    (tmp_path / "two").mkdir()
    (tmp_path / "two" / _sweep.CHECKPOINT).write_bytes(pickle.dumps(dict(
        version=_sweep.CHECKPOINT_VERSION, fingerprint=dev.fingerprint(), starts=starts, groups={})))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    code = _TWO_DEVICES.format(tests=str(pathlib.Path(__file__).parent), path=str(path), out=str(tmp_path / "two"))
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    printed = json.loads(proc.stdout.strip().splitlines()[-1])
    two = printed["finals"]
    # actually sharded: every problem-axis array of every Stage-2 call, its inputs (the row
    # settings too) and its result, is split along "problems" over both devices, 2 of the 4
    # problems on each
    assert printed["layouts"], "no batched Stage-2 call recorded"
    for call in printed["layouts"]:
        for name, leaves in call.items():
            assert leaves == [["problems", 2, [2, 2], 4]], (name, leaves)
    one = [[r["final_time"], r["final_cspace"], r["iterations"]] for r in done.rows if r["seed"] == 0]
    assert len(two) == len(one) == 4
    np.testing.assert_allclose(np.array(two), np.array(one), rtol=DEVICES_RTOL)


@pytest.mark.parametrize("grid, base_extra, message", [
    ("bogus = [1]", "", "grid.bogus: unknown key"),
    ("", "", None),
    ("b_half_width_deg = [-5]", "", "grid.b_half_width_deg[0]: must be >= 0"),
    ("c_range_deg = [[10, 0]]", "", "grid.c_range_deg[0]: lower 10 > upper 0"),
    ("metric = ['speed']", "", "grid.metric[0]: expected one of"),
    ("tool_length = [0]", "", "grid.tool_length[0]: must be > 0"),
    ("seed = [1.5]", "", "grid.seed[0]: expected an integer"),
    ("", "[optimizer]\npipeline = 'jaxseq'", "base: base.toml turns optimizer.polish on, which sweeps do not run"),
])
def test_sweep_file_errors(tmp_path, grid, base_extra, message):
    path = _write_sweep(tmp_path, grid, base_extra)
    if message is None:
        assert len(_sweep.load_sweep(path).cells) == 8
        return
    with pytest.raises(jaxseq.ConfigError) as e:
        _sweep.load_sweep(path)
    assert str(e.value).startswith(str(path)) and message in str(e.value) and "\n" not in str(e.value)


def test_sweep_file_structural_errors(tmp_path):
    path = _write_sweep(tmp_path)
    cases = {
        "extra = 1\nbase = 'base.toml'": "extra: unknown key",
        "name = 'x'": "base: missing",
        "base = 'nope.toml'": "base: file not found",
        "base = 'base.toml'\n[grid]\na_half_width_deg = [91]": "grid.a_half_width_deg[0]: must be <= 90",
        "base = 'base.toml'\n[grid]\nseed = []": "grid.seed: expected a non-empty array",
    }
    for text, message in cases.items():
        path.write_text(text)
        with pytest.raises(jaxseq.ConfigError) as e:
            _sweep.load_sweep(path)
        assert str(e.value).startswith(str(path)) and message in str(e.value), e.value
    # a base without a window override needs every window axis
    (tmp_path / "base.toml").write_text('[instance]\npath = "i4.json"\n')
    path.write_text("base = 'base.toml'\n[grid]\na_half_width_deg = [10]")
    with pytest.raises(jaxseq.ConfigError, match="grid.b_half_width_deg: missing, and the base config"):
        _sweep.load_sweep(path)


def test_checkpoint_of_another_sweep_is_refused(done, sweep_dir, tmp_path):
    path = _write_sweep(tmp_path, "b_half_width_deg = [5]")
    out = tmp_path / "o"
    out.mkdir()
    (out / _sweep.CHECKPOINT).write_bytes((sweep_dir / "out" / _sweep.CHECKPOINT).read_bytes())
    with pytest.raises(jaxseq.ConfigError, match="checkpoint of a different sweep"):
        _sweep.run_sweep(_sweep.load_sweep(path), out)


def test_cli_sweep_error_is_one_line(tmp_path, capsys):
    from jaxseq.app import cli

    bad = tmp_path / "s.toml"
    bad.write_text("base = 'missing.toml'")
    assert cli.main(["sweep", str(bad), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("jaxseq: error:") and "base: file not found" in err and "\n" not in err


def test_cli_sweep_prints_table(done, sweep_dir, capsys):
    """`jaxseq sweep` on the finished fixture sweep: everything comes from its checkpoint."""
    from jaxseq.app import cli

    assert cli.main(["sweep", str(sweep_dir / "sweep.toml"), "--out", str(sweep_dir / "out"), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "% of init" in text and "unit" in text and len([l for l in text.splitlines() if l.strip().startswith(("0 ", "7 "))]) == 2


@pytest.mark.slow  # kernels of shapes no other test compiles, or a process of its own
def test_sigkill_during_a_batch_leaves_a_consistent_resumable_folder(robot, done, tmp_path):
    """SIGKILL `jaxseq sweep` (a real process, resuming from the fixture's starts so it only
    compiles and runs the batch) soon after its batch begins: the folder holds a loadable
    checkpoint of this sweep and either none or all of the outputs, nothing beside it; the
    same sweep then resumes from it and ends where the uninterrupted one ended.  (Where in
    the batch the kill lands varies; the promised at-most-5-s loss is measured by
    test_checkpoint_written_during_a_batch_at_the_promised_interval.)"""
    import random
    import signal
    import time

    path = _write_sweep(tmp_path)
    sweep = _sweep.load_sweep(path)
    out = tmp_path / "killed"
    out.mkdir()
    full = pickle.loads((pathlib.Path(done.out_dir) / _sweep.CHECKPOINT).read_bytes())
    (out / _sweep.CHECKPOINT).write_bytes(pickle.dumps(dict(
        version=_sweep.CHECKPOINT_VERSION, fingerprint=sweep.fingerprint(), starts=full["starts"], groups={})))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    proc = subprocess.Popen([sys.executable, "-m", "jaxseq.app.cli", "sweep", str(path), "--out", str(out)],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env)
    for line in proc.stderr:  # progress on: the batch announces its compile
        if "compiling" in line:
            break
    time.sleep(random.Random(1).uniform(0.0, 3.0))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    names = sorted(p.name for p in out.iterdir())
    outputs = {"sweep.csv", "sweep.json", "sweep.png"}
    assert set(names) in ({_sweep.CHECKPOINT}, outputs | {_sweep.CHECKPOINT}) or any(
        n.startswith(".checkpoint.pkl.") for n in names), names  # a killed checkpoint write's temp file
    ck = pickle.loads((out / _sweep.CHECKPOINT).read_bytes())
    assert ck["fingerprint"] == sweep.fingerprint()
    resumed = _sweep.run_sweep(sweep, out, robot=robot)
    assert sorted(p.name for p in out.iterdir()) == sorted(outputs | {_sweep.CHECKPOINT})
    # what a kill inside the final swap leaves beside the folder is gone after the next run
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".killed.") and p.name != ".killed.lock"] == []
    for a, b in zip(resumed.rows, done.rows):
        assert (a["final_time"], a["iterations"]) == (b["final_time"], b["iterations"])


def test_fingerprint_covers_instance_bytes_and_collision_settings(tmp_path):
    """A checkpoint's fingerprint changes with the bytes of an instance file (same name,
    one coordinate moved by 1 µm) and with each collision setting of the base, so a
    checkpoint computed for other geometry or another check is refused (no compute here)."""
    path = _write_sweep(tmp_path)
    fp0 = _sweep.load_sweep(path).fingerprint()
    assert _sweep.load_sweep(path).fingerprint() == fp0  # deterministic
    inst = json.loads((tmp_path / "i3.json").read_text())
    inst["tasks"][0]["points"][0][0] += 1e-6
    (tmp_path / "i3.json").write_text(json.dumps(inst))
    assert _sweep.load_sweep(path).fingerprint() != fp0, "instance bytes"
    write_instance(tmp_path / "i3.json", random_instance(22, n_tasks=3))
    assert _sweep.load_sweep(path).fingerprint() == fp0
    seen = [fp0]
    for collision in ("enabled = false", "margin_m = 0.02", "self = false"):
        fp = _sweep.load_sweep(_write_sweep(tmp_path, base_extra=f"[collision]\n{collision}")).fingerprint()
        assert fp not in seen, collision
        seen.append(fp)


def _resume_from_fixture_starts(sweep, sweep_dir, out):
    """A checkpoint holding the fixture's initial solutions and no batch progress."""
    full = pickle.loads((sweep_dir / "out" / _sweep.CHECKPOINT).read_bytes())
    out.mkdir()
    (out / _sweep.CHECKPOINT).write_bytes(pickle.dumps(dict(
        version=_sweep.CHECKPOINT_VERSION, fingerprint=sweep.fingerprint(), starts=full["starts"], groups={})))
    return full


def test_cli_sweep_fresh_ignores_the_checkpoint(done, sweep_dir, tmp_path, monkeypatch, capsys):
    """`jaxseq sweep --fresh` starts over: on a folder whose checkpoint holds the finished
    sweep it computes initial solutions again (stopped at the first one here), where the
    same command without --fresh reads every result from the checkpoint."""
    import shutil

    import jaxseq._pipeline
    from jaxseq.app import cli

    class Started(Exception):
        pass

    def first_start(*a, **k):
        raise Started

    out = tmp_path / "out"
    out.mkdir()
    shutil.copy(sweep_dir / "out" / _sweep.CHECKPOINT, out / _sweep.CHECKPOINT)
    monkeypatch.setattr(jaxseq._pipeline, "start", first_start)
    path = str(sweep_dir / "sweep.toml")
    assert cli.main(["sweep", path, "--out", str(out), "--quiet"]) == 0  # no start computed
    with pytest.raises(Started):
        cli.main(["sweep", path, "--out", str(out), "--quiet", "--fresh"])


def test_checkpoint_written_during_a_batch_at_the_promised_interval(robot, done, sweep_dir, tmp_path, monkeypatch,
                                                                   capsys):
    """`jaxseq sweep` (cli.main, without --quiet) resumed from the fixture's starts: its batch
    shows a progress bar, and `checkpoint.pkl` is rewritten during the batch at most every
    CHECKPOINT_EVERY_S: at every progress report the file holds the booked iterations of a
    report made less than the interval (+ slack) before the previous one, so a SIGKILL there
    loses at most the interval plus one batched round.  The interval is shortened to 0.3 s
    so this 8-cell, 5-iteration batch (a few seconds) spans several; the file is written
    mid-batch, not only at the batch's end."""
    import functools

    from jaxseq.app import cli

    interval, slack = 0.3, 0.5  # slack: a checkpoint's pickle write and the file read here, on a loaded machine
    monkeypatch.setattr(_sweep, "CHECKPOINT_EVERY_S", interval)
    path = sweep_dir / "sweep.toml"
    out = tmp_path / "ck"
    _resume_from_fixture_starts(_sweep.load_sweep(path), sweep_dir, out)
    reports = []  # (time, booked iterations now, booked iterations in the file)

    def look(states):
        ck = pickle.loads((out / _sweep.CHECKPOINT).read_bytes())
        snap = ck["groups"]["time"]["snapshot"] if ck["groups"] else None
        on_disk = -1 if snap is None else sum(s.iteration for s in snap.states)
        reports.append((time.perf_counter(), sum(s.iteration for s in states), on_disk))

    # the CLI calls the public name (jaxseq.run_sweep)
    monkeypatch.setattr(jaxseq, "run_sweep", functools.partial(_sweep.run_sweep, robot=robot, callback=look))
    assert cli.main(["sweep", str(path), "--out", str(out)]) == 0
    total = 8 * N_ITER
    err = capsys.readouterr().err
    assert "time (8 cells)" in err and f"{total}/{total}" in err, err[-2000:]  # the batch's progress bar
    assert reports[0][2] == 0 and reports[-1][1] == total
    assert any(0 < d < total for _, _, d in reports), reports  # a checkpoint inside the batch
    for k in range(1, len(reports)):
        on_disk = reports[k][2]
        j = max(i for i in range(k + 1) if reports[i][1] == on_disk)  # the report whose state is on disk
        assert j == k or reports[k - 1][0] - reports[j][0] < interval + slack, (k, j, reports)
    assert pickle.loads((out / _sweep.CHECKPOINT).read_bytes())["groups"]["time"]["final"] is not None
