"""``jaxseq warmup``: fill the persistent compile cache for the shipped buckets in one command.

For every task bucket (:data:`jaxseq._buckets.TASK_BUCKETS`, default the first three: 6-24
contours), pipeline and collision setting, one short run (one sweep of the rubber band)
of a seeded random instance whose contours fall in the first point bucket
(:data:`jaxseq._buckets.PIECE_BUCKETS`) compiles every kernel a run of that shape needs:
the initial solution's IK batches, the rubber band's Stage-1 step, its metrics and the
validation and outputs (written to a temporary folder, as ``jaxseq run`` writes them).
Every kernel's executable also goes to the store of :mod:`jaxseq._aot`, so a later
``jaxseq run`` on an instance in those buckets loads them without tracing or compiling.
The polish and the layered DPs run on the task bucket too, and the grid DP's node axis
is fixed by the grid and IK settings (:mod:`jaxseq._buckets`).  What a warmup cannot
foresee: which of the grid DP's kernels an instance needs (the prune method's backward
bound pass and its exact stage run only where the forward pass does not settle the
tour, the exact stage on a pruned graph whose size follows the instance), and settings
other than the defaults.
"""

from __future__ import annotations

import pathlib
import sys
import tempfile
import time

WARMUP_HELP = "compile the kernels of the shipped shape buckets into the persistent cache (JAXSEQ_CACHE_DIR)"


def add_arguments(p) -> None:
    from .._buckets import TASK_BUCKETS

    p.add_argument("--tasks", type=int, nargs="+", default=list(TASK_BUCKETS[:3]),
                   help=f"task buckets to compile (default {' '.join(map(str, TASK_BUCKETS[:3]))})")
    p.add_argument("--points", type=int, nargs="+", default=[24], help="points per contour, one bucket each")
    p.add_argument("--pipelines", nargs="+", default=["paper", "jaxseq"], choices=["paper", "jaxseq"])
    p.add_argument("--collision", nargs="+", default=["on"], choices=["on", "off"])
    p.add_argument("--metric", default="time", choices=["tspace", "cspace", "time"])
    p.add_argument("--quiet", action="store_true")


def _config_text(inst: pathlib.Path, n: int, pipeline: str, collision: str, metric: str) -> str:
    return f"""name = "warmup_{n}_{pipeline}"
metric = "{metric}"
[instance]
path = "{inst.name}"
[stop]
max_iterations = {n}
[ik]
include_2pi = true
[robot]
accel_time_s = 0.1
[collision]
enabled = {"true" if collision == "on" else "false"}
[optimizer]
pipeline = "{pipeline}"
[output]
dir = "{inst.parent / 'out'}"
"""


def run_cli(args) -> int:
    from .._buckets import bucket
    from ._cache import cache_dir
    from ._config import load_config
    from .._optimize import optimize
    from .._global import warm_grid_dp
    from ._report import write_run
    from .._random_instances import random_instance, write_instance

    t0 = time.perf_counter()
    robot = None
    with tempfile.TemporaryDirectory(prefix="jaxseq_warmup_") as tmp:
        for n in sorted({bucket(t) for t in args.tasks}):
            for points in args.points:
                inst = write_instance(pathlib.Path(tmp) / f"inst_{n}_{points}.json",
                                      random_instance(1, n_tasks=n, n_points=points))
                for pipeline in args.pipelines:
                    for coll in args.collision:
                        cfg_path = pathlib.Path(tmp) / f"warmup_{n}_{points}_{pipeline}_{coll}.toml"
                        cfg_path.write_text(_config_text(inst, n, pipeline, coll, args.metric))
                        cfg = load_config(cfg_path)
                        robot = robot or cfg.load_robot()
                        t = time.perf_counter()
                        res = optimize(cfg.load_problem(), cfg, robot=robot)
                        # the outputs too, as `jaxseq run` writes them: the report's float64
                        # frames and checks are kernels of the task bucket as well
                        write_run(res, pathlib.Path(tmp) / "out" / cfg_path.stem, robot, "warmup")
                        if pipeline == "jaxseq":  # the grid DP's kernels this run's values did not need
                            settings = cfg.settings()
                            rba = cfg.rubber_band(settings)
                            warm_grid_dp(robot, res.prob, rba.objective, rba.ik, settings.grid())
                        if not args.quiet:
                            print(f"warmup: {n} tasks, {points} points, {pipeline} pipeline, collision {coll}: "
                                  f"{time.perf_counter() - t:.1f} s", file=sys.stderr)
    print(f"warmup: done in {time.perf_counter() - t0:.1f} s, cache {cache_dir()}")
    return 0
