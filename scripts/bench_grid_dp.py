"""The jaxseq pipeline's grid DP on a seeded random instance: IK and DP seconds per call, warm.

The instance is ``scripts/bench_startup.py``'s (``jaxseq.random_instance(seed, n_tasks)``, time
metric + 0.01 C-space, include_2pi, collision off), in the product's float32.  The first call
compiles (or loads from the cache); later ones are the warm figure.  Prints the DP's optimum, the
returned tour's exact objective and a checksum of the chosen joint vectors, so two trees can be
compared for the same tour.

    PYTHONPATH=. python scripts/bench_grid_dp.py [--tasks 20] [--seed 7] [--reps 3]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import tempfile
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=20)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()

    import jax
    import numpy as np

    import jaxseq
    from jaxseq._global import global_initial_solution
    from jaxseq._pipeline import start
    from jaxseq.app._cache import setup_compile_cache

    setup_compile_cache()
    folder = pathlib.Path(tempfile.mkdtemp())
    robot = jaxseq.load_robot()
    problem = jaxseq.load_problem(jaxseq.write_instance(folder / "instance.json",
                                                        jaxseq.random_instance(args.seed, n_tasks=args.tasks)))
    rba = jaxseq.RubberBand(objective=jaxseq.Objective("time", cspace_weight=0.01),
                            ik=jaxseq.IKConfig(include_2pi=True))
    st = start(robot, problem, rba, jaxseq.OptimizerSettings.for_pipeline("paper"),
               jaxseq.CollisionSettings(enabled=False))
    grid = jaxseq.OptimizerSettings.for_pipeline("jaxseq").grid()
    print(f"jax {jax.__version__}, {args.tasks} tasks, seed {args.seed}, load {os.getloadavg()[0]:.1f}")
    for r in range(args.reps):
        t0 = time.perf_counter()
        eps, info = global_initial_solution(robot, st.prob, st.eps0, rba.objective, rba.ik, grid, return_info=True)
        jax.block_until_ready(eps)
        print(f"call {r}: wall {time.perf_counter() - t0:6.2f} s  IK {info.ik_s:6.2f} s  DP {info.dp_s:6.2f} s  "
              f"nodes per task {int(np.median(info.nodes_per_task))} (median)  DP optimum {info.round_costs[0]:.9f}  "
              f"objective {info.cost:.9f} ({info.source})", flush=True)
    print(f"checksum of the chosen joint vectors: {float(np.asarray(eps.q, np.float64).sum()):.6f}")


if __name__ == "__main__":
    main()
