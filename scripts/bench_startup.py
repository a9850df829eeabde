"""Time to first result: fresh `jaxseq run` processes on instances of sizes the cache has not seen.

For every cache state (``empty``: a new cache folder; ``warm``: a cache filled only by the
shipped configs, ``configs/test_a.toml``, ``test_b.toml`` and ``default.toml``; ``warmup``: a
cache filled by ``jaxseq warmup``), every instance size and both pipelines, one fresh
process runs ``jaxseq run --quiet --profile`` (time metric, collision off, 3n iterations)
on a seeded random instance (:func:`jaxseq._random_instances.random_instance`) and the
script prints the wall clock and its phases (``profile.json``: import, load/validate,
initial solution, grid DP, RBA compile, RBA, polish, validation, plots; each split into
trace, compile, cache load and run), with the ratio to ``python -c "import jaxseq"`` and to
``python -c "import jaxseq; jaxseq.optimize"`` (the whole API imported) measured in the same
run.  ``uptime``'s load average is printed with every figure: the machines are shared.

    PYTHONPATH=. python scripts/bench_startup.py --sizes 8 20 --caches empty warm
    PYTHONPATH=. python scripts/bench_startup.py --tree /path/to/other/checkout   # the same, on another tree

A checkout without ``--profile`` (an older one) is timed end to end only.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import shutil
import subprocess
import sys
import tempfile
import time

from jaxseq.app._profile import worth_a_line


def load() -> str:
    return open("/proc/loadavg").read().split()[0] if os.path.exists("/proc/loadavg") else "?"


def timed(cmd, env, cwd) -> tuple[float, subprocess.CompletedProcess]:
    """Wall (s) and the finished process; its CPU time (user + sys, s) is ``p.cpu_s``: on a
    shared machine the wall follows the load, the CPU time much less."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    p.cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, p


def import_time(python, env, cwd, code: str, repeats: int) -> float:
    """Median wall (s) of ``python -c code`` over ``repeats`` fresh processes."""
    ts = sorted(timed([python, "-c", code], env, cwd)[0] for _ in range(repeats))
    return ts[len(ts) // 2]


def write_config(folder: pathlib.Path, n: int, pipeline: str, seed: int) -> pathlib.Path:
    sys.path.insert(0, str(TREE))
    from jaxseq import random_instance, write_instance

    inst = write_instance(folder / f"inst_{n}.json", random_instance(seed, n_tasks=n))
    cfg = folder / f"exp_{n}_{pipeline}.toml"
    cfg.write_text(f"""name = "startup_{n}_{pipeline}"
metric = "time"
[instance]
path = "{inst.name}"
[stop]
max_iterations = {3 * n}
[ik]
include_2pi = true
[robot]
accel_time_s = 0.1
[collision]
enabled = false
[optimizer]
pipeline = "{pipeline}"
[output]
dir = "{folder / 'out'}"
""")
    return cfg


def main() -> int:
    global TREE
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", default=str(pathlib.Path(__file__).resolve().parents[1]), help="checkout to time")
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 20])
    ap.add_argument("--pipelines", nargs="+", default=["paper", "jaxseq"])
    ap.add_argument("--caches", nargs="+", default=["empty", "warm"], choices=["empty", "warm", "warmup"])
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--import-repeats", type=int, default=3)
    ap.add_argument("--warmup-args", default="", help="arguments of `jaxseq warmup` for --caches warmup, e.g. "
                    "'--tasks 24 --pipelines paper --collision off' (default: its defaults)")
    ap.add_argument("--json", help="write every measurement here")
    args = ap.parse_args()
    TREE = pathlib.Path(args.tree).resolve()
    python = sys.executable
    work = pathlib.Path(tempfile.mkdtemp(prefix="bench_startup_"))
    env = {**os.environ, "PYTHONPATH": str(TREE)}
    has_profile = "--profile" in timed([python, "-m", "jaxseq.app.cli", "run", "--help"], env, TREE)[1].stdout
    has_warmup = timed([python, "-m", "jaxseq.app.cli", "warmup", "--help"], env, TREE)[1].returncode == 0
    t_import = import_time(python, env, TREE, "import jaxseq", args.import_repeats)
    t_api = import_time(python, env, TREE, "import jaxseq; jaxseq.optimize; jaxseq.load_robot", args.import_repeats)
    print(f"tree {TREE}; load {load()}; import jaxseq {t_import:.2f} s; whole API {t_api:.2f} s; "
          f"--profile {'yes' if has_profile else 'no'}", flush=True)
    rows = []
    for cache_kind in args.caches:
        if cache_kind == "warmup" and not has_warmup:
            print("warmup: this tree has no `jaxseq warmup`; skipped")
            continue
        cache = work / f"cache_{cache_kind}"
        cenv = {**env, "JAXSEQ_CACHE_DIR": str(cache)}
        fill = 0.0
        if cache_kind == "warm":
            for c in ("test_a.toml", "test_b.toml", "default.toml"):
                dt, p = timed([python, "-m", "jaxseq.app.cli", "run", str(TREE / "configs" / c), "--quiet",
                               "--out", str(work / "fill" / c)], cenv, TREE)
                fill += dt
                if p.returncode:
                    print(p.stderr[-2000:])
                    return 1
        elif cache_kind == "warmup":
            fill, p = timed([python, "-m", "jaxseq.app.cli", "warmup", "--quiet", *args.warmup_args.split()], cenv, TREE)
            if p.returncode:
                print(p.stderr[-2000:])
                return 1
        if fill:
            print(f"cache {cache_kind}: filled in {fill:.1f} s (load {load()})", flush=True)
        for n in args.sizes:
            for pipeline in args.pipelines:
                folder = work / f"{cache_kind}_{n}_{pipeline}"
                folder.mkdir(parents=True)
                cfg = write_config(folder, n, pipeline, args.seed)
                out = folder / "run"
                cmd = [python, "-m", "jaxseq.app.cli", "run", str(cfg), "--quiet", "--out", str(out)]
                if has_profile:
                    cmd.append("--profile")
                la = load()
                wall, p = timed(cmd, cenv, TREE)
                if p.returncode:
                    print(p.stderr[-3000:])
                    return 1
                prof = json.loads((out / "profile.json").read_text()) if has_profile else None
                final = json.loads((out / "summary.json").read_text())
                row = {"cache": cache_kind, "n": n, "pipeline": pipeline, "wall": wall, "cpu": p.cpu_s, "load": la,
                       "ratio_import": wall / t_import, "ratio_api": wall / t_api, "profile": prof,
                       "final": final.get("final")}
                rows.append(row)
                print(f"\n{cache_kind} cache, {n} contours, {pipeline}: {wall:.1f} s wall, {p.cpu_s:.1f} s CPU "
                      f"({wall / t_import:.1f}x import jaxseq, {wall / t_api:.1f}x the API's import), load {la}",
                      flush=True)
                if prof:
                    cols = ("wall", "trace", "compile", "cache load", "run")
                    print(f"  {'phase':<18}" + "".join(f"{c:>11}" for c in cols))
                    for r in filter(worth_a_line, prof["rows"]):
                        print(f"  {r['phase']:<18}" + "".join(f"{r[c]:>10.2f}s" for c in cols))
                    print("  " + ", ".join(f"{k} {v}" for k, v in prof["counts"].items()))
    print("\n| cache | contours | pipeline | wall (s) | CPU (s) | x import | x API import | load |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['cache']} | {r['n']} | {r['pipeline']} | {r['wall']:.1f} | {r['cpu']:.1f} | "
              f"{r['ratio_import']:.1f} | {r['ratio_api']:.1f} | {r['load']} |")
    print(f"\nimport jaxseq {t_import:.2f} s, whole API {t_api:.2f} s; load now {load()}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps({"import": t_import, "api": t_api, "rows": rows}, indent=1))
    shutil.rmtree(work, ignore_errors=True)
    return 0


TREE = pathlib.Path(".")

if __name__ == "__main__":
    sys.exit(main())
