"""``jaxseq.optimize(problem, config)``: the paper's initial solution, then the rubber band.

Pipeline ``paper`` (DESIGN.md §2, the setting of Table I): order and Cartesian entry
points by CIH + 2-opt on T-space over contour points, orientations at the window
middles, configurations by the exact closed layered DP over every IK solution, then
Alg. 1-4 on the pure metric.

Pipeline ``jaxseq`` (issue 8): the same order, then the exact best closed tour over a
grid of entry points (:mod:`jaxseq._global`), the rubber band on the time objective with
a C-space tie-breaker (``cspace_weight``, default 0.01 s/rad in this pipeline) and the
orientation search started at the current orientation, then the joint gradient polish
with batched restarts (:mod:`jaxseq._polish`), alternated with one rubber-band sweep
(Stage 3 may find a better branch at the polished entry points) while either gains, at
most ``polish_rounds`` times.  Keys not set in ``[optimizer]`` take the pipeline's
defaults (:data:`PIPELINE_DEFAULTS`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from typing import Any, Callable, Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import _ik
from ._batch import compile_batch, pad_problem
from ._buckets import bucket, on_task_rows, pad_rows
from ._cih import cih_tour
from ._collision import CollisionArrays, env_arrays
from ._config import CollisionSettings, Config, Spec, _Reader
from ._configuration import base_config, probe_goal
from ._contour import positions, window_middle
from ._entry_points import EntryPoints, ProblemArrays
from ._feasibility import _free
from ._initial import initial_configurations
from ._kinematics import fk
from ._objective import Objective, improves, tour_metrics
from ._orientation import OrientationSettings
from ._phases import Phases
from ._position import PositionSettings
from ._problem import Problem, ProblemError, kernel_geoms
from ._rubber_band import RBAState, RubberBand, Status

PIPELINES = ("paper", "jaxseq")

# keys whose default depends on the pipeline (the dataclass defaults are the paper's)
PIPELINE_DEFAULTS = {
    "paper": {},
    "jaxseq": {"cspace_weight": 0.01, "orientation_start": "current", "polish": True},
}


_POS = dict(lo=0.0, lo_open=True)
# [optimizer]: every key of OptimizerSettings, checked by _config._Reader.value
OPTIMIZER_SPECS = {
    "pipeline": Spec("string", choices=PIPELINES),
    "samples_per_contour": Spec("integer", lo=3),
    "dk0": Spec("number", **_POS, hi=1.0),
    "dk_min": Spec("number", **_POS),
    "stall_rtol": Spec("number", lo=0.0),
    "orientation_tol_deg": Spec("number", **_POS),
    "orientation_max_iters": Spec("integer", lo=1),
    "orientation_start": Spec("string", choices=("middle", "current")),
    "cspace_weight": Spec("number", lo=0.0),
    "surrogate_temperature": Spec("number", lo=0.0),
    "grid_n_k": Spec("integer", lo=1),
    "grid_n_a": Spec("integer", lo=1),
    "grid_n_b": Spec("integer", lo=1),
    "grid_n_c": Spec("integer", lo=1),
    "grid_coarse_to_fine": Spec("integer", lo=0),
    "grid_ik_chunk": Spec("integer", lo=1),
    "polish": Spec("boolean"),
    "polish_rounds": Spec("integer", lo=1),
    "polish_restarts": Spec("integer", lo=1),
    "polish_max_steps": Spec("integer", lo=1),
    "polish_learning_rate": Spec("number", **_POS),
    "polish_temperature": Spec("number", **_POS),
    "polish_seed": Spec("integer", lo=0),
}


@dataclasses.dataclass(frozen=True)
class OptimizerSettings:
    """The ``[optimizer]`` table of a config file (all keys optional).

    Build from a table with :meth:`from_table` (or :meth:`for_pipeline`): keys it does
    not set take the pipeline's defaults (:data:`PIPELINE_DEFAULTS`).
    """

    pipeline: str = "paper"
    samples_per_contour: int = 64  # candidate entry points per contour for CIH
    dk0: float = PositionSettings().dk0
    dk_min: float = PositionSettings().dk_min
    stall_rtol: float = PositionSettings().stall_rtol
    orientation_tol_deg: float = OrientationSettings().tol_deg
    orientation_max_iters: int = OrientationSettings().max_iters
    orientation_start: str = OrientationSettings().start
    cspace_weight: float = 0.0  # s/rad (time) tie-breaker: objective + w * cspace
    surrogate_temperature: float = 0.0  # s: > 0 puts the log-sum-exp time into the rubber band's searches
    grid_n_k: int = 24  # jaxseq pipeline: k values per task of the global grid
    grid_n_a: int = 3
    grid_n_b: int = 3
    grid_n_c: int = 2
    grid_coarse_to_fine: int = 0  # extra refinement rounds of the grid DP
    grid_ik_chunk: int = 2048  # poses per jitted grid-IK call
    polish: bool = False  # gradient polish after the rubber band (jaxseq default: on)
    polish_rounds: int = 3  # polish / rubber-band-sweep alternations at most
    polish_restarts: int = 8  # R starts polished as one batch (restart 0 = the tour itself)
    polish_max_steps: int = 300
    polish_learning_rate: float = 0.003
    polish_temperature: float = 0.005  # s: log-sum-exp temperature of the polish objective
    polish_seed: int = 0

    @classmethod
    def for_pipeline(cls, pipeline: str, **overrides) -> "OptimizerSettings":
        """Settings of ``pipeline`` with its defaults, plus ``overrides`` (checked)."""
        return cls.from_table({"pipeline": pipeline, **overrides}, "<settings>")

    @classmethod
    def from_table(cls, table: Mapping[str, Any], where: str) -> "OptimizerSettings":
        """Settings from a config's ``[optimizer]`` table, every key checked against
        :data:`OPTIMIZER_SPECS` in the one-line form of the rest of the file (``where``:
        the file)."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        r = _Reader(where)
        kw = {}
        for key, val in table.items():
            if key not in fields:
                r.fail(f"optimizer.{key}: unknown key (expected {', '.join(fields)})")
            val = r.value(val, f"optimizer.{key}", OPTIMIZER_SPECS[key])
            kw[key] = type(fields[key].default)(val)
        pipeline = kw.get("pipeline", cls.pipeline)
        for key, val in PIPELINE_DEFAULTS.get(pipeline, {}).items():
            kw.setdefault(key, val)
        s = cls(**kw)
        if s.dk_min > s.dk0:
            r.fail(f"optimizer.dk_min: must be in (0, dk0 = {s.dk0:g}], got {s.dk_min:g}")
        return s

    def grid(self):
        from ._global import GridSettings

        return GridSettings(n_k=self.grid_n_k, n_a=self.grid_n_a, n_b=self.grid_n_b, n_c=self.grid_n_c,
                            coarse_to_fine=self.grid_coarse_to_fine, ik_chunk=self.grid_ik_chunk).check()

    def polish_settings(self):
        from ._polish import PolishSettings

        return PolishSettings(temperature=self.polish_temperature, learning_rate=self.polish_learning_rate,
                              max_steps=self.polish_max_steps, restarts=self.polish_restarts,
                              seed=self.polish_seed).check()

    def rubber_band(self, metric: str, ik_config, stop) -> RubberBand:
        # the C-space tie-breaker on the cspace metric would only scale it by (1 + w): none there
        weight = 0.0 if metric == "cspace" else self.cspace_weight
        return RubberBand(
            objective=Objective(metric, weight, self.surrogate_temperature),
            ik=ik_config,
            orientation=OrientationSettings(self.orientation_tol_deg, self.orientation_max_iters,
                                            self.orientation_start),
            position=PositionSettings(self.dk0, self.dk_min, self.stall_rtol),
            max_iterations=stop.max_iterations if stop.max_iterations is not None else 10**9,
            max_time_s=stop.max_time_s if stop.max_time_s is not None else math.inf,
            rel_tol=stop.rel_tol,
        )


@dataclasses.dataclass
class Result:
    """A finished run.  Entry points are in tour order; ``order[i]`` is the task index."""

    problem: Problem
    objective: Objective
    order: np.ndarray  # (n,) task indices in tour order
    prob: ProblemArrays  # tour order
    initial_eps: EntryPoints
    final_eps: EntryPoints
    initial: dict  # {tspace, cspace, time}
    final: dict
    history: tuple
    status: Status
    iterations: int
    wall_time_s: float  # the rubber band's loop, compile excluded
    compile_time_s: float  # the Stage-1 step's XLA compilation
    init_time_s: float  # CIH + IK + DP of the initial solution, compile included
    evaluations: int  # Stage-3 probes evaluated
    pipeline: str = "paper"
    polish: tuple = ()  # jaxseq._polish.PolishInfo of every polish round
    polish_time_s: float = 0.0  # wall of the polish rounds, compile excluded (also in wall_time_s)
    paper_initial: Optional[dict] = None  # jaxseq pipeline: metrics of the paper's initial solution
    collision: CollisionSettings = CollisionSettings()
    removed_initial: int = 0  # colliding joint vectors the initial DP's check removed (variants included)
    removed_stage3: int = 0  # colliding joint vectors removed over every Stage-3 probe
    start_deviations: tuple = ()  # StartDeviation: tasks the paper start moved off the window middle
    engine: str = "jax"  # the rubber band's: "jax", or "reference" (jaxseq run --reference)
    rba_iterations: int = 0  # iterations of the rubber band itself; ``iterations`` adds the polish sweeps'
    phases: tuple = ()  # ((name, s), ...): jaxseq._phases wall-clock phases of this run, one clock

    @classmethod
    def of_run(cls, problem: Problem, objective: Objective, order, prob: ProblemArrays, initial_eps: EntryPoints,
               state: RBAState, **info) -> "Result":
        """The result of a rubber-band run whose final :class:`RBAState` is ``state`` (its
        ``eps`` the final entry points, its history from the initial solution on): the one
        place where a run becomes a :class:`Result`, for ``jaxseq run`` and a sweep's cells.
        ``info``: the remaining fields (pipeline, times, polish, collision, counts)."""
        hist = state.history
        return cls(problem=problem, objective=objective, order=np.asarray(order), prob=prob,
                   initial_eps=initial_eps, final_eps=state.eps, initial=_metrics_dict(hist[0]),
                   final=_metrics_dict(hist[-1]), history=hist, status=state.status, iterations=state.iteration,
                   wall_time_s=hist[-1].wall_s, evaluations=state.evaluations, removed_stage3=state.removed,
                   **{"compile_time_s": 0.0, "init_time_s": 0.0, **info})

    @property
    def task_names(self) -> list:
        return [self.problem.task_names[t] for t in self.order]


def collision_arrays(problem: Problem, settings: CollisionSettings, dtype):
    """The traced collision check of ``problem`` under ``settings``; None when disabled."""
    if not settings.enabled:
        return None
    return CollisionArrays(env_arrays(kernel_geoms(problem.environment), dtype=dtype),
                           jnp.asarray(settings.margin_m, dtype), jnp.asarray(settings.self_check))


def problem_arrays(problem: Problem, robot, order, collision: Optional[CollisionSettings] = None) -> ProblemArrays:
    """The problem's tasks permuted into tour ``order``, as traced arrays.  ``collision``:
    the validity check's settings (None: no check)."""
    tasks = jax.tree.map(lambda x: x[np.asarray(order)], problem.tasks)
    dtype = tasks.coeffs.dtype
    if problem.home is None:
        home_q, home_p = jnp.zeros(6, dtype), jnp.zeros(3, dtype)
    else:
        home_q = jnp.asarray(problem.home, dtype)
        home_p = fk(robot, home_q)[0]
    return ProblemArrays(
        tasks=tasks,
        tool_length=jnp.asarray(problem.tool_length, dtype),
        home_q=home_q,
        home_p=home_p,
        has_home=jnp.asarray(problem.home is not None),
        v_max=jnp.asarray(robot.v_max, dtype),
        a_max=jnp.asarray(robot.a_max, dtype),
        n_tasks=jnp.asarray(len(order), jnp.int32),
        collision=None if collision is None else collision_arrays(problem, collision, dtype),
    )


_positions = jax.jit(positions)  # contour points (n, S, 3) m of tasks (n, 1) at k (1, S)


class StartDeviation(NamedTuple):
    """A task whose paper start leaves the window middle (issue 14; README): at its CIH entry
    point ``k`` the middle ``middle_deg`` is infeasible (``why``), so the start takes the
    feasible orientation nearest to it, ``abc_deg`` (a, b, c in degrees)."""

    task: str
    k: float
    abc_deg: tuple
    middle_deg: tuple
    why: str

    def describe(self) -> str:
        fmt = lambda v: "(" + ", ".join(f"{x:.1f}" for x in v) + ")"
        return f"task {self.task!r} at k {self.k:.4f}: abc {fmt(self.abc_deg)} deg, not the middle {fmt(self.middle_deg)} ({self.why})"


class InitialSolution(NamedTuple):
    """The paper's initial solution (:func:`initial_solution`), tour order."""

    order: np.ndarray  # (n,) task indices
    prob: ProblemArrays
    eps: EntryPoints
    removed: int  # colliding joint vectors the initial DP's check removed (variants included)
    deviations: tuple  # of StartDeviation, tour order


def paper_initial(robot, problem: Problem, rba: RubberBand, samples: int = 64,
                  collision: Optional[CollisionSettings] = None, ik_chunk: int = 2048) -> InitialSolution:
    """The paper's baseline on the feasible part of every window.

    Order and entry k by CIH + 2-opt over the contour points at ``samples`` evenly spaced k
    where the window middle is feasible (:func:`jaxseq._feasibility.task_feasibility`: in
    range, collision-free under ``collision``); a task whose middle is feasible at no k
    offers CIH the k where some orientation of its window is, and starts at the feasible
    orientation nearest to the middle there (a :class:`StartDeviation`).  Configurations by
    the closed layered DP.  Raises :class:`ProblemError` (one line) for a task feasible
    nowhere in its window.  ``ik_chunk``: poses per IK call of the window search.
    """
    from ._feasibility import middle_reason, task_feasibility

    dtype = problem.tasks.coeffs.dtype
    coll = None if collision is None else collision_arrays(problem, collision, dtype)
    feas = task_feasibility(robot, problem, rba.ik, collision, coll, samples, ik_chunk)
    pts = np.asarray(_positions(problem.tasks, jnp.arange(problem.n_tasks)[:, None],
                                jnp.asarray(feas.k, dtype)[None, :]))
    # CIH sees the k with a feasible middle; only a task without one sees its other feasible k
    cand_ok = np.where(feas.middle.any(1, keepdims=True), feas.middle, feas.feasible)
    idx = [np.flatnonzero(cand_ok[t]) for t in range(problem.n_tasks)]
    cih = cih_tour([pts[t][idx[t]] for t in range(problem.n_tasks)], problem.sequence)
    order = np.asarray(cih.order)
    s = np.array([idx[t][cih.entry_idx[t]] for t in order])
    abc = feas.abc[order, s]
    prob = problem_arrays(problem, robot, order)._replace(collision=coll)  # coll: built once, above
    eps, removed = _initial_entry_points(robot, rba.ik, rba.objective, prob, jnp.asarray(feas.k[s], dtype),
                                         jnp.asarray(abc, dtype))
    mid = np.degrees(np.asarray(window_middle(problem.tasks), np.float64))
    deviations = tuple(
        StartDeviation(problem.task_names[t], float(feas.k[si]), tuple(np.degrees(abc[i]).tolist()),
                       tuple(mid[t].tolist()), middle_reason(robot, problem, collision, feas, t, si))
        for i, (t, si) in enumerate(zip(order, s)) if not feas.middle[t, si])
    return InitialSolution(order, prob, eps, removed, deviations)


def initial_solution(robot, problem: Problem, rba: RubberBand, samples: int = 64,
                     collision: Optional[CollisionSettings] = None, return_removed: bool = False):
    """The paper's baseline (:func:`paper_initial`).  Returns ``(order (n,), prob
    ProblemArrays, eps EntryPoints)``, plus ``removed`` (colliding joint vectors the initial
    DP's check dropped) when ``return_removed``.  ``collision``: the validity check (None: none)."""
    init = paper_initial(robot, problem, rba, samples, collision)
    return init[:4] if return_removed else init[:3]


@jax.jit
def _goals(prob, k, abc):
    return probe_goal(prob, jnp.arange(k.shape[0], dtype=jnp.int32), k, abc)


def _initial_entry_points(robot, ik_config, objective, prob, k, abc):
    """Entry points at ``k``/``abc`` with the DP's configurations, and the number of
    colliding joint vectors (variants included) the DP was not offered."""
    n = int(k.shape[0])
    p, R = _goals(prob, k, abc)
    base = on_task_rows(lambda p, R: _ik.ik_solve(robot, p, R, base_config(ik_config)), n, p, R)
    variants = lambda b: (on_task_rows(lambda b: _ik.add_2pi_variants(robot, b, ik_config.max_solutions), n, b)
                          if ik_config.include_2pi else b)
    checked = base
    if prob.collision is not None:
        # the 2pi variants share their base branch's geometry: check the base branches only
        free = on_task_rows(lambda q: _free(robot, q, prob.collision), n, base.q)
        checked = base._replace(valid=base.valid & free)
    sols = variants(checked)
    removed = 0 if prob.collision is None else int(jnp.sum(variants(base).valid)) - int(jnp.sum(sols.valid))
    if not bool(jnp.all(jnp.any(sols.valid, axis=-1))):
        raise ProblemError(f"initial solution: entry point {int(jnp.argmin(jnp.any(sols.valid, -1)))} "
                           "has no collision-free IK solution")
    pair = objective.static_pair_cost(prob.v_max, prob.a_max)
    home = prob.home_q if bool(prob.has_home) else None
    p_home = prob.home_p if home is not None else None
    choice, _ = initial_configurations(sols.q, sols.valid, p, pair, home, p_home)
    q = jnp.take_along_axis(sols.q, jnp.asarray(choice)[:, None, None], axis=1)[:, 0]
    return EntryPoints(k, abc, q, p, base.q, base.valid), removed


@jax.jit
def _exact_metrics(prob, eps):
    return tour_metrics(prob, eps)


class Start(NamedTuple):
    """The rubber band's starting point (:func:`start`)."""

    order: np.ndarray  # (n,) task indices in tour order
    prob: ProblemArrays
    eps0: EntryPoints
    seconds: float  # wall time of the whole start, compile included
    paper_initial: Optional[dict]  # exact metrics of the paper's initial solution when the grid DP replaced it
    removed: int  # colliding joint vectors the initial DP's check removed
    deviations: tuple = ()  # StartDeviation of every task the paper start moved off its window middle


def start(robot, problem: Problem, rba: RubberBand, settings: OptimizerSettings,
          collision: Optional[CollisionSettings] = None, phases: Optional[Phases] = None) -> Start:
    """The rubber band's start for ``settings.pipeline`` (``collision``: the validity
    check's settings, None or disabled for none; ``phases``: times the initial solution
    and the grid DP apart, :mod:`jaxseq._phases`).

    Shared by :func:`optimize` and the sweeps (:mod:`jaxseq._sweep`).
    """
    from ._feasibility import check_home

    phases = phases if phases is not None else Phases()
    t0 = time.perf_counter()
    coll = collision if collision is not None and collision.enabled else None
    check_home(robot, problem, coll)  # before any optimisation: the tour starts and ends there
    with phases("initial solution", "(CIH + 2-opt, IK, DP over configurations; compile included)"):
        init = paper_initial(robot, problem, rba, settings.samples_per_contour, coll, settings.grid_ik_chunk)
        prob, eps0 = init.prob, init.eps
        jax.block_until_ready(eps0)
    paper_metrics = None
    if settings.pipeline == "jaxseq":
        from ._global import global_initial_solution

        g = settings.grid()
        with phases("grid DP", f"(best closed tour over {g.n_k} x {g.n_a} x {g.n_b} x {g.n_c} entry points "
                               "per task; compile included)"):
            paper_metrics = dict(zip(("tspace", "cspace", "time"), (float(x) for x in _exact_metrics(prob, eps0))))
            eps0 = global_initial_solution(robot, prob, eps0, rba.objective, rba.ik, g)
            jax.block_until_ready(eps0)
    return Start(init.order, prob, eps0, time.perf_counter() - t0, paper_metrics, init.removed, init.deviations)


def _metrics_dict(row) -> dict:
    return {"tspace": row.tspace, "cspace": row.cspace, "time": row.time}


def optimize(problem: Problem, config: Optional[Config] = None, *, robot=None, rba: Optional[RubberBand] = None,
             settings: Optional[OptimizerSettings] = None, callback: Optional[Callable[[RBAState], None]] = None,
             collision: Optional[CollisionSettings] = None, phases: Optional[Phases] = None) -> Result:
    """Run the pipeline on ``problem``.

    Hyper-parameters come from ``config`` (a loaded experiment file) unless ``rba`` /
    ``settings`` / ``collision`` are given (``collision`` default: ``config.collision``,
    else :class:`~jaxseq._config.CollisionSettings` defaults).  ``callback(state)`` is called after every iteration
    of the rubber band (not of the sweeps after a polish).  ``phases``: a
    :class:`~jaxseq._phases.Phases` that times (and, when it prints, announces) each phase;
    the result's :attr:`Result.phases` holds them either way.
    """
    phases = phases if phases is not None else Phases()
    first_phase = len(phases.parts)  # a shared Phases (``--compare``) holds the other run's phases too
    if robot is None:
        robot = config.load_robot() if config is not None else __import__("jaxseq").load_robot()
    if settings is None:
        settings = (OptimizerSettings.from_table(config.optimizer, str(config.path))
                    if config is not None else OptimizerSettings())
    if rba is None:
        if config is None:
            raise ValueError("optimize: give a config or an explicit RubberBand")
        rba = settings.rubber_band(config.metric, config.ik_config(), config.stop)
    if collision is None:
        collision = config.collision if config is not None else CollisionSettings()
    st = start(robot, problem, rba, settings, collision, phases)
    order, prob, eps0, init_time = st.order, st.prob, st.eps0, st.seconds
    n = len(order)
    padded = lambda e: pad_rows(e, bucket(n))
    real = lambda e: jax.tree.map(lambda x: x[:n], e)

    compile_time = 0.0
    iterate = rba.max_iterations > 0
    timed = phases if iterate else lambda *a: contextlib.nullcontext()  # `jaxseq init`: no such phases
    with timed("compile", "(the rubber band's Stage-1 step and metrics; XLA)"):
        # the rubber band runs on the task count rounded up to a bucket, so its kernels are
        # shared by instances of other sizes (jaxseq._buckets); padded tasks weigh zero
        prob_b, eps0_b = pad_problem(prob, eps0, bucket(n), int(prob.tasks.coeffs.shape[1]))
        # a single run is a batch of one (RubberBand.run): its kernels compiled outside the timed loop
        if iterate:
            compile_time = compile_batch(robot, rba, [prob_b], [eps0_b], devices=jax.devices()[:1])

    with timed("rubber band", _iterations_detail(rba.max_iterations)):
        run_state = rba.run(robot, prob_b, eps0_b, callback=callback)
    hist, status, iterations = run_state.history, run_state.status, run_state.iteration
    evaluations, eps, removed_stage3 = run_state.evaluations, real(run_state.eps), run_state.removed
    polish_infos, polish_s = [], 0.0
    if settings.polish and rba.max_iterations > 0 and status not in (Status.INTERRUPTED, Status.TIME_LIMIT):
        from ._polish import polish

        for _ in range(settings.polish_rounds):
            if hist[-1].wall_s >= rba.max_time_s:  # the stop rule's clock covers the polish rounds too
                status = Status.TIME_LIMIT
                break
            try:
                with phases("polish", f"round {len(polish_infos) + 1} of at most {settings.polish_rounds} "
                                      f"(from cost {hist[-1].objective:.4f})"):
                    eps_p, info = polish(robot, prob, eps, rba.objective, rba.ik, settings.polish_settings(),
                                         return_info=True)
            except KeyboardInterrupt:  # as in the sweep: keep the best tour so far
                status = Status.INTERRUPTED
                break
            polish_infos.append(info)
            phases.say(f"polish round {len(polish_infos)}: cost {info.cost_in:.4f} -> {info.cost_out:.4f}"
                       + ("" if info.improved else " (no gain: polish ends)"))
            polish_s += info.wall_s
            compile_time += info.compile_s
            if not info.improved:
                break
            # the polished tour, then one sweep: Stage 3 may switch branches where polish cannot
            offset = hist[-1].wall_s + info.wall_s
            sweep = dataclasses.replace(rba, max_iterations=n, max_time_s=max(rba.max_time_s - offset, 0.0),
                                        rel_tol=0.0)
            with phases("sweep after polish", f"({n} iterations: Stage 3 may switch IK branches)"):
                sw = sweep.run(robot, prob_b, padded(eps_p))
            phases.say(f"after polish round {len(polish_infos)} and its sweep: cost {sw.cost:.4f}")
            rows = [r._replace(iteration=r.iteration + iterations, wall_s=r.wall_s + offset) for r in sw.history]
            hist = hist + (rows[0]._replace(task=-2, improved=True),) + tuple(rows[1:])
            iterations += sw.iteration
            evaluations += sw.evaluations
            removed_stage3 += sw.removed
            gained = bool(improves(sw.cost, sw.history[0].objective))
            eps = real(sw.eps)
            if sw.status in (Status.INTERRUPTED, Status.TIME_LIMIT):
                status = sw.status
                break
            if not gained:
                break
    final = run_state._replace(eps=eps, history=hist, status=status, iteration=iterations,
                               evaluations=evaluations, removed=removed_stage3)
    return Result.of_run(problem, rba.objective, order, prob, eps0, final, pipeline=settings.pipeline,
                         compile_time_s=compile_time, init_time_s=init_time, paper_initial=st.paper_initial,
                         removed_initial=st.removed, collision=collision, polish=tuple(polish_infos),
                         polish_time_s=polish_s, start_deviations=st.deviations,
                         rba_iterations=run_state.iteration, phases=tuple(phases.parts[first_phase:]))


def _iterations_detail(max_iterations: int) -> str:
    return f"({max_iterations} iterations at most)" if max_iterations < 10**9 else ""
