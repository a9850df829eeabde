"""Benchmark the global initialiser (jaxseq._global) on test B against the paper pipeline.

Objective time + cspace_weight x C-space (default 0.01), 24 x 3 x 3 x 2 grid.  Prints nodes
per task, IK time, DP time (cold = with compilation, then warm), the tour time / C-space of
the paper's initial solution, of the grid tour, of the paper pipeline's final result
(``jaxseq.optimize`` with ``RubberBand(max_iterations)``, metric time, no tie-breaker: the
paper's setting) and of the rubber band (with the tie-breaker) started from the grid tour.

    python scripts/bench_global.py [--config configs/test_b.toml] [--iters 100] [--weight 0.01]
                                   [--grid 24,3,3,2] [--rounds 0] [--skip-rba]
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import platform
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "test_b.toml"))
    ap.add_argument("--iters", type=int, default=100)
    ap.add_argument("--weight", type=float, default=0.01)
    ap.add_argument("--grid", default="24,3,3,2")
    ap.add_argument("--rounds", type=int, default=0, help="coarse_to_fine rounds")
    ap.add_argument("--skip-rba", action="store_true")
    args = ap.parse_args()

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import jaxseq
    from jaxseq import GridSettings, compile_batch, exact_metrics, global_initial_solution, initial_solution

    cfg = jaxseq.load_config(args.config)
    robot = cfg.load_robot()
    problem = cfg.load_problem()
    ik = cfg.ik_config()
    n_k, n_a, n_b, n_c = (int(x) for x in args.grid.split(","))
    grid = GridSettings(n_k, n_a, n_b, n_c, coarse_to_fine=args.rounds)
    obj = jaxseq.Objective("time", args.weight)
    print(f"jaxseq global-initialiser benchmark: {platform.machine()}, {jax.device_count()} x "
          f"{jax.devices()[0].platform}, jax {jax.__version__}, x64={jax.config.jax_enable_x64}")
    print(f"instance {problem.name} ({problem.n_tasks} tasks), grid {grid}, objective {obj}, include_2pi={ik.include_2pi}")

    settings = cfg.settings()
    rba_paper = dataclasses.replace(settings.rubber_band("time", ik, cfg.stop), objective=jaxseq.Objective("time"),
                                    max_iterations=args.iters, max_time_s=float("inf"), rel_tol=0.0)
    t0 = time.perf_counter()
    order, prob, eps_paper = initial_solution(robot, problem, rba_paper, settings.samples_per_contour)[:3]
    jax.block_until_ready(eps_paper)
    print(f"paper initial solution (CIH + 2-opt + DP): {time.perf_counter() - t0:.2f} s (compile included)")

    def metrics(eps):
        ts, cs, tm = (float(x) for x in exact_metrics(prob, eps))
        return dict(tspace=ts, cspace=cs, time=tm)

    cold_t = time.perf_counter()
    eps_g, info = global_initial_solution(robot, prob, eps_paper, obj, ik, grid, return_info=True)
    cold_t = time.perf_counter() - cold_t
    warm_t = time.perf_counter()
    eps_g2, info2 = global_initial_solution(robot, prob, eps_paper, obj, ik, grid, return_info=True)
    warm_t = time.perf_counter() - warm_t
    assert np.array_equal(np.asarray(eps_g.q), np.asarray(eps_g2.q)), "the initialiser must be deterministic"
    print(f"goals per task {info.goals_per_task}; valid nodes per task: min {info.nodes_per_task.min()}, "
          f"median {int(np.median(info.nodes_per_task))}, max {info.nodes_per_task.max()}, "
          f"total {info.nodes_per_task.sum()}")
    print(f"IK of the grid: cold {info.ik_s:.2f} s, warm {info2.ik_s:.2f} s")
    print(f"DP over the grid: cold {info.dp_s:.2f} s, warm {info2.dp_s:.2f} s")
    print(f"whole initialiser: cold {cold_t:.2f} s, warm {warm_t:.2f} s; round costs {info2.round_costs}; "
          f"returned {info2.source}")
    m_paper0, m_g = metrics(eps_paper), metrics(eps_g2)
    rows = [("paper initial", m_paper0), ("grid DP (global initial)", m_g)]

    if not args.skip_rba:
        res = jaxseq.optimize(problem, robot=robot, rba=rba_paper, settings=settings)
        rows.append((f"paper pipeline final ({args.iters} it, pure time)", res.final))
        print(f"paper pipeline: loop {res.wall_time_s:.1f} s, compile {res.compile_time_s:.1f} s")
        for start in ("middle", "current"):
            rba_g = dataclasses.replace(
                rba_paper, objective=obj, orientation=rba_paper.orientation._replace(start=start))
            comp = compile_batch(robot, rba_g, [prob], [eps_g2], devices=jax.devices()[:1])
            st = rba_g.run(robot, prob, eps_g2)
            rows.append((f"grid DP + RBA ({args.iters} it, tie-break, start={start})", metrics(st.eps)))
            print(f"RBA from the grid tour (orientation start {start}): loop {st.history[-1].wall_s:.1f} s, "
                  f"compile {comp:.1f} s")
    base = rows[2][1]["time"] if len(rows) > 2 else rows[0][1]["time"]
    print(f"{'tour':<55}{'time s':>9}{'cspace':>9}{'tspace':>9}{'vs paper final':>16}")
    for name, m in rows:
        print(f"{name:<55}{m['time']:>9.3f}{m['cspace']:>9.3f}{m['tspace']:>9.3f}"
              f"{100 * (m['time'] / base - 1):>+15.1f}%")


if __name__ == "__main__":
    main()
