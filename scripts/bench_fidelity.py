"""Fidelity of the JAX rubber band to the algorithm it implements.

On generated instances spread over the KR30's workspace (``jaxseq._random_instances.
fidelity_instance``: low contours close to the robot, far ones, tilted ones, each task its own
window), C-space metric, ``pipeline = "paper"``: ``jaxseq.optimize`` and
``jaxseq.reference.reference_optimize`` start from the SAME initial solution (the JAX run's
``initial_eps`` and order) and run the same Alg. 1-4 settings for the same iterations.

Printed per instance: both finals (rad), their ratio (JAX / reference), the JAX run's warm-start
branch loss (a second JAX run with ``OrientationSettings.check_warm``: every active Stage-2
probe also evaluated with full IK discovery; "fewer" = its usable solution set is smaller than
discovery's, "worse" = its choice costs more than discovery's best; discovery itself is held to
the closed form by tests/test_ik.py), and both loop walls (the JAX one warm: compile apart).

    python scripts/bench_fidelity.py [--sizes 6,12,20] [--seeds 0,1,2,3] [--sweeps 3]
                                     [--collision off|on] [--no-check] [--warm-iters N]
                                     [--warm-outside on|off] [--x64] [--json out.json]

``--collision on`` checks self-collision (and any environment) on both sides: the JAX kernel,
and the reference's :class:`jaxseq.reference.ClearanceRule` (MuJoCo C distances, same pairs).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import statistics
import tempfile
import time


import jaxseq
from jaxseq import reference
from jaxseq import CollisionSettings, OptimizerSettings
from jaxseq._orientation import warm_check_tally
from jaxseq import fidelity_instance, write_instance

RATIO_MAX, RATIO_MEDIAN = 1.05, 1.0  # the targets: every instance, and the median


def run_instance(robot, problem, n_iter: int, collision: bool, check: bool, ik=None) -> dict:
    """One instance, both optimisers from the same start: a row of the table."""
    settings = OptimizerSettings.for_pipeline("paper")
    rba = jaxseq.RubberBand(objective=jaxseq.Objective("cspace"),
                            ik=ik or jaxseq.IKConfig(include_2pi=True), max_iterations=n_iter)
    coll = CollisionSettings(enabled=collision)
    jaxseq.optimize(problem, robot=robot, rba=rba, settings=settings, collision=coll)  # compile, warm caches
    res = jaxseq.optimize(problem, robot=robot, rba=rba, settings=settings, collision=coll)
    row = dict(name=problem.name, n_tasks=problem.n_tasks, iterations=n_iter, collision=collision,
               initial=res.initial["cspace"], jax_final=res.final["cspace"], jax_wall_s=res.wall_time_s)
    if check:
        warm_check_tally(reset=True)
        checked = jaxseq.optimize(problem, robot=robot, settings=settings, collision=coll,
                                  rba=dataclasses.replace(rba, orientation=rba.orientation._replace(check_warm=True)))
        if checked.final != res.final:
            raise RuntimeError(f"{problem.name}: the checked run ended elsewhere ({checked.final} vs {res.final})")
        t = warm_check_tally(reset=True)
        row.update(probes_checked=t["probes"], fewer_pct=100.0 * t["fewer_solutions"] / max(t["probes"], 1),
                   worse_pct=100.0 * t["worse_choice"] / max(t["probes"], 1))
    kw = {}
    if collision:  # the same validity rule: MuJoCo C distances on the JAX check's pairs
        kw["valid"] = reference.ClearanceRule(robot, problem.environment, coll.margin_m, coll.self_check)
    eps, hist, ref_wall = reference.reference_optimize(
        robot, problem, res.order, res.initial_eps, "cspace", n_iter,
        settings=reference.ReferenceSettings.from_rubber_band(rba), **kw)
    row.update(ref_final=hist[-1].cspace, ref_wall_s=ref_wall, ref_initial=hist[0].cspace)
    row["ratio"] = row["jax_final"] / row["ref_final"]
    return row


def instances(robot, sizes, seeds, folder: pathlib.Path):
    for n in sizes:
        for s in seeds:
            data = fidelity_instance(s, n, robot=robot)
            yield jaxseq.load_problem(write_instance(folder / f"fidelity_{s}_{n}.json", data))


def summarise(rows) -> dict:
    ratios = [r["ratio"] for r in rows]
    out = dict(instances=len(rows), ratio_max=max(ratios), ratio_median=statistics.median(ratios))
    if all("fewer_pct" in r for r in rows):
        n = sum(r["probes_checked"] for r in rows)
        out.update(probes_checked=n,
                   fewer_pct=sum(r["fewer_pct"] * r["probes_checked"] for r in rows) / max(n, 1),
                   worse_pct=sum(r["worse_pct"] * r["probes_checked"] for r in rows) / max(n, 1))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="6,12,20", help="task counts (each compiles once)")
    ap.add_argument("--seeds", default="0,1,2,3")
    ap.add_argument("--sweeps", type=int, default=3, help="iterations = sweeps x tasks")
    ap.add_argument("--collision", choices=("off", "on"), default="off")
    ap.add_argument("--no-check", action="store_true", help="skip the branch-loss run (halves the time)")
    ap.add_argument("--warm-iters", type=int, default=jaxseq.IKConfig().warm_iters,
                    help="IKConfig.warm_iters (3 with --warm-outside off: the old warm start)")
    ap.add_argument("--warm-outside", choices=("on", "off"), default="on" if jaxseq.IKConfig().warm_outside else "off")
    ap.add_argument("--x64", action="store_true", help="run jaxseq in float64 (default float32, as shipped)")
    ap.add_argument("--json")
    args = ap.parse_args()
    if args.x64:
        import jax

        jax.config.update("jax_enable_x64", True)
    ik = jaxseq.IKConfig(include_2pi=True, warm_iters=args.warm_iters, warm_outside=args.warm_outside == "on")
    collision = args.collision == "on"
    import jax

    robot = jaxseq.load_robot()
    sizes = [int(x) for x in args.sizes.split(",")]
    seeds = [int(x) for x in args.seeds.split(",")]
    print(f"jaxseq vs reference, C-space, paper pipeline, collision {args.collision}: {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}, jax {jax.__version__}, x64={jax.config.jax_enable_x64}, {ik}")
    print(f"{'instance':<16}{'n':>3}{'iter':>5}{'init':>8}{'jax':>8}{'ref':>8}{'ratio':>7}{'fewer%':>8}{'worse%':>8}"
          f"{'jax s':>7}{'ref s':>7}", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for problem in instances(robot, sizes, seeds, pathlib.Path(tmp)):
            t0 = time.perf_counter()
            r = run_instance(robot, problem, args.sweeps * problem.n_tasks, collision, not args.no_check, ik)
            rows.append(r)
            loss = (f"{r['fewer_pct']:>8.2f}{r['worse_pct']:>8.2f}" if "fewer_pct" in r else f"{'-':>8}{'-':>8}")
            print(f"{r['name']:<16}{r['n_tasks']:>3}{r['iterations']:>5}{r['initial']:>8.3f}{r['jax_final']:>8.3f}"
                  f"{r['ref_final']:>8.3f}{r['ratio']:>7.3f}{loss}{r['jax_wall_s']:>7.2f}{r['ref_wall_s']:>7.1f}"
                  f"   ({time.perf_counter() - t0:.0f} s)", flush=True)
    s = summarise(rows)
    ok = s["ratio_max"] <= RATIO_MAX and s["ratio_median"] <= RATIO_MEDIAN
    print(f"ratio max {s['ratio_max']:.3f} (target <= {RATIO_MAX}), median {s['ratio_median']:.3f} "
          f"(target <= {RATIO_MEDIAN}): {'met' if ok else 'NOT met'}"
          + (f"; warm-start probes checked {s['probes_checked']}: fewer solutions {s['fewer_pct']:.3f} %, "
             f"worse choice {s['worse_pct']:.3f} %" if "fewer_pct" in s else ""))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(dict(rows=rows, summary=s), indent=1))


if __name__ == "__main__":
    main()
