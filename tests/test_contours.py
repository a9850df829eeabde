"""`jaxseq contours` / `jaxseq.part_instance`: a part's contours from a mesh or a CSV into an instance.

The mesh is a plate the test builds: 0.4 m x 0.3 m in its z = 0 plane, faces wound
counter-clockwise seen from +z (normal +z), with a rectangular cut-out (0.10 m x 0.05 m)
and a circular one (radius 0.03 m, a 64-gon).  Expectations come from that geometry and
from scipy's rotations, not from the code under test.
"""

import json
import math

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

import jaxseq
from jaxseq.app import cli
from jaxseq.app._part import vector_area
from jaxseq._problem import load_problem
from jaxseq.app._report import environment_record

CELL = 0.01  # m, the plate's grid
RECT = (0.05, 0.05, 0.15, 0.10)  # x0, y0, x1, y1 of the rectangular cut-out
CIRCLE_C, CIRCLE_R = np.array([0.28, 0.18]), 0.03
BLOCK = 16  # cells per side of the square block the circular cut-out's ring fills
POSE_XYZ, POSE_RPY = np.array([1.5, -0.1, 0.7]), np.array([10.0, -20.0, 30.0])
POS_TOL = 1e-6  # m: STL stores float32 coordinates


def _plate_mesh() -> trimesh.Trimesh:
    nx, ny = 40, 30
    s = BLOCK * CELL / 2
    tris = []
    for i in range(nx):
        for j in range(ny):
            x0, y0 = i * CELL, j * CELL
            xc, yc = x0 + CELL / 2, y0 + CELL / 2
            if RECT[0] < xc < RECT[2] and RECT[1] < yc < RECT[3]:
                continue
            if abs(xc - CIRCLE_C[0]) < s and abs(yc - CIRCLE_C[1]) < s:
                continue
            a, b, c, d = (x0, y0), (x0 + CELL, y0), (x0 + CELL, y0 + CELL), (x0, y0 + CELL)
            tris += [(a, b, c), (a, c, d)]
    # a ring of quads between the block's square outline (its grid vertices, counter-clockwise)
    # and the circle, at the angles of those vertices: a 64-gon
    k = np.arange(BLOCK) * CELL
    square = np.concatenate([np.stack([-s + k, -s + 0 * k], 1), np.stack([s + 0 * k, -s + k], 1),
                             np.stack([s - k, s + 0 * k], 1), np.stack([-s + 0 * k, s - k], 1)]) + CIRCLE_C
    ang = np.arctan2(*(square - CIRCLE_C).T[::-1])
    circle = CIRCLE_C + CIRCLE_R * np.stack([np.cos(ang), np.sin(ang)], 1)
    n = len(square)
    for j in range(n):
        q0, q1, c0, c1 = square[j], square[(j + 1) % n], circle[j], circle[(j + 1) % n]
        tris += [(c0, q0, q1), (c0, q1, c1)]
    T = np.array([[[*p, 0.0] for p in t] for t in tris])
    mesh = trimesh.Trimesh(T.reshape(-1, 3), np.arange(3 * len(T)).reshape(-1, 3), process=True)
    assert np.allclose(mesh.face_normals, [0, 0, 1]) and mesh.euler_number == -1  # a disc with two holes
    return mesh


@pytest.fixture(scope="module")
def plate_stl(tmp_path_factory):
    path = tmp_path_factory.mktemp("mesh") / "plate.stl"
    _plate_mesh().export(path)
    return path


def _R():
    # scipy's lowercase "xyz": rotations about the fixed x, then y, then z axes
    return Rotation.from_euler("xyz", POSE_RPY, degrees=True).as_matrix()


def _to_part(points):
    return (points - POSE_XYZ) @ _R()


def test_pose_matrix_against_scipy():
    T = jaxseq.pose_matrix(POSE_XYZ, rpy_deg=POSE_RPY)
    np.testing.assert_allclose(T[:3, :3], _R(), atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], POSE_XYZ)
    q = np.array([0.3, -0.2, 0.5, 0.7])  # w, x, y, z, not normalised
    Tq = jaxseq.pose_matrix(POSE_XYZ, quat=q)
    np.testing.assert_allclose(Tq[:3, :3], Rotation.from_quat(np.roll(q, -1)).as_matrix(), atol=1e-12)


def test_mesh_cut_outs_in_the_robot_frame(plate_stl, tmp_path):
    out = tmp_path / "plate.json"
    spacing = 0.004
    prob = jaxseq.part_instance(plate_stl, out, jaxseq.pose_matrix(POSE_XYZ, rpy_deg=POSE_RPY), spacing=spacing)
    again = load_problem(out)  # the written file loads through the instance loader
    assert again.task_names == prob.task_names == ("hole_1", "hole_2")
    assert again.tool_length == 0.25 and again.window_deg.tolist() == [[30, 150], [-15, 15], [0, 10]]
    by_size = sorted(range(2), key=lambda i: len(again.points[i]))
    circle, rect = (again.points[i] for i in by_size)
    normals = [again.normals[i] for i in by_size]

    for pts, nrm in zip((circle, rect), normals):
        part = _to_part(pts)
        np.testing.assert_allclose(part[:, 2], 0.0, atol=POS_TOL)  # in the plate's plane
        np.testing.assert_allclose(nrm, np.tile(_R()[:, 2], (len(nrm), 1)), atol=1e-6)  # R @ +z
        assert vector_area(part)[2] > 0  # counter-clockwise about the normal
        steps = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
        assert steps.max() < 1.3 * spacing and abs(steps.mean() - spacing) < 0.1 * spacing

    # the rectangle: on its outline, its four corners kept, its perimeter exact
    rp = _to_part(rect)[:, :2]
    lo, hi = np.array(RECT[:2]), np.array(RECT[2:])
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    np.testing.assert_allclose(np.max(np.abs(rp - centre) / half, axis=1), 1.0, atol=POS_TOL / half.min())
    for corner in ((RECT[0], RECT[1]), (RECT[2], RECT[1]), (RECT[2], RECT[3]), (RECT[0], RECT[3])):
        assert np.min(np.linalg.norm(rp - corner, axis=1)) < POS_TOL
    perimeter = lambda p: np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1).sum()
    assert perimeter(rect) == pytest.approx(2 * (2 * half).sum(), abs=1e-5)

    # the circle: on the 64-gon between its inscribed and its circumscribed radius
    r = np.linalg.norm(_to_part(circle)[:, :2] - CIRCLE_C, axis=1)
    max_half_angle = 0.5 * math.atan(2 / BLOCK)  # half the polygon's widest step, seen from the centre
    assert np.all(r <= CIRCLE_R + POS_TOL) and np.all(r >= CIRCLE_R * math.cos(max_half_angle) - POS_TOL)
    assert perimeter(circle) == pytest.approx(2 * math.pi * CIRCLE_R, rel=2e-3)


def test_mesh_outer_edge_and_flipped_normals(plate_stl, tmp_path):
    prob = jaxseq.part_instance(plate_stl, tmp_path / "a.json", outer=True)
    assert sorted(prob.task_names) == ["hole_1", "hole_2", "outer_1"]
    outer = prob.points[prob.task_names.index("outer_1")]
    assert np.linalg.norm(np.roll(outer, -1, axis=0) - outer, axis=1).sum() == pytest.approx(1.4, abs=1e-5)
    flipped = jaxseq.part_instance(plate_stl, tmp_path / "b.json", flip_normals=True)
    assert flipped.task_names == ("hole_1", "hole_2")  # still the cut-outs
    for pts, nrm in zip(flipped.points, flipped.normals):
        np.testing.assert_allclose(nrm, np.tile([0, 0, -1.0], (len(nrm), 1)), atol=1e-6)
        assert vector_area(pts)[2] < 0  # counter-clockwise about -z


@pytest.mark.parametrize("suffix", [".obj", ".ply"])
def test_other_mesh_formats_give_the_same_loops(plate_stl, tmp_path, suffix):
    src = tmp_path / f"plate{suffix}"
    _plate_mesh().export(src)
    ref = jaxseq.part_instance(plate_stl, tmp_path / "stl.json", outer=True)
    prob = jaxseq.part_instance(src, tmp_path / "other.json", outer=True)
    assert prob.task_names == ref.task_names
    for p, q in zip(prob.points, ref.points):
        np.testing.assert_allclose(p, q, atol=POS_TOL)


def _ellipse(n=40):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    normal = np.array([0.0, math.sin(0.3), math.cos(0.3)])  # a plane tilted about x
    u = np.array([1.0, 0, 0])
    v = np.cross(normal, u)
    return 40 * np.cos(t)[:, None] * u + 25 * np.sin(t)[:, None] * v + [100, 50, 20], normal  # mm


def test_csv_round_trip(tmp_path):
    pts, normal = _ellipse()
    sq = np.array([[0, 0, 0], [30, 0, 0], [30, 30, 0], [0, 30, 0], [0, 0, 0]], float)  # closed explicitly
    lines = ["# a comment", "contour;x;y;z;nx;ny;nz"]
    lines += ["ell;" + ";".join(repr(float(x)) for x in (*p, *normal)) for p in pts]
    lines += [f"sq;{p[0]};{p[1]};{p[2]};0;0;2" for p in sq]
    src = tmp_path / "part.csv"
    src.write_text("\n".join(lines) + "\n")
    T = jaxseq.pose_matrix(POSE_XYZ, rpy_deg=POSE_RPY)
    out = tmp_path / "part.json"
    jaxseq.part_instance(src, out, T, scale=0.001, direction="keep",
                         task_windows={"sq": {"a": [60, 120], "b": [0, 0], "c": [0, 5]}})
    prob = load_problem(out)
    assert prob.task_names == ("ell", "sq")
    np.testing.assert_allclose(_to_part(prob.points[0]), pts * 0.001, atol=2e-9)
    np.testing.assert_allclose(prob.normals[0], np.tile(_R() @ normal, (len(pts), 1)), atol=2e-9)
    np.testing.assert_allclose(_to_part(prob.points[1]), sq[:4] * 0.001, atol=2e-9)  # repeat dropped
    np.testing.assert_allclose(prob.windows_deg[1], [[60, 120], [0, 0], [0, 5]])
    np.testing.assert_allclose(prob.windows_deg[0], [[30, 150], [-15, 15], [0, 10]])
    data = json.loads(out.read_text())
    assert data["tasks"][0]["window_deg"] is None and data["sequence"] is None and data["home"] is None

    # no normals: the best-fit plane's, on the hint's side; ccw (the default) reverses a cw list
    src.write_text("x,y,z\n" + "\n".join(",".join(repr(float(x)) for x in p) for p in pts[::-1]) + "\n")
    prob = jaxseq.part_instance(src, out, scale=0.001, normal_hint=(0, 0, -1))
    assert prob.task_names == ("part",)
    np.testing.assert_allclose(prob.normals[0], np.tile(-normal, (len(pts), 1)), atol=1e-9)
    assert vector_area(prob.points[0]) @ -normal > 0
    np.testing.assert_allclose(prob.points[0][0], pts[-1] * 0.001, atol=1e-9)  # the list reversed


def test_cli_writes_a_loadable_instance(plate_stl, tmp_path, capsys):
    out = tmp_path / "sub" / "inst.json"
    args = ["contours", str(plate_stl), "--out", str(out), "--pose", *map(str, POSE_XYZ), "0.3", "0.1", "0.2", "0.927",
            "--spacing", "0.006", "--tool-length", "0.3", "--window", "20", "160", "-10", "10", "0", "0",
            "--task-window", "hole_2", "45", "135", "-5", "5", "0", "10", "--name", "plate_cell"]
    assert cli.main(args) == 0
    text = capsys.readouterr().out
    assert "hole_1:" in text and "hole_2:" in text and f"wrote {out}" in text
    prob = load_problem(out)
    assert prob.name == "plate_cell" and prob.tool_length == 0.3
    np.testing.assert_allclose(prob.windows_deg, [[[20, 160], [-10, 10], [0, 0]], [[45, 135], [-5, 5], [0, 10]]])
    q = np.array([0.3, 0.1, 0.2, 0.927])
    R = Rotation.from_quat(np.roll(q / np.linalg.norm(q), -1)).as_matrix()
    np.testing.assert_allclose(prob.normals[0], np.tile(R[:, 2], (len(prob.normals[0]), 1)), atol=1e-6)


def _closed_box(path):
    trimesh.creation.box((0.1, 0.1, 0.1)).export(path)


@pytest.mark.parametrize("name, make, kwargs, message", [
    ("missing.stl", None, {}, "mesh file not found"),
    ("missing.csv", None, {}, "contour file not found"),
    ("box.stl", _closed_box, {}, "no boundary loop: the mesh is closed"),
    ("nan.csv", "x,y,z\n0,0,0\n1,0,0\n1,1,nan\n0,1,0\n", {}, "line 4: z = nan, expected a finite number"),
    ("open.csv", "x,y,z\n" + "".join(f"{0.01 * i},0,{0.001 * (i % 2)}\n" for i in range(10)), {},
     "looks like an open polyline"),
    ("three.csv", "contour,x,y,z\nt,0,0,0\nt,1,0,0\nt,0,1,0\nt,0,0,0\n", {},
     "contour 't' (line 2): a closed contour needs at least 4 distinct points, got 3"),
    ("split.csv", "contour,x,y,z\na,0,0,0\nb,1,0,0\na,0,1,0\n", {}, "line 4: contour 'a' continues after contour 'b'"),
    ("along.csv", "x,y,z,nx,ny,nz\n0,0,0,1,0,0\n1,0,0,1,0,0\n2,0,0,1,0,0\n2,1,0,1,0,0\n0,1,0,1,0,0\n", {},
     "the instance does not load: tasks[0] ('along').normals[1]: (nearly) parallel to the contour"),
    ("coarse.stl", "plate", {"spacing": 0.1}, "m long): 2 points at spacing 0.1 m, a closed contour needs at least 4"),
    ("badwin.stl", "plate", {"task_windows": {"hole_1": [[0, 190], [0, 0], [0, 0]]}}, "leaves [0, 180]"),
    ("nohole.stl", "plate", {"task_windows": {"hole_7": [[0, 90], [0, 0], [0, 0]]}}, "no such contour"),
])
def test_bad_input_is_one_line_naming_the_file(tmp_path, plate_stl, name, make, kwargs, message):
    src = tmp_path / name
    if make == "plate":
        src.write_bytes(plate_stl.read_bytes())
    elif isinstance(make, str):
        src.write_text(make)
    elif make is not None:
        make(src)
    out = tmp_path / "out" / "inst.json"
    with pytest.raises(jaxseq.ContourError) as e:
        jaxseq.part_instance(src, out, **kwargs)
    msg = str(e.value)
    assert msg.startswith(f"{src}: ") and message in msg and "\n" not in msg, msg
    assert not out.exists() and (not out.parent.exists() or not any(out.parent.iterdir()))


def test_cli_error_is_one_line(tmp_path, capsys):
    out = tmp_path / "inst.json"
    assert cli.main(["contours", str(tmp_path / "nope.stl"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"jaxseq: error: {tmp_path / 'nope.stl'}: mesh file not found" and not out.exists()


def test_environment_record_uses_the_instance_keys(tmp_path):
    """summary.json's environment has the instance's names: fed back as an instance, the same cell."""
    pts, normal = _ellipse()
    mesh_file = tmp_path / "block.stl"
    trimesh.creation.box((0.2, 0.1, 0.05)).export(mesh_file)
    inst = {"tool_length": 0.25, "window_deg": {"a": [30, 150], "b": [-15, 15], "c": [0, 10]},
            "tasks": [{"name": "t", "points": (pts * 0.001).tolist(), "normals": [normal.tolist()] * len(pts)}],
            "environment": {
                "boxes": [{"name": "table", "pos": [1.5, 0, 0.3], "half_size": [0.5, 0.4, 0.3],
                           "euler_deg": [0, 0, 20]}],
                "cylinders": [{"name": "post", "pos": [1, 1, 0.5], "radius": 0.1, "half_height": 0.4}],
                "meshes": [{"name": "block", "pos": [1, -1, 0.2], "file": "block.stl", "scale": [1, 2, 1]}]}}
    (tmp_path / "a.json").write_text(json.dumps(inst))
    prob = load_problem(tmp_path / "a.json")
    rec = environment_record(prob)
    assert "size" not in json.dumps(rec).replace("half_size", "")
    back = {"boxes": [], "cylinders": [], "meshes": []}
    for r in rec:
        back[{"box": "boxes", "cylinder": "cylinders", "mesh": "meshes"}[r.pop("kind")]].append(r)
    (tmp_path / "b.json").write_text(json.dumps({**inst, "environment": back}))
    env = load_problem(tmp_path / "b.json").environment
    assert [(g.name, g.kind, g.mesh) for g in env] == [(g.name, g.kind, g.mesh) for g in prob.environment]
    for g, h in zip(env, prob.environment):
        np.testing.assert_allclose(g.pos + g.quat + g.size, h.pos + h.quat + h.size, atol=1e-12)
