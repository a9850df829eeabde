"""Benchmark jaxseq's batched DLS IK against the closed-form oracle (float64, CPU).

Prints, for batches of 1k and 16k random reachable poses (from random in-limit q):
full-discovery poses/s and branch coverage against the closed form (2 pi variants off and on),
warm-start refinement poses/s, time per pose against a NumPy loop over the closed form, and
compile times.  Then the warm start on Stage-2-like probes of generated instances
(``fidelity_instance``: entry points at the window middle, probes at +-1, 1/2, 1/4, 1/8 of each
half window width, warm-started from the middle's branches): the fraction of probes whose
in-limit solution set misses a closed-form solution, for the old warm start (3
iterations inside the limits) and now (``IKConfig.warm_iters`` outside the limits).
Usage: ``python scripts/bench_ik.py [--reps 3] [--float32] [--probes-only] [--warm-iters 4,6]``.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax

if "--float32" not in sys.argv:
    jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxseq  # noqa: E402
from jaxseq._ik import IKConfig, ik_refine, ik_solve, in_limits  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
import closed_form_ik as cf  # noqa: E402

MATCH_TOL = 1e-4  # rad, same as tests/test_ik.py
WRAPPED = np.array([i in cf.WRAPPED for i in range(6)])


def _poses(n, seed):
    q = np.random.default_rng(seed).uniform(cf.Q_LOWER, cf.Q_UPPER, size=(n, 6))
    P, R = zip(*(cf.dh_fk(x) for x in q))
    return q, np.array(P), np.array(R)


def _timed(fn, reps):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return out, first - best, best  # (result, ~compile time, run time)


def _coverage(sols, P, R, include_2pi):
    q_out, valid = np.asarray(sols.q), np.asarray(sols.valid)
    found = total = 0
    for i in range(len(P)):
        mine = q_out[i][valid[i]]
        for x in cf.solve(P[i], R[i], include_2pi):
            total += 1
            if len(mine):
                d = mine - x
                if not include_2pi:
                    d = np.where(WRAPPED, (d + np.pi) % (2 * np.pi) - np.pi, d)
                found += np.min(np.max(np.abs(d), axis=-1)) < MATCH_TOL
    return 100.0 * found / total, total


def _stage2_probes(robot, n_instances=4, n_tasks=12, n_k=6, seed=0):
    """``(P0, R0, P1, R1, frac, step)``: entry poses at the window middle and their Stage-2 probes
    (``step`` rad: the probe's angle offset, ``frac`` of its half window)."""
    import json
    import tempfile

    from jaxseq import reference
    from jaxseq._random_instances import fidelity_instance

    rng = np.random.default_rng(seed)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for s in range(n_instances):
            path = pathlib.Path(tmp) / f"f{s}.json"
            path.write_text(json.dumps(fidelity_instance(s, n_tasks, robot=robot)))
            pr = jaxseq.load_problem(path)
            for t in range(pr.n_tasks):
                con = reference.Contour(pr.points[t], pr.normals[t])
                w = np.radians(pr.windows_deg[t])
                mid, half = w.mean(1), 0.5 * (w[:, 1] - w[:, 0])
                for k in rng.uniform(0, 1, n_k):
                    p_n, R_n = con.frame(k)
                    p0, r0 = reference.goal_pose(p_n, R_n, *mid, pr.tool_length)
                    for ax in np.flatnonzero(half > 0):
                        for frac in (1.0, 0.5, 0.25, 0.125):
                            for sign in (-1, 1):
                                abc = mid.copy()
                                abc[ax] += sign * frac * half[ax]
                                rows.append((p0, r0, *reference.goal_pose(p_n, R_n, *abc, pr.tool_length), frac,
                                             frac * half[ax]))
    return tuple(np.array([r[j] for r in rows]) for j in range(6))


def warm_start_loss(robot, dtype, reps, outside_iters=()):
    """Print the warm start's branch loss on Stage-2 probes, before / now, against the closed form."""
    from jaxseq import reference

    P0, R0, P1, R1, frac, step = _stage2_probes(robot)
    step_deg = np.degrees(step)
    cf_ik = reference.ClosedFormIK.from_robot(robot)
    oracle = [cf_ik.solutions(p, r, include_2pi=False) for p, r in zip(P1, R1)]
    cast = lambda x: jax.numpy.asarray(x, dtype)  # noqa: E731
    now = IKConfig()

    def lost(q, valid):
        q, valid = np.asarray(q, np.float64), np.asarray(valid)
        out = np.zeros(len(P1), bool)
        for i, x in enumerate(oracle):
            mine = q[i][valid[i]]
            for s in x:
                d = mine - s
                d = np.where(WRAPPED, (d + np.pi) % (2 * np.pi) - np.pi, d)
                out[i] |= not len(mine) or np.min(np.max(np.abs(d), axis=-1)) > WARM_MATCH_TOL
        return out

    print(f"warm start on {len(P1)} Stage-2 probes of 4 generated instances ({jax.numpy.dtype(dtype).name}):")
    stop = " (early stop)" if now.warm_early_stop else ""
    runs = [("before: in limits, 3 iterations", False, 3, False),
            (f"now: outside the limits, {now.warm_iters} iterations{stop}", True, now.warm_iters, now.warm_early_stop)]
    runs += [(f"outside the limits, {n} iterations{e}", True, n, bool(e)) for n in outside_iters
             for e in ("", " (early stop)") if (n, bool(e)) != (now.warm_iters, now.warm_early_stop)]
    for name, outside, iters, early in runs:
        start = ik_solve(robot, cast(P0), cast(R0), IKConfig(), outside=outside)
        cfg = IKConfig(refine_iters=iters)
        out, t_comp, t_run = _timed(lambda: ik_refine(robot, cast(P1), cast(R1), start.q, start.valid, cfg,
                                                      outside=outside, early_stop=early), reps)
        usable = out.valid & in_limits(robot, out.q) if outside else out.valid
        lo = lost(out.q, usable)
        by = ", ".join(f"{f:g}: {100 * lo[frac == f].mean():.2f} %" for f in (1.0, 0.5, 0.25, 0.125))
        bins = (0, 4, 8, 16, 32, 90)
        by += "; by step in deg " + ", ".join(
            f"{a}-{b}: {100 * lo[(step_deg > a) & (step_deg <= b)].mean():.2f} % of {np.sum((step_deg > a) & (step_deg <= b))}"
            for a, b in zip(bins[:-1], bins[1:]))
        print(f"  {name:<42} probes missing a closed-form branch {100 * lo.mean():6.2f} % (by step / half width "
              f"{by}), {1e6 * t_run / len(P1):6.2f} us/probe")
    sols, _, t_run = _timed(lambda: ik_solve(robot, cast(P1), cast(R1), IKConfig()), reps)
    print(f"  {'full discovery at every probe':<42} probes missing a closed-form branch "
          f"{100 * lost(sols.q, sols.valid).mean():6.2f} %, {1e6 * t_run / len(P1):6.2f} us/probe")


WARM_MATCH_TOL = 2e-3  # rad: float32 rounding of q at a converged branch, well under branch spacing


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3, help="timed repetitions (best is reported)")
    ap.add_argument("--float32", action="store_true", help="run in float32 (the optimiser's default)")
    ap.add_argument("--probes-only", action="store_true", help="only the warm start on Stage-2 probes")
    ap.add_argument("--warm-iters", default="", help="also the warm start outside the limits with these "
                    "iteration counts, e.g. 4,6")
    args = ap.parse_args()
    robot = jaxseq.load_robot()
    dtype = np.float32 if args.float32 else np.float64
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, {np.dtype(dtype).name}; {IKConfig()}")
    if args.probes_only:
        warm_start_loss(robot, dtype, args.reps, [int(x) for x in args.warm_iters.split(",") if x])
        return

    # closed-form baselines: a plain NumPy loop, one pose at a time, without / with 2pi variants
    _, P_cf, R_cf = _poses(2000, 99)
    t_cf = {}
    for include_2pi in (False, True):
        t0 = time.perf_counter()
        for p, r in zip(P_cf, R_cf):
            cf.solve(p, r, include_2pi=include_2pi)
        t_cf[include_2pi] = (time.perf_counter() - t0) / len(P_cf)
        print(
            f"closed form, NumPy loop, 2pi={'on ' if include_2pi else 'off'}: "
            f"{t_cf[include_2pi] * 1e6:7.1f} us/pose = {1 / t_cf[include_2pi]:,.0f} poses/s"
        )

    for n in (1000, 16000):
        q, P, R = _poses(n, n)
        for include_2pi in (False, True):
            cfg = IKConfig(include_2pi=include_2pi)
            sols, t_comp, t_run = _timed(lambda: ik_solve(robot, P, R, cfg), args.reps)
            cov, total = _coverage(sols, P, R, include_2pi)
            per_pose = t_run / n
            print(
                f"discovery  B={n:5d} 2pi={'on ' if include_2pi else 'off'}: {n / t_run:9,.0f} poses/s "
                f"({per_pose * 1e6:6.1f} us/pose, {per_pose / t_cf[include_2pi]:5.3f}x the closed-form loop), "
                f"coverage {cov:7.3f} % of {total} closed-form solutions, "
                f"mean {np.asarray(sols.valid).sum(-1).mean():.1f} valid/pose, compile {t_comp:.1f} s"
            )
        base = ik_solve(robot, P, R, IKConfig())
        rng = np.random.default_rng(1)
        P_near = P + rng.normal(size=P.shape) * 1e-3  # 1 mm probe, same orientation
        for iters in (3, 6):
            cfg = IKConfig(refine_iters=iters)
            out, t_comp, t_run = _timed(lambda: ik_refine(robot, P_near, R, base.q, base.valid, cfg), args.reps)
            kept = np.asarray(out.valid).sum() / max(1, np.asarray(base.valid).sum())
            per_pose = t_run / n
            print(
                f"refinement B={n:5d} M={base.q.shape[-2]} iters={iters}: {n / t_run:11,.0f} poses/s "
                f"({per_pose * 1e6:6.2f} us/pose, {per_pose / t_cf[False]:6.4f}x the closed-form loop), "
                f"{100 * kept:.2f} % of branches re-converged, compile {t_comp:.1f} s"
            )
    warm_start_loss(robot, dtype, args.reps)


if __name__ == "__main__":
    main()
