"""Instance files: the shipped instances, their reachability, and every validation error."""

import copy
import json
import math
import pathlib
import re
import sys

import numpy as np
import pytest

from jaxseq._feasibility import task_feasibility
from jaxseq._feasibility import middle_goals
from jaxseq._problem import ProblemError, load_problem

ROOT = pathlib.Path(__file__).resolve().parents[1]
INSTANCES = ROOT / "configs" / "instances"
N_K = 64  # evenly spaced k per task for the reachability checks (issue 4)
TOL = 1e-9  # float64 geometry of metre-scale data written to 1 um: comparisons of derived values
WRITE_TOL = 1e-6  # m, the instance files round points to 1 um
MAX_DIAGONAL_A = 0.090  # m
NORMAL_DRIFT = 1e-3  # rad: splined tangent vs the exact surface tangent at a sampled point


@pytest.fixture(scope="module")
def shipped():
    return {name: load_problem(INSTANCES / f"{name}.json") for name in ("test_a", "test_b")}


def test_shipped_instances_shape(shipped):
    a, b = shipped["test_a"], shipped["test_b"]
    assert (a.name, a.n_tasks) == ("test_a", 6)
    assert (b.name, b.n_tasks) == ("test_b", 15)
    for prob in (a, b):
        assert prob.tool_length == pytest.approx(0.25)
        np.testing.assert_array_equal(prob.window_deg, [[30, 150], [-15, 15], [0, 10]])
        np.testing.assert_array_equal(prob.windows_deg, np.broadcast_to(prob.window_deg, (prob.n_tasks, 3, 2)))
        np.testing.assert_allclose(np.asarray(prob.tasks.window), np.radians(prob.windows_deg), atol=TOL)
        assert prob.home is None and prob.sequence is None
        assert all(24 <= len(p) <= 64 for p in prob.points)
        for p, n in zip(prob.points, prob.normals):
            np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=TOL)
            # outward normals of a workpiece lying in front of the robot: upwards
            assert np.all(n[:, 2] > 0.5)
            assert np.all((p[:, 0] > 1.2) & (p[:, 0] < 2.0))


def _extent(p):
    """Largest in-surface size of a contour (m): its diameter."""
    d = p[:, None, :] - p[None, :, :]
    return np.sqrt((d * d).sum(-1)).max()


def test_shipped_geometry_matches_the_brief(shipped):
    sizes = [_extent(p) for p in shipped["test_a"].points]
    # nominal sizes 20-80 mm; a rounded 80 x 50 mm window's diagonal is ~89 mm
    assert min(sizes) >= 0.020 - WRITE_TOL and max(sizes) <= MAX_DIAGONAL_A
    span = np.ptp(np.concatenate(shipped["test_b"].points), axis=0)
    assert 1.2 < span[1] < 1.5  # dashboard about 1.4 m wide
    # doubly curved: the surface normals of test B turn in both directions
    normals = np.concatenate(shipped["test_b"].normals)
    assert np.ptp(normals[:, 0]) > 0.1 and np.ptp(normals[:, 1]) > 0.1


def test_make_instances_is_deterministic(tmp_path):
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import make_instances
    finally:
        sys.path.pop(0)
    assert make_instances.main([str(tmp_path)]) == 0
    for name in ("test_a", "test_b"):
        assert (tmp_path / f"{name}.json").read_text() == (INSTANCES / f"{name}.json").read_text()


@pytest.fixture(scope="module")
def reach(shipped, robot):
    # no collision check: reachability in the joint ranges (the collision-aware runs: test_feasibility.py)
    return {name: task_feasibility(robot, prob, n_k=N_K).middle for name, prob in shipped.items()}


@pytest.mark.parametrize("name", ["test_a", "test_b"])
def test_every_node_point_reachable_with_middle_orientation(reach, name):
    r = reach[name]
    assert r.shape[1] == N_K
    assert r.all(), f"{name}: unreachable (task, k): {np.argwhere(~r).tolist()}"


@pytest.mark.parametrize("name", ["test_a", "test_b"])
def test_reachable_by_closed_form_oracle(shipped, name):
    """Independent of jaxseq's IK: the analytic KR30 solver finds in-limit solutions too."""
    import closed_form_ik

    p, R = middle_goals(shipped[name], N_K)
    p, R = np.asarray(p[:, ::8]).reshape(-1, 3), np.asarray(R[:, ::8]).reshape(-1, 3, 3)
    counts = [len(closed_form_ik.solve(pi, Ri)) for pi, Ri in zip(p, R)]
    assert min(counts) >= 1


def test_middle_goal_geometry(shipped):
    """Window middle (a=90, b=0, c=5): flange R above the contour along the normal, z pointing down at it."""
    prob = shipped["test_a"]
    p, R = middle_goals(prob, N_K)
    for i in range(prob.n_tasks):
        k_knots = np.asarray(prob.tasks.knots[i, :1])
        assert k_knots[0] == 0.0
        p0, n0 = prob.points[i][0], prob.normals[i][0]
        # X_w is the file's normal made orthogonal to the spline tangent, which differs from
        # the surface's true tangent by the sampling of the outline
        np.testing.assert_allclose(np.asarray(p[i, 0]), p0 + prob.tool_length * n0, atol=prob.tool_length * NORMAL_DRIFT)
        np.testing.assert_allclose(np.asarray(R[i, 0, :, 2]), -n0, atol=NORMAL_DRIFT)


# ---- validation ----

def _circle(n=8, x=1.5, y=0.0, z=0.8, r=0.03):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return [[x + r * math.cos(a), y + r * math.sin(a), z] for a in t]


BASE = {
    "name": "tiny",
    "tool_length": 0.25,
    "window_deg": {"a": [30, 150], "b": [-15, 15], "c": [0, 10]},
    "home": None,
    "tasks": [
        {"name": "c1", "points": _circle(), "normals": [[0, 0, 1]] * 8, "window_deg": None},
        {"name": "c2", "points": _circle(y=0.1), "normals": [[0, 0, 2]] * 8, "window_deg": {"a": [60, 120], "b": [0, 360], "c": [-10, 10]}},
        {"name": "c3", "points": _circle(6, y=-0.1), "normals": [[0, 0.1, 1]] * 6},
    ],
    "sequence": None,
}


def _write(tmp_path, data, name="inst.json"):
    path = tmp_path / name
    path.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return path


def _mutated(fn):
    d = copy.deepcopy(BASE)
    fn(d)
    return d


def test_base_instance_loads(tmp_path):
    prob = load_problem(_write(tmp_path, BASE))
    assert prob.task_names == ("c1", "c2", "c3")
    np.testing.assert_array_equal(prob.windows_deg[1], [[60, 120], [0, 360], [-10, 10]])
    for i in (0, 2):  # null or absent window_deg: the instance's
        np.testing.assert_array_equal(prob.windows_deg[i], [[30, 150], [-15, 15], [0, 10]])
    np.testing.assert_allclose(np.linalg.norm(prob.normals[1], axis=1), 1.0, atol=TOL)
    assert prob.tasks.coeffs.shape[:2] == (3, 31)  # 8 points, padded to the smallest piece bucket


def test_optional_keys_and_sequence_by_name(tmp_path):
    d = _mutated(lambda d: (d.pop("name"), d.pop("home"), d.update(sequence=["c3", "c1", "c2"])))
    for t in d["tasks"]:
        t.pop("name")
    d["sequence"] = [2, 0, 1]
    prob = load_problem(_write(tmp_path, d, "noname.json"))
    assert prob.name == "noname" and prob.task_names == ("task_0", "task_1", "task_2")
    assert prob.sequence == (2, 0, 1)
    d2 = _mutated(lambda d: d.update(sequence=["c3", "c1", "c2"], home=[0, -0.5, 0.5, 0, 0.3, 0]))
    prob = load_problem(_write(tmp_path, d2))
    assert prob.sequence == (2, 0, 1)
    np.testing.assert_array_equal(prob.home, [0, -0.5, 0.5, 0, 0.3, 0])


def test_signed_and_full_circle_ranges_valid(tmp_path):
    d = _mutated(lambda d: d.update(window_deg={"a": [0, 180], "b": [-180, 180], "c": [350, 370]}))
    prob = load_problem(_write(tmp_path, d))
    np.testing.assert_array_equal(prob.window_deg, [[0, 180], [-180, 180], [350, 370]])


def test_window_override_replaces_every_window(tmp_path):
    over = {"a": [80, 100], "b": [-5, 5], "c": [0, 0]}
    prob = load_problem(_write(tmp_path, BASE), window_override_deg=over)
    np.testing.assert_array_equal(prob.windows_deg, np.broadcast_to([[80, 100], [-5, 5], [0, 0]], (3, 3, 2)))
    np.testing.assert_allclose(np.asarray(prob.tasks.window), np.radians(prob.windows_deg), atol=TOL)
    prob = load_problem(_write(tmp_path, BASE), window_override_deg=[[80, 100], [-5, 5], [0, 0]])
    np.testing.assert_array_equal(prob.window_deg, [[80, 100], [-5, 5], [0, 0]])
    with pytest.raises(ProblemError, match=r"window override\.a"):
        load_problem(_write(tmp_path, BASE), window_override_deg={"a": [-10, 100], "b": [0, 0], "c": [0, 0]})


def _set_task(i, key, value):
    def fn(d):
        d["tasks"][i][key] = value
    return fn


NAN = float("nan")
INF = float("inf")

BAD_CASES = [
    # (id, mutation, pattern the one-line message must contain)
    ("unknown top key", lambda d: d.update(tol=1), r"tol: unknown key"),
    ("unknown task key", _set_task(1, "colour", "red"), r"tasks\[1\] \('c2'\)\.colour: unknown key"),
    ("unknown window key", lambda d: d["window_deg"].update(d=[0, 1]), r"window_deg\.d: unknown key"),
    ("missing tasks", lambda d: d.pop("tasks"), r"tasks: missing"),
    ("missing points", lambda d: d["tasks"][0].pop("points"), r"tasks\[0\] \('c1'\)\.points: missing"),
    ("missing window c", lambda d: d["window_deg"].pop("c"), r"window_deg\.c: missing"),
    ("tool length type", lambda d: d.update(tool_length="25cm"), r"tool_length: expected a number"),
    ("tool length bool", lambda d: d.update(tool_length=True), r"tool_length: expected a number"),
    ("tool length zero", lambda d: d.update(tool_length=0.0), r"tool_length: must be > 0"),
    ("tool length negative", lambda d: d.update(tool_length=-0.1), r"tool_length: must be > 0"),
    ("tool length nan", lambda d: d.update(tool_length=NAN), r"tool_length: expected a finite number"),
    ("a below 0", lambda d: d["window_deg"].update(a=[-5, 150]), r"window_deg\.a: .* leaves \[0, 180\]"),
    ("a above 180", lambda d: d["window_deg"].update(a=[30, 181]), r"window_deg\.a: .* leaves \[0, 180\]"),
    ("b wider than 360", lambda d: d["window_deg"].update(b=[-190, 180]), r"window_deg\.b: .* wider than 360"),
    ("c wider than 360", lambda d: d["window_deg"].update(c=[0, 400]), r"window_deg\.c: .* wider than 360"),
    ("lower > upper", lambda d: d["window_deg"].update(c=[10, 0]), r"window_deg\.c: lower 10 > upper 0"),
    ("task window lower > upper", _set_task(0, "window_deg", {"a": [100, 90], "b": [0, 0], "c": [0, 0]}),
     r"tasks\[0\] \('c1'\)\.window_deg\.a: lower 100 > upper 90"),
    ("window range shape", lambda d: d["window_deg"].update(b=[0, 1, 2]), r"window_deg\.b: expected \[lower, upper\]"),
    ("window inf", lambda d: d["window_deg"].update(b=[-INF, 0]), r"window_deg\.b\[0\]: expected a finite number"),
    ("point nan", lambda d: d["tasks"][2]["points"][3].__setitem__(1, NAN),
     r"tasks\[2\] \('c3'\)\.points\[3\]\[1\]: expected a finite number"),
    ("normal inf", lambda d: d["tasks"][0]["normals"].__setitem__(2, [0, INF, 1]),
     r"tasks\[0\] \('c1'\)\.normals\[2\]\[1\]: expected a finite number"),
    ("point not a triple", lambda d: d["tasks"][0]["points"].__setitem__(0, [1.5, 0.0]),
     r"tasks\[0\] \('c1'\)\.points\[0\]: expected 3 numbers"),
    ("two points", _set_task(1, "points", [[1.5, 0, 0.8], [1.6, 0, 0.8]]),
     r"tasks\[1\] \('c2'\)\.points: a closed contour needs at least 3 points, got 2"),
    ("zero normal", lambda d: d["tasks"][1]["normals"].__setitem__(4, [0, 0, 0]),
     r"tasks\[1\] \('c2'\)\.normals\[4\]: zero-length normal"),
    ("length mismatch", _set_task(0, "normals", [[0, 0, 1]] * 7), r"tasks\[0\] \('c1'\)\.normals: 7 normals for 8 points"),
    ("duplicate point", lambda d: d["tasks"][0]["points"].__setitem__(1, d["tasks"][0]["points"][0]),
     r"tasks\[0\] \('c1'\)\.points\[0\]: coincides with points\[1\]"),
    ("normal along contour", lambda d: d["tasks"][0]["normals"].__setitem__(0, [0, 1, 0]),
     r"tasks\[0\] \('c1'\)\.normals\[0\]: \(nearly\) parallel to the contour"),
    ("no tasks", lambda d: d.update(tasks=[]), r"tasks: expected a non-empty list"),
    ("duplicate task name", _set_task(2, "name", "c1"), r"tasks: task name 'c1' is used twice"),
    ("home length", lambda d: d.update(home=[0, 0, 0]), r"home: expected null or the 6 axis values A1..A6"),
    ("home nan", lambda d: d.update(home=[0, 0, NAN, 0, 0, 0]), r"home\[2\]: expected a finite number"),
    ("sequence unknown name", lambda d: d.update(sequence=["c1", "c2", "c9"]), r"sequence\[2\]: no task named 'c9'"),
    ("sequence repeats", lambda d: d.update(sequence=[0, 1, 1]), r"sequence: must visit every task exactly once"),
    ("sequence index range", lambda d: d.update(sequence=[0, 1, 3]), r"sequence\[2\]: task index 3 outside 0\.\.2"),
    # environment (issue 7)
    ("env not an object", lambda d: d.update(environment=[1]), r"environment: expected an object"),
    ("env unknown section", lambda d: d.update(environment={"spheres": []}), r"environment\.spheres: unknown key"),
    ("env unknown object key", lambda d: d.update(environment={"boxes": [
        {"name": "t", "pos": [1, 0, 0], "half_size": [1, 1, 1], "colour": 1}]}),
     r"environment\.boxes\[0\] \('t'\)\.colour: unknown key"),
    ("env missing name", lambda d: d.update(environment={"boxes": [{"pos": [1, 0, 0], "half_size": [1, 1, 1]}]}),
     r"environment\.boxes\[0\]\.name: expected a non-empty string"),
    ("env missing size", lambda d: d.update(environment={"boxes": [{"name": "t", "pos": [1, 0, 0]}]}),
     r"environment\.boxes\[0\] \('t'\)\.half_size: missing"),
    ("env pos nan", lambda d: d.update(environment={"boxes": [{"name": "t", "pos": [1, NAN, 0], "half_size": [1, 1, 1]}]}),
     r"environment\.boxes\[0\] \('t'\)\.pos\[1\]: expected a finite number"),
    ("env negative half size", lambda d: d.update(environment={"boxes": [
        {"name": "t", "pos": [1, 0, 0], "half_size": [1, -1, 1]}]}),
     r"environment\.boxes\[0\] \('t'\)\.half_size: every half-size must be > 0"),
    ("env zero radius", lambda d: d.update(environment={"cylinders": [
        {"name": "p", "pos": [1, 0, 0], "radius": 0, "half_height": 1}]}),
     r"environment\.cylinders\[0\] \('p'\)\.radius: must be > 0 m"),
    ("env zero quat", lambda d: d.update(environment={"boxes": [
        {"name": "t", "pos": [1, 0, 0], "half_size": [1, 1, 1], "quat": [0, 0, 0, 0]}]}),
     r"environment\.boxes\[0\] \('t'\)\.quat: zero quaternion"),
    ("env quat and euler", lambda d: d.update(environment={"boxes": [
        {"name": "t", "pos": [1, 0, 0], "half_size": [1, 1, 1], "quat": [1, 0, 0, 0], "euler_deg": [0, 0, 0]}]}),
     r"environment\.boxes\[0\] \('t'\): give quat or euler_deg, not both"),
    ("env duplicate name", lambda d: d.update(environment={"boxes": [
        {"name": "t", "pos": [1, 0, 0], "half_size": [1, 1, 1]}],
        "cylinders": [{"name": "t", "pos": [1, 0, 0], "radius": 1, "half_height": 1}]}),
     r"environment\.cylinders\[0\] \('t'\)\.name: 't' is used twice"),
    ("env missing mesh file", lambda d: d.update(environment={"meshes": [{"name": "m", "pos": [1, 0, 0], "file": "no.stl"}]}),
     r"environment\.meshes\[0\] \('m'\)\.file: mesh file .*no\.stl' not found"),
    ("env mesh suffix", lambda d: d.update(environment={"meshes": [{"name": "m", "pos": [1, 0, 0], "file": "m.ply"}]}),
     r"environment\.meshes\[0\] \('m'\)\.file: 'm\.ply' is not an STL or OBJ file"),
]


@pytest.mark.parametrize("case", BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_invalid_instance_one_line_error(tmp_path, case):
    _, mutate, pattern = case
    path = _write(tmp_path, _mutated(mutate))
    with pytest.raises(ProblemError) as err:
        load_problem(path)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: ")
    assert re.search(pattern, msg), msg


def test_missing_file_and_bad_json(tmp_path):
    with pytest.raises(ProblemError, match=r"nope\.json: instance file not found"):
        load_problem(tmp_path / "nope.json")
    (tmp_path / "dir.json").mkdir()
    with pytest.raises(ProblemError, match=r"dir\.json: a folder, not an instance file"):
        load_problem(tmp_path / "dir.json")
    with pytest.raises(ProblemError, match=r"bad\.json: not valid JSON"):
        load_problem(_write(tmp_path, '{"tasks": [', "bad.json"))
    with pytest.raises(ProblemError, match=r"list\.json: expected a JSON object"):
        load_problem(_write(tmp_path, "[1, 2]", "list.json"))


def test_unreachable_task_named(tmp_path, robot, reach):
    """A contour 6 m away (beyond the 2.7 m reach), with its window middle only: the one
    feasibility check names it and why.  Uses `reach` only to run after the shipped check,
    which compiled the same middle-goal IK.  A run's settings (collision check on, the +-2 pi
    variants, tests/test_cli.py's grid-IK chunk), so the window grid's kernel is the CLI tests'."""
    from jaxseq import CollisionSettings, IKConfig

    d = _mutated(_set_task(1, "points", _circle(x=6.0, y=0.1)))
    d["tasks"][1]["window_deg"] = {"a": [90, 90], "b": [0, 0], "c": [5, 5]}
    path = _write(tmp_path, d)
    prob = load_problem(path)
    with pytest.raises(ProblemError) as err:
        task_feasibility(robot, prob, IKConfig(include_2pi=True), CollisionSettings(), n_k=N_K, ik_chunk=256)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{path}: ")
    assert "tasks[1] ('c2'): no feasible configuration anywhere in its window" in msg
    assert msg.endswith("out of reach: no arm pose reaches any of these goals")
