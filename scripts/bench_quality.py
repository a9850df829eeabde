"""Quality benchmark: the ``paper`` pipeline against the ``jaxseq`` pipeline.

Instances: the shipped test A and test B (their configs, 30 and 100 iterations), then
``--random`` generated instances of 6-20 contours with per-task windows
(:func:`jaxseq._random_instances.benchmark_instance`, seeds 0, 1, ...), each with
``6 n`` iterations (the paper's budget per task of test A and B).  The metric is time.
Budgets: both pipelines' rubber band runs that many iterations (column ``iter``); the
``jaxseq`` pipeline starts from its grid DP instead and then adds up to ``polish_rounds``
(3) gradient polishes of ``polish_restarts`` (8) restarts, each followed by one more
rubber-band sweep of ``n`` iterations while they gain (column ``j it``: the rubber-band
iterations it ran in all, at most ``iter + 3 n``).  Prints, per instance, the final time,
C-space and wall time of both and the ratios, then the median ratios jaxseq / paper.

Wall time = initial solution (CIH + IK + configuration DP, and for jaxseq the grid DP)
+ the rubber-band loop (+ gradient polish), the Stage-1 step's and the polish step's XLA
compilation excluded, the initial solution's included unless the run is warm.  The
shipped instances run twice (the warm run counts, ``--cold`` skips it); random
instances run once (each has its own shapes, so every run compiles).

``--thorough`` adds a third run per instance: the jaxseq pipeline with five times the
iterations, a finer global grid (48 k x 5 a x 5 b x 3 c, one coarse-to-fine round) and
twice the polish restarts and rounds (:data:`THOROUGH`), to see how far the default
budget is from what more search finds.

    python scripts/bench_quality.py [--random 10] [--json quality.json] [--cold] [--thorough]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import platform
import statistics
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHIPPED = (("A", "test_a.toml", 30), ("B", "test_b.toml", 100))
# --thorough: the jaxseq pipeline with more of everything (iterations x THOROUGH_ITERATIONS)
THOROUGH = dict(grid_n_k=48, grid_n_a=5, grid_n_b=5, grid_n_c=3, grid_coarse_to_fine=1, polish_restarts=16,
                polish_rounds=6)
THOROUGH_ITERATIONS = 5


def _run(problem, cfg, robot, pipeline: str, iterations: int):
    import jaxseq
    from jaxseq import OptimizerSettings

    if pipeline == "thorough":
        settings = OptimizerSettings.for_pipeline("jaxseq", **THOROUGH)
        iterations *= THOROUGH_ITERATIONS
    else:
        settings = OptimizerSettings.for_pipeline(pipeline)
    rba = settings.rubber_band("time", cfg.ik_config(), cfg.stop)
    rba = dataclasses.replace(rba, max_iterations=iterations, max_time_s=float("inf"), rel_tol=0.0)
    t0 = time.perf_counter()
    res = jaxseq.optimize(problem, robot=robot, rba=rba, settings=settings)
    total = time.perf_counter() - t0
    return dict(time=res.final["time"], cspace=res.final["cspace"], tspace=res.final["tspace"],
                initial_time=res.initial["time"], wall_s=res.init_time_s + res.wall_time_s,
                init_s=res.init_time_s, loop_s=res.wall_time_s, polish_s=res.polish_time_s,
                compile_s=res.compile_time_s, process_s=total, iterations=res.iterations)


def _random_sizes(count: int):
    """``count`` contour counts spread evenly over 6..20."""
    if count == 1:
        return [6]
    return [round(6 + 14 * i / (count - 1)) for i in range(count)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--random", type=int, default=10, help="generated instances (6-20 contours)")
    ap.add_argument("--json", default="bench_quality.json")
    ap.add_argument("--cold", action="store_true", help="shipped instances once (no warm rerun)")
    ap.add_argument("--skip-shipped", action="store_true")
    ap.add_argument("--thorough", action="store_true", help="also the jaxseq pipeline with more search (THOROUGH)")
    args = ap.parse_args()
    import jax

    import jaxseq
    from jaxseq import OptimizerSettings
    from jaxseq import benchmark_instance, write_instance

    print(f"jaxseq quality benchmark: {platform.machine()}, {jax.device_count()} x {jax.devices()[0].platform}, "
          f"jax {jax.__version__}, x64={jax.config.jax_enable_x64}")
    cfg_b = jaxseq.load_config(ROOT / "configs" / "test_b.toml")
    robot = cfg_b.load_robot()
    cases = []
    if not args.skip_shipped:
        for name, fname, iters in SHIPPED:
            cfg = jaxseq.load_config(ROOT / "configs" / fname)
            cases.append((f"test_{name}", cfg, cfg.load_problem(), iters, not args.cold))
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="jaxseq_quality_"))

    def random_case(seed, n):
        path = write_instance(tmp / f"bench_{seed}.json", benchmark_instance(seed, n))
        return (f"random_{seed}", cfg_b, jaxseq.load_problem(path), 6 * n, False)

    for seed, n in enumerate(_random_sizes(args.random)):
        cases.append(random_case(seed, n))

    js = OptimizerSettings.for_pipeline("jaxseq")
    print(f"budget: both rubber bands 'iter' iterations; jaxseq starts from its grid DP and adds up to "
          f"{js.polish_rounds} polish rounds ({js.polish_restarts} restarts), each followed by one more sweep of "
          f"n iterations while they gain ('j it': its rubber-band iterations in all, <= iter + {js.polish_rounds} n)")
    head = (f"{'instance':<11}{'n':>3}{'iter':>5}{'j it':>5}{'paper T':>9}{'paper C':>9}{'paper s':>9}"
            f"{'jaxseq T':>10}{'jaxseq C':>10}{'jaxseq s':>10}{'T ratio':>9}{'C ratio':>9}"
            + (f"{'thor. T':>9}{'thor. s':>9}{'ratio':>7}" if args.thorough else ""))
    print(head, flush=True)
    rows, skipped = [], []
    queue = list(cases)
    while queue:
        label, cfg, problem, iters, warm = queue.pop(0)
        row = dict(instance=label, n=len(problem.task_names), iterations=iters, warm=warm)
        try:
            for pipeline in ("paper", "jaxseq") + (("thorough",) if args.thorough else ()):
                r = _run(problem, cfg, robot, pipeline, iters)
                if warm:
                    r = dict(_run(problem, cfg, robot, pipeline, iters), cold_wall_s=r["wall_s"])
                row[pipeline] = r
        except jaxseq.ProblemError as e:
            # a generated instance with a task feasible nowhere in its window (a window middle
            # infeasible everywhere does not refuse): reported, replaced by a fresh draw
            if not label.startswith("random"):
                raise
            print(f"{label:<11}{row['n']:>3} skipped: {e}", flush=True)
            skipped.append(dict(instance=label, n=row["n"], reason=str(e)))
            seed = int(label.split("_")[1]) + 100
            queue.insert(0, random_case(seed, row["n"]))
            continue
        row["time_ratio"] = row["jaxseq"]["time"] / row["paper"]["time"]
        row["cspace_ratio"] = row["jaxseq"]["cspace"] / row["paper"]["cspace"]
        if args.thorough:
            row["thorough_time_ratio"] = row["thorough"]["time"] / row["paper"]["time"]
        rows.append(row)
        p, j = row["paper"], row["jaxseq"]
        print(f"{label:<11}{row['n']:>3}{iters:>5}{j['iterations']:>5}{p['time']:>9.3f}{p['cspace']:>9.3f}{p['wall_s']:>9.2f}"
              f"{j['time']:>10.3f}{j['cspace']:>10.3f}{j['wall_s']:>10.2f}{row['time_ratio']:>9.3f}"
              f"{row['cspace_ratio']:>9.3f}"
              + (f"{row['thorough']['time']:>9.3f}{row['thorough']['wall_s']:>9.1f}{row['thorough_time_ratio']:>7.3f}"
                 if args.thorough else ""), flush=True)
    rnd = [r for r in rows if r["instance"].startswith("random")]
    summary = {}
    for name, sel in (("random", rnd), ("all", rows)):
        if sel:
            summary[name] = dict(median_time_ratio=statistics.median(r["time_ratio"] for r in sel),
                                 median_cspace_ratio=statistics.median(r["cspace_ratio"] for r in sel),
                                 count=len(sel))
            if args.thorough:
                summary[name]["median_thorough_time_ratio"] = statistics.median(r["thorough_time_ratio"] for r in sel)
            s = summary[name]
            print(f"median jaxseq/paper over {name} ({s['count']}): time {s['median_time_ratio']:.3f}, "
                  f"C-space {s['median_cspace_ratio']:.3f}"
                  + (f", thorough time {s['median_thorough_time_ratio']:.3f}" if args.thorough else ""))
    b = [r for r in rows if r["instance"] == "test_B"]
    if b:
        j = b[0]["jaxseq"]
        print(f"test B jaxseq end to end{' (warm)' if b[0]['warm'] else ''}: {j['wall_s']:.2f} s "
              f"(initial solution incl. grid DP {j['init_s']:.2f} s, RBA + polish {j['loop_s']:.2f} s, "
              f"polish {j['polish_s']:.2f} s)")
    out = dict(machine=platform.machine(), jax=jax.__version__, rows=rows, summary=summary, skipped=skipped)
    pathlib.Path(args.json).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
