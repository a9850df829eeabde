"""Benchmark a window sweep as ONE batch against the same cells run one after another.

64 cells on test B (``configs/test_b.toml``: time metric, its IK and robot settings):
half-width of ``a`` around 90 deg in {0, 10, ..., 70} x half-width of ``b`` in
{0, 5, 10, 15} x ``c`` in {[0, 10], [0, 20]}, seed 0, the same stop rule for both
sides (``--iterations``, default 100; no time limit, no rel_tol).

* batched: :func:`jaxseq._batch.run_batch` on all cells; ``compile`` is
  :func:`jaxseq._batch.compile_batch` (apart), ``wall`` the rubber-band loop only.
* sequential: one :func:`jaxseq.optimize` per cell (what a user would write); ``wall``
  is the sum of their rubber-band loops (``Result.wall_time_s``: the Stage-1 step is
  compiled before the loop, once, since every cell has the same shapes), ``compile`` the
  first call's.  ``--sequential N`` measures only N cells spread evenly over the grid
  and extrapolates the rate (said in the table).

Initial solutions are apart from both walls (listed as ``init``: the batch shares one
start per distinct window middle, the sequential calls compute one each).

``--processes N`` measures something else: the same sweep as ``jaxseq sweep`` (the
command, fresh processes, float32) over 1 process with 1 CPU device, over 1 process
with N forced host devices (``XLA_FLAGS=--xla_force_host_platform_device_count=N``) and
over N processes of 1 device each on localhost (``jax.distributed``, gloo), and prints
each one's command wall, its rubber-band loop (the largest ``wall_s`` of
``sweep.csv``), the loop's speed-up over 1 process, and how many rows equal the
1-process rows.

    python scripts/bench_sweep.py [--iterations 100] [--sequential 64] [--json out.json]
    python scripts/bench_sweep.py --processes 2 [--iterations 100]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import pathlib
import platform
import socket
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
A_HALF = [0, 10, 20, 30, 40, 50, 60, 70]
B_HALF = [0, 5, 10, 15]
C_RANGES = [[0, 10], [0, 20]]


def sweep_config(tmp: pathlib.Path, iterations: int) -> pathlib.Path:
    base = (ROOT / "configs" / "test_b.toml").read_text()
    base = base.replace('path = "instances/test_b.json"', f'path = "{ROOT / "configs" / "instances" / "test_b.json"}"')
    base = base.replace("max_iterations = 100", f"max_iterations = {iterations}").replace(
        "max_time_s = 600.0", "max_time_s = 1e9")
    (tmp / "base.toml").write_text(base)
    path = tmp / "bench_sweep.toml"
    path.write_text(f"""
name = "bench_sweep"
base = "base.toml"
[grid]
a_half_width_deg = {A_HALF}
b_half_width_deg = {B_HALF}
c_range_deg = {C_RANGES}
[output]
dir = "{tmp / 'out'}"
""")
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--sequential", type=int, default=64, help="cells of the sequential baseline (<= 64)")
    ap.add_argument("--chunk", type=int, default=None, help="Stage-2 iterations per batched call "
                    "(default jaxseq._batch.STAGE2_CHUNK)")
    ap.add_argument("--json")
    ap.add_argument("--processes", type=int, default=None,
                    help="compare `jaxseq sweep` over this many processes against 1 (see the docstring)")
    args = ap.parse_args()
    if args.processes is not None:
        return processes_main(args)
    import jax
    import numpy as np

    import jaxseq
    from jaxseq.app import _sweep
    from jaxseq import _batch as _batch_mod
    from jaxseq._batch import compile_batch, run_batch

    if args.chunk is None:
        args.chunk = _batch_mod.STAGE2_CHUNK
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="bench_sweep."))
    sweep = _sweep.load_sweep(sweep_config(tmp, args.iterations))
    cells = sweep.cells
    robot = sweep.base.load_robot()
    rba = sweep.rubber_band(sweep.base.metric)
    settings = sweep.settings()
    print(f"jaxseq sweep benchmark: {platform.machine()}, {jax.device_count()} x {jax.devices()[0].platform}, "
          f"jax {jax.__version__}, {len(cells)} cells of test B, {args.iterations} iterations each", flush=True)

    t0 = time.perf_counter()
    starts = list(_sweep.cell_starts(sweep, robot, cells))
    init_batch = time.perf_counter() - t0
    probs = [s[1] for s in starts]
    eps0 = [s[2] for s in starts]
    compile_b = compile_batch(robot, rba, probs, eps0, stage2_chunk=args.chunk)
    # profile: count the batched calls (Stage-1 starts, Stage-2 chunks) and the time inside them
    from jaxseq import _batch

    inner = dict(start=_batch.batched_start, advance=_batch.batched_advance)
    prof = dict(start_calls=0, start_rows=0, advance_calls=0, start_s=0.0, advance_s=0.0, start_sizes={})

    def counted(name):
        def call(*a):
            t = time.perf_counter()
            out = jax.block_until_ready(inner[name](*a))
            prof[f"{name}_s"] += time.perf_counter() - t
            prof[f"{name}_calls"] += 1
            if name == "start":
                prof["start_rows"] += int((np.asarray(a[6]) < len(a[7])).sum())
                prof["start_sizes"][len(a[6])] = prof["start_sizes"].get(len(a[6]), 0) + 1
            return out
        return call

    _batch.batched_start, _batch.batched_advance = counted("start"), counted("advance")
    t0 = time.perf_counter()
    finals = run_batch(robot, rba, probs, eps0, stage2_chunk=args.chunk)
    wall_b = time.perf_counter() - t0
    _batch.batched_start, _batch.batched_advance = inner["start"], inner["advance"]

    n_seq = max(1, min(args.sequential, len(cells)))
    # a subset spread over the grid: the first cells have zero-width windows (cheap)
    picked = sorted({int(j) for j in np.linspace(0, len(cells) - 1, n_seq).round()})
    n_seq = len(picked)
    seq = []
    for c in (cells[j] for j in picked):
        seq.append(jaxseq.optimize(c.problem(), robot=robot, rba=rba, settings=settings))
        print(f"  sequential {len(seq)}/{n_seq}: loop {seq[-1].wall_time_s:.2f} s", flush=True)
    wall_s = sum(r.wall_time_s for r in seq)
    init_s = sum(r.init_time_s for r in seq)
    compile_s = seq[0].compile_time_s

    agree = sum(abs(f.history[-1].objective - r.final[rba.objective.metric]) <= 1e-6 * abs(r.final[rba.objective.metric])
                for f, r in zip((finals[j] for j in picked), seq))
    rate_b = len(cells) / wall_b
    rate_s = n_seq / wall_s
    rows = [
        dict(side="batched", cells=len(cells), wall_s=wall_b, cells_per_s=rate_b, compile_s=compile_b,
             init_s=init_batch, ratio=rate_b / rate_s),
        dict(side="sequential", cells=n_seq, wall_s=wall_s, cells_per_s=rate_s, compile_s=compile_s, init_s=init_s,
             ratio=1.0, extrapolated_wall_64_s=wall_s * len(cells) / n_seq),
    ]
    print(f"{'side':<12}{'cells':>6}{'wall s':>9}{'cells/s':>9}{'ratio':>8}{'compile s':>11}{'init s':>8}")
    for r in rows:
        print(f"{r['side']:<12}{r['cells']:>6}{r['wall_s']:>9.2f}{r['cells_per_s']:>9.3f}{r['ratio']:>7.1f}x"
              f"{r['compile_s']:>11.1f}{r['init_s']:>8.1f}")
    if n_seq < len(cells):
        print(f"(sequential: {n_seq} of {len(cells)} cells measured, rate extrapolated)")
    print(f"final {rba.objective.metric} equal within 1e-6 (batched vs sequential): {agree} of {n_seq} cells "
          f"(float32: a near tie may be settled differently by the rounding of a batched sum)")
    steps = sum(f.evaluations for f in finals)
    inside = prof["start_s"] + prof["advance_s"]
    print(f"batched: {prof['advance_calls']} Stage-2 chunk calls ({args.chunk} iterations each at most) "
          f"{prof['advance_s']:.2f} s, {prof['start_calls']} start calls ({prof['start_rows']} problem starts, "
          f"calls per size {prof['start_sizes']}) "
          f"{prof['start_s']:.2f} s: {100 * inside / wall_b:.0f} % of the loop; Stage-3 probes evaluated {steps} "
          f"(sequential cells: {sum(r.evaluations for r in seq)} for {n_seq})")
    mean_impr = sum(1 - f.history[-1].objective / f.history[0].objective for f in finals) / len(finals)
    print(f"mean improvement of the batch: {100 * mean_impr:.1f} %")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(dict(
            machine=platform.machine(), devices=jax.device_count(), platform=jax.devices()[0].platform,
            jax=jax.__version__, iterations=args.iterations, rows=rows, agree_1e6=agree, batched_profile=prof,
            stage2_chunk=args.chunk,
            batched_finals=[f.history[-1].objective for f in finals],
            sequential_finals=[r.final[rba.objective.metric] for r in seq]), indent=1))


def _sweep_command(path: pathlib.Path, out: pathlib.Path, processes: int = 1, devices: int = 1) -> float:
    """Wall seconds of ``jaxseq sweep path --out out`` over ``processes`` processes of
    ``devices`` CPU devices each (every process must succeed)."""
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    procs = []
    t0 = time.perf_counter()
    for i in range(processes):
        env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([str(ROOT)] + sys.path))
        env.pop("XLA_FLAGS", None)
        if devices > 1:
            env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
        if processes > 1:
            env.update(JAXSEQ_COORDINATOR=f"localhost:{port}", JAXSEQ_NUM_PROCESSES=str(processes),
                       JAXSEQ_PROCESS_ID=str(i))
        procs.append(subprocess.Popen([sys.executable, "-m", "jaxseq", "sweep", str(path), "--out", str(out),
                                       "--quiet"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                      text=True))
    errs = [p.communicate()[1] for p in procs]
    wall = time.perf_counter() - t0
    for p, err in zip(procs, errs):
        if p.returncode:
            raise SystemExit(f"jaxseq sweep failed (exit {p.returncode}):\n{err[-2000:]}")
    return wall


def processes_main(args) -> None:
    """``--processes N``: the sweep over 1 process, 1 process of N devices, N processes."""
    n = args.processes
    if n < 2:
        raise SystemExit("--processes: give 2 or more")
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="bench_sweep."))
    path = sweep_config(tmp, args.iterations)
    print(f"jaxseq sweep over processes: {platform.machine()}, {os.cpu_count()} cores, 64 cells of test B, "
          f"{args.iterations} iterations each, load average {os.getloadavg()[0]:.1f}", flush=True)
    sides = [("1 process, 1 device", 1, 1), (f"1 process, {n} host devices", 1, n),
             (f"{n} processes, 1 device each", n, 1)]
    rows = []
    for name, procs, devices in sides:
        out = tmp / f"p{procs}d{devices}"
        wall = _sweep_command(path, out, procs, devices)
        with open(out / "sweep.csv") as f:
            cells = list(csv.DictReader(f))
        rows.append(dict(side=name, processes=procs, devices=devices, command_s=wall,
                         loop_s=max(float(r["wall_s"]) for r in cells), cells=cells,
                         load=os.getloadavg()[0]))
        print(f"  {name}: command {wall:.1f} s, loop {rows[-1]['loop_s']:.1f} s", flush=True)
    metrics = ("initial_time", "final_time", "final_tspace", "final_cspace", "iterations")
    base = rows[0]
    print(f"{'side':<30}{'command s':>10}{'loop s':>9}{'loop speed-up':>15}{'rows = 1 process':>18}{'load':>6}")
    for r in rows:
        same = sum(all(a[m] == b[m] for m in metrics) for a, b in zip(r["cells"], base["cells"]))
        r["same_rows"] = same
        print(f"{r['side']:<30}{r['command_s']:>10.1f}{r['loop_s']:>9.1f}{base['loop_s'] / r['loop_s']:>14.2f}x"
              f"{same:>12} of {len(r['cells'])}{r['load']:>6.1f}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(dict(
            machine=platform.machine(), cores=os.cpu_count(), iterations=args.iterations,
            rows=[{k: v for k, v in r.items() if k != "cells"} for r in rows]), indent=1))


if __name__ == "__main__":
    main()
