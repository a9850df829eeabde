"""Results of a run: validation, ``summary.json``, ``history.csv``, pictures, Table I.

Everything written is validated first (:func:`reported_entry_points`): every angle inside
its window (float32 rounding of a bound, ``WINDOW_ROUND_TOL``, clipped onto it; the goal is
then computed from the clipped angles),
joints inside their limits, FK(q) by MuJoCo's C kinematics in float64 within 1e-5 m
and 1e-4 rad of the goal, no NaN, and (collision check on) every chosen configuration
keeps the margin from the environment (and itself) by MuJoCo's C distances,
:func:`jaxseq._scene.min_clearances`, within ``CLEARANCE_TOL``.  Files are rendered in memory, written into a
complete new folder beside the output folder and swapped in with one rename
(:func:`jaxseq.app._outdir.write_outputs`), so a failed or killed run writes nothing half-way.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
from typing import Sequence

import mujoco
import numpy as np

from ._outdir import write_outputs  # noqa: F401  (the home of output writing)
from .._phases import merged

GOAL_TOL_POS = 1e-5  # m: the acceptance of IK, re-checked in float64
GOAL_TOL_ROT = 1e-4  # rad
# rad: an angle this far past its window's bound is the float32 rounding of an accepted
# probe (ulp 2.4e-7 rad at 150 deg, the bound itself rounded by half of one, the probe's
# sum abc + step by another); it is clipped onto the bound, farther out is an error
WINDOW_ROUND_TOL = 1e-6
LIMIT_TOL = 1e-9  # rad
# m: the kernel's distances are exact (capsules, boxes) or lower bounds within 2.4e-5 m
# (cylinders), MuJoCo's convex solver is within ~1e-6 m (tests/test_collision.py), so a
# kernel-approved configuration reads at least margin - CLEARANCE_TOL here
CLEARANCE_TOL = 1e-5


class ResultError(RuntimeError):
    """A result failed validation; nothing was written."""


def _rot_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle of ``Ra^T Rb`` by atan2 of its axial vector and trace: unlike arccos of the
    trace, this stays accurate near 0 (arccos turns a 1e-7 trace error into 4e-4 rad)."""
    E = Ra.T @ Rb
    v = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    return float(np.arctan2(np.linalg.norm(v), 0.5 * (np.trace(E) - 1.0)))


def window_clipped(task_names: Sequence[str], abc, windows_deg) -> np.ndarray:
    """The reported angles ``(n, 3)`` rad, float64: ``abc (n, 3)`` rad clipped into the
    windows ``windows_deg (n, 3, 2)`` (the instance's, in degrees as written).  Raises
    :class:`ResultError` for an angle more than ``WINDOW_ROUND_TOL`` outside."""
    abc = np.asarray(abc, np.float64)
    w = np.radians(np.asarray(windows_deg, np.float64))
    for i, name in enumerate(task_names):
        for j, axis in enumerate("abc"):
            if not (w[i, j, 0] - WINDOW_ROUND_TOL <= abc[i, j] <= w[i, j, 1] + WINDOW_ROUND_TOL):
                raise ResultError(
                    f"entry point {i} (task {name!r}): {axis} = {math.degrees(abc[i, j]):.6f} deg outside its "
                    f"window [{windows_deg[i][j][0]:.6f}, {windows_deg[i][j][1]:.6f}]")
    return np.clip(abc, w[..., 0], w[..., 1])


def entry_point_records(robot, task_names: Sequence[str], eps, node_frames, goals, windows_deg) -> list:
    """Validated per-entry-point records in tour order.

    ``node_frames``, ``goals``: ``(n, 4, 4)`` of the angles ``eps.abc`` (rad, already
    :func:`window_clipped`); ``windows_deg``: ``(n, 3, 2)`` degrees; ``eps`` an
    :class:`~jaxseq._entry_points.EntryPoints` in tour order.  The reported degrees are
    clipped into the windows too (radians -> degrees may round past a bound by an ulp), an
    angle on a bound reports the bound.
    """
    m = robot.mj_model
    d = mujoco.MjData(m)
    k = np.asarray(eps.k, np.float64)
    abc = np.asarray(eps.abc, np.float64)
    q = np.asarray(eps.q, np.float64)
    records = []
    for i, name in enumerate(task_names):
        where = f"entry point {i} (task {name!r})"
        vals = np.concatenate([[k[i]], abc[i], q[i], node_frames[i].ravel(), goals[i].ravel()])
        if not np.all(np.isfinite(vals)):
            raise ResultError(f"{where}: NaN or infinite value in the result")
        w = np.asarray(windows_deg[i], np.float64)
        deg = np.degrees(abc[i])
        tol = math.degrees(WINDOW_ROUND_TOL)
        if not np.all((w[:, 0] - tol <= deg) & (deg <= w[:, 1] + tol)):
            raise ResultError(f"{where}: angles {deg.tolist()} deg outside their windows {w.tolist()}")
        # an angle on a bound reports the bound as written (degrees(radians(120)) is 119.99999999999999)
        w_rad = np.radians(w)
        deg = np.where(abc[i] <= w_rad[:, 0], w[:, 0],
                       np.where(abc[i] >= w_rad[:, 1], w[:, 1], np.clip(deg, w[:, 0], w[:, 1])))
        if np.any(q[i] < robot.q_lower - LIMIT_TOL) or np.any(q[i] > robot.q_upper + LIMIT_TOL):
            raise ResultError(f"{where}: configuration outside the joint limits: {q[i].tolist()}")
        d.qpos[:] = q[i]
        mujoco.mj_kinematics(m, d)
        p_fk = d.site_xpos[robot.site_id]
        R_fk = d.site_xmat[robot.site_id].reshape(3, 3)
        dp = float(np.linalg.norm(p_fk - goals[i][:3, 3]))
        dr = _rot_angle(R_fk, goals[i][:3, :3])
        if dp > GOAL_TOL_POS or dr > GOAL_TOL_ROT:
            raise ResultError(f"{where}: FK(q) misses the goal by {dp:.3g} m / {dr:.3g} rad")
        records.append(dict(
            task=name, k=float(k[i]),
            a_deg=float(deg[0]), b_deg=float(deg[1]), c_deg=float(deg[2]),
            q=q[i].tolist(), node_frame=node_frames[i].tolist(), goal=goals[i].tolist(),
            goal_error_m=dp, goal_error_rad=dr,
        ))
    return records


# history.csv: one row per iteration, with units in the header (the objective's is its
# metric's: s for time, with the C-space tie-breaker in s/rad x rad); ``stage`` says what
# the row is: "initial" (the start, task -1), "rubber band" (one task per iteration),
# "polish" (after a gradient polish, task -2; no iteration of its own, so its iteration
# cell is empty) and "sweep after polish" (the rubber-band sweep that follows it).
HISTORY_FIELDS = ("iteration", "stage", "task", "objective", "tspace_m", "cspace_rad", "time_s", "wall_s",
                  "improved")
TASK_INITIAL, TASK_POLISH = -1, -2  # HistoryRow.task codes of the rows that are not an iteration


def history_stages(history) -> list:
    """The ``stage`` of each :class:`~jaxseq._rubber_band.HistoryRow` (see HISTORY_FIELDS)."""
    out, polished = [], False
    for row in history:
        if row.task == TASK_INITIAL:
            out.append("initial")
        elif row.task == TASK_POLISH:
            polished = True
            out.append("polish")
        else:
            out.append("sweep after polish" if polished else "rubber band")
    return out


def history_csv(history) -> str:
    """``history.csv`` (columns :data:`HISTORY_FIELDS`; task = tour position, 0-based)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(HISTORY_FIELDS)
    for row, stage in zip(history, history_stages(history)):
        it = "" if row.task == TASK_POLISH else row.iteration
        w.writerow([it, stage, row.task, row.objective, row.tspace, row.cspace, row.time, row.wall_s, row.improved])
    return buf.getvalue()


_ROWS = (("T-space", "tspace", "m"), ("Time", "time", "s"), ("C-space", "cspace", "rad"))


def _pct(value: float, initial: float, digits: int) -> str:
    """``value`` as % of ``initial``; "-" for a zero initial (a one-task or all-identical
    instance has a tour of length 0, of which no percentage exists)."""
    return f"{100.0 * value / initial:.{digits}f}%" if initial else "-"


def iterations_line(rba_iterations: int, iterations: int, polish_rounds: int) -> str:
    """Iterations counted as the config's ``max_iterations`` counts them (the rubber band's
    own), then what the sweeps after the gradient polish added."""
    s = f"{rba_iterations} (rubber band; [stop] max_iterations counts these)"
    if polish_rounds:
        s += (f", then {polish_rounds} polish round{'s' if polish_rounds > 1 else ''} and "
              f"{iterations - rba_iterations} iterations of the sweeps after them")
    return s


def table_one(title: str, initial: dict, final: dict, iterations: str, timing: str, extra: Sequence[tuple] = (),
              start: dict | None = None) -> str:
    """The paper's Table I for one run: rows T-space / Time / C-space; columns the paper's
    initial solution (CIH + 2-opt + DP, the reference of the percentages, as in the
    paper), the grid-DP start (``start``, jaxseq pipeline only: a stage of that
    pipeline), the final tour and final as % of the paper's initial solution; then the
    iterations (:func:`iterations_line`), the timing (:meth:`jaxseq._phases.Phases.line`)
    and ``extra`` lines.  ``initial``, ``start``, ``final``: ``{tspace m, cspace rad, time s}``."""
    head = f"{'Metric':<14}{'initial':>10}" + (f"{'grid DP':>10}" if start else "") + \
        f"{'final':>10}{'% of initial':>14}"
    lines = [title, head]
    for label, key, unit in _ROWS:
        i, f = initial[key], final[key]
        mid = f"{start[key]:>10.3f}" if start else ""
        lines.append(f"{label + ' (' + unit + ')':<14}{i:>10.3f}{mid}{f:>10.3f}{_pct(f, i, 2):>14}")
    lines.append("initial: the paper's initial solution (CIH + 2-opt, window middles, DP over IK solutions)"
                 + ("; grid DP: the jaxseq pipeline's start, the best closed tour over a grid of entry points"
                    if start else ""))
    lines.append(f"Number of iterations: {iterations}")
    lines.append(f"Calculation time: {timing}")
    for k, v in extra:
        lines.append(f"{k}: {v}")
    return "\n".join(lines)


def table_compare(title: str, initial: dict, paper, jaxseq, timing: str) -> str:
    """Table I for two runs of the same experiment: rows T-space / Time / C-space; columns
    initial (the paper's initial solution, the reference of every %), paper final and %,
    jaxseq grid-DP start and %, jaxseq final and %.  ``paper``, ``jaxseq``: :class:`Result`
    (their :attr:`~jaxseq.Result.phases` give each run's time); ``timing``: the
    command's breakdown (:meth:`jaxseq._phases.Phases.line`)."""
    start = jaxseq.initial
    head = (f"{'Metric':<18}{'initial':>10}{'paper final':>14}{'%':>8}{'jaxseq grid DP':>16}{'%':>8}"
            f"{'jaxseq final':>14}{'%':>8}")
    lines = [title, head]
    for label, key, unit in _ROWS:
        i, a, g, b = initial[key], paper.final[key], start[key], jaxseq.final[key]
        lines.append(f"{label + ' (' + unit + ')':<18}{i:>10.3f}{a:>14.3f}{_pct(a, i, 1):>8}"
                     f"{g:>16.3f}{_pct(g, i, 1):>8}{b:>14.3f}{_pct(b, i, 1):>8}")

    def calc(r):
        return f"{sum(s for _, s in r.phases):.2f} s"

    lines.append(f"{'optimisation time':<18}{'':>10}{calc(paper):>14}{'':>8}{'':>16}{'':>8}{calc(jaxseq):>14}")
    for r in (paper, jaxseq):
        parts = " + ".join(f"{name} {s:.1f}" for name, s in merged(r.phases))
        lines.append(f"{r.pipeline}: objective {r.objective.describe()}; iterations "
                     f"{iterations_line(r.rba_iterations, r.iterations, len(r.polish))}; {parts} s")
    lines.append(f"Calculation time: {timing}")
    return "\n".join(lines)


_PREFETCH: list = []  # [True] once prefetch_plotting has started its thread


def prefetch_plotting() -> None:
    """Import matplotlib (Agg) and its 3-D axes in a daemon thread (once per process), while the run computes:
    the plots at its end then find them imported (about 1 s of the 2-core CPU's wall).  The
    optimiser's time is mostly XLA's, which releases the GIL; a plot that comes first waits
    on the import lock, as any import would, and a failed import is raised there again."""
    import importlib
    import threading

    if _PREFETCH:
        return
    _PREFETCH.append(True)

    def load():
        try:
            importlib.import_module("matplotlib").use("Agg")
            for name in ("matplotlib.pyplot", "mpl_toolkits.mplot3d"):
                importlib.import_module(name)
        except Exception:  # the plot's own import raises it where it is handled
            pass

    threading.Thread(target=load, name="jaxseq-prefetch-matplotlib", daemon=True).start()


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def _footprints(environment) -> list:
    """Top-view outlines ``[(name, (m, 2) xy)]`` of the environment's boxes and cylinders
    (a mesh by its collision stand-in box, :func:`jaxseq._problem.kernel_geoms`)."""
    from .._cih import _hull_2d
    from .._problem import kernel_geoms

    out = []
    for g, (kind, R, p, size) in zip(environment, kernel_geoms(environment)):
        if kind == "box":
            local = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * size
        else:  # cylinder: radius size[0], half height size[1] along its local z
            t = np.linspace(0, 2 * np.pi, 24, endpoint=False)
            ring = np.stack([size[0] * np.cos(t), size[0] * np.sin(t), np.zeros_like(t)], 1)
            local = np.vstack([ring + [0, 0, -size[1]], ring + [0, 0, size[1]]])
        xy = (local @ np.asarray(R).T + p)[:, :2]
        out.append((g.name, xy[_hull_2d(xy)]))
    return out


def _arm_points(robot, q) -> np.ndarray:
    """World positions ``(m, 3)`` m of the robot's bodies from the base to the flange at ``q (6,)``."""
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    return np.vstack([np.zeros(3), d.xpos[1:], d.site_xpos[robot.site_id]])


def _label_offsets(pts: np.ndarray, scale: float) -> np.ndarray:
    """Label positions ``(n, 3)``: each point pushed away from the points' centroid in x-y
    by ``scale`` m, so the order numbers sit outside the tour instead of on its lines."""
    d = pts[:, :2] - pts[:, :2].mean(0)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where(norm > 1e-9, d / np.maximum(norm, 1e-12), np.array([[1.0, 0.0]]))
    out = pts.copy()
    out[:, :2] += scale * d
    return out


def _tour_3d(ax, ep: np.ndarray, fl: np.ndarray, path: np.ndarray) -> None:
    """The left panel: entry points ``ep (n, 3)``, tools to the flanges ``fl (n, 3)``, the flange path, order numbers."""
    lo, hi = np.minimum(ep.min(0), fl.min(0)), np.maximum(ep.max(0), fl.max(0))
    mid, half = 0.5 * (lo + hi), 0.5 * max(float(np.max(hi - lo)), 1e-3)
    labels = _label_offsets(fl, 0.12 * half)
    box = dict(boxstyle="round,pad=0.15", fc="white", ec="tab:blue", lw=0.5, alpha=0.85)
    ax.scatter(ep[:, 0], ep[:, 1], ep[:, 2], color="tab:red", s=18, label="entry points", depthshade=False)
    for j, (a, b) in enumerate(zip(ep, fl)):
        ax.plot([a[0], b[0]], [a[1], b[1]], [a[2], b[2]], color="tab:orange", lw=1.2,
                label="tool (entry point to flange)" if j == 0 else None)
    ax.plot(path[:, 0], path[:, 1], path[:, 2], color="tab:blue", lw=1.0, ls="--", label="flange path (PTP moves)")
    for i, p in enumerate(labels):
        ax.text(p[0], p[1], p[2], str(i + 1), fontsize=7, color="tab:blue", ha="center", va="center", bbox=box)
    ax.plot([], [], ls="none", marker="s", mfc="white", mec="tab:blue", label="n: tour order")
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title("tour (robot frame)", fontsize=9)
    ax.legend(loc="upper left", fontsize=7)


def _cell_top(top, ep: np.ndarray, fl: np.ndarray, path: np.ndarray, records: list, robot, environment) -> None:
    """The right panel: the cell from above, environment footprints, the robot's base and arm, the tour."""
    import matplotlib

    for j, (name, xy) in enumerate(_footprints(environment)):  # a floor or table is drawn under the rest
        top.fill(xy[:, 0], xy[:, 1], fc="0.88", ec="0.55", lw=0.8, alpha=0.6, zorder=0,
                 label="environment (footprint)" if j == 0 else None)
    top.plot(ep[:, 0], ep[:, 1], "o", color="tab:red", ms=3)
    top.plot(path[:, 0], path[:, 1], color="tab:blue", lw=1.0, ls="--")
    seen = np.vstack([ep[:, :2], fl[:, :2], [[-0.4, -0.4], [0.4, 0.4]]])  # the tour and the robot's base
    if robot is not None:
        arm = _arm_points(robot, records[0]["q"])
        top.plot(arm[:, 0], arm[:, 1], "-o", color="0.15", lw=2.5, ms=3, label="arm at entry point 1")
        g = mujoco.mj_name2id(robot.mj_model, mujoco.mjtObj.mjOBJ_GEOM, "base")
        hx, hy = robot.mj_model.geom_size[g][:2] if g >= 0 else (0.3, 0.3)  # the model's base block
        top.add_patch(matplotlib.patches.Rectangle((-hx, -hy), 2 * hx, 2 * hy, fc="0.2", ec="none", alpha=0.8))
        top.plot([0], [0], "+", color="white", ms=9, mew=1.5)
        top.plot([], [], "s", color="0.2", ms=8, label="robot base (A1 axis +)")
        seen = np.vstack([seen, arm[:, :2]])
    span_lo, span_hi = seen.min(0), seen.max(0)
    pad = 0.15 * float(np.max(span_hi - span_lo))
    top.set_xlim(span_lo[0] - pad, span_hi[0] + pad)  # the cell around robot and tour, not a whole floor
    top.set_ylim(span_lo[1] - pad, span_hi[1] + pad)
    top.set_aspect("equal", adjustable="box")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.grid(alpha=0.3)
    top.set_title("cell, top view", fontsize=9)
    top.legend(loc="best", fontsize=7)


def tour_png(contours: Sequence[np.ndarray], records: list, title: str, robot=None, environment=()) -> bytes:
    """The tour like the paper's Fig. 3, beside a top view of the cell.

    Left (3-D): contours, entry points, the tool of each entry point (entry point to
    flange), the closed flange path with its order numbers.  Right (top view, x-y):
    the robot's base and its arm at entry point 1 (``robot``), the environment's
    footprints, contours and the tour.  ``contours``: ``[(m_i, 3)]`` m in tour order;
    ``records``: :func:`entry_point_records`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(13, 6.2))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    top = fig.add_subplot(1, 2, 2)
    ep = np.array([r["node_frame"] for r in records])[:, :3, 3]
    fl = np.array([r["goal"] for r in records])[:, :3, 3]
    path = np.vstack([fl, fl[:1]])
    for j, pts in enumerate(contours):
        c = np.vstack([pts, pts[:1]])
        ax.plot(c[:, 0], c[:, 1], c[:, 2], color="0.35", lw=1.0, label="contours (tasks)" if j == 0 else None)
        top.plot(c[:, 0], c[:, 1], color="0.35", lw=1.0)
    _tour_3d(ax, ep, fl, path)
    _cell_top(top, ep, fl, path, records, robot, environment)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _png(fig)


def convergence_png(history, objective: str, title: str, reference: dict | None = None) -> bytes | None:
    """Like the paper's Fig. 4: each metric against the iteration, as % of its initial
    value, the meaning of "% of initial" in Table I: final / initial.  ``reference``: the
    paper's initial solution ``{tspace, cspace, time}`` where the run started elsewhere
    (the jaxseq pipeline's grid DP, whose curve then starts below 100 %); default the
    first row.  Polish rounds are marked.

    A metric whose initial value is 0 has no percentage and is left out; None (no plot)
    when no iteration ran or no metric is left (a tour of length 0)."""
    ref = reference or {key: getattr(history[0], key) for _, key, _ in _ROWS}
    rows = [(label, key, np.array([getattr(r, key) for r in history], np.float64)) for label, key, _ in _ROWS]
    rows = [(label, key, v) for label, key, v in rows if ref[key] != 0]
    if len(history) < 2 or not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = np.array([r.iteration for r in history])
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, key, v in rows:
        ax.plot(it, 100.0 * v / ref[key], label=label + (" (objective)" if key == objective else ""),
                lw=2.0 if key == objective else 1.2)
    if reference:
        ax.axhline(100.0, color="0.5", lw=0.8, ls="--", label="paper's initial solution (100 %)")
    for j, x in enumerate(r.iteration for r in history if r.task == TASK_POLISH):
        ax.axvline(x, color="0.4", ls=":", lw=1.0, label="gradient polish" if j == 0 else None)
    ax.set_xlabel("iteration (one task each; the sweeps after a polish count on)")
    ax.set_ylabel("% of the paper's initial solution" if reference else "% of initial")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(title, fontsize=10)
    return _png(fig)


def summary_json(summary: dict) -> str:
    def default(x):
        if isinstance(x, (np.floating, np.integer)):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
        raise TypeError(type(x).__name__)

    return json.dumps(summary, indent=1, default=default, allow_nan=False)


@functools.lru_cache(maxsize=1)
def _float64_frames():
    """``jit(f)(tasks, k (n,), abc (n, 3), tool_length) -> (p_node, R_node, p_goal, R_goal)``:
    one kernel, where eager ops would compile one small kernel each per task count."""
    import jax
    import jax.numpy as jnp

    from .._contour import node_frames
    from .._goal import goal_pose

    def f(tasks, k, abc, tool_length):
        p_node, R_node = node_frames(tasks, jnp.arange(k.shape[0]), k)
        return (p_node, R_node, *goal_pose(p_node, R_node, abc[:, 0], abc[:, 1], abc[:, 2], tool_length))

    return jax.jit(f)


def _frames_and_goals(problem, order, eps):
    """Node frames and goals ``(n, 4, 4)`` of the entry points, recomputed in float64
    from the instance's points (independent of the optimiser's float32 arrays)."""
    import jax
    import jax.numpy as jnp

    from .._buckets import on_task_rows
    from .._contour import make_tasks

    order = np.asarray(order)
    with jax.enable_x64(True):
        tasks = make_tasks([problem.points[t] for t in order], [problem.normals[t] for t in order],
                           np.zeros((len(order), 3, 2)), dtype=jnp.float64)
        tool = jnp.asarray(float(problem.tool_length))
        # row by row, so on the task bucket: one kernel serves every instance of the bucket
        out = on_task_rows(lambda t, k, abc: _float64_frames()(t, k, abc, tool), len(order), tasks,
                           np.asarray(eps.k, np.float64), np.asarray(eps.abc, np.float64))
        p_node, R_node, p_goal, R_goal = (np.asarray(x, np.float64) for x in out)
    n = p_node.shape[0]

    def hom(R, p):
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, :3, :3], T[:, :3, 3] = R, p
        return T

    return hom(R_node, p_node), hom(R_goal, p_goal)


def check_clearance(robot, problem, collision, task_names, q, records=None) -> np.ndarray:
    """MuJoCo-C clearance ``(n,)`` m of the chosen configurations ``q (n, 6)``; raises
    :class:`ResultError` naming the entry point when one breaks ``collision.margin_m``.
    Stores ``min_clearance_m`` in ``records`` when given."""
    from .._scene import min_clearances

    d = min_clearances(robot, problem.environment, q, collision.self_check)
    for i, name in enumerate(task_names):
        if collision.enabled and d[i] < collision.margin_m - CLEARANCE_TOL:
            raise ResultError(f"entry point {i} (task {name!r}): the chosen configuration collides "
                              f"(clearance {d[i]:.4g} m < margin {collision.margin_m:g} m)")
        if records is not None:
            records[i]["min_clearance_m"] = float(d[i])
    return d


def environment_record(problem) -> list:
    """The instance's environment as plain data for ``summary.json``, with the instance's
    keys: ``half_size`` (box), ``radius`` and ``half_height`` (cylinder), ``file`` (absolute)
    and ``scale`` (mesh); ``quat`` (w, x, y, z) whichever rotation the instance gave.
    (Summaries before this wrote the three numbers of every kind as ``size``.)"""
    out = []
    for g in problem.environment:
        r = dict(name=g.name, kind=g.kind, pos=list(g.pos), quat=list(g.quat))
        if g.kind == "box":
            r["half_size"] = list(g.size)
        elif g.kind == "cylinder":
            r["radius"], r["half_height"] = g.size[0], g.size[1]
        else:
            r["file"], r["scale"] = str(g.mesh), list(g.size)
        out.append(r)
    return out


def reported_entry_points(robot, problem, order, task_names, eps) -> list:
    """Validated records of the entry points ``eps`` (tour ``order``): angles clipped into
    the instance's windows (:func:`window_clipped`), node frames and goals recomputed in
    float64 from the CLIPPED angles, and FK(q) checked against those goals."""
    windows_deg = np.asarray(problem.windows_deg, np.float64)[np.asarray(order)]
    eps = eps._replace(abc=window_clipped(task_names, eps.abc, windows_deg))
    frames, goals = _frames_and_goals(problem, order, eps)
    return entry_point_records(robot, task_names, eps, frames, goals, windows_deg)


def final_branch_check(result, robot, include_2pi: bool) -> dict:
    """:func:`jaxseq.reference.branch_check` of the final tour: the run's objective, its
    collision rule (MuJoCo C distances), ``include_2pi`` as the run's ``IKConfig``.  Cheap
    (one closed-form IK per task), so every ``jaxseq run`` reports it."""
    from .. import reference

    c = result.collision
    valid = (reference.ClearanceRule(robot, result.problem.environment, c.margin_m, c.self_check)
             if c.enabled else None)
    return reference.branch_check(robot, result.problem, result.order, result.final_eps, result.objective.metric,
                                  cspace_weight=result.objective.cspace_weight, include_2pi=include_2pi, valid=valid)


def result_summary(result, robot, extra: dict | None = None):
    """Validated ``(summary dict, entry-point records)`` of a :class:`jaxseq.Result`."""
    names = result.task_names
    records = reported_entry_points(robot, result.problem, result.order, names, result.final_eps)
    check_clearance(robot, result.problem, result.collision, names, np.asarray(result.final_eps.q), records)
    for label, m in (("initial", result.initial), ("final", result.final)):
        if not all(math.isfinite(v) for v in m.values()):
            raise ResultError(f"{label} metrics are not finite: {m}")
    summary = dict(
        instance=result.problem.name,
        instance_path=str(result.problem.path),
        metric=result.objective.metric,
        cspace_weight=result.objective.cspace_weight,
        objective=result.objective.describe(),
        pipeline=result.pipeline,
        engine=result.engine,
        polish=[p._asdict() for p in result.polish],
        polish_time_s=result.polish_time_s,
        paper_initial=result.paper_initial,
        status=result.status.value,
        initial=result.initial,
        final=result.final,
        iterations=result.iterations,
        wall_time_s=result.wall_time_s,
        compile_time_s=result.compile_time_s,
        init_time_s=result.init_time_s,
        # the run's wall-clock phases, one clock (jaxseq._phases): what the printed breakdown sums
        phases_s=dict(merged(result.phases)),
        rba_iterations=result.rba_iterations,
        evaluations=result.evaluations,
        sequence=names,
        tool_length=result.problem.tool_length,
        robot_model=str(robot.path),
        # q, home and every joint vector: the KUKA axis vector A1..A6 in rad (the export relies on it)
        joint_convention="kuka",
        home=None if result.problem.home is None else np.asarray(result.problem.home).tolist(),
        collision=dict(enabled=result.collision.enabled, margin_m=result.collision.margin_m,
                       self=result.collision.self_check,
                       removed_initial=result.removed_initial, removed_stage3=result.removed_stage3),
        environment=environment_record(result.problem),
        # tasks whose paper start (CIH + window middles) took another orientation: the middle is
        # infeasible there (a deviation from the paper; README)
        start_deviations=[d._asdict() for d in result.start_deviations],
        history=[r._asdict() for r in result.history],
        entry_points=records,
    )
    if extra:
        summary.update(extra)
    return summary, records


def result_files(result, robot, title: str, extra: dict | None = None) -> dict:
    """Every output file of a run, rendered in memory: ``{name: str | bytes}``
    (``convergence.png`` only where :func:`convergence_png` has something to draw)."""
    summary, records = result_summary(result, robot, extra)
    contours = [result.problem.points[t] for t in result.order]
    files = {
        "summary.json": summary_json(summary),
        "history.csv": history_csv(result.history),
        "tour.png": tour_png(contours, records, title, robot, result.problem.environment),
        "convergence.png": convergence_png(result.history, result.objective.metric, title, result.paper_initial),
    }
    return {name: data for name, data in files.items() if data is not None}


def write_run(result, out_dir, robot=None, title: str | None = None, *, summary_extra: dict | None = None,
              extra_files: dict | None = None, on_removed=None) -> list:
    """Write a :class:`~jaxseq.Result` as ``jaxseq run`` does: ``summary.json``,
    ``history.csv``, ``tour.png`` and ``convergence.png`` (when something iterated) into
    ``out_dir``, validated first (:func:`result_summary`; :class:`ResultError`, nothing
    written, when a check fails) and swapped in whole (:func:`jaxseq.app._outdir.write_outputs`;
    files of an earlier run there are replaced).  ``robot``: the model the result was
    optimised with (default: :func:`jaxseq.load_robot`'s).  ``summary_extra``: keys added
    to ``summary.json``; ``extra_files``: ``{name: str | bytes | callable}`` written beside
    (a callable is called after the run's files are rendered); ``on_removed(names)``:
    told the files of an earlier run the swap removed.  Returns the paths written;
    ``jaxseq export`` / ``jaxseq render`` take ``out_dir`` as their RUN_DIR."""
    import pathlib

    from .._robot import load_robot

    robot = robot if robot is not None else load_robot()
    out_dir = pathlib.Path(out_dir)
    if title is None:
        title = f"{result.problem.name}: min {result.objective.describe()} ({result.pipeline} pipeline)"
    files = result_files(result, robot, title, extra=summary_extra)
    for name, data in (extra_files or {}).items():
        files[name] = data() if callable(data) else data
    removed = write_outputs(out_dir, files, keep=())
    if on_removed is not None:
        on_removed(removed)
    return [out_dir / name for name in files]
