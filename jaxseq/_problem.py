"""Instance files (JSON, DESIGN.md §4): loading and validation (feasibility: :mod:`jaxseq._feasibility`).

::

    {"name": "test_b", "tool_length": 0.25,
     "window_deg": {"a": [30, 150], "b": [-15, 15], "c": [0, 10]},
     "home": null,
     "tasks": [{"name": "vent_1", "points": [[x, y, z], ...],
                "normals": [[nx, ny, nz], ...], "window_deg": null}],
     "sequence": null,
     "environment": {
       "boxes": [{"name": "table", "pos": [1.6, 0, 0.3], "half_size": [0.5, 0.8, 0.3],
                  "euler_deg": [0, 0, 0]}],
       "cylinders": [{"name": "post", "pos": [x, y, z], "radius": 0.1, "half_height": 0.4,
                      "quat": [1, 0, 0, 0]}],
       "meshes": [{"name": "part", "file": "part.stl", "pos": [x, y, z], "scale": [1, 1, 1]}]}}

Points and normals are in metres in the robot base frame; a contour is closed
implicitly.  ``home``: optional joint vector, the KUKA axis values A1..A6 (rad).  ``sequence``: optional fixed
order, as 0-based task indices or task names.  A task's ``window_deg`` (null:
the instance's) follows DESIGN.md §1: ``a`` within [0, 180]; ``b`` and ``c`` are
arcs on a circle, any ``lower <= upper`` with width <= 360 (signed ranges such as
[-15, 15] are valid).

``environment`` (optional; the robot's cell, in the robot base frame, m): ``boxes``
(``half_size``, all > 0), ``cylinders`` (``radius``, ``half_height`` > 0, axis along the
geom's z) and ``meshes`` (``file``: an STL or OBJ path relative to the instance file,
loaded by MuJoCo; optional ``scale``, > 0).  Every object has a unique ``name``, a
``pos`` and at most one of ``quat`` (w, x, y, z; normalised) or ``euler_deg`` (rotations
about x, then the new y, then the new z, MuJoCo's default ``eulerseq="xyz"``); neither
means no rotation.  The collision check sees a mesh as its stand-in box
(:func:`mesh_stand_in`): the bounding box of its vertices in MuJoCo's principal-axis
frame of the mesh, which contains the mesh's convex hull (what MuJoCo collides), so
the check is conservative there.  Renders and MuJoCo's own distances use the mesh.

Every problem with the file is a :class:`ProblemError` whose one-line message
names the file and the key or task.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from typing import Mapping, NamedTuple

import numpy as np

from ._contour import Tasks, make_tasks
from ._validate import is_number as _is_number, show as _show

TOP_KEYS = {"name", "tool_length", "window_deg", "home", "tasks", "sequence", "environment"}
ENV_KEYS = ("boxes", "cylinders", "meshes")
ENV_OBJECT_KEYS = {
    "boxes": ({"name", "pos", "half_size"}, {"quat", "euler_deg"}),
    "cylinders": ({"name", "pos", "radius", "half_height"}, {"quat", "euler_deg"}),
    "meshes": ({"name", "pos", "file"}, {"quat", "euler_deg", "scale"}),
}
MESH_SUFFIXES = (".stl", ".obj")
MIN_QUAT_NORM = 1e-9  # a quaternion shorter than this has no direction
TOP_REQUIRED = ("tool_length", "window_deg", "tasks")
TASK_KEYS = {"name", "points", "normals", "window_deg"}
TASK_REQUIRED = ("points", "normals")
WINDOW_KEYS = ("a", "b", "c")
MIN_POINTS = 3
# normals shorter than this are treated as zero: no direction can be read from them
MIN_NORMAL_LENGTH = 1e-9
# consecutive points closer than this (m) leave a zero-length spline piece
MIN_POINT_SPACING = 1e-9
# |cos| between a normal and the contour's chord tangent above this: the normal
# lies (almost) along the contour and Gram-Schmidt cannot build X_w from it
MAX_NORMAL_TANGENT_COS = 0.95
# a window range may be this far (deg) past its bounds: decimal rounding in files
WINDOW_EPS_DEG = 1e-9


class ProblemError(ValueError):
    """An instance file is missing, malformed, or describes an impossible problem."""


@dataclasses.dataclass(frozen=True)
class EnvGeom:
    """One object of the instance's environment, in the robot base frame (m).

    ``size``: box half-sizes, ``(radius, half_height, 0)`` of a cylinder, or the mesh
    ``scale``; ``mesh``: the mesh file (absolute) or None.
    """

    name: str
    kind: str  # "box" | "cylinder" | "mesh"
    pos: tuple  # (3,)
    quat: tuple  # (4,) w, x, y, z, unit
    size: tuple  # (3,)
    mesh: pathlib.Path | None = None

    @property
    def R_world_geom(self) -> np.ndarray:
        return _quat_to_mat(np.asarray(self.quat))


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _euler_xyz_quat(deg) -> np.ndarray:
    """Quaternion of intrinsic x-y-z rotations (MuJoCo's default ``eulerseq``)."""
    q = np.array([1.0, 0.0, 0.0, 0.0])
    for axis, a in enumerate(np.radians(deg)):
        r = np.zeros(4)
        r[0], r[1 + axis] = math.cos(a / 2), math.sin(a / 2)
        w1, v1, w2, v2 = q[0], q[1:], r[0], r[1:]
        q = np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])
    return q / np.linalg.norm(q)


def mjcf_geoms(environment, name_prefix: str = "env_") -> tuple[str, str]:
    """``(asset XML, worldbody XML)`` of the environment as MuJoCo geoms (meshes by file)."""
    assets, geoms = [], []
    for g in environment:
        pos = " ".join(f"{x:.12g}" for x in g.pos)
        quat = " ".join(f"{x:.12g}" for x in g.quat)
        name = name_prefix + g.name
        if g.kind == "box":
            geoms.append(f'<geom name="{name}" type="box" pos="{pos}" quat="{quat}" '
                         f'size="{" ".join(f"{x:.12g}" for x in g.size)}" rgba="0.6 0.6 0.62 1"/>')
        elif g.kind == "cylinder":
            geoms.append(f'<geom name="{name}" type="cylinder" pos="{pos}" quat="{quat}" '
                         f'size="{g.size[0]:.12g} {g.size[1]:.12g}" rgba="0.5 0.55 0.6 1"/>')
        else:
            scale = " ".join(f"{x:.12g}" for x in g.size)
            assets.append(f'<mesh name="{name}_mesh" file="{g.mesh}" scale="{scale}"/>')
            geoms.append(f'<geom name="{name}" type="mesh" mesh="{name}_mesh" pos="{pos}" quat="{quat}" '
                         f'rgba="0.7 0.7 0.75 1"/>')
    return "\n".join(assets), "\n".join(geoms)


def mesh_stand_in(geom: EnvGeom):
    """The box the collision kernel uses for a mesh: ``(R_world_box (3, 3), p_world_box (3,),
    half_size (3,))``, the vertices' bounding box in MuJoCo's principal-axis mesh frame
    (contains the convex hull; see the module docstring)."""
    import mujoco

    asset, body = mjcf_geoms([geom])
    m = mujoco.MjModel.from_xml_string(f"<mujoco><asset>{asset}</asset><worldbody>{body}</worldbody></mujoco>")
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    start, count = int(m.mesh_vertadr[0]), int(m.mesh_vertnum[0])
    v = np.asarray(m.mesh_vert[start:start + count], np.float64)  # geom frame
    lo, hi = v.min(axis=0), v.max(axis=0)
    R = d.geom_xmat[0].reshape(3, 3).copy()
    return R, d.geom_xpos[0] + R @ (0.5 * (lo + hi)), np.maximum(0.5 * (hi - lo), 1e-9)


def kernel_geoms(environment) -> list:
    """The environment as the collision kernel's ``(kind, R, p, size)`` boxes and cylinders."""
    out = []
    for g in environment:
        if g.kind == "mesh":
            out.append(("box", *mesh_stand_in(g)))
        else:
            out.append((g.kind, g.R_world_geom, np.asarray(g.pos), np.asarray(g.size)))
    return out


def _orientation(o: Mapping, label: str, fail) -> np.ndarray:
    """An environment object's unit quaternion ``(4,)`` [w, x, y, z]: ``quat``, ``euler_deg`` or none."""
    if "quat" in o and "euler_deg" in o:
        fail(f"{label}: give quat or euler_deg, not both")
    if "quat" in o:
        qv = o["quat"]
        if not isinstance(qv, list) or len(qv) != 4:
            fail(f"{label}.quat: expected 4 numbers [w, x, y, z], got {_show(qv)}")
        quat = np.array([_number(x, f"{label}.quat[{i}]", fail) for i, x in enumerate(qv)])
        if np.linalg.norm(quat) < MIN_QUAT_NORM:
            fail(f"{label}.quat: zero quaternion")
        return quat / np.linalg.norm(quat)
    if "euler_deg" in o:
        return _euler_xyz_quat(_vector(o["euler_deg"], f"{label}.euler_deg", 3, fail))
    return np.array([1.0, 0.0, 0.0, 0.0])


def _shape(key: str, o: Mapping, label: str, base: pathlib.Path, fail) -> tuple:
    """``(kind, size (3,), mesh file or None)`` of an object of the list ``key``."""
    def positive(k):
        v = _number(o[k], f"{label}.{k}", fail)
        if v <= 0:
            fail(f"{label}.{k}: must be > 0 m, got {v:g}")
        return v

    if key == "boxes":
        size = _vector(o["half_size"], f"{label}.half_size", 3, fail)
        if np.any(size <= 0):
            fail(f"{label}.half_size: every half-size must be > 0 m, got {size.tolist()}")
        return "box", size, None
    if key == "cylinders":
        return "cylinder", np.array([positive("radius"), positive("half_height"), 0.0]), None
    f = o["file"]
    if not isinstance(f, str) or not f:
        fail(f"{label}.file: expected a file path, got {_show(f)}")
    mesh = (base / f).resolve()
    if mesh.suffix.lower() not in MESH_SUFFIXES:
        fail(f"{label}.file: {f!r} is not an STL or OBJ file")
    if not mesh.is_file():
        fail(f"{label}.file: mesh file {str(mesh)!r} not found")
    size = _vector(o.get("scale", [1.0, 1.0, 1.0]), f"{label}.scale", 3, fail)
    if np.any(size <= 0):
        fail(f"{label}.scale: must be > 0, got {size.tolist()}")
    return "mesh", size, mesh


def _env_object(key: str, j: int, o, names: set, base: pathlib.Path, fail) -> EnvGeom:
    """Object ``j`` of the environment's list ``key``, checked (its name added to ``names``)."""
    label = f"environment.{key}[{j}]"
    if not isinstance(o, Mapping):
        fail(f"{label}: expected an object, got {_show(o)}")
    name = o.get("name")
    if not isinstance(name, str) or not name:
        fail(f"{label}.name: expected a non-empty string, got {_show(name)}")
    label = f"environment.{key}[{j}] ({name!r})"
    required, optional = ENV_OBJECT_KEYS[key]
    bad = sorted(set(o) - required - optional)
    if bad:
        fail(f"{label}.{bad[0]}: unknown key (expected {', '.join(sorted(required | optional))})")
    for r in sorted(required):
        if r not in o:
            fail(f"{label}.{r}: missing")
    if name in names:
        fail(f"{label}.name: {name!r} is used twice in the environment")
    names.add(name)
    pos = _vector(o["pos"], f"{label}.pos", 3, fail)
    quat = _orientation(o, label, fail)
    kind, size, mesh = _shape(key, o, label, base, fail)
    geom = EnvGeom(name, kind, tuple(pos.tolist()), tuple(quat.tolist()), tuple(size.tolist()), mesh)
    if mesh is not None:
        try:
            mesh_stand_in(geom)
        except ValueError as e:
            fail(f"{label}.file: MuJoCo cannot load the mesh: {str(e).splitlines()[0]}")
    return geom


def _parse_environment(env, base: pathlib.Path, fail) -> tuple:
    """The instance's ``environment`` as :class:`EnvGeom` s (``base``: the folder mesh files are relative to)."""
    if env is None:
        return ()
    if not isinstance(env, Mapping):
        fail(f"environment: expected an object with {', '.join(ENV_KEYS)}, got {_show(env)}")
    unknown = sorted(set(env) - set(ENV_KEYS))
    if unknown:
        fail(f"environment.{unknown[0]}: unknown key (expected {', '.join(ENV_KEYS)})")
    out, names = [], set()
    for key in ENV_KEYS:
        items = env.get(key, [])
        if not isinstance(items, list):
            fail(f"environment.{key}: expected a list of objects, got {_show(items)}")
        out.extend(_env_object(key, j, o, names, base, fail) for j, o in enumerate(items))
    return tuple(out)


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """A loaded instance.  Angles of windows in degrees (as written), lengths in m.

    ``points[i]``, ``normals[i]`` (unit): ``(P_i, 3)``; ``windows_deg``:
    ``(n_tasks, 3, 2)`` after any override; ``home``: ``(6,)`` rad (A1..A6) or None;
    ``sequence``: tuple of task indices or None; ``tasks``: the splines
    (:class:`jaxseq._contour.Tasks`, windows in rad); ``environment``: tuple of
    :class:`EnvGeom` (empty: no cell geometry).
    """

    name: str
    path: pathlib.Path
    tool_length: float
    window_deg: np.ndarray
    home: np.ndarray | None
    task_names: tuple[str, ...]
    points: list
    normals: list
    windows_deg: np.ndarray
    sequence: tuple[int, ...] | None
    tasks: Tasks
    environment: tuple = ()  # of EnvGeom

    @property
    def n_tasks(self) -> int:
        return len(self.task_names)


def _number(x, where: str, fail) -> float:
    if not _is_number(x):
        fail(f"{where}: expected a number, got {_show(x)}")
    if not math.isfinite(x):
        fail(f"{where}: expected a finite number, got {x}")
    return float(x)


def _vectors(x, where: str, dim: int, fail) -> np.ndarray:
    """A list of ``dim``-vectors of finite numbers -> ``(n, dim)`` float64."""
    if not isinstance(x, list):
        fail(f"{where}: expected a list of [{', '.join('xyz'[:dim])}] triples, got {_show(x)}")
    out = np.empty((len(x), dim))
    for i, v in enumerate(x):
        if not isinstance(v, list) or len(v) != dim:
            fail(f"{where}[{i}]: expected {dim} numbers, got {_show(v)}")
        for j, c in enumerate(v):
            out[i, j] = _number(c, f"{where}[{i}][{j}]", fail)
    return out


def _vector(x, where: str, dim: int, fail) -> np.ndarray:
    """``dim`` finite numbers -> ``(dim,)`` float64."""
    if not isinstance(x, list) or len(x) != dim:
        fail(f"{where}: expected {dim} numbers, got {_show(x)}")
    return np.array([_number(c, f"{where}[{j}]", fail) for j, c in enumerate(x)])


def parse_window(w, where: str, fail) -> np.ndarray:
    """``{"a": [l, u], "b": [l, u], "c": [l, u]}`` (deg) -> ``(3, 2)``, validated.

    Also accepts a ``(3, 2)`` nested sequence.  ``fail(msg)`` raises.
    """
    if isinstance(w, Mapping):
        unknown = sorted(set(w) - set(WINDOW_KEYS))
        if unknown:
            fail(f"{where}.{unknown[0]}: unknown key (expected a, b, c)")
        missing = [k for k in WINDOW_KEYS if k not in w]
        if missing:
            fail(f"{where}.{missing[0]}: missing")
        rows = [w[k] for k in WINDOW_KEYS]
    elif isinstance(w, (list, tuple, np.ndarray)) and len(w) == 3:
        rows = [list(np.asarray(r).tolist()) if isinstance(r, np.ndarray) else r for r in w]
    else:
        fail(f"{where}: expected {{\"a\": [lo, hi], \"b\": [lo, hi], \"c\": [lo, hi]}} in degrees, got {_show(w)}")
    out = np.empty((3, 2))
    for i, (key, r) in enumerate(zip(WINDOW_KEYS, rows)):
        if not isinstance(r, (list, tuple)) or len(r) != 2:
            fail(f"{where}.{key}: expected [lower, upper] in degrees, got {_show(r)}")
        lo = _number(r[0], f"{where}.{key}[0]", fail)
        hi = _number(r[1], f"{where}.{key}[1]", fail)
        if lo > hi:
            fail(f"{where}.{key}: lower {lo:g} > upper {hi:g}")
        if key == "a" and (lo < -WINDOW_EPS_DEG or hi > 180 + WINDOW_EPS_DEG):
            fail(f"{where}.a: [{lo:g}, {hi:g}] leaves [0, 180] (a is a polar angle)")
        if key != "a" and hi - lo > 360 + WINDOW_EPS_DEG:
            fail(f"{where}.{key}: [{lo:g}, {hi:g}] is wider than 360 degrees")
        out[i] = lo, hi
    return out


class _TaskRecord(NamedTuple):
    name: str
    points: np.ndarray  # (m, 3) m
    normals: np.ndarray  # (m, 3)
    window: np.ndarray  # (3, 2) deg


def _parse_task(t, i: int, default_window: np.ndarray, fail) -> _TaskRecord:
    if not isinstance(t, Mapping):
        fail(f"tasks[{i}]: expected an object, got {_show(t)}")
    label = f"tasks[{i}]"
    name = t.get("name", f"task_{i}")
    if not isinstance(name, str) or not name:
        fail(f"{label}.name: expected a non-empty string, got {_show(name)}")
    label = f"tasks[{i}] ({name!r})"
    unknown = sorted(set(t) - TASK_KEYS)
    if unknown:
        fail(f"{label}.{unknown[0]}: unknown key (expected {', '.join(sorted(TASK_KEYS))})")
    for key in TASK_REQUIRED:
        if key not in t:
            fail(f"{label}.{key}: missing")
    points = _vectors(t["points"], f"{label}.points", 3, fail)
    normals = _vectors(t["normals"], f"{label}.normals", 3, fail)
    if len(points) < MIN_POINTS:
        fail(f"{label}.points: a closed contour needs at least {MIN_POINTS} points, got {len(points)}")
    if len(normals) != len(points):
        fail(f"{label}.normals: {len(normals)} normals for {len(points)} points")
    length = np.linalg.norm(normals, axis=1)
    bad = np.flatnonzero(length < MIN_NORMAL_LENGTH)
    if bad.size:
        fail(f"{label}.normals[{bad[0]}]: zero-length normal")
    normals = normals / length[:, None]
    step = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)
    bad = np.flatnonzero(step < MIN_POINT_SPACING)
    if bad.size:
        j = bad[0]
        fail(f"{label}.points[{j}]: coincides with points[{(j + 1) % len(points)}] (zero-length piece)")
    chord = np.roll(points, -1, axis=0) - np.roll(points, 1, axis=0)
    chord_len = np.linalg.norm(chord, axis=1)
    cos = np.abs(np.sum(chord * normals, axis=1)) / np.maximum(chord_len, MIN_POINT_SPACING)
    bad = np.flatnonzero(cos > MAX_NORMAL_TANGENT_COS)
    if bad.size:
        fail(f"{label}.normals[{bad[0]}]: (nearly) parallel to the contour; normals must point off the surface")
    w = t.get("window_deg")
    window = default_window if w is None else parse_window(w, f"{label}.window_deg", fail)
    return _TaskRecord(name, points, normals, window)


def _parse_sequence(seq, names: tuple[str, ...], fail):
    if seq is None:
        return None
    if not isinstance(seq, list):
        fail(f"sequence: expected null or a list of task indices or names, got {_show(seq)}")
    out = []
    for j, s in enumerate(seq):
        if isinstance(s, str):
            if s not in names:
                fail(f"sequence[{j}]: no task named {s!r}")
            out.append(names.index(s))
        elif isinstance(s, int) and not isinstance(s, bool):
            if not 0 <= s < len(names):
                fail(f"sequence[{j}]: task index {s} outside 0..{len(names) - 1}")
            out.append(s)
        else:
            fail(f"sequence[{j}]: expected a task index or name, got {_show(s)}")
    if sorted(out) != list(range(len(names))):
        missing = sorted(set(range(len(names))) - set(out))
        what = f"misses task {names[missing[0]]!r}" if missing else "repeats a task"
        fail(f"sequence: must visit every task exactly once; it {what}")
    return tuple(out)


def _read_json(path: pathlib.Path, fail) -> dict:
    """The instance file's top-level object, its keys checked."""
    if path.is_dir():
        fail("a folder, not an instance file")
    if not path.is_file():
        fail("instance file not found")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        fail(f"not valid JSON: {str(e).splitlines()[0]}")
    if not isinstance(data, dict):
        fail(f"expected a JSON object at the top level, got {_show(data)}")
    unknown = sorted(set(data) - TOP_KEYS)
    if unknown:
        fail(f"{unknown[0]}: unknown key (expected {', '.join(sorted(TOP_KEYS))})")
    for key in TOP_REQUIRED:
        if key not in data:
            fail(f"{key}: missing")
    return data


def _home(home, fail):
    """``home`` as ``(6,)`` rad, or None."""
    if home is None:
        return None
    if not isinstance(home, list) or len(home) != 6:
        fail(f"home: expected null or the 6 axis values A1..A6 (rad), got {_show(home)}")
    return np.array([_number(x, f"home[{j}]", fail) for j, x in enumerate(home)])


def _parse_tasks(tasks_in, window: np.ndarray, fail) -> list:
    """Every task's :class:`_TaskRecord` (``window``: the instance's, for tasks without their own)."""
    if not isinstance(tasks_in, list) or not tasks_in:
        fail(f"tasks: expected a non-empty list of tasks, got {_show(tasks_in)}")
    parsed = [_parse_task(t, i, window, fail) for i, t in enumerate(tasks_in)]
    names = [p.name for p in parsed]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        fail(f"tasks: task name {dup!r} is used twice")
    return parsed


def load_problem(path, window_override_deg=None, dtype=None) -> Problem:
    """Load and validate an instance file.

    ``window_override_deg``: optional window (``{"a": .., "b": .., "c": ..}`` or
    ``(3, 2)``, degrees) that replaces the instance's and every task's own window
    (experiments sweep windows over a fixed workpiece).  ``dtype``: float dtype
    of the splines (default: JAX's default float).
    """
    path = pathlib.Path(path)

    def fail(msg: str):
        raise ProblemError(f"{path}: {msg}")

    data = _read_json(path, fail)
    name = data.get("name", path.stem)
    if not isinstance(name, str) or not name:
        fail(f"name: expected a non-empty string, got {_show(name)}")
    tool_length = _number(data["tool_length"], "tool_length", fail)
    if tool_length <= 0:
        fail(f"tool_length: must be > 0 m, got {tool_length:g}")
    window = parse_window(data["window_deg"], "window_deg", fail)
    if window_override_deg is not None:
        window = parse_window(window_override_deg, "window override", fail)
    home = _home(data.get("home"), fail)
    parsed = _parse_tasks(data["tasks"], window, fail)
    names = tuple(p.name for p in parsed)
    points = [p.points for p in parsed]
    normals = [p.normals for p in parsed]
    windows = np.stack([window if window_override_deg is not None else p.window for p in parsed])
    sequence = _parse_sequence(data.get("sequence"), names, fail)
    environment = _parse_environment(data.get("environment"), path.parent, fail)
    tasks = make_tasks(points, normals, np.radians(windows), dtype=dtype)
    return Problem(
        name=name,
        path=path,
        tool_length=tool_length,
        window_deg=window,
        home=home,
        task_names=names,
        points=points,
        normals=normals,
        windows_deg=windows,
        sequence=sequence,
        tasks=tasks,
        environment=environment,
    )
