"""jaxseq's batched optimiser against the sequential NumPy reference (jaxseq.reference).

For test A (30 iterations) and test B (100 iterations), metrics C-space and time: both
start from the SAME initial solution (jaxseq's ``Result.initial_eps`` and tour order) and
run the same Alg. 1-4 settings on the same problem: with ``--collision on`` (default, the
configs' ``[collision]``) both check every Stage-3 candidate for collision (jaxseq its JAX
kernel, the reference :class:`jaxseq.reference.ClearanceRule`, MuJoCo's C distances on the
same pairs), with ``off`` neither does; the header line says which.  jaxseq runs twice in
the process; the second (warm) run's loop wall time counts, its compile time is reported
apart.  The reference probes one Stage-3 evaluation at a time with a closed-form IK, as
the paper's Python + IKFast code did.

Reported: wall time and ms per RBA iteration of each, their ratio, final costs, and the
gap of jaxseq's cost to the reference's at the same iteration count.  ``--max-iterations N``
cuts the reference short (it then compares with jaxseq's cost after N iterations too).

    python scripts/bench_reference.py [--json out.json] [--cases A:cspace,B:time] [--max-iterations N] [--x64]
                                      [--collision on|off]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform

from bench_rba import run_case  # scripts/ is on sys.path when a script in it runs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the rows here")
    ap.add_argument("--cases", default="A:cspace,A:time,B:cspace,B:time")
    ap.add_argument("--max-iterations", type=int, default=None,
                    help="cap on the reference's iterations (default: as many as jaxseq's)")
    ap.add_argument("--x64", action="store_true", help="run jaxseq in float64 (default float32, as the CLI)")
    ap.add_argument("--collision", choices=("on", "off"), default="on",
                    help="the configs' collision check on both sides (on) or on neither (off)")
    args = ap.parse_args()
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    from jaxseq import reference

    print(f"jaxseq vs sequential reference: {platform.machine()}, {os.cpu_count()} CPUs, "
          f"{jax.device_count()} x {jax.devices()[0].platform}, jax {jax.__version__}, "
          f"jaxseq x64={jax.config.jax_enable_x64}, reference float64")
    collision = args.collision == "on"
    head = (f"{'test':<5}{'metric':<7}{'iter':>5}{'ref it':>7}{'init':>8}{'jax fin':>9}{'jax@ref':>9}"
            f"{'ref fin':>9}{'gap %':>7}{'compile s':>10}{'jax s':>7}{'ref s':>8}{'jax ms/it':>10}"
            f"{'ref ms/it':>10}{'ratio':>7}")
    print(head, flush=True)
    rows = []
    for case in args.cases.split(","):
        test, metric = case.split(":")
        run = run_case(test, metric, collision)  # the same cases, run as bench_rba.py runs them
        robot, problem, rba, iters = run["robot"], run["problem"], run["rba"], run["iterations"]
        cold, warm = run["cold"], run["warm"]
        c = warm.collision
        if not rows:
            print(f"collision check: {'ON on both sides' if c.enabled else 'OFF on both sides'}"
                  + (f" (margin {c.margin_m:g} m, self {'on' if c.self_check else 'off'}, the instance's "
                     f"environment; jaxseq: JAX kernel, reference: MuJoCo C on the same pairs)" if c.enabled else ""),
                  flush=True)
        ref_iters = iters if args.max_iterations is None else min(iters, args.max_iterations)
        rule = (reference.ClearanceRule(robot, problem.environment, c.margin_m, c.self_check)
                if c.enabled else None)
        ref_run = reference.reference_run(
            robot, problem, warm.order, warm.initial_eps, metric, ref_iters,
            settings=reference.ReferenceSettings.from_rubber_band(rba), valid=rule)
        hist, ref_wall = ref_run.history, ref_run.wall_s
        jax_ms = 1e3 * warm.wall_time_s / warm.iterations
        ref_ms = 1e3 * ref_wall / max(len(hist) - 1, 1)
        jax_final = warm.final[metric]
        jax_at_ref = getattr(warm.history[len(hist) - 1], metric)  # same iteration count
        ref_final = getattr(hist[-1], metric)
        gap = 100.0 * (jax_at_ref - ref_final) / ref_final
        ref_evals = sum(r.evaluations for r in hist)
        row = dict(test=test, metric=metric, iterations=warm.iterations, ref_iterations=len(hist) - 1,
                   initial_jaxseq=warm.initial[metric], initial_reference=getattr(hist[0], metric),
                   final_jaxseq=jax_final, jaxseq_at_ref_iterations=jax_at_ref, final_reference=ref_final,
                   gap_pct=gap, compile_s=cold.compile_time_s, jaxseq_wall_warm_s=warm.wall_time_s,
                   jaxseq_wall_cold_s=cold.wall_time_s, reference_wall_s=ref_wall, jaxseq_ms_per_iter=jax_ms,
                   reference_ms_per_iter=ref_ms, ratio_per_iter=ref_ms / jax_ms,
                   jaxseq_evaluations=warm.evaluations, reference_evaluations=ref_evals,
                   reference_us_per_probe=1e6 * ref_wall / max(ref_evals, 1),
                   collision=c.enabled, reference_collision_checks=ref_run.checked,
                   reference_rejected=ref_run.rejected, jaxseq_removed_stage3=warm.removed_stage3,
                   final_all_jaxseq=warm.final,
                   final_all_reference={k: getattr(hist[-1], k) for k in reference.METRICS})
        rows.append(row)
        print(f"{test:<5}{metric:<7}{warm.iterations:>5}{row['ref_iterations']:>7}{warm.initial[metric]:>8.3f}"
              f"{jax_final:>9.3f}{jax_at_ref:>9.3f}{ref_final:>9.3f}{gap:>7.1f}{cold.compile_time_s:>10.1f}"
              f"{warm.wall_time_s:>7.2f}{ref_wall:>8.1f}{jax_ms:>10.1f}{ref_ms:>10.1f}{ref_ms / jax_ms:>7.0f}",
              flush=True)
    print("gap %: (jaxseq - reference) / reference at the reference's iteration count (negative: jaxseq "
          "better); ratio: reference ms/iter over jaxseq ms/iter (warm)")
    for r in rows:
        print(f"  {r['test']}:{r['metric']}: probes jaxseq {r['jaxseq_evaluations']} (batched, incl. masked) "
              f"vs reference {r['reference_evaluations']} ({r['reference_us_per_probe']:.0f} us each)")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
