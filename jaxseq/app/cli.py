"""The ``jaxseq`` command line: ``jaxseq run [CONFIG] [--out DIR] [--compare | --reference]``,
``jaxseq init CONFIG``, ``jaxseq sweep CONFIG``, ``jaxseq export RUN_DIR``, ``jaxseq render RUN_DIR``,
``jaxseq contours SOURCE --out INSTANCE``."""

from __future__ import annotations

import argparse
import contextlib
import os
import pathlib
import sys

# Compiling the IK kernels makes XLA log a harmless "algebraic simplifier is likely stuck"
# ERROR line each time: unless the user set a level, the command keeps XLA's C++ log to fatal
# messages (XLA failures that matter still raise Python exceptions).  The application's
# choice, so it is made here and not by `import jaxseq`; it takes effect because the
# package's import does not load jax (jaxseq/__init__.py is lazy).
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

DEFAULT_CONFIG = pathlib.Path("configs") / "default.toml"
INIT_STATUS = "initial_solution"  # summary.json status of `jaxseq init`


def _default_config() -> pathlib.Path:
    """``configs/default.toml`` of the working directory, else of the source checkout."""
    here = pathlib.Path.cwd() / DEFAULT_CONFIG
    if here.is_file():
        return here
    repo = pathlib.Path(__file__).resolve().parents[2] / DEFAULT_CONFIG
    if repo.is_file():
        return repo
    raise FileNotFoundError(f"{DEFAULT_CONFIG}: no default config here or in the jaxseq checkout; pass CONFIG")


def _setup_jax() -> None:
    from jaxseq.app._cache import setup_compile_cache

    setup_compile_cache()  # a second `jaxseq run` reuses the compiled kernels instead of compiling again


def _progress(total: int, phases):
    """The rubber band's bar (None when quiet): opened on its first callback, closed when
    the phase "rubber band" ends, so the polish's own lines follow a finished bar."""
    if phases.out is None:
        return None
    from tqdm import tqdm

    holder = {}

    def callback(state):
        row = state.history[-1]
        if state.iteration == 0:
            holder["bar"] = tqdm(total=total, unit="it", dynamic_ncols=True, file=sys.stderr, desc="rubber band")
        else:
            holder["bar"].update(1)
        holder["bar"].set_postfix_str(f"cost {row.objective:.4f}")

    before = phases.on_end

    def close(name):
        if before is not None:
            before(name)
        if name == "rubber band" and "bar" in holder:
            holder.pop("bar").close()

    phases.on_end = close
    return callback


def _note_removed(out, removed) -> None:
    from jaxseq.app._outdir import removed_note

    note = removed_note(out, removed)
    if note:
        print(note, file=sys.stderr)


def _claimed(*folders):
    """Check and lock every output folder of a command before it computes anything."""
    from jaxseq.app._outdir import claim_output

    stack = contextlib.ExitStack()
    try:
        for f in folders:
            stack.enter_context(claim_output(f))
    except BaseException:
        stack.close()
        raise
    return stack


def _run_one(cfg, robot, problem, settings, out, phases, engine="jax"):
    from jaxseq import optimize
    from jaxseq.app._reference_engine import optimize_reference

    rba = cfg.rubber_band(settings)
    total = rba.max_iterations if rba.max_iterations < 10**9 else None
    phases.say(f"{problem.name} ({len(problem.task_names)} tasks), objective {rba.objective.describe()}, "
               f"pipeline {settings.pipeline}" + (", engine jaxseq.reference" if engine == "reference" else ""))
    callback = _progress(total, phases)
    if engine == "reference":
        res = optimize_reference(problem, robot=robot, rba=rba, settings=settings, collision=cfg.collision,
                                 ik_config=cfg.ik_config(), callback=callback, phases=phases)
    else:
        res = optimize(problem, cfg, robot=robot, rba=rba, settings=settings, callback=callback, phases=phases,
                       precompile=True)
    _print_deviations(res)
    title = f"{problem.name}: min {res.objective.describe()} ({settings.pipeline} pipeline" + (
        ", jaxseq.reference)" if engine == "reference" else ")")
    _write(res, robot, out, title, phases, include_2pi=rba.ik.include_2pi)
    return res


def _print_deviations(res) -> None:
    """The paper start's tasks off the window middle (README), one line each."""
    for d in res.start_deviations:
        print(f"{res.pipeline} pipeline, paper start off the window middle: {d.describe()}")


def _write(res, robot, out, title, phases, extra=None, include_2pi=None):
    import jaxseq
    from jaxseq.app._report import final_branch_check

    removed = []
    with phases("validation and outputs", f"(FK, limits, clearance by MuJoCo; summary, plots -> {out})"):
        if include_2pi is not None:  # the final tour's branches against the closed form (README)
            extra = {**(extra or {}), "branch_check": final_branch_check(res, robot, include_2pi)}
        # --profile: the breakdown up to here, beside the results
        profile = {} if phases.profile is None else {"profile.json": phases.profile.json}
        jaxseq.write_run(res, out, robot, title, summary_extra=extra, extra_files=profile, on_removed=removed.extend)
    _note_removed(out, removed)


# [optimizer] keys --compare gives the paper run: its method's own, and grid_ik_chunk, a
# compile-size knob (not a method setting) whose IK kernel the paper start's window search
# shares with the grid, so that both runs of one --compare compile one chunk size
_PAPER_KEYS = ("samples_per_contour", "dk0", "dk_min", "stall_rtol", "orientation_tol_deg", "orientation_max_iters",
               "grid_ik_chunk")


def _load(args, config):
    """Config, robot, problem, timed as the phase "startup" (with the imports)."""
    # not announced: it is short, and a bad file's error must stay the one line on stderr
    with args.phases("startup", announce=False):
        import jaxseq

        _setup_jax()
        cfg = jaxseq.load_config(config)
        return cfg, cfg.load_robot(), cfg.load_problem()


def cmd_run(args) -> int:
    from jaxseq import ConfigError
    from jaxseq.app._report import prefetch_plotting

    cfg, robot, problem = _load(args, args.config or _default_config())
    settings = cfg.settings()
    # matplotlib's import (about 1 s of Python, holding the GIL) overlaps the computation best
    # once the initial solution's host work is done: the phases after it run in XLA, which
    # releases the GIL; started at once, it slowed that host work (LAPACK's set-up 0.3 -> 1.4 s)
    args.phases.on_end = lambda name: prefetch_plotting() if name == "initial solution" else None
    out = pathlib.Path(args.out) if args.out else cfg.output_dir
    if args.reference and args.compare:
        raise ConfigError("--reference with --compare: jaxseq.reference does not implement the jaxseq pipeline")
    with _claimed(*((out / "paper", out / "jaxseq") if args.compare else (out,))):
        return _run_claimed(args, cfg, robot, problem, settings, out)


def _run_claimed(args, cfg, robot, problem, settings, out) -> int:
    from jaxseq import Status, optimizer_settings
    from jaxseq.app._report import iterations_line, table_compare, table_one

    if args.compare:
        paper_table = {k: v for k, v in cfg.optimizer.items() if k in _PAPER_KEYS}
        paper_table["pipeline"] = "paper"
        jaxseq_table = {**cfg.optimizer, "pipeline": "jaxseq"}
        runs = {}
        for name, table in (("paper", paper_table), ("jaxseq", jaxseq_table)):
            s = optimizer_settings(table, cfg.path)
            runs[name] = _run_one(cfg, robot, problem, s, out / name, args.phases)
            if runs[name].status is Status.INTERRUPTED:
                return 130
        print(table_compare(f"Test {problem.name}, metric: {cfg.metric} (results in {out})",
                            runs["paper"].initial, runs["paper"], runs["jaxseq"], args.phases.line()))
        return 0
    engine = "reference" if args.reference else "jax"
    res = _run_one(cfg, robot, problem, settings, out, args.phases, engine)
    extra = [("Pipeline", settings.pipeline), ("Engine", engine),
             ("Gradient polish", _polish_line(settings.polish, res.polish, res.status)),
             ("Collision check", _collision_line(res)), ("Status", res.status.value), ("Results", str(out))]
    print(table_one(f"Test {problem.name}, objective: {res.objective.describe()}", res.paper_initial or res.initial,
                    res.final, iterations_line(res.rba_iterations, res.iterations, len(res.polish)),
                    args.phases.line(), extra=extra, start=res.initial if res.paper_initial else None))
    return 130 if res.status is Status.INTERRUPTED else 0


def _polish_line(enabled: bool, rounds, status) -> str:
    """The Table's polish line: "off" only when the settings turned it off (a polish that
    was on but finished no round, e.g. interrupted, says so); its time is in the breakdown."""
    if not enabled:
        return "off"
    if not rounds:
        return f"on, no round completed (status {status.value})"
    return f"{len(rounds)} round{'s' if len(rounds) > 1 else ''}, cost {rounds[0].cost_in:.4f} -> {rounds[-1].cost_out:.4f}"


def _collision_line(res) -> str:
    c = res.collision
    if not c.enabled:
        return "off"
    return (f"margin {c.margin_m:g} m, self {'on' if c.self_check else 'off'}, "
            f"{len(res.problem.environment)} environment objects; removed {res.removed_initial} candidate "
            f"solutions in the paper's initial DP, {res.removed_stage3} in Stage 3 probes"
            + (" (checked in cost order up to the first clear one)" if res.engine == "reference" else ""))


def cmd_init(args) -> int:
    from jaxseq import optimize

    cfg, robot, problem = _load(args, args.config)
    settings = cfg.settings()
    rba = cfg.rubber_band(settings)
    import dataclasses

    out = pathlib.Path(args.out) if args.out else cfg.output_dir.with_name(cfg.output_dir.name + "_init")
    with _claimed(out):
        res = optimize(problem, cfg, robot=robot, rba=dataclasses.replace(rba, max_iterations=0), settings=settings,
                       phases=args.phases)
        how = "CIH + 2-opt + DP" if settings.pipeline == "paper" else "CIH + 2-opt, then the grid DP"
        # its own status: no stop rule ended it (and no convergence plot: nothing iterated)
        _write(res, robot, out, f"{problem.name}: initial solution ({how})", args.phases,
               extra=dict(status=INIT_STATUS))
    _print_deviations(res)
    m = res.initial
    print(f"initial solution of {problem.name}: tspace {m['tspace']:.4f} m, cspace {m['cspace']:.4f} rad, "
          f"time {m['time']:.4f} s -> {out}\nCalculation time: {args.phases.line()}")
    return 0


def cmd_sweep(args) -> int:
    from jaxseq import load_sweep, run_sweep
    from jaxseq.app._distributed import team
    from jaxseq.app._sweep import CHECKPOINT, table

    sweep = load_sweep(args.config)
    out = pathlib.Path(args.out) if args.out else sweep.output_dir
    if not team().main:  # one of several processes: process 0 speaks for the sweep
        args.quiet = True
        run_sweep(sweep, out, fresh=args.fresh)
        return 0
    if not args.quiet:
        print(f"jaxseq sweep {sweep.name}: {len(sweep.cells)} cells from {sweep.base.path.name} -> {out}",
              file=sys.stderr)
    resume = f"jaxseq: sweep interrupted; run the same command again to resume from {out / CHECKPOINT}"
    try:
        res = run_sweep(sweep, out, fresh=args.fresh, progress=not args.quiet)
    except KeyboardInterrupt:  # before its first batch iteration: the starts may be checkpointed already
        if (out / CHECKPOINT).is_file():
            print(resume, file=sys.stderr)
            return 130
        raise
    if res.interrupted:
        print(resume, file=sys.stderr)
        return 130
    _note_removed(out, res.removed)
    print(table(res.rows))
    print(f"Results: {out} (sweep.csv, sweep.png, sweep.json)")
    return 0


def _parser() -> argparse.ArgumentParser:
    """Every subcommand's arguments (each with its ``fn``)."""
    ap = argparse.ArgumentParser(prog="jaxseq", description="Improve robotic task sequences with freedom of execution.")
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="optimise an experiment (default: configs/default.toml, test B, time)")
    r.add_argument("config", nargs="?", help="experiment TOML file")
    r.add_argument("--out", help="output folder (default: the config's output.dir)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--compare", action="store_true",
                   help="run the paper and the jaxseq pipeline, print both in one Table I, "
                        "write each into OUT/paper and OUT/jaxseq")
    r.add_argument("--reference", action="store_true",
                   help="the same initial solution, then jaxseq.reference (sequential NumPy, closed-form IK) "
                        "as the rubber band; paper pipeline only")
    r.add_argument("--profile", action="store_true",
                   help="print where the wall clock went (import, load, trace, compile, cache loads, "
                        "initial solution, grid DP, RBA, validation, plots) and write OUT/profile.json")
    r.set_defaults(fn=cmd_run)
    i = sub.add_parser("init", help="compute and write the paper's initial solution only")
    i.add_argument("config", help="experiment TOML file")
    i.add_argument("--out", help="output folder")
    i.set_defaults(fn=cmd_init)
    w = sub.add_parser("sweep", help="run a grid of experiments (windows, tool, metric, instance, seed) as batches")
    w.add_argument("config", help="sweep TOML file (schema: jaxseq/app/_sweep.py)")
    w.add_argument("--out", help="output folder (default: the sweep's output.dir)")
    w.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint and start over")
    w.add_argument("--quiet", action="store_true", help="no progress bars")
    w.set_defaults(fn=cmd_sweep)
    from jaxseq.app._export import EXPORT_DESCRIPTION, EXPORT_HELP, FORMATS, run_cli

    x = sub.add_parser("export", help=EXPORT_HELP, description=EXPORT_DESCRIPTION)
    x.add_argument("run_dir", help="output folder of `jaxseq run` (holds summary.json)")
    x.add_argument("--format", dest="fmt", choices=FORMATS, required=True,
                   help="krl: KUKA .src/.dat pair; csv: joint_targets.csv")
    x.add_argument("--out", help="folder to write into (default: RUN_DIR)")
    x.set_defaults(fn=run_cli)
    from jaxseq.app._render import RENDER_HELP
    from jaxseq.app._render import run_cli as render_cli

    g = sub.add_parser("render", help=RENDER_HELP, description=RENDER_HELP)
    g.add_argument("run_dir", help="output folder of `jaxseq run` (holds summary.json)")
    g.add_argument("--out", help="folder to write into (default: RUN_DIR)")
    g.add_argument("--width", type=int, default=480, help="pixels per picture")
    g.add_argument("--height", type=int, default=360)
    g.add_argument("--frames", type=int, default=10, help="animation frames per PTP move")
    g.add_argument("--no-animation", action="store_true", help="contact sheet only")
    g.set_defaults(fn=render_cli)
    from jaxseq.app._part import CONTOURS_DESCRIPTION, CONTOURS_HELP, add_arguments
    from jaxseq.app._part import run_cli as contours_cli

    c = sub.add_parser("contours", help=CONTOURS_HELP, description=CONTOURS_DESCRIPTION)
    add_arguments(c)
    c.set_defaults(fn=contours_cli)
    from jaxseq.app._warmup import WARMUP_HELP, add_arguments as warmup_arguments, run_cli as warmup_cli

    u = sub.add_parser("warmup", help=WARMUP_HELP, description=WARMUP_HELP)
    warmup_arguments(u)
    u.set_defaults(fn=warmup_cli)
    return ap


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    profile = None
    if getattr(args, "profile", False):
        from jaxseq.app._profile import Profile, process_start

        profile = Profile(process_start()).start()
    from jaxseq import Phases

    # run and init announce their phases on stderr; the one clock starts here
    timed = args.command in ("run", "init")
    args.phases = Phases(None if getattr(args, "quiet", False) else sys.stderr) if timed else Phases()
    args.phases.profile = profile  # --profile: the same phases, split into trace / compile / cache load
    if args.command == "sweep":  # several processes join before anything starts jax
        from jaxseq.app._distributed import DistributedError, initialize_from_env

        try:
            initialize_from_env()
        except DistributedError as e:
            print(f"jaxseq: error: {e}", file=sys.stderr)
            return 2
    if not timed:  # run and init set jax up inside their phase "startup"
        _setup_jax()
    from jaxseq import ConfigError, ModelError, OutputError, ProblemError, RenderError, ResultError
    from jaxseq.app._distributed import EXIT_PEER_LOST, DistributedError, PeerLost

    try:
        rc = args.fn(args)
        if profile is not None:
            print(profile.table(), file=sys.stderr)
        return rc
    except PeerLost as e:  # leave now: exiting normally would wait for the dead process's shutdown
        print(f"jaxseq: error: {e}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(EXIT_PEER_LOST)
    except (ConfigError, OutputError, DistributedError, ProblemError, ModelError, ResultError, RenderError,
            FileNotFoundError) as e:
        print(f"jaxseq: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # before the sweep started (during the sweep the best tour is written)
        print("jaxseq: interrupted before the first iteration; nothing written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
