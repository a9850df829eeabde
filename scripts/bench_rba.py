"""Benchmark the rubber-band optimiser on the shipped instances (the paper's Table I runs).

For test A (30 iterations) and test B (100 iterations), metrics C-space and time: the
initial and final costs, wall time of the loop (warm: compile excluded), the Stage-1
step's compile time, and the initial solution's time.  Each run is done twice in the
same process; the second, warm run is the one whose wall time counts.

    python scripts/bench_rba.py [--json out.json] [--cases A:time,B:cspace,...] [--collision on|off|both] [--cache]
                                [--warm before,fixed,now]

``--collision`` (default ``on``, the config default): the collision check
(``[collision]`` defaults: margin 0.01 m, self-collision on, the instance's environment);
``both`` runs every case without and with it, for the slowdown.  ``--warm``: Stage 3's warm
start (:data:`WARM_STARTS`: ``before`` = 3 DLS steps inside the limits, ``fixed`` = 10 steps
tracking branches outside them, ``now`` = the shipped ``IKConfig``), several in one run for a
side-by-side comparison under the same load.  ``cpu s``: the process CPU time of the whole
warm ``optimize`` call (initial solution included; less sensitive to other jobs than the wall).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import platform
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
CASES = {"A": ("test_a.toml", 30), "B": ("test_b.toml", 100)}


# --warm: the Stage-3 warm start (jaxseq.IKConfig keys), compared in one process
WARM_STARTS = {
    "before": dict(warm_iters=3, warm_outside=False, warm_early_stop=False),  # in limits, 3 DLS steps
    "fixed": dict(warm_iters=10, warm_outside=True, warm_early_stop=False),  # outside, 10 steps always
    "now": {},  # the shipped defaults
}


def run_case(test: str, metric: str, collision: bool = True, warm: str = "now") -> dict:
    """One Table-I case (shipped config of test ``A``/``B``, ``metric``), run cold then warm,
    with the config's collision check or (``collision=False``) none.

    Returns ``{cfg, robot, problem, settings, rba, iterations, cold, warm}``.
    """
    import jaxseq

    fname, iters = CASES[test]
    cfg = jaxseq.load_config(ROOT / "configs" / fname)
    robot = cfg.load_robot()
    problem = cfg.load_problem()
    settings = cfg.settings()
    rba = settings.rubber_band(metric, cfg.ik_config()._replace(**WARM_STARTS[warm]), cfg.stop)
    rba = dataclasses.replace(rba, max_iterations=iters, max_time_s=float("inf"), rel_tol=0.0)
    coll = dataclasses.replace(cfg.collision, enabled=collision and cfg.collision.enabled)
    cold = jaxseq.optimize(problem, robot=robot, rba=rba, settings=settings, collision=coll)
    cpu0 = time.process_time()
    warm = jaxseq.optimize(problem, robot=robot, rba=rba, settings=settings, collision=coll)
    cpu_s = time.process_time() - cpu0
    assert warm.final == cold.final, "the optimiser must be deterministic"
    return dict(cfg=cfg, robot=robot, problem=problem, settings=settings, rba=rba, iterations=iters,
                cold=cold, warm=warm, cpu_s=cpu_s)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json")
    ap.add_argument("--cases", default="A:cspace,A:time,B:cspace,B:time")
    ap.add_argument("--collision", choices=("on", "off", "both"), default="on")
    ap.add_argument("--warm", default="now", help=f"comma-separated Stage-3 warm starts of {sorted(WARM_STARTS)} "
                    "(each case is run with each, in this process)")
    ap.add_argument("--cache", action="store_true", help="the persistent compile cache and the executable store "
                    "(jaxseq._aot) on, as in `jaxseq run` (JAXSEQ_CACHE_DIR)")
    args = ap.parse_args()
    if args.cache:
        from jaxseq.app._cache import setup_compile_cache

        setup_compile_cache()
    modes = {"on": [True], "off": [False], "both": [False, True]}[args.collision]
    import jax

    rows = []
    print(f"jaxseq RBA benchmark: {platform.machine()}, {jax.device_count()} x {jax.devices()[0].platform}, "
          f"jax {jax.__version__}, x64={jax.config.jax_enable_x64}")
    head = (f"{'test':<5}{'metric':<8}{'coll':>5}{'iter':>5}{'init T':>9}{'final T':>9}{'init C':>9}{'final C':>9}"
            f"{'impr %':>8}{'compile s':>10}{'init s':>8}{'wall s':>8}{'ms/iter':>9}{'cpu s':>7}{'removed':>14}")
    warms = args.warm.split(",")
    if len(warms) > 1:
        head += f"{'warm':>8}"
    print(head)
    for case, coll, ws in [(c, m, w) for c in args.cases.split(",") for m in modes for w in warms]:
        test, metric = case.split(":")
        run = run_case(test, metric, coll, ws)
        cold, warm = run["cold"], run["warm"]
        key = metric
        impr = 100.0 * (1 - warm.final[key] / warm.initial[key])
        row = dict(test=test, metric=metric, iterations=warm.iterations, initial=warm.initial, final=warm.final,
                   improvement_pct=impr, compile_s=cold.compile_time_s, init_cold_s=cold.init_time_s,
                   init_warm_s=warm.init_time_s, wall_warm_s=warm.wall_time_s, wall_cold_s=cold.wall_time_s,
                   evaluations=warm.evaluations, collision=coll, removed_initial=warm.removed_initial,
                   removed_stage3=warm.removed_stage3, warm_start=ws, cpu_s=run["cpu_s"])
        rows.append(row)
        removed = f"{warm.removed_initial}+{warm.removed_stage3}" if coll else "-"
        print(f"{test:<5}{metric:<8}{'on' if coll else 'off':>5}{warm.iterations:>5}{warm.initial['time']:>9.3f}{warm.final['time']:>9.3f}"
              f"{warm.initial['cspace']:>9.3f}{warm.final['cspace']:>9.3f}{impr:>8.1f}{cold.compile_time_s:>10.1f}"
              f"{warm.init_time_s:>8.2f}{warm.wall_time_s:>8.2f}{1e3 * warm.wall_time_s / warm.iterations:>9.1f}{run['cpu_s']:>7.1f}{removed:>14}"
              + (f"{ws:>8}" if len(warms) > 1 else ""), flush=True)
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
