"""A user's part as an instance: closed contours from CSV point lists or from a mesh.

:func:`part_instance` reads a source file, places its contours in the robot base frame
and writes an instance JSON (:mod:`jaxseq._problem`) that :func:`~jaxseq.load_problem`
loads; ``jaxseq contours`` is its command line.  The guide is ``docs/contours.md``.

Sources (lengths in the file's unit times ``scale``, in the part's own frame):

* **CSV** (``.csv``): one file, a header row, one row per point; ``,`` ``;`` or tab
  separated; lines starting with ``#`` are comments.  Columns, in any order:
  ``x, y, z`` (required), ``nx, ny, nz`` (optional, all three or none: the outward
  surface normal), ``contour`` (optional: the contour's name; the rows of one contour are
  consecutive; without the column the whole file is one contour named after the file).
  A contour is closed implicitly (its last point joins its first) or explicitly (its
  last row repeats its first).  An implicit closing step longer than
  :data:`OPEN_GAP_FACTOR` times the contour's longest other step is refused as an open
  polyline.  Without normals, every point of a contour gets the normal of the contour's
  best-fit plane, signed to agree with ``normal_hint``.
* **Mesh** (``.stl``, ``.obj``, ``.ply``, read by ``trimesh``): a surface (sheet) mesh.
  Its boundary loops, chains of edges that belong to one face only, are the contours:
  the cut-outs (loops the surface surrounds) and, with ``outer=True``, the outer edge.
  A loop vertex's normal is the angle-weighted mean of the normals of the faces that
  meet there, each by the right-hand rule of its winding (``flip_normals`` turns them
  all over).  A closed (watertight) mesh has no boundary loop and is refused.

Then every contour is resampled at ``spacing`` (m, along the polyline; vertices where
it turns by more than ``corner_deg`` are kept, so straight edges stay straight and
corners stay sharp), ordered counter-clockwise about its normal (``direction``; seen
from the tool side, as the shipped instances), and placed by ``pose`` (the part frame
in the robot base frame, 4x4; :func:`pose_matrix`).

Every problem with a source is a :class:`ContourError` (a :class:`ProblemError`) whose
one-line message names the file; nothing is written then.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import pathlib
import tempfile
from typing import Mapping, NamedTuple, Sequence

import numpy as np

from .._problem import ProblemError, _quat_to_mat, load_problem, parse_window

MESH_SUFFIXES = (".stl", ".obj", ".ply")
CSV_SUFFIXES = (".csv",)
PAPER_WINDOW_DEG = {"a": [30, 150], "b": [-15, 15], "c": [0, 10]}  # the paper's evaluation window
TOOL_LENGTH = 0.25  # m, the shipped instances' tool
MESH_SPACING = 0.005  # m between resampled mesh contour points
CORNER_DEG = 20.0  # a polyline vertex turning more than this is a corner, kept by the resampling
MIN_POINTS = 4  # fewer points than this: a degenerate loop
# points closer than this (m) are one point (the instance loader's zero-length piece)
DUP_TOL = 1e-9
# implicit closing step longer than this times the longest other step: an open polyline
OPEN_GAP_FACTOR = 4.0
# |cos| between a missing normal's hint and the plane normal below this: no sign to read
MIN_HINT_COS = 0.1
# second singular value / first of a contour's centred points below this: collinear
MIN_PLANE_RATIO = 1e-6
CSV_COLUMNS = ("contour", "x", "y", "z", "nx", "ny", "nz")
DIRECTIONS = ("ccw", "cw", "keep")


class ContourError(ProblemError):
    """A contour source (CSV or mesh) cannot become an instance; nothing was written."""


class Contour(NamedTuple):
    """One closed contour: ``points (P, 3)`` m and unit outward ``normals (P, 3)``; the last
    point joins the first.  ``outer``: a mesh's outer edge (False for holes and CSV)."""

    name: str
    points: np.ndarray
    normals: np.ndarray
    outer: bool = False


def _failer(path):
    def fail(msg: str):
        raise ContourError(f"{path}: {msg}")

    return fail


# ------------------------------------------------------------------ placement

def _rpy_matrix(rpy_deg) -> np.ndarray:
    r, p, y = np.radians(np.asarray(rpy_deg, np.float64))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def pose_matrix(xyz=(0.0, 0.0, 0.0), rpy_deg=None, quat=None) -> np.ndarray:
    """``T_base_part (4, 4)``: the part frame in the robot base frame.

    ``xyz``: origin (m).  Rotation by ``rpy_deg`` = (roll, pitch, yaw) degrees about the
    base's fixed x, then y, then z axes, ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (URDF's rpy;
    KUKA's ``A, B, C`` are yaw, pitch, roll of the same matrix), or by ``quat`` = (w, x,
    y, z) (normalised here); neither: no rotation.
    """
    xyz = np.asarray(xyz, np.float64)
    if xyz.shape != (3,) or not np.all(np.isfinite(xyz)):
        raise ValueError(f"pose: expected 3 finite numbers x, y, z (m), got {xyz.tolist()}")
    if rpy_deg is not None and quat is not None:
        raise ValueError("pose: give roll/pitch/yaw or a quaternion, not both")
    R = np.eye(3)
    if rpy_deg is not None:
        rpy = np.asarray(rpy_deg, np.float64)
        if rpy.shape != (3,) or not np.all(np.isfinite(rpy)):
            raise ValueError(f"pose: expected 3 finite angles roll, pitch, yaw (deg), got {rpy.tolist()}")
        R = _rpy_matrix(rpy)
    elif quat is not None:
        q = np.asarray(quat, np.float64)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
            raise ValueError(f"pose: expected a non-zero quaternion w, x, y, z, got {q.tolist()}")
        R = _quat_to_mat(q / np.linalg.norm(q))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, xyz
    return T


def place(contours: Sequence[Contour], T_base_part) -> list[Contour]:
    """The contours moved from the part frame into the robot base frame by ``T_base_part (4, 4)``."""
    T = np.asarray(T_base_part, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    return [c._replace(points=c.points @ R.T + t, normals=c.normals @ R.T) for c in contours]


# ------------------------------------------------------------------ loop geometry

def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def vector_area(points: np.ndarray) -> np.ndarray:
    """``(3,)`` vector area of a closed polygon ``(P, 3)``: normal to it by the right-hand
    rule of its order, as long as its area (m²) where it is planar."""
    return 0.5 * np.cross(points, np.roll(points, -1, axis=0)).sum(axis=0)


def loop_length(points: np.ndarray) -> float:
    """Length (m) of the closed polygon ``points (P, 3)``, the closing step included."""
    return float(np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1).sum())


def orient(contour: Contour, direction: str = "ccw") -> Contour:
    """``contour`` running counter-clockwise (``"ccw"``) or clockwise (``"cw"``) about its
    mean normal (right-hand rule), or as it is (``"keep"``)."""
    if direction not in DIRECTIONS:
        raise ValueError(f"direction: expected one of {', '.join(DIRECTIONS)}, got {direction!r}")
    if direction == "keep":
        return contour
    s = float(vector_area(contour.points) @ contour.normals.mean(axis=0))
    if (s < 0) == (direction == "ccw"):
        return contour._replace(points=contour.points[::-1].copy(), normals=contour.normals[::-1].copy())
    return contour


def resample(contour: Contour, spacing: float, corner_deg: float = CORNER_DEG) -> Contour:
    """``contour`` resampled about every ``spacing`` m along its closed polyline.

    Vertices where the polyline turns by more than ``corner_deg`` are kept; each stretch
    between two of them (or the whole loop, starting at point 0, when there are none) is
    cut into ``max(1, round(length / spacing))`` equal steps.  Normals are interpolated
    linearly along the polyline and renormalised.
    """
    p, n = contour.points, contour.normals
    step = np.roll(p, -1, axis=0) - p
    d_in = p - np.roll(p, 1, axis=0)
    cos = np.sum(d_in * step, axis=1) / np.maximum(
        np.linalg.norm(d_in, axis=1) * np.linalg.norm(step, axis=1), 1e-300)
    corners = np.flatnonzero(cos < math.cos(math.radians(corner_deg)))
    start = int(corners[0]) if corners.size else 0
    p, n = np.roll(p, -start, axis=0), np.roll(n, -start, axis=0)
    closed_p, closed_n = np.vstack([p, p[:1]]), np.vstack([n, n[:1]])
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed_p, axis=0), axis=1))])
    breaks = np.append(cum[(corners - start) % len(p)] if corners.size else [0.0], cum[-1])
    breaks = np.unique(breaks)
    s = []
    for s0, s1 in zip(breaks[:-1], breaks[1:]):
        m = max(1, int(round((s1 - s0) / spacing)))
        s.append(s0 + np.arange(m) * (s1 - s0) / m)
    s = np.concatenate(s)
    pts = np.stack([np.interp(s, cum, closed_p[:, d]) for d in range(3)], axis=1)
    nrm = _unit(np.stack([np.interp(s, cum, closed_n[:, d]) for d in range(3)], axis=1))
    return contour._replace(points=pts, normals=nrm)


def _dedup(points: np.ndarray, normals: np.ndarray):
    """Drop points that coincide with their predecessor (within :data:`DUP_TOL`)."""
    keep = np.ones(len(points), bool)
    keep[1:] = np.linalg.norm(np.diff(points, axis=0), axis=1) > DUP_TOL
    return points[keep], normals[keep]


# ------------------------------------------------------------------ CSV

def read_csv(path, scale: float = 1.0, normal_hint=(0.0, 0.0, 1.0)) -> list[Contour]:
    """The contours of a CSV point list (module docstring), in the part frame, not resampled.

    ``scale``: metres per file unit (0.001 for mm).  ``normal_hint (3,)``: the side the
    normals of contours without ``nx, ny, nz`` point to (part frame).
    """
    path = pathlib.Path(path)
    fail = _failer(path)
    lines, rows, header = _csv_table(path, fail)
    has_n = all(c in header for c in ("nx", "ny", "nz"))
    cols = {c: header.index(c) for c in header}
    groups: dict[str, list] = {}
    order: list[str] = []
    for (lineno, _), row in zip(lines[1:], rows[1:]):
        if len(row) != len(header):
            fail(f"line {lineno}: {len(row)} fields for {len(header)} columns")
        name = row[cols["contour"]].strip() if "contour" in cols else path.stem
        if not name:
            fail(f"line {lineno}: empty contour name")
        if name in groups and order[-1] != name:
            fail(f"line {lineno}: contour {name!r} continues after contour {order[-1]!r}; "
                 "the rows of one contour must be consecutive")
        values = [_csv_number(row[cols[c]].strip(), c, lineno, fail)
                  for c in (("x", "y", "z", "nx", "ny", "nz") if has_n else ("x", "y", "z"))]
        if name not in groups:
            groups[name] = []
            order.append(name)
        groups[name].append((lineno, values))
    return [_csv_contour(name, groups[name], scale, has_n, normal_hint, fail) for name in order]


def _csv_table(path: pathlib.Path, fail) -> tuple[list, list, list]:
    """``(lines [(line number, text)], rows, header)`` of a CSV contour file, the header checked."""
    if not path.is_file():
        fail("contour file not found")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        fail(f"not a text file: {e}")
    lines = [(i, line) for i, line in enumerate(text.splitlines(), 1)
             if line.strip() and not line.lstrip().startswith("#")]
    if len(lines) < 2:
        fail("expected a header row (x, y, z[, nx, ny, nz][, contour]) and point rows")
    try:
        dialect = csv.Sniffer().sniff(lines[0][1], delimiters=",;\t")
    except csv.Error:
        dialect = csv.excel
    rows = list(csv.reader(io.StringIO("\n".join(line for _, line in lines)), dialect))
    header = [c.strip().lower() for c in rows[0]]
    for c in header:
        if c not in CSV_COLUMNS:
            fail(f"line {lines[0][0]}: unknown column {c!r} (expected {', '.join(CSV_COLUMNS)})")
    if len(set(header)) != len(header):
        fail(f"line {lines[0][0]}: a column appears twice")
    for c in "xyz":
        if c not in header:
            fail(f"line {lines[0][0]}: column {c!r} missing (header: {', '.join(header)})")
    has_n = [c in header for c in ("nx", "ny", "nz")]
    if any(has_n) and not all(has_n):
        fail(f"line {lines[0][0]}: give all of nx, ny, nz or none")
    return lines, rows, header


def _csv_number(cell: str, column: str, lineno: int, fail) -> float:
    try:
        v = float(cell)
    except ValueError:
        fail(f"line {lineno}: {column} = {cell!r} is not a number")
    if not math.isfinite(v):
        fail(f"line {lineno}: {column} = {cell}, expected a finite number")
    return v


def _csv_contour(name, rows, scale, has_normals, normal_hint, fail) -> Contour:
    first_line = rows[0][0]
    label = f"contour {name!r} (line {first_line})"
    data = np.array([v for _, v in rows], np.float64)
    points = data[:, :3] * scale
    if has_normals:
        length = np.linalg.norm(data[:, 3:], axis=1)
        bad = np.flatnonzero(length < 1e-9)
        if bad.size:
            fail(f"line {rows[bad[0]][0]}: zero-length normal")
        normals = data[:, 3:] / length[:, None]
    else:
        normals = np.zeros_like(points)
    points, normals = _dedup(points, normals)
    explicit = len(points) > 1 and np.linalg.norm(points[-1] - points[0]) <= DUP_TOL
    if explicit:  # the last row repeats the first: closed on purpose
        points, normals = points[:-1], normals[:-1]
    if len(points) < MIN_POINTS:
        fail(f"{label}: a closed contour needs at least {MIN_POINTS} distinct points, got {len(points)}")
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    gap = float(np.linalg.norm(points[0] - points[-1]))
    if not explicit and gap > OPEN_GAP_FACTOR * steps.max():
        fail(f"{label}: looks like an open polyline: its last point is {gap:.4g} m from its first, "
             f"{gap / steps.max():.1f}x its longest step; close it by repeating the first point at the end")
    if not has_normals:
        centred = points - points.mean(axis=0)
        _, sv, vt = np.linalg.svd(centred, full_matrices=False)
        if sv[1] <= MIN_PLANE_RATIO * sv[0]:
            fail(f"{label}: the points are collinear (a degenerate loop)")
        hint = np.asarray(normal_hint, np.float64)
        hint = hint / np.linalg.norm(hint)
        plane_n = vt[2]
        cos = float(plane_n @ hint)
        if abs(cos) < MIN_HINT_COS:
            fail(f"{label}: no normals given and the contour's plane holds the normal hint "
                 f"{hint.round(3).tolist()}: give nx, ny, nz columns or another hint (--normal)")
        normals = np.tile(plane_n * np.sign(cos), (len(points), 1))
    return Contour(name, points, normals)


# ------------------------------------------------------------------ mesh

def _face_normals_and_angles(V: np.ndarray, F: np.ndarray):
    """Unit right-hand normals ``(F, 3)`` of the faces and their corner angles ``(F, 3)`` rad."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    normals = _unit(np.cross(b - a, c - a))

    def angle(u, v):
        cos = np.sum(u * v, axis=1) / np.maximum(np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1), 1e-300)
        return np.arccos(np.clip(cos, -1.0, 1.0))

    return normals, np.stack([angle(b - a, c - a), angle(c - b, a - b), angle(a - c, b - c)], axis=1)


def _boundary_edges(F: np.ndarray):
    """Directed boundary edges ``(E, 2)`` (each in its face's winding) and whether every interior
    edge is wound consistently (met once in each direction)."""
    directed = F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    key = np.sort(directed, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    per_edge = counts[inverse]
    interior = per_edge == 2
    # an interior edge wound the same way by both faces: the same directed pair twice
    _, dir_counts = np.unique(directed[interior], axis=0, return_counts=True)
    return directed[per_edge == 1], bool(np.all(dir_counts == 1))


def _chain_loops(edges: np.ndarray, V: np.ndarray, fail) -> list[np.ndarray]:
    """Vertex index loops from directed boundary edges; a vertex two loops share is refused."""
    nxt = {}
    for a, b in edges:
        if a in nxt:
            fail(f"vertex {int(a)} at {V[a].round(6).tolist()} starts two boundary edges "
                 "(boundary loops touch there); separate them in the mesh")
        nxt[int(a)] = int(b)
    loops, seen = [], set()
    for a0, _ in edges:
        a0 = int(a0)
        if a0 in seen:
            continue
        loop, a = [], a0
        while a not in seen:
            seen.add(a)
            loop.append(a)
            if a not in nxt:
                fail(f"vertex {a} at {V[a].round(6).tolist()} ends a boundary chain that does not close")
            a = nxt[a]
        if a != a0:
            fail(f"vertex {a} at {V[a].round(6).tolist()} joins two boundary chains")
        loops.append(np.array(loop))
    return loops


def _mesh_boundary(path: pathlib.Path, scale: float, fail) -> tuple:
    """``(V (v, 3) m, F (f, 3), boundary edges)`` of a surface mesh file, its faces wound
    consistently."""
    if not path.is_file():
        fail("mesh file not found")
    if path.suffix.lower() not in MESH_SUFFIXES:
        fail(f"not a mesh file (expected {', '.join(MESH_SUFFIXES)})")
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as e:  # trimesh raises many kinds on a bad file
        fail(f"trimesh cannot read it: {(str(e).splitlines() or [type(e).__name__])[0]}")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        fail("no triangles in the mesh")
    # one vertex per position: OBJ/PLY files split vertices at texture and normal seams,
    # which would read as open edges
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    V = np.asarray(mesh.vertices, np.float64) * scale
    if not np.all(np.isfinite(V)):
        fail("the mesh has non-finite vertex coordinates")
    F = np.asarray(mesh.faces, np.int64)
    edges, consistent = _boundary_edges(F)
    if not consistent:
        # an orientable sheet exported with mixed windings: make them agree (the sign may
        # come out either way; the written normals say which, flip_normals turns them)
        trimesh.repair.fix_winding(mesh)
        F = np.asarray(mesh.faces, np.int64)
        edges, consistent = _boundary_edges(F)
        if not consistent:
            fail("the faces cannot be wound consistently (a non-orientable or non-manifold mesh)")
    if len(edges) == 0:
        fail("no boundary loop: the mesh is closed (watertight); jaxseq takes the open edges of a "
             "surface (sheet) mesh as contours, e.g. the part's visible face with its cut-outs")
    return V, F, edges


def read_mesh(path, scale: float = 1.0, outer: bool = False, flip_normals: bool = False) -> list[Contour]:
    """The boundary loops of a surface mesh (module docstring), in the part frame, not resampled.

    Holes are named ``hole_1, hole_2, ...`` in the order the mesh meets them, the outer
    edge(s) (``outer=True`` only) ``outer_1, ...``.  ``scale``: metres per file unit.
    """
    path = pathlib.Path(path)
    fail = _failer(path)
    V, F, edges = _mesh_boundary(path, scale, fail)
    face_n, angles = _face_normals_and_angles(V, F)
    vertex_n = np.zeros_like(V)
    for j in range(3):
        np.add.at(vertex_n, F[:, j], face_n * angles[:, j:j + 1])
    vertex_n = _unit(vertex_n)
    if flip_normals:
        vertex_n = -vertex_n
    contours, n_outer, n_hole, skipped = [], 0, 0, 0
    for loop in _chain_loops(edges, V, fail):
        p, n = V[loop], vertex_n[loop]
        # boundary edges run with their face on the left: counter-clockwise about the face
        # normal round the outer edge, clockwise round a hole (independent of flip_normals)
        is_outer = float(vector_area(p) @ n.mean(axis=0)) > 0
        if flip_normals:
            is_outer = not is_outer
        if is_outer and not outer:
            skipped += 1
            continue
        if is_outer:
            n_outer += 1
        else:
            n_hole += 1
        contours.append(Contour(f"outer_{n_outer}" if is_outer else f"hole_{n_hole}", p, n, is_outer))
    if not contours:
        fail(f"no hole boundary loop ({skipped} outer edge{'s' if skipped != 1 else ''}; "
             "--outer / outer=True takes it as a contour)")
    return contours


# ------------------------------------------------------------------ instance

def read_contours(path, scale: float = 1.0, outer: bool = False, flip_normals: bool = False,
                  normal_hint=(0.0, 0.0, 1.0)) -> list[Contour]:
    """:func:`read_csv` or :func:`read_mesh` by the file's suffix (part frame, not resampled)."""
    path = pathlib.Path(path)
    suffix = path.suffix.lower()
    if suffix in CSV_SUFFIXES:
        return read_csv(path, scale, normal_hint)
    if suffix in MESH_SUFFIXES:
        return read_mesh(path, scale, outer, flip_normals)
    _failer(path)(f"unknown kind of file (expected {', '.join(CSV_SUFFIXES + MESH_SUFFIXES)})")


def _json_text(data: dict) -> str:
    """Instance JSON with one point per line; points and normals to 1e-9 (m)."""

    def vectors(vs):
        return "[" + ",\n      ".join("[" + ", ".join(f"{x:.9f}" for x in v) + "]" for v in vs) + "]"

    lines = ["{"] + [f"  {json.dumps(k)}: {json.dumps(v)}," for k, v in data.items() if k not in ("tasks", "sequence")]
    tasks = [f'    {{"name": {json.dumps(t["name"])},\n     "points": {vectors(t["points"])},\n'
             f'     "normals": {vectors(t["normals"])},\n     "window_deg": {json.dumps(t["window_deg"])}}}'
             for t in data["tasks"]]
    lines += ['  "tasks": [', ",\n".join(tasks), "  ],", f'  "sequence": {json.dumps(data["sequence"])}', "}"]
    return "\n".join(lines) + "\n"


def _window_dict(w, where: str, fail) -> dict:
    rows = parse_window(w, where, fail)
    return {k: [float(lo), float(hi)] for k, (lo, hi) in zip("abc", rows)}


def part_instance(source, out, pose=None, *, name: str | None = None, scale: float = 1.0,
                  spacing: float | None = None, corner_deg: float = CORNER_DEG, direction: str = "ccw",
                  tool_length: float = TOOL_LENGTH, window_deg=None, task_windows: Mapping | None = None,
                  outer: bool = False, flip_normals: bool = False, normal_hint=(0.0, 0.0, 1.0), robot=None):
    """Write the instance of a part's contours to ``out`` and return it loaded (:class:`~jaxseq.Problem`).

    ``source``: a CSV point list or a mesh (module docstring).  ``pose``: ``T_base_part
    (4, 4)`` (:func:`pose_matrix`; default identity).  ``scale``: metres per file unit.
    ``spacing`` (m): resampling step, default :data:`MESH_SPACING` for a mesh and none
    (points as given) for CSV; ``corner_deg``: turns kept as corners.  ``direction``:
    ``"ccw"`` | ``"cw"`` about the normal, or ``"keep"`` the source's order.
    ``tool_length`` (m) and ``window_deg`` (``{"a": [lo, hi], ...}`` or ``(3, 2)``, degrees;
    default the paper's) as in the instance format; ``task_windows``: ``{task name:
    window}`` for the tasks with their own.  ``outer``, ``flip_normals``: see
    :func:`read_mesh`; ``normal_hint``: see :func:`read_csv`.  ``robot``: when given, every
    task must have a configuration in its window that the bare robot reaches in range
    (:func:`jaxseq._feasibility.task_feasibility`, without the cell: the part has none yet).

    The file is written (atomically) only after it has loaded; every problem is a
    :class:`ContourError` naming ``source``.
    """
    source, out = pathlib.Path(source), pathlib.Path(out)
    fail = _failer(source)
    for what, x, unit in (("scale", scale, ""), ("spacing", spacing, " m"), ("tool length", tool_length, " m")):
        if x is not None and not (math.isfinite(x) and x > 0):
            fail(f"{what} must be > 0{unit}, got {x:g}")
    window = _window_dict(PAPER_WINDOW_DEG if window_deg is None else window_deg, "window_deg", fail)
    contours = read_contours(source, scale, outer, flip_normals, normal_hint)
    own = _own_windows(task_windows or {}, [c.name for c in contours], fail)
    if spacing is None and source.suffix.lower() in MESH_SUFFIXES:
        spacing = MESH_SPACING
    if spacing is not None:
        contours = _resampled(contours, spacing, corner_deg, fail)
    contours = place([orient(c, direction) for c in contours], np.eye(4) if pose is None else pose)
    data = {
        "name": name or source.stem,
        "tool_length": float(tool_length),
        "window_deg": window,
        "home": None,
        "tasks": [{"name": c.name, "points": c.points.tolist(), "normals": c.normals.tolist(),
                   "window_deg": own.get(c.name)} for c in contours],
        "sequence": None,
    }
    return _write_instance(data, out, robot, fail)


def _own_windows(task_windows: Mapping, names: list, fail) -> dict:
    """``{task: window dict}`` of the tasks with their own window, each naming a contour."""
    own = {}
    for task, w in task_windows.items():
        if task not in names:
            fail(f"task window for {task!r}: no such contour (contours: {', '.join(names)})")
        own[task] = _window_dict(w, f"window_deg of task {task!r}", fail)
    return own


def _resampled(contours: list, spacing: float, corner_deg: float, fail) -> list:
    """Every contour resampled at ``spacing`` m (corners kept), each still a closed contour."""
    out = []
    for c in contours:
        r = resample(c, spacing, corner_deg)
        if len(r.points) < MIN_POINTS:
            fail(f"contour {c.name!r} ({loop_length(c.points):.4g} m long): {len(r.points)} points "
                 f"at spacing {spacing:g} m, a closed contour needs at least {MIN_POINTS}: use a smaller spacing")
        out.append(r)
    return out


def _write_instance(data: dict, out: pathlib.Path, robot, fail):
    """Write the instance ``data`` to ``out`` atomically once it loads (and, with ``robot``,
    every task is reachable); returns it loaded."""
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(_json_text(data))
        what = "the instance does not load"
        try:  # messages name the source, not the temporary file
            problem = load_problem(tmp)
            if robot is not None:
                from .._feasibility import task_feasibility

                what = "placed by this pose, the robot cannot reach a task"
                task_feasibility(robot, problem)
        except ProblemError as e:
            fail(f"{what}: {str(e).removeprefix(f'{tmp}: ')}")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return dataclasses.replace(problem, path=out)


# ------------------------------------------------------------------ command line

CONTOURS_HELP = "write an instance from a part: the cut-outs of a mesh (STL/OBJ/PLY) or CSV point lists"
CONTOURS_DESCRIPTION = (
    "Read closed contours from SOURCE (a surface mesh: its boundary loops with the faces' normals; "
    "or a CSV with columns x, y, z[, nx, ny, nz][, contour]), resample them, place them in the robot "
    "base frame by --pose and write an instance JSON that `jaxseq run` loads. Guide: docs/contours.md.")


def add_arguments(p) -> None:
    """The ``jaxseq contours`` options on the argparse parser ``p``."""
    p.add_argument("source", help="mesh (.stl, .obj, .ply) or point list (.csv)")
    p.add_argument("--out", required=True, help="instance JSON to write")
    p.add_argument("--pose", nargs="+", type=float, metavar="V",
                   help="the part frame in the robot base frame: X Y Z (m), then ROLL PITCH YAW (deg, "
                        "fixed axes x, y, z) or QW QX QY QZ; default: the identity")
    p.add_argument("--scale", type=float, default=1.0, help="metres per file unit (0.001 for mm); default 1")
    p.add_argument("--spacing", type=float, help=f"point spacing in m (mesh default {MESH_SPACING}; "
                                                   "CSV default: points as given)")
    p.add_argument("--corner-deg", type=float, default=CORNER_DEG, help="turns above this are kept as corners")
    p.add_argument("--direction", choices=DIRECTIONS, default="ccw",
                   help="contour direction about its normal (ccw: counter-clockwise seen from the tool side)")
    p.add_argument("--tool-length", type=float, default=TOOL_LENGTH, help="m, flange to tool tip")
    p.add_argument("--window", nargs=6, type=float, metavar=("A_LO", "A_HI", "B_LO", "B_HI", "C_LO", "C_HI"),
                   help="the instance's orientation window in degrees (default: the paper's 30 150 -15 15 0 10)")
    p.add_argument("--task-window", nargs=7, action="append", default=[],
                   metavar=("TASK", "A_LO", "A_HI", "B_LO", "B_HI", "C_LO", "C_HI"),
                   help="a window for one task (repeatable)")
    p.add_argument("--name", help="instance name (default: the source's file name)")
    p.add_argument("--outer", action="store_true", help="mesh: take the outer edge as a contour too")
    p.add_argument("--flip-normals", action="store_true", help="mesh: normals against the faces' winding")
    p.add_argument("--normal", nargs=3, type=float, default=[0.0, 0.0, 1.0], metavar=("NX", "NY", "NZ"),
                   help="CSV without normals: the side the plane normal points to (part frame); default 0 0 1")
    p.add_argument("--check", action="store_true", help="also check with IK that every task is reachable")


def run_cli(args) -> int:
    """``jaxseq contours``: write the instance, print one line per task."""
    fail = _failer(args.source)
    v = args.pose or [0.0, 0.0, 0.0]
    if len(v) not in (3, 6, 7):
        fail(f"--pose: expected X Y Z [ROLL PITCH YAW | QW QX QY QZ], got {len(v)} numbers")
    try:
        T = pose_matrix(v[:3], rpy_deg=v[3:] if len(v) == 6 else None, quat=v[3:] if len(v) == 7 else None)
    except ValueError as e:
        fail(f"--{e}")
    task_windows = {}
    for t in args.task_window:
        try:
            task_windows[t[0]] = np.array([float(x) for x in t[1:]]).reshape(3, 2).tolist()
        except ValueError:
            fail(f"--task-window {' '.join(t)}: expected a task name and 6 numbers")
    robot = None
    if args.check:
        from .._robot import load_robot

        robot = load_robot()
    problem = part_instance(
        args.source, args.out, T, name=args.name, scale=args.scale, spacing=args.spacing,
        corner_deg=args.corner_deg, direction=args.direction, tool_length=args.tool_length,
        window_deg=None if args.window is None else np.reshape(args.window, (3, 2)).tolist(),
        task_windows=task_windows, outer=args.outer, flip_normals=args.flip_normals,
        normal_hint=args.normal, robot=robot)
    for i, name in enumerate(problem.task_names):
        p, n = problem.points[i], problem.normals[i]
        print(f"{name}: {len(p)} points, {loop_length(p):.4f} m, centre {p.mean(axis=0).round(4).tolist()} m, "
              f"mean normal {_unit(n.mean(axis=0)).round(3).tolist()} (robot base frame)")
    print(f"wrote {problem.path} ({problem.n_tasks} tasks{', all reachable' if args.check else ''})")
    return 0
