"""``jaxseq sweep CONFIG``: a grid of experiments run as batches (:mod:`jaxseq._batch`).

A sweep file (TOML) names a base experiment (:mod:`jaxseq.app._config`: instance, stop
rule, IK, robot, optimizer) and a grid of axes; every combination is one *cell*::

    name = "sweep_windows"          # default: the file's stem
    base = "test_b.toml"            # REQUIRED, relative to this file; its optimizer.polish must be off;
                                    # its stop.max_time_s counts the whole batch's wall clock

    [grid]                          # every axis optional; a missing one takes the base's value
    a_half_width_deg = [0, 30, 60]  # a in [90 - h, 90 + h], h in [0, 90]
    b_half_width_deg = [0, 15]      # b in [-h, h], h in [0, 180]
    c_range_deg = [[0, 10]]         # c in [lo, hi]
    tool_length = [0.25]            # m, > 0 (default: the instance's)
    metric = ["time", "cspace"]     # objective: tspace | cspace | time
    instance = ["instances/test_b.json"]   # relative to this file
    seed = [0, 1, 2]                # integer >= 0, see below

    [output]
    dir = "runs/sweep_windows"      # default: runs/<name>

A missing window axis takes the angle's range from the base's ``instance.window_deg``
(which then must be given).  Cells that share their static settings (the metric; IK,
robot and optimizer come from the base) form one batch; windows, tool length,
instance and seed are traced and share it.

Seeds: seed 0 starts a cell from the paper's initial solution (:func:`jaxseq._pipeline
.start`), exactly what ``jaxseq run`` starts from.  Seed ``s > 0`` perturbs it with a
draw of ``numpy.random.default_rng(s)``: every entry point's ``k`` moves by a uniform
offset in ``[-0.1, 0.1)`` (wrapped) and its ``(a, b, c)`` is drawn uniformly inside the
cell's window; the configurations are then re-chosen by the same exact closed layered
DP.  A task whose drawn goal the robot cannot reach keeps its unperturbed entry point.

Outputs (all-or-nothing, after validating every entry point of every cell like
``jaxseq run``): ``sweep.csv`` (one row per cell: axis values, initial and final
metrics, ``improvement_pct`` = 100 - final as % of initial, iterations, status, times),
``sweep.png`` (the final objective as % of initial, as in Table I, against the window's
``a`` half-width, one line per metric and ``b`` half-width) and
``sweep.json`` (per cell: its axis values and ``jaxseq run``'s summary with entry
points).  ``checkpoint.pkl`` in the output folder is rewritten atomically after each
initial solution, during a batch at most every 5 s (and at once on Ctrl-C), and after it; running the same sweep again
resumes from it (finished batches and booked iterations are not redone; a killed
process loses at most the last 5 s); ``--fresh`` ignores it.

Several processes (``jax.distributed``, :mod:`jaxseq.app._distributed`): each builds and
validates only the cells of its rows of each batch, process 0 alone claims the folder
and writes it; the checkpoint records the process count and is resumed by the same.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import hashlib
import io
import itertools
import pathlib
import pickle
import sys
import time
from typing import Callable, Optional

import numpy as np

from ._config import Config, ConfigError, _Reader, load_config
from .._metrics import METRICS, check_metric
from ._outdir import claim_output, write_file_atomic, write_outputs
from .._validate import type_name

SWEEP_KEYS = {"name", "base", "grid", "output"}
GRID_KEYS = ("a_half_width_deg", "b_half_width_deg", "c_range_deg", "tool_length", "metric", "instance", "seed")
CHECKPOINT = "checkpoint.pkl"
CHECKPOINT_VERSION = 2  # 2: starts carry the collision check's removed count and paper metrics
CHECKPOINT_EVERY_S = 5.0  # a killed sweep redoes at most this much of a batch; Ctrl-C redoes nothing
SEED_DK = 0.1  # seeded start: k offsets are uniform in [-SEED_DK, SEED_DK)


@dataclasses.dataclass(frozen=True)
class Cell:
    """One grid point.  Angles deg (as written), tool length m (None: the instance's)."""

    index: int
    instance: pathlib.Path
    window_deg: tuple  # ((a_lo, a_hi), (b_lo, b_hi), (c_lo, c_hi))
    tool_length: float | None
    metric: str
    seed: int

    def axes(self) -> dict:
        (a0, a1), (b0, b1), (c0, c1) = self.window_deg
        return dict(cell=self.index, instance=self.instance.stem, metric=self.metric,
                    tool_length="" if self.tool_length is None else self.tool_length,
                    a_half_width_deg=0.5 * (a1 - a0), b_half_width_deg=0.5 * (b1 - b0),
                    a_lo_deg=a0, a_hi_deg=a1, b_lo_deg=b0, b_hi_deg=b1, c_lo_deg=c0, c_hi_deg=c1, seed=self.seed)

    def problem(self, dtype=None):
        """The cell's instance with its window and tool length."""
        from .._problem import load_problem

        p = load_problem(self.instance, [list(r) for r in self.window_deg], dtype=dtype)
        return p if self.tool_length is None else dataclasses.replace(p, tool_length=self.tool_length)


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    path: pathlib.Path
    name: str
    base: Config
    cells: tuple
    output_dir: pathlib.Path

    def fingerprint(self) -> str:
        """Identifies the sweep's work, for resuming: the base file's text, every cell, the
        bytes of every instance file and the collision settings (a checkpoint whose starts
        were computed for other geometry or another check is refused, not reused)."""
        h = hashlib.sha256(self.base.path.read_bytes())
        h.update(repr([dataclasses.astuple(c) for c in self.cells]).encode())
        for inst in sorted({c.instance for c in self.cells}):
            h.update(pathlib.Path(inst).read_bytes())
        h.update(repr(self.base.collision).encode())
        return h.hexdigest()

    def settings(self):
        return self.base.settings()

    @property
    def collision(self):
        """The base's collision settings when its check is on, else None."""
        c = self.base.collision
        return c if c.enabled else None

    def rubber_band(self, metric: str):
        return self.settings().rubber_band(metric, self.base.ik_config(), self.base.stop)


def _axis(r: _Reader, grid: dict, key: str, item: Callable) -> list | None:
    if key not in grid:
        return None
    vals = grid[key]
    if not isinstance(vals, list) or not vals:
        r.fail(f"grid.{key}: expected a non-empty array, got {type_name(vals)}")
    return [item(v, f"grid.{key}[{j}]") for j, v in enumerate(vals)]


def load_sweep(path) -> SweepConfig:
    """Load and validate a sweep file (schema in this module's docstring)."""
    path = pathlib.Path(path)
    r = _Reader(path)
    data = r.toml("sweep", SWEEP_KEYS)
    name = r.string(data.get("name", path.stem), "name")
    if "base" not in data:
        r.fail("base: missing (the experiment config the cells start from)")
    base = load_config(r.file(data["base"], "base"))
    if base.settings().polish:
        # the batch runs the rubber band only; a silently skipped polish would make cells
        # disagree with `jaxseq run` of the same config
        r.fail(f"base: {base.path.name} turns optimizer.polish on, which sweeps do not run; "
               "set polish = false in the base")
    grid = r.table(data, "grid", set(GRID_KEYS))

    def half(lo_max):
        def f(v, where):
            x = r.number(v, where, lo=0.0)
            if x > lo_max:
                r.fail(f"{where}: must be <= {lo_max:g}, got {x:g}")
            return x
        return f

    def c_range(v, where):
        if not isinstance(v, list) or len(v) != 2:
            r.fail(f"{where}: expected [lower, upper] in degrees, got {type_name(v)}")
        lo, hi = r.number(v[0], f"{where}[0]"), r.number(v[1], f"{where}[1]")
        if lo > hi:
            r.fail(f"{where}: lower {lo:g} > upper {hi:g}")
        if hi - lo > 360:
            r.fail(f"{where}: [{lo:g}, {hi:g}] is wider than 360 degrees")
        return (lo, hi)

    a_half = _axis(r, grid, "a_half_width_deg", half(90.0))
    b_half = _axis(r, grid, "b_half_width_deg", half(180.0))
    c_rng = _axis(r, grid, "c_range_deg", c_range)
    tools = _axis(r, grid, "tool_length", lambda v, w: r.number(v, w, lo=0.0, lo_open=True)) or [None]
    metrics = _axis(r, grid, "metric", lambda v, where: check_metric(v, where, r.fail)) or [base.metric]
    instances = _axis(r, grid, "instance", r.file) or [base.instance]
    seeds = _axis(r, grid, "seed", lambda v, w: r.integer(v, w, lo=0)) or [0]

    bw = base.window_deg
    for key, vals in (("a_half_width_deg", a_half), ("b_half_width_deg", b_half), ("c_range_deg", c_rng)):
        if vals is None and bw is None:
            r.fail(f"grid.{key}: missing, and the base config {base.path.name} has no instance.window_deg")
    a_rng = [(90.0 - h, 90.0 + h) for h in a_half] if a_half is not None else [tuple(bw[0])]
    b_rng = [(0.0 - h, h) for h in b_half] if b_half is not None else [tuple(bw[1])]
    c_rng = c_rng if c_rng is not None else [tuple(bw[2])]

    cells = tuple(Cell(j, inst, (a, b, c), tool, m, seed) for j, (inst, m, tool, a, b, c, seed) in enumerate(
        itertools.product(instances, metrics, tools, a_rng, b_rng, c_rng, seeds)))
    out = r.table(data, "output", {"dir"})
    output_dir = pathlib.Path(r.string(out.get("dir", f"runs/{name}"), "output.dir"))
    return SweepConfig(path, name, base, cells, output_dir)


# ----------------------------------------------------------------------------- starts

def seeded_start(robot, rba, prob, eps0, seed: int, columns: int = 1):
    """The start of seed ``seed`` (0: ``eps0`` itself; see the module docstring).
    ``columns``: the initial solution's samples per contour, so that the seeded entry
    points' IK runs on its executables (:func:`jaxseq._initial.entry_solutions`)."""
    if seed == 0:
        return eps0
    from .._buckets import device_array
    from .._initial import entry_solutions, initial_entry_points

    rng = np.random.default_rng(seed)
    n = int(eps0.k.shape[0])
    dtype = eps0.k.dtype
    win = np.asarray(prob.tasks.window, np.float64)  # (n, 3, 2) rad
    k = np.mod(np.asarray(eps0.k, np.float64) + rng.uniform(-SEED_DK, SEED_DK, n), 1.0)
    abc = win[:, :, 0] + rng.uniform(0.0, 1.0, (n, 3)) * (win[:, :, 1] - win[:, :, 0])
    reach = entry_solutions(robot, rba.ik, prob, device_array(k, dtype), device_array(abc, dtype), columns)[2].any(-1)
    k = np.where(reach, k, np.asarray(eps0.k, np.float64))  # reachable AND collision-free, else the seed-0 entry
    abc = np.where(reach[:, None], abc, np.asarray(eps0.abc, np.float64))
    return initial_entry_points(robot, rba.ik, rba.objective, prob, device_array(k, dtype), device_array(abc, dtype),
                                columns)[0]


def _start_key(cell: Cell, rba, settings) -> tuple:
    """What the paper's start of a cell depends on: the window enters only through its
    middle (CIH's reachability and the start orientation), so cells that differ in
    window half-widths share one start.  The ``jaxseq`` pipeline's grid spans the
    whole window: there the window is part of the key."""
    mid = tuple(0.5 * (lo + hi) for lo, hi in cell.window_deg)
    window = cell.window_deg if settings.pipeline != "paper" else None
    return (cell.instance, cell.tool_length, mid, window, rba.objective, rba.ik, settings)


def cell_starts(sweep: SweepConfig, robot, cells, problems: Optional[dict] = None):
    """Yield ``(order, prob, eps0, seconds, info)`` of each cell in ``cells``
    (``info``: the start's ``removed`` count and ``paper_initial`` metrics): the pipeline's
    start (:func:`jaxseq._pipeline.start`, computed once per :func:`_start_key`), then
    the cell's seed (:func:`seeded_start`).  ``problems``: ``{index: Problem}`` already
    loaded."""
    import jax

    from .._arrays import problem_arrays
    from .._pipeline import start

    settings = sweep.settings()
    cache = {}
    for c in cells:
        problem = problems[c.index] if problems is not None else c.problem()
        rba = sweep.rubber_band(c.metric)
        key = _start_key(c, rba, settings)
        t0 = time.perf_counter()
        if key not in cache:
            st = start(robot, problem, rba, settings, sweep.collision)
            cache[key] = (st.order, st.eps0, dict(removed=st.removed, paper_initial=st.paper_initial))
        order, eps0, info = cache[key]
        prob = problem_arrays(problem, robot, order, sweep.collision)
        eps = jax.block_until_ready(seeded_start(robot, rba, prob, eps0, c.seed, settings.samples_per_contour))
        yield order, prob, eps, time.perf_counter() - t0, info


# ----------------------------------------------------------------------------- checkpoint

def _to_numpy(tree):
    import jax

    return jax.tree.map(np.asarray, jax.device_get(tree))


@dataclasses.dataclass
class SweepOutcome:
    """A finished (or interrupted) sweep: one row and one summary per cell."""

    sweep: SweepConfig
    rows: list  # dicts, the columns of sweep.csv
    summaries: list
    interrupted: bool
    out_dir: pathlib.Path
    files: dict
    removed: list = dataclasses.field(default_factory=list)  # files of an earlier run the outputs replaced


def run_sweep(sweep: SweepConfig, out_dir=None, *, robot=None, fresh: bool = False, progress: bool = False,
              callback: Optional[Callable] = None, devices=None) -> SweepOutcome:
    """Run every cell, batch by batch, resuming from ``out_dir/checkpoint.pkl``.

    ``callback(states)``: whenever a cell of a batch has finished an iteration (see
    :func:`jaxseq._batch.run_batch`); a ``KeyboardInterrupt`` from it (or Ctrl-C) stops
    the sweep with the checkpoint of the booked iterations and nothing else written
    (``interrupted=True``).  On success the outputs are written.  The output folder is
    checked and locked before anything is computed (:func:`jaxseq.app._outdir.claim_output`).

    Under ``jax.distributed`` every process calls this alike; each builds only its own
    cells, process 0 alone touches the folder (:mod:`jaxseq.app._distributed`), and every
    process returns every row.
    """
    from ._distributed import team as current_team

    out_dir = pathlib.Path(out_dir) if out_dir is not None else sweep.output_dir
    team = current_team()
    fp = sweep.fingerprint()
    team.same(fp, "sweep (config, instances or collision settings)")
    with contextlib.ExitStack() as held:
        def claim():
            held.enter_context(claim_output(out_dir))
            return _load_checkpoint(out_dir / CHECKPOINT, fp, fresh, team.count)

        ck = team.agree(claim)
        robot = robot if robot is not None else sweep.base.load_robot()
        return _run_sweep(sweep, out_dir, robot, ck, team, progress and team.main, callback, devices)


def _load_checkpoint(path: pathlib.Path, fp: str, fresh: bool, processes: int) -> dict:
    """The checkpoint to resume from (a new one if there is none or ``fresh``)."""
    if path.is_file() and not fresh:
        try:
            ck = pickle.loads(path.read_bytes())
        except Exception as e:  # a foreign or corrupt file: refuse rather than overwrite it
            raise ConfigError(f"{path}: unreadable checkpoint ({type(e).__name__}); rerun with --fresh") from None
        if ck.get("version") != CHECKPOINT_VERSION or ck.get("fingerprint") != fp:
            raise ConfigError(f"{path}: checkpoint of a different sweep or version; rerun with --fresh")
        if ck.get("processes", 1) != processes:
            raise ConfigError(f"{path}: checkpoint of this sweep over {ck.get('processes', 1)} process(es), this run "
                              f"has {processes}; rerun over {ck.get('processes', 1)} or with --fresh")
        return ck
    ck = dict(version=CHECKPOINT_VERSION, fingerprint=fp, starts={}, groups={})
    if processes > 1:  # one process keeps the checkpoints of earlier versions readable
        ck["processes"] = processes
    return ck


def _run_sweep(sweep, out_dir, robot, ck, team, progress, callback, devices) -> SweepOutcome:
    def save():
        if team.main:
            out_dir.mkdir(parents=True, exist_ok=True)
            write_file_atomic(out_dir / CHECKPOINT, pickle.dumps(ck, protocol=pickle.HIGHEST_PROTOCOL))

    groups = {}
    for c in sweep.cells:
        groups.setdefault(c.metric, []).append(c)
    layouts = {m: team.layout(len(cells), devices, functools.partial(_pad_row, sweep, robot, ck, cells[0]))
               for m, cells in groups.items()}
    owned = {cells[r].index for m, cells in groups.items() for r in layouts[m].mine}
    mine = [c for c in sweep.cells if c.index in owned]
    problems = {c.index: c.problem() for c in mine}
    _starts(sweep, robot, problems, mine, ck, save, progress, team)
    for metric, cells in groups.items():
        if _run_group(sweep, robot, cells, layouts[metric], problems, ck, save, progress, callback, devices):
            return SweepOutcome(sweep, [], [], True, out_dir, {})
    final = {i: f for g in ck["groups"].values() for i, f in zip(g["cells"], g["final"])}
    results = [(c.index, *_cell_result(sweep, robot, problems[c.index], ck["starts"][c.index], final[c.index], c))
               for c in mine]
    if team.count > 1:
        results = sorted((x for part in team.gather(results) for x in part), key=lambda x: x[0])
    rows, summaries = [r for _, r, _ in results], [s for _, _, s in results]
    if not team.main:
        return SweepOutcome(sweep, rows, summaries, False, out_dir, {})
    files = _files(sweep, rows, summaries)
    removed = write_outputs(out_dir, files, keep={CHECKPOINT})
    return SweepOutcome(sweep, rows, summaries, False, out_dir, files, removed)


def _starts(sweep, robot, problems, cells, ck, save, progress, team) -> None:
    """The initial solutions of ``cells`` not in the checkpoint yet (one per distinct
    start, seeds drawn per cell), then every process's."""
    missing = [c for c in cells if c.index not in ck["starts"]]
    new = {}
    if missing:
        if progress:
            from tqdm import tqdm
        it = tqdm(missing, desc="starts", unit="cell", file=sys.stderr, dynamic_ncols=True) if progress else missing
        for c, (order, prob, eps, init_s, info) in zip(it, cell_starts(sweep, robot, missing, problems)):
            new[c.index] = ck["starts"][c.index] = dict(order=np.asarray(order), eps0=_to_numpy(eps), init_s=init_s,
                                                        **info)
            save()
    if team.count > 1:
        for part in team.gather(new):
            ck["starts"].update(part)
        save()


def _pad_row(sweep, robot, ck, cell):
    """``(ProblemArrays, EntryPoints)`` of ``cell`` from its checkpointed start: the
    padding rows of a process that holds no cell of a batch."""
    import jax
    import jax.numpy as jnp

    from .._arrays import problem_arrays

    st = ck["starts"][cell.index]
    return (problem_arrays(cell.problem(), robot, st["order"], sweep.collision),
            jax.tree.map(jnp.asarray, st["eps0"]))


def _run_group(sweep, robot, cells, layout, problems, ck, save, progress, callback, devices) -> bool:
    """Run one batch (the cells of one metric) unless the checkpoint holds its finals;
    True when it was interrupted."""
    from .._batch import compile_batch, run_batch
    from .._arrays import problem_arrays
    from .._rubber_band import Status

    metric = cells[0].metric
    g = ck["groups"].setdefault(metric, dict(snapshot=None, final=None))
    if g["final"] is not None:
        return False
    rba = sweep.rubber_band(metric)
    probs = [problem_arrays(problems[cells[r].index], robot, ck["starts"][cells[r].index]["order"], sweep.collision)
             for r in layout.mine]
    snap = g["snapshot"]
    eps = [snap.eps[r] if snap is not None else ck["starts"][cells[r].index]["eps0"] for r in layout.mine]
    if progress:
        from tqdm import tqdm

        sys.stderr.write(f"sweep {sweep.name}: {len(cells)} cells, objective {metric}; compiling ...\n")
    compile_batch(robot, rba, probs, eps, devices, make_driver=layout.make_driver)
    bar = None
    done_its = [sum(s.iteration for s in snap.states) if snap is not None else 0]
    if progress:
        cap = min(rba.max_iterations, 10**6)
        bar = tqdm(total=cap * len(cells), initial=done_its[0], desc=f"{metric} ({len(cells)} cells)",
                   unit="it", file=sys.stderr, dynamic_ncols=True)

    def on_checkpoint(s):
        g["snapshot"] = s
        save()

    def on_iteration(states):
        if bar is not None:
            n = sum(s.iteration for s in states)
            bar.update(n - done_its[0])
            done_its[0] = n
            bar.set_postfix_str(f"running {sum(s.status is Status.RUNNING for s in states)}")
        if callback is not None:
            callback(states)

    try:
        final = run_batch(robot, rba, probs, eps, callback=on_iteration, checkpoint=on_checkpoint,
                          states=None if snap is None else snap.states,
                          elapsed_s=0.0 if snap is None else snap.elapsed_s, devices=devices,
                          checkpoint_every_s=CHECKPOINT_EVERY_S, make_driver=layout.make_driver)
    finally:
        if bar is not None:
            bar.close()
    if any(s.status is Status.INTERRUPTED for s in final):
        return True
    g["final"] = [(_to_numpy(s.eps), s._replace(eps=None)) for s in final]
    g["snapshot"] = None
    g["cells"] = [c.index for c in cells]
    save()
    return False


# ----------------------------------------------------------------------------- outputs

CSV_FIELDS = ("cell", "instance", "metric", "tool_length", "a_half_width_deg", "b_half_width_deg", "a_lo_deg",
              "a_hi_deg", "b_lo_deg", "b_hi_deg", "c_lo_deg", "c_hi_deg", "seed", "n_tasks",
              "initial_tspace", "initial_cspace", "initial_time", "final_tspace", "final_cspace", "final_time",
              "improvement_pct", "iterations", "status", "init_s", "wall_s")


def _cell_result(sweep: SweepConfig, robot, problem, st: dict, final: tuple, c: Cell):
    """``(row, summary)`` of cell ``c``, validated: its checkpointed start ``st`` and
    ``final`` ``(eps, RBAState)``."""
    import jax
    import jax.numpy as jnp

    from .._arrays import problem_arrays
    from .._result import Result
    from ._report import result_summary

    eps, state = final
    rba = sweep.rubber_band(c.metric)
    res = Result.of_run(problem, rba.objective, st["order"], problem_arrays(problem, robot, st["order"], sweep.collision),
                        jax.tree.map(jnp.asarray, st["eps0"]), state._replace(eps=jax.tree.map(jnp.asarray, eps)),
                        init_time_s=st["init_s"], pipeline=sweep.settings().pipeline,
                        paper_initial=st.get("paper_initial"), removed_initial=st.get("removed", 0),
                        collision=sweep.base.collision, rba_iterations=state.iteration)
    axes = c.axes()
    summary, _ = result_summary(res, robot, extra=dict(sweep=sweep.name, cell=axes))
    i0, f0 = res.initial[c.metric], res.final[c.metric]
    row = dict(axes, tool_length=problem.tool_length, n_tasks=problem.n_tasks,
               **{f"initial_{m}": res.initial[m] for m in METRICS},
               **{f"final_{m}": res.final[m] for m in METRICS},
               improvement_pct=100.0 * (1.0 - f0 / i0) if i0 else 0.0,
               iterations=res.iterations, status=res.status.value, init_s=st["init_s"], wall_s=res.wall_time_s)
    return row, summary


def _files(sweep: SweepConfig, rows: list, summaries: list) -> dict:
    """The rendered output files (nothing written here)."""
    from ._report import summary_json

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS)
    w.writeheader()
    w.writerows(rows)
    return {"sweep.csv": buf.getvalue(), "sweep.png": sweep_png(rows, sweep.name),
            "sweep.json": summary_json(dict(sweep=sweep.name, path=str(sweep.path), base=str(sweep.base.path),
                                            cells=summaries))}


def sweep_png(rows: list, title: str) -> bytes:
    """Each cell's final objective as % of its initial one (the meaning of "% of initial"
    in Table I and ``convergence.png``; mean over instances, tool lengths, c ranges and
    seeds) against the ``a`` half-width, one line per metric and ``b`` half-width: the
    plot of how much freedom of execution buys (lower is better)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ._report import _png

    fig, ax = plt.subplots(figsize=(7, 4))
    lines = {}
    for r in rows:
        lines.setdefault((r["metric"], r["b_half_width_deg"]), {}).setdefault(r["a_half_width_deg"], []).append(
            _final_pct(r))
    for (metric, bh), pts in sorted(lines.items()):
        xs = sorted(pts)
        ax.plot(xs, [float(np.mean(pts[x])) for x in xs], marker="o", label=f"{metric}, b ±{bh:g}°")
    ax.set_xlabel("half-width of the a window around 90° (deg)")
    ax.set_ylabel("final objective (% of initial; lower is better)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    return _png(fig)


def _final_pct(row: dict) -> float:
    """Final objective as % of initial (100 for a zero initial: nothing to improve)."""
    m = row["metric"]
    i0 = row["initial_" + m]
    return 100.0 * row["final_" + m] / i0 if i0 else 100.0


_UNITS = {"tspace": "m", "cspace": "rad", "time": "s"}


def table(rows: list) -> str:
    """A short text table of the cells for the terminal: windows in degrees, the cell's
    metric in its unit (m, rad or s, column ``unit``), final as % of initial."""
    head = (f"{'cell':>4} {'metric':<7}{'a ±deg':>7}{'b ±deg':>7}{'c deg':>10}{'seed':>5}{'initial':>10}{'final':>10}"
            f"{'unit':>5}{'% of init':>10}{'iter':>6}")
    lines = [head]
    for r in rows:
        m = r["metric"]
        lines.append(f"{r['cell']:>4} {m:<7}{r['a_half_width_deg']:>7g}{r['b_half_width_deg']:>7g}"
                     f"{'[' + format(r['c_lo_deg'], 'g') + ', ' + format(r['c_hi_deg'], 'g') + ']':>10}{r['seed']:>5}"
                     f"{r['initial_' + m]:>10.4f}{r['final_' + m]:>10.4f}{_UNITS[m]:>5}{_final_pct(r):>10.1f}"
                     f"{r['iterations']:>6}")
    return "\n".join(lines)
