"""Generate the shipped instances ``configs/instances/test_a.json`` and ``test_b.json``.

Deterministic (pure geometry, no randomness).  Both are of the paper's kind and
size (Table I; the paper's geometry is not public):

* ``test_a``: a plastic cover, 6 closed contours (circles, slots, rounded
  rectangles, 20-80 mm) on a gently curved surface;
* ``test_b``: a car dashboard casing about 1.4 m wide, 15 contours (air vents,
  gauge holes, switch cut-outs) on a doubly curved surface.

A workpiece is a height field ``w = f(u, v)`` in its own frame (u forward, v
left, w up), optionally tilted about the world y axis, and placed in front of the
robot (x = 1.4-1.7 m, z = 0.7-0.85 m, normals about +z), where the KR 30 L16
reaches every node point with the window-middle orientation (tool along the
surface normal) on its front, elbow-up branches with |A5| >= 40°.  Placements
that tilt the surface towards the robot put the tool axis nearly in line with
the forearm (|A5| ~ 0-20°, the wrist singularity), where DLS IK converges slowly
and misses solutions that exist.
Contours are drawn in the (u, v) plane, counter-clockwise seen from above,
sampled evenly by arc length, and lifted onto the surface; each point's normal
is the surface's outward normal ``(-f_u, -f_v, 1)`` there.

Each instance has an ``environment`` (the collision check's cell): the workpiece body, a
box whose top lies ``BODY_GAP`` below the lowest contour point (the tool tip touches the
contours, the robot must not touch the body), two clamp plates standing on its left and
right ends, a table whose top is the body's bottom, and the floor the robot stands on.
The KR 30 reaches these node points only on its front, elbow-up branches, whose two
wrist-flip solutions differ only in the wrist: the clamps are placed where the wrist's
drive housing hits them on one flip, near the outermost contours only, so some IK
branches really collide and every task stays reachable collision-free (``--measure``
prints the fraction of IK solutions at middle-window node points the check removes, and
each task's collision-free node points).

Usage: ``python scripts/make_instances.py [OUT_DIR] [--measure]`` (default ``configs/instances``).
Files are written only after both instances load and validate.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
TOOL_LENGTH = 0.25  # m, flange to tool tip
PAPER_WINDOW = {"a": [30, 150], "b": [-15, 15], "c": [0, 10]}
MIN_POINTS, MAX_POINTS = 24, 64
_DENSE = 4000  # samples of a shape's outline before resampling by arc length


# ---- 2-D outlines, counter-clockwise, in the workpiece's (u, v) plane (m) ----

def _circle(d: float, n: int = _DENSE) -> np.ndarray:
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return 0.5 * d * np.stack([np.cos(t), np.sin(t)], axis=1)


def _rounded_rect(w: float, h: float, r: float, n: int = _DENSE) -> np.ndarray:
    """``w × h`` rectangle with corner radius ``r``; a slot when ``r = h / 2``."""
    cx, cy = w / 2 - r, h / 2 - r
    corners = [(cx, cy, 0.0), (-cx, cy, 0.5 * np.pi), (-cx, -cy, np.pi), (cx, -cy, 1.5 * np.pi)]
    pts = []
    m = n // 4
    for x0, y0, start in corners:
        # each quarter: the corner arc, then the straight edge to the next corner
        t = np.linspace(start, start + 0.5 * np.pi, m // 2, endpoint=False)
        pts.append(np.stack([x0 + r * np.cos(t), y0 + r * np.sin(t)], axis=1))
        end = np.array([x0 + r * np.cos(start + 0.5 * np.pi), y0 + r * np.sin(start + 0.5 * np.pi)])
        nxt = corners[(corners.index((x0, y0, start)) + 1) % 4]
        end2 = np.array([nxt[0] + r * np.cos(nxt[2]), nxt[1] + r * np.sin(nxt[2])])
        s = np.linspace(0.0, 1.0, m - m // 2, endpoint=False)[:, None]
        pts.append(end + s * (end2 - end))
    return np.concatenate(pts)


def _slot(length: float, width: float, n: int = _DENSE) -> np.ndarray:
    return _rounded_rect(length, width, width / 2, n)


def _resample(outline: np.ndarray, spacing: float) -> np.ndarray:
    """Evenly spaced points by arc length on a closed outline ``(N, 2)``."""
    closed = np.vstack([outline, outline[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    keep = seg > 0
    closed = np.vstack([outline[keep], outline[keep][:1]])
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    n = int(np.clip(round(cum[-1] / spacing), MIN_POINTS, MAX_POINTS))
    s = np.arange(n) * cum[-1] / n
    return np.stack([np.interp(s, cum, closed[:, i]) for i in range(2)], axis=1)


def _place(outline: np.ndarray, centre, angle_deg: float = 0.0) -> np.ndarray:
    a = math.radians(angle_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return outline @ rot.T + np.asarray(centre)


# ---- workpieces ----

class Surface:
    """Height field ``w = f(u, v)`` with curvatures ``ku, kv`` (1/m) and twist ``kuv``,
    tilted by ``tilt_deg`` towards the robot (about world y) and moved to ``origin``."""

    def __init__(self, ku, kv, kuv, tilt_deg, origin):
        self.ku, self.kv, self.kuv = ku, kv, kuv
        t = math.radians(tilt_deg)
        # RotY(-t): the surface's up axis leans towards -x, i.e. towards the robot base
        self.R = np.array([[math.cos(t), 0.0, -math.sin(t)], [0.0, 1.0, 0.0], [math.sin(t), 0.0, math.cos(t)]])
        self.origin = np.asarray(origin, dtype=np.float64)

    def lift(self, uv: np.ndarray):
        u, v = uv[:, 0], uv[:, 1]
        w = -0.5 * self.ku * u**2 - 0.5 * self.kv * v**2 + self.kuv * u * v
        fu = -self.ku * u + self.kuv * v
        fv = -self.kv * v + self.kuv * u
        n = np.stack([-fu, -fv, np.ones_like(u)], axis=1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        p = np.stack([u, v, w], axis=1)
        return p @ self.R.T + self.origin, n @ self.R.T


def _task(name, surface, outline_uv, spacing):
    pts, nrm = surface.lift(_resample(outline_uv, spacing))
    return {"name": name, "points": pts, "normals": nrm, "window_deg": None}


def test_a():
    """Plastic cover, ~0.36 × 0.26 m, radii of curvature 1.5 m and 2.5 m."""
    s = Surface(ku=1 / 1.5, kv=1 / 2.5, kuv=0.0, tilt_deg=0.0, origin=(1.55, 0.0, 0.8))
    sp = 0.004  # m between contour points
    tasks = [
        _task("hole_d20", s, _place(_circle(0.020), (-0.10, 0.08)), sp),
        _task("hole_d40", s, _place(_circle(0.040), (0.09, 0.09)), sp),
        _task("slot_60x20", s, _place(_slot(0.060, 0.020), (-0.10, -0.07), 30.0), sp),
        _task("slot_80x25", s, _place(_slot(0.080, 0.025), (0.00, 0.00), 90.0), sp),
        _task("window_80x50", s, _place(_rounded_rect(0.080, 0.050, 0.008), (0.10, -0.08)), sp),
        _task("window_50x30", s, _place(_rounded_rect(0.050, 0.030, 0.006), (-0.01, -0.10), -15.0), sp),
    ]
    return _instance("test_a", tasks)


def test_b():
    """Dashboard casing, ~1.4 m wide (v), ~0.4 m deep (u), doubly curved and slightly twisted."""
    s = Surface(ku=1 / 0.7, kv=1 / 3.0, kuv=0.08, tilt_deg=0.0, origin=(1.55, 0.0, 0.8))
    sp = 0.006
    tasks = [
        _task("vent_left", s, _place(_rounded_rect(0.150, 0.050, 0.012), (0.02, 0.62)), sp),
        _task("gauge_speed", s, _place(_circle(0.130), (0.00, 0.40)), sp),
        _task("gauge_rpm", s, _place(_circle(0.130), (0.00, 0.24)), sp),
        _task("gauge_fuel", s, _place(_circle(0.050), (-0.11, 0.32)), sp),
        _task("switch_light", s, _place(_rounded_rect(0.030, 0.020, 0.004), (-0.12, 0.52)), sp),
        _task("vent_centre_left", s, _place(_rounded_rect(0.120, 0.045, 0.010), (0.06, 0.08)), sp),
        _task("vent_centre_right", s, _place(_rounded_rect(0.120, 0.045, 0.010), (0.06, -0.08)), sp),
        _task("radio_slot", s, _place(_slot(0.180, 0.020), (-0.03, 0.00)), sp),
        _task("switch_hazard", s, _place(_circle(0.028), (-0.11, 0.00)), sp),
        _task("switch_1", s, _place(_rounded_rect(0.030, 0.018, 0.003), (-0.11, 0.09)), sp),
        _task("switch_2", s, _place(_rounded_rect(0.030, 0.018, 0.003), (-0.11, -0.09)), sp),
        _task("display", s, _place(_rounded_rect(0.160, 0.090, 0.010), (0.06, -0.30)), sp),
        _task("glovebox_lock", s, _place(_slot(0.060, 0.020), (-0.12, -0.45)), sp),
        _task("vent_right", s, _place(_rounded_rect(0.150, 0.050, 0.012), (0.02, -0.62)), sp),
        _task("switch_passenger_airbag", s, _place(_rounded_rect(0.040, 0.015, 0.003), (-0.12, -0.22)), sp),
    ]
    return _instance("test_b", tasks)


BODY_GAP = 0.03  # m, contour surface to the workpiece body's top
BODY_DEPTH = 0.10  # m, thickness of the workpiece body
BODY_PAD = 0.02  # m, the body reaches this far past the outermost contour point
TABLE_HEIGHT = 0.10  # m, table top thickness (a slab on the floor would be plainer but hides less)
TABLE_NEAR_X = 0.95  # m, the table's edge nearest the robot base (base radius 0.3 m, link 1 0.26 m)
TABLE_FAR_PAD = 0.25  # m, table past the body on the far side and the flanks
# Clamp plates stand on the body's left and right ends, CLAMP_GAP beside the outermost
# contour points and CLAMP_HEIGHT tall: at the wrist's height (0.41 m above the contour
# with the tool along the normal) the wrist's drive housing (0.23 m off the forearm axis)
# reaches them on one wrist-flip branch, the forearm (0.10 m) and the wrist capsule (0.165 m along the A5 axis) do not.
CLAMP_GAP = 0.20  # m
CLAMP_HALF_THICKNESS = 0.02  # m
CLAMP_HEIGHT = 0.70  # m above the body's top


def _environment(tasks):
    """Workpiece body, its clamps, table and floor boxes around the contours (module docstring)."""
    pts = np.concatenate([t["points"] for t in tasks])
    lo, hi = pts.min(axis=0) - BODY_PAD, pts.max(axis=0) + BODY_PAD
    top = float(pts[:, 2].min()) - BODY_GAP
    body_c = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), top - 0.5 * BODY_DEPTH]
    body_h = [0.5 * (hi[0] - lo[0]), 0.5 * (hi[1] - lo[1]), 0.5 * BODY_DEPTH]
    t_top = top - BODY_DEPTH
    t_x0, t_x1 = TABLE_NEAR_X, hi[0] + TABLE_FAR_PAD
    t_y = max(abs(lo[1]), abs(hi[1])) + TABLE_FAR_PAD
    r = lambda v: [round(float(x), 6) for x in v]
    clamps = []
    for side, y in (("left", float(pts[:, 1].max())), ("right", float(pts[:, 1].min()))):
        sign = 1.0 if side == "left" else -1.0
        yc = y + sign * (CLAMP_GAP + CLAMP_HALF_THICKNESS)
        clamps.append({"name": f"clamp_{side}", "pos": r([body_c[0], yc, top + 0.5 * CLAMP_HEIGHT]),
                       "half_size": r([body_h[0], CLAMP_HALF_THICKNESS, 0.5 * CLAMP_HEIGHT])})
    return {
        "boxes": [
            {"name": "workpiece", "pos": r(body_c), "half_size": r(body_h)},
            *clamps,
            {"name": "table", "pos": r([0.5 * (t_x0 + t_x1), 0.0, t_top - 0.5 * TABLE_HEIGHT]),
             "half_size": r([0.5 * (t_x1 - t_x0), t_y, 0.5 * TABLE_HEIGHT])},
            {"name": "floor", "pos": [0.0, 0.0, -0.05], "half_size": [3.0, 3.0, 0.05]},
        ],
    }


def _instance(name, tasks):
    return {
        "name": name,
        "tool_length": TOOL_LENGTH,
        "window_deg": PAPER_WINDOW,
        "home": None,
        "tasks": tasks,
        "sequence": None,
        "environment": _environment(tasks),
    }


# ---- output ----

def _fmt_vectors(vs, decimals):
    return "[" + ",\n      ".join("[" + ", ".join(f"{x:.{decimals}f}" for x in v) + "]" for v in vs) + "]"


def to_json(inst) -> str:
    """DESIGN.md §4 JSON, one point per line; points to 1 µm, normals to 1e-9."""
    head = {k: inst[k] for k in ("name", "tool_length", "window_deg", "home")}
    lines = ["{"]
    lines += [f"  {json.dumps(k)}: {json.dumps(v)}," for k, v in head.items()]
    lines.append('  "tasks": [')
    task_txt = []
    for t in inst["tasks"]:
        task_txt.append(
            "    {" + f'"name": {json.dumps(t["name"])},\n'
            f'     "points": {_fmt_vectors(t["points"], 6)},\n'
            f'     "normals": {_fmt_vectors(t["normals"], 9)},\n'
            f'     "window_deg": {json.dumps(t["window_deg"])}' + "}"
        )
    lines.append(",\n".join(task_txt))
    lines.append("  ],")
    lines.append(f'  "sequence": {json.dumps(inst["sequence"])},')
    env = inst["environment"]
    lines.append('  "environment": {')
    lines.append(",\n".join(f"    {json.dumps(k)}: [\n" + ",\n".join(f"      {json.dumps(o)}" for o in v) + "]"
                            for k, v in env.items()))
    lines.append("  }")
    lines.append("}")
    return "\n".join(lines) + "\n"


def measure(path, n_k: int = 16) -> None:
    """Print how many IK solutions at ``n_k`` middle-window node points per task collide."""
    import jax.numpy as jnp

    import jaxseq
    from jaxseq._collision import CollisionArrays, env_arrays, robot_collision_free
    from jaxseq import CollisionSettings
    from jaxseq._feasibility import middle_goals
    from jaxseq._problem import kernel_geoms, load_problem

    robot, prob, cs = jaxseq.load_robot(), load_problem(path), CollisionSettings()
    p, R = middle_goals(prob, n_k)
    sol = jaxseq.ik_solve(robot, jnp.reshape(p, (-1, 3)), jnp.reshape(R, (-1, 3, 3)),
                          jaxseq.IKConfig(include_2pi=False))
    coll = CollisionArrays(env_arrays(kernel_geoms(prob.environment)), jnp.asarray(cs.margin_m), jnp.asarray(True))
    valid = np.asarray(sol.valid)
    free = valid & np.asarray(robot_collision_free(robot, sol.q, coll))
    n, f = int(valid.sum()), int(free.sum())
    print(f"{prob.name}: {n - f} of {n} IK solutions ({100.0 * (n - f) / n:.1f} %) at {n_k} middle-window node "
          f"points per task collide (margin {cs.margin_m} m)")
    per_task = free.reshape(prob.n_tasks, n_k, -1).any(-1).sum(-1)
    print("  collision-free node points per task: "
          + ", ".join(f"{name} {c}/{n_k}" for name, c in zip(prob.task_names, per_task)))


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    do_measure = "--measure" in argv
    argv = [a for a in argv if a != "--measure"]
    out_dir = pathlib.Path(argv[0]) if argv else ROOT / "configs" / "instances"
    sys.path.insert(0, str(ROOT))
    from jaxseq._problem import load_problem

    texts = {inst["name"]: to_json(inst) for inst in (test_a(), test_b())}
    # validate every file before writing any, and write each atomically
    with tempfile.TemporaryDirectory() as tmp:
        for name, text in texts.items():
            path = pathlib.Path(tmp) / f"{name}.json"
            path.write_text(text)
            prob = load_problem(path)
            sizes = [len(p) for p in prob.points]
            print(f"{name}: {prob.n_tasks} tasks, {min(sizes)}-{max(sizes)} points per contour")
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, text in texts.items():
        path = out_dir / f"{name}.json"
        with tempfile.NamedTemporaryFile("w", dir=out_dir, delete=False, suffix=".tmp") as f:
            f.write(text)
        os.replace(f.name, path)
        print(f"wrote {path}")
    if do_measure:
        for name in texts:
            measure(out_dir / f"{name}.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
